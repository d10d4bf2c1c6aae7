#!/usr/bin/env bash
# One unit of a distributed `porepatch build` (README, "Building on a cluster").
#
# Environment contract (the same for every engine):
#   PP_WORKSPACE   workspace holding subjects.toml, at the same path on every node (required)
#   PP_STORE       store URL every unit and the reducer write to, e.g. s3://bucket/pp (required)
#   PP_UNITS       number of units N (required)
#   unit index I   the first set of SLURM_ARRAY_TASK_ID (Slurm array), JOB_COMPLETION_INDEX
#                  (Kubernetes Indexed Job), PP_UNIT (anything else); the engines' own
#                  variables win, so a PP_UNIT exported from the submitting shell cannot make
#                  every task run the same unit
#   PP_BUILD_ARGS  further `porepatch build` options, identical for the units and the reducer
#                  (e.g. "--anchor-threshold 5 --target-keypoints 10000"); optional
#   PORE_PATCH_BIN the porepatch binary (default: porepatch on PATH)
# Store credentials come from the backend's own variables (AWS_ACCESS_KEY_ID, AWS_ENDPOINT_URL…).
#
# Idempotent: a unit that already finished does nothing; re-run a failed or killed one as is.
set -euo pipefail

: "${PP_WORKSPACE:?set PP_WORKSPACE to the workspace (subjects.toml)}"
: "${PP_STORE:?set PP_STORE to the store URL}"
: "${PP_UNITS:?set PP_UNITS to the number of units}"
unit="${SLURM_ARRAY_TASK_ID:-${JOB_COMPLETION_INDEX:-${PP_UNIT:-}}}"
: "${unit:?no unit index: set PP_UNIT, SLURM_ARRAY_TASK_ID or JOB_COMPLETION_INDEX}"

# Word splitting of PP_BUILD_ARGS is intended (it holds options); globbing is not.
set -f
# shellcheck disable=SC2086
exec "${PORE_PATCH_BIN:-porepatch}" build --workspace "$PP_WORKSPACE" --store "$PP_STORE" \
  --unit "$unit" --units "$PP_UNITS" ${PP_BUILD_ARGS:-}
