#!/usr/bin/env bash
# One evaluation job as a SLURM array of 4 shards: each array task starts local TissueScan
# servers on its own cores (mact eval does that when no --servers are given) and runs its shard
# (mact reads SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT). Submit and merge:
#   jid=$(sbatch --parsable deploy/slurm/eval-array.sbatch)
#   sbatch --dependency=afterok:$jid --wrap "mact eval merge results/mact_t15_k5-raster/shard-*-of-4 --out results/mact_t15_k5-raster"
#SBATCH --job-name=mact-eval
#SBATCH --array=0-3
#SBATCH --cpus-per-task=4
#SBATCH --mem=8G
#SBATCH --time=01:00:00
#SBATCH --output=logs/mact-eval-%A_%a.out
set -euo pipefail
mact eval --policy runs/mact_t15_k5 --task raster --episodes 200 --seed 1000 \
  --local-servers "${SLURM_CPUS_PER_TASK:-2}" --out results/mact_t15_k5-raster
