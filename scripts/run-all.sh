#!/usr/bin/env bash
# The main job on built-in defaults. Until the gRPC server and the agent exist: run the scripted
# expert in-process on the paper's three simulated tasks (and their dynamic variants), print its
# scores, and save example pictures (tissue, target region, expert path) to out/figures.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$repo"
episodes="${EPISODES:-50}"
echo "Scripted expert, $episodes episodes per task (paper's expert: 95.9 contour, 88.1 / 85.2 raster 1 / 5 tissues)"
first=1
for args in "--task contour" "--task raster" "--task raster --tissue all" "--task contour --dynamic" "--task raster --dynamic"; do
  # shellcheck disable=SC2086
  tissue-scan expert $args --episodes "$episodes" | { if [ $first = 1 ]; then cat; else tail -n 1; fi; }
  first=0
done
tissue-scan figures --out out/figures
