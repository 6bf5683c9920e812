#!/usr/bin/env bash
# The batch evaluation as a Slurm job array: task i scores shard i of 4. Submit both steps with
#   jid=$(sbatch --parsable deploy/slurm/eval-array.sbatch)
#   sbatch --dependency=afterok:$jid deploy/slurm/eval-merge.sbatch
# PRED, REF and REPORTS default to folders under the submit directory.
#SBATCH --job-name=wmunit-eval
#SBATCH --array=0-3
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=04:00:00
set -euo pipefail
PRED=${PRED:-eval/pred} REF=${REF:-eval/ref} REPORTS=${REPORTS:-eval/reports}
mkdir -p "$REPORTS"
srun wmunit eval --pred "$PRED" --ref "$REF" --shard "${SLURM_ARRAY_TASK_ID}/4" --out "$REPORTS/shard-${SLURM_ARRAY_TASK_ID}.json"
