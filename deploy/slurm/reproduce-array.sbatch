#!/usr/bin/env bash
# Table I as a SLURM array of 4 shards over one working folder on the shared file system: each
# task runs `mact reproduce` on its share of the plan's units (unit i goes to shard i % 4; mact
# reads SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT) with local servers on its own cores; the
# datasets are collected once under a lock. Submit, then write the table once all have finished:
#   jid=$(sbatch --parsable deploy/slurm/reproduce-array.sbatch)
#   sbatch --dependency=afterok:$jid --wrap "mact reproduce --preset cpu --table-only --out out/reproduce-cpu --archive docs/results/cpu"
#SBATCH --job-name=mact-reproduce
#SBATCH --array=0-3
#SBATCH --cpus-per-task=2
#SBATCH --mem=8G
#SBATCH --time=12:00:00
#SBATCH --output=logs/mact-reproduce-%A_%a.out
set -euo pipefail
mact reproduce --preset cpu --out out/reproduce-cpu --archive docs/results/cpu \
  --local-servers "${SLURM_CPUS_PER_TASK:-2}"
