# How far one training's score moves between neighbouring checkpoints, and whether a moving
# average of the weights (EMA 0.999) steadies and lifts it: the recipe (T 5 stride 4 untracked,
# 400 demonstrations, raster/5), last weights at 7 step counts, 50 held-out seeds.
#   bash scripts/ablations/stability-raster5.sh   (resumable; the table: docs/ablation-stability-raster5.md)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
b="--T 5 --frame-stride 4 --no-memory-grad --val-every 0 --demos 400"
NAME=stability-raster5 TISSUE=all EPISODES=50 MODES="chunk ensemble" \
  STAGES="9800 10600 11400 12200 13000 13807 14635" bash scripts/ablate.sh raster 14635 \
  "const=$b" \
  "ema=$b --ema-decay 0.999" \
  "const_seed1=$b --train-seed 1" \
  "ema_seed1=$b --ema-decay 0.999 --train-seed 1" \
  "const_seed2=$b --train-seed 2" \
  "ema_seed2=$b --ema-decay 0.999 --train-seed 2"
