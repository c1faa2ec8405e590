# The recipe's parts on raster/5 at its equal-compute budget: T 5 every 4 steps untracked, with
# seeds, demonstrations (200, 400), injected action noise, a cosine schedule; MORE=1 adds depth,
# GroupNorm, 96 px input and more seeds. Last weights, 50 held-out seeds.
#   bash scripts/ablations/recipe-raster5.sh   (resumable; the table: docs/ablation-recipe-raster5.md)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
b="--T 5 --frame-stride 4 --no-memory-grad --val-every 0"
NAME=recipe-raster5 TISSUE=all EPISODES=50 MODES="chunk ensemble" bash scripts/ablate.sh raster 14635 \
  "s4u=$b --max-steps 14635" \
  "s4u_seed1=$b --max-steps 14635 --train-seed 1" \
  "s4u_seed2=$b --max-steps 14635 --train-seed 2" \
  "s4u_demos200=$b --max-steps 14635 --demos 200" \
  "s4u_dart=$b --max-steps 14635 --action-noise 0.002" \
  "s4u_cosine=$b --max-steps 14635 --lr-schedule cosine" \
  "s4u_demos400=$b --max-steps 14635 --demos 400" \
  ${MORE:+"s4u_depth=$b --max-steps 9190 --depth"} \
  ${MORE:+"s4u_groupnorm=$b --max-steps 13800 --group-norm"} \
  ${MORE:+"s4u_96px=$b --max-steps 9235 --input-size 96"} \
  ${MORE:+"s4u_demos200_seed1=$b --max-steps 14635 --demos 200 --train-seed 1"} \
  ${MORE:+"s4u_demos200_seed2=$b --max-steps 14635 --demos 200 --train-seed 2"}
