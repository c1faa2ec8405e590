#!/usr/bin/env bash
# The default demonstration sets, 50 scripted-expert episodes each, as in the paper:
# data/contour_1 (contour, one tissue), data/raster_1 (raster, one tissue), data/raster_5
# (raster, all five tissues). Re-running resumes any set that is incomplete.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$repo"
episodes="${EPISODES:-50}"
mact collect --task contour --tissue liver --episodes "$episodes" --out data/contour_1
mact collect --task raster --tissue liver --episodes "$episodes" --out data/raster_1
mact collect --task raster --tissue all --episodes "$episodes" --out data/raster_5
for d in data/contour_1 data/raster_1 data/raster_5; do mact dataset info "$d"; done
