#!/usr/bin/env bash
# The reducer job: runs after every unit task succeeded (submitted with
# --dependency=afterok:<array job id> by tools/cluster/slurm-submit.sh).
#SBATCH --job-name=porepatch-commit
#SBATCH --cpus-per-task=2
#SBATCH --mem=8G
#SBATCH --time=00:30:00
#SBATCH --output=porepatch-commit-%j.log
set -euo pipefail
exec bash "${PP_TOOLS:-$(dirname "$0")}/commit.sh"
