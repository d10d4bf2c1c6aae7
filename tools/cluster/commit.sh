#!/usr/bin/env bash
# The reducer of a distributed `porepatch build`: commits the version from the units' results
# and moves the ref (README, "Building on a cluster").
#
# Environment contract: PP_WORKSPACE, PP_STORE, PP_UNITS, PP_BUILD_ARGS and PORE_PATCH_BIN as in
# unit.sh, and
#   PP_REF                 the ref to set (required)
#   PP_COMMIT_WAIT_SECONDS keep retrying while units are still missing (exit 5) for up to this
#                          many seconds (default 0: try once). Engines that order jobs (Slurm's
#                          afterok) need none; a Kubernetes reducer Job uses it.
#   PP_COMMIT_POLL_SECONDS seconds between tries (default 120): each try hashes the workspace's
#                          input files again to derive the result keys.
# Exit codes as porepatch's: 0 committed, 5 subjects still without a result (named on stderr,
# with the units to re-run), others as in the README.
set -euo pipefail

: "${PP_WORKSPACE:?set PP_WORKSPACE to the workspace (subjects.toml)}"
: "${PP_STORE:?set PP_STORE to the store URL}"
: "${PP_REF:?set PP_REF to the ref to commit}"
wait_s="${PP_COMMIT_WAIT_SECONDS:-0}"
poll_s="${PP_COMMIT_POLL_SECONDS:-120}"
units_args=""
if [ -n "${PP_UNITS:-}" ]; then units_args="--units $PP_UNITS"; fi
# Word splitting of the option strings is intended; globbing is not.
set -f

deadline=$((SECONDS + wait_s))
while true; do
  rc=0
  # shellcheck disable=SC2086
  "${PORE_PATCH_BIN:-porepatch}" build --workspace "$PP_WORKSPACE" --store "$PP_STORE" \
    --ref "$PP_REF" --commit $units_args ${PP_BUILD_ARGS:-} || rc=$?
  if [ "$rc" -ne 5 ] || [ "$SECONDS" -ge "$deadline" ]; then exit "$rc"; fi
  echo "commit.sh: units still missing; retrying in $poll_s s" >&2
  sleep "$poll_s"
done
