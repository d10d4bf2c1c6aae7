#!/usr/bin/env bash
# Submits a distributed build to Slurm: the unit array, then the reducer once every task
# succeeded. Environment: as tools/cluster/unit.sh and commit.sh (PP_WORKSPACE, PP_STORE,
# PP_UNITS, PP_REF, PP_BUILD_ARGS, PORE_PATCH_BIN); SBATCH (default sbatch) runs the submissions.
# To re-submit only the units still missing: PP_ARRAY=3,7 (from `porepatch build --plan`).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
: "${PP_UNITS:?set PP_UNITS to the number of units}"
: "${PP_REF:?set PP_REF to the ref to commit}"
sbatch="${SBATCH:-sbatch}"
array="${PP_ARRAY:-0-$((PP_UNITS - 1))}"
export PP_TOOLS="$here"
# The array's own SLURM_ARRAY_TASK_ID names each unit; a PP_UNIT of this shell must not leak.
unset PP_UNIT
units_job=$("$sbatch" --parsable --export=ALL --array="$array" "$here/slurm-units.sbatch")
units_job="${units_job%%;*}"
# If a unit fails for good, the reducer is cancelled rather than left pending: re-submit the
# missing units (PP_ARRAY) and the reducer.
commit_job=$("$sbatch" --parsable --export=ALL --dependency="afterok:$units_job" \
  --kill-on-invalid-dep=yes "$here/slurm-commit.sbatch")
echo "units: job $units_job (array $array); reducer: job ${commit_job%%;*}"
