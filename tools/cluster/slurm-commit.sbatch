#!/usr/bin/env bash
# The reducer job: runs after every unit task succeeded (submitted with
# --dependency=afterok:<array job id> by tools/cluster/slurm-submit.sh).
#SBATCH --job-name=porepatch-commit
#SBATCH --cpus-per-task=2
#SBATCH --mem=8G
#SBATCH --time=00:30:00
#SBATCH --output=porepatch-commit-%j.log
set -euo pipefail
# sbatch runs a copy of this file from its spool directory, so "$0" does not lead back to the
# checkout: PP_TOOLS (set by slurm-submit.sh), else tools/cluster under the directory sbatch
# was run from, else (run by hand with bash) this file's directory.
tools="${PP_TOOLS:-}"
if [ -z "$tools" ] && [ -f "${SLURM_SUBMIT_DIR:-}/tools/cluster/commit.sh" ]; then
  tools="$SLURM_SUBMIT_DIR/tools/cluster"
fi
exec bash "${tools:-$(dirname "$0")}/commit.sh"
