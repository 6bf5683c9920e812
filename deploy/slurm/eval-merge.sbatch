#!/usr/bin/env bash
# Merges the shard reports of eval-array.sbatch (submit with --dependency=afterok:<array job>).
#SBATCH --job-name=wmunit-eval-merge
#SBATCH --cpus-per-task=1
#SBATCH --mem=1G
#SBATCH --time=00:10:00
set -euo pipefail
REPORTS=${REPORTS:-eval/reports}
srun wmunit eval merge "$REPORTS/shard-0.json" "$REPORTS/shard-1.json" "$REPORTS/shard-2.json" "$REPORTS/shard-3.json" --out "$REPORTS/report.json" --csv "$REPORTS/per-video.csv"
