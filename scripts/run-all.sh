#!/usr/bin/env bash
# The main job on built-in defaults: the quickstart. Sets up the machine and builds (setup.sh),
# then `mact reproduce --quick`: starts local TissueScan servers (one per core), records 50
# scripted-expert raster demonstrations, trains ACT (T=1) and MACT (T=5) for the same compute,
# evaluates them, the expert and a policy that stays still on 20 held-out seeds, and prints the
# table (ours beside the paper's). About 8-15 minutes on 2 cores after the build; a second run resumes or reuses
# what the first one finished. Everything lands in out/reproduce-cpu-quick/: datasets, runs
# (loss curves), reports (JSON, CSV, Markdown) and pictures (overviews with the tip path, wrist
# GIFs). Extra arguments go to `mact reproduce` (e.g. --budget-minutes 8).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$repo"
mact reproduce --quick "$@"
echo "pictures: out/reproduce-cpu-quick/eval/*/pictures/"
