#!/usr/bin/env bash
# The libFuzzer smoke (`.ci/run` runs it): every cargo-fuzz target built with coverage
# instrumentation on the stable toolchain (no sanitizer: `cargo fuzz build -s none` does the
# same), then run for a fixed number of inputs from a fixed seed — deterministic, never timed —
# on inputs of at most 64 KB, with libFuzzer's memory limits set low, so an amplification (an
# allocation above 512 MiB, or the process's RSS above 512 MiB) is a crash that fails the run.
# Seeds: the objects of a small procedural version (manifest, shard, tables).
#   FUZZ_RUNS=N (inputs per target, default 20000), FUZZ_TARGET_DIR (build directory).
set -euo pipefail
cd "$(dirname "$0")"
RUNS="${FUZZ_RUNS:-20000}"
TARGET_DIR="${FUZZ_TARGET_DIR:-$PWD/target}"
BIN="${POREPATCH_BIN:?the porepatch binary, to write the seed version}"

# cargo-fuzz's instrumentation flags (its `build -s none`).
export RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares --cfg fuzzing -Cdebug-assertions"
# An explicit --target keeps the flags off build scripts and proc macros (as cargo-fuzz does).
# Opt-level 1: a fraction of the build time, speed enough for the runs.
HOST=$(rustc -vV | sed -n 's/^host: //p')
CARGO_PROFILE_RELEASE_OPT_LEVEL=1 CARGO_TARGET_DIR="$TARGET_DIR" \
  cargo build --release --quiet --bins --target "$HOST"
TARGETS=$(sed -n 's/^name = "\(.*\)"$/\1/p' Cargo.toml | grep -v '^porepatch-fuzz$')

WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
"$BIN" demo --procedural --out "$WORK/store" --subjects 1 --labels 6 --views 2 >/dev/null
for t in $TARGETS; do
  mkdir -p "$WORK/corpus/$t"
done
# Every object of the seed version, into the targets that read objects.
for f in "$WORK"/store/objects/*/*; do
  for t in manifest shard table; do
    cp "$f" "$WORK/corpus/$t/$(basename "$f")"
  done
done

for t in $TARGETS; do
  printf 'fuzz %-14s ' "$t"
  if ! "$TARGET_DIR/$HOST/release/$t" "$WORK/corpus/$t" -runs="$RUNS" -seed=1 -max_len=65536 \
      -rss_limit_mb=512 -malloc_limit_mb=512 -timeout=30 -print_final_stats=1 \
      -artifact_prefix="$WORK/" >"$WORK/$t.log" 2>&1; then
    echo "FAILED"
    tail -n 40 "$WORK/$t.log"
    for a in "$WORK"/crash-* "$WORK"/oom-* "$WORK"/timeout-* "$WORK"/leak-*; do
      [ -e "$a" ] && { echo "artifact: $a"; xxd "$a" | head -n 20; }
    done
    exit 1
  fi
  grep -o 'stat::number_of_executed_units: *[0-9]*\|stat::peak_rss_mb: *[0-9]*' "$WORK/$t.log" \
    | tr -s ' \n' '  '
  echo
done
