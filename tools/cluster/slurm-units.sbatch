#!/usr/bin/env bash
# Slurm array of build units: one task per unit, SLURM_ARRAY_TASK_ID = the unit index.
# Submit with tools/cluster/slurm-submit.sh (which sizes --array from PP_UNITS and chains the
# reducer with --dependency=afterok), or by hand:
#   sbatch --array=0-$((PP_UNITS - 1)) --export=ALL tools/cluster/slurm-units.sbatch
#SBATCH --job-name=porepatch-unit
#SBATCH --cpus-per-task=8
#SBATCH --mem=32G
#SBATCH --time=02:00:00
#SBATCH --output=porepatch-unit-%A_%a.log
set -euo pipefail
# Each task uses the CPUs Slurm gave it (the builder parallelises over images and patches).
export RAYON_NUM_THREADS="${SLURM_CPUS_PER_TASK:-${RAYON_NUM_THREADS:-}}"
[ -n "$RAYON_NUM_THREADS" ] || unset RAYON_NUM_THREADS
# sbatch runs a copy of this file from its spool directory, so "$0" does not lead back to the
# checkout: PP_TOOLS (set by slurm-submit.sh), else tools/cluster under the directory sbatch
# was run from, else (run by hand with bash) this file's directory.
tools="${PP_TOOLS:-}"
if [ -z "$tools" ] && [ -f "${SLURM_SUBMIT_DIR:-}/tools/cluster/unit.sh" ]; then
  tools="$SLURM_SUBMIT_DIR/tools/cluster"
fi
exec bash "${tools:-$(dirname "$0")}/unit.sh"
