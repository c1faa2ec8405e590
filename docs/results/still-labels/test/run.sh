#!/usr/bin/env bash
# DAgger with still labels not trained on anywhere in an episode (not only its tail): the copycat
# test's runs again, same base network, rounds, steps and seeds; the last round evaluated.
# Usage: T=5|15 run.sh COLUMN...  (columns: contour_1 raster_1 raster_5)
set -uo pipefail
cd /work/main
export PATH=/tmp/q-bin-dag:$PATH TISSUE_SCAN_ASSETS=/work/main/assets/tissues
T=${T:-5}
for c in "${@:-contour_1}"; do
  case $c in contour_1) task=contour tissue=liver;; raster_1) task=raster tissue=liver;; raster_5) task=raster tissue=all;; esac
  d=out/idle-dagger/t$T-$c
  mact dagger --run out/reproduce-cpu-trim-idle-equal-steps/runs/mact_t${T}_k5-$c --out $d --rounds 2 --steps 1000 --episodes 20 --val-episodes 10
  for x in chunk ensemble; do
    mact eval --policy $d/round-01 --weights last --task $task --tissue $tissue --episodes 50 --seed 1000 --execution $x --out out/idle-dagger/eval-t$T-$c-$x
  done
  echo "DONE $c $(date)"
done
