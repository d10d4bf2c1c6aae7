#!/usr/bin/env bash
# setup-torch.sh: libtorch for porepatch's `tch` cargo feature (TorchScript descriptors, tensor
# batches, tensor hardest negatives, examples/train_hardnet.rs).
#
# tch 0.26 links against libtorch 2.13.0. This script installs torch==2.13.0 and
# torchvision==0.28.0 from PyPI into the project venv (.venv at the repository root, created with
# `python3 -m venv` when missing) and points torch-sys's build script and the runtime loader at
# the libtorch inside that wheel. Idempotent: pip skips pins that are already installed.
#
# Usage:
#   source tools/setup-torch.sh          # installs, then exports the variables into this shell
#   cargo test --features tch --test tch_train
#
#   tools/setup-torch.sh                 # installs, then prints `export …` lines, so also:
#   eval "$(tools/setup-torch.sh)"
#
# Variables set:
#   LIBTORCH_USE_PYTORCH=1   torch-sys asks `python3` for the libtorch of the installed wheel
#   PATH                     the venv's bin first, so that `python3` is the venv's
#   LD_LIBRARY_PATH          <venv site-packages>/torch/lib first (test and example binaries
#                            load libtorch_cpu.so etc. from there at run time)
# LIBTORCH_BYPASS_VERSION_CHECK is unset: the versions match, and a mismatch should fail loudly.
#
# The first `cargo build --features tch` compiles torch-sys's C++ wrapper (~2.5 min on 2 cores).
# The default build (no `tch` feature) needs none of this.

_pp_torch_setup() {
  local root venv py lib
  root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)" || return 1
  venv="$root/.venv"
  if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv" || return 1
  fi
  py="$venv/bin/python"
  # stdout of pip goes to stderr so that `eval "$(tools/setup-torch.sh)"` sees only exports.
  "$py" -m pip install --quiet --disable-pip-version-check \
    torch==2.13.0 torchvision==0.28.0 1>&2 || return 1
  lib="$("$py" -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))')" \
    || return 1
  if [ ! -f "$lib/libtorch_cpu.so" ] && [ ! -f "$lib/libtorch_cpu.dylib" ]; then
    echo "setup-torch.sh: no libtorch_cpu in $lib" >&2
    return 1
  fi
  _PP_TORCH_BIN="$venv/bin"
  _PP_TORCH_LIB="$lib"
}

if [ "${BASH_SOURCE[0]}" != "$0" ]; then
  # Sourced: export into the caller's shell; do not change its `set` options or exit it.
  if _pp_torch_setup; then
    export LIBTORCH_USE_PYTORCH=1
    case ":$PATH:" in
      ":$_PP_TORCH_BIN:"*) ;;
      *) export PATH="$_PP_TORCH_BIN:$PATH" ;;
    esac
    case ":${LD_LIBRARY_PATH:-}:" in
      *":$_PP_TORCH_LIB:"*) ;;
      *) export LD_LIBRARY_PATH="$_PP_TORCH_LIB${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" ;;
    esac
    unset LIBTORCH_BYPASS_VERSION_CHECK
    unset _PP_TORCH_BIN _PP_TORCH_LIB
    unset -f _pp_torch_setup
  else
    unset -f _pp_torch_setup
    echo "setup-torch.sh: setup failed" >&2
    return 1
  fi
else
  set -euo pipefail
  _pp_torch_setup
  printf 'export LIBTORCH_USE_PYTORCH=1\n'
  printf 'export PATH=%q:"$PATH"\n' "$_PP_TORCH_BIN"
  printf 'export LD_LIBRARY_PATH=%q"${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"\n' "$_PP_TORCH_LIB"
  printf 'unset LIBTORCH_BYPASS_VERSION_CHECK\n'
fi
