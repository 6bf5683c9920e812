#!/usr/bin/env bash
# Data-parallel training of the world model on 2 nodes, one rank per node: srun starts one task
# per node, each reads its rank and the world size from $SLURM_PROCID and $SLURM_NTASKS, and rank
# 0 (the first node) listens on port 29500 for the others. --batch is the global batch. CKPT must
# be on a filesystem every node sees (rank 0 writes it; all read it on --resume).
#   sbatch deploy/slurm/train.sbatch
#SBATCH --job-name=wmunit-train
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --mem=16G
#SBATCH --time=24:00:00
set -euo pipefail
DATA=${DATA:-data} WEIGHTS=${WEIGHTS:-weights} CKPT=${CKPT:-ckpt/wm}
# Each node's own latent cache (ranks never share one).
CACHE=${CACHE:-${TMPDIR:-/tmp}/wmunit-cache}
MASTER="$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1):29500"
srun wmunit train wm --data "$DATA/human" --data "$DATA/humanoid" --autoencoder "$WEIGHTS/autoencoder-tabletop" --cond unit --tokenizer "$WEIGHTS/wm-unit-tabletop/tokenizer" --horizon 16 --steps 8000 --batch 16 --lr 5e-4 --ema 0.995 --moving-weight 1 --context-noise 0.2 --latent-cache "$CACHE" --out "$CKPT" --resume --master "$MASTER"
