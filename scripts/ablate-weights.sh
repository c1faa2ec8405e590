#!/usr/bin/env bash
# Checkpoint selection, evaluated without training: Table I's networks of one column, each with
# its last weights beside the best by validation rollouts (the table's own reports), on the same
# held-out seeds. Reads the working folder of `mact reproduce --preset cpu` (out/reproduce-cpu)
# and the archive (docs/results/cpu); keeps the reports in docs/results/ablation/weights-COLUMN
# and writes docs/ablation-weights-COLUMN.md.
#   bash scripts/ablate-weights.sh raster_5 act_t1_k5:chunk mact_t5_k5:chunk mact_t5_k5:ensemble
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
column=$1; shift
work=out/reproduce-cpu archive=docs/results/cpu
task=${column%_*}; tissues=${column#*_}
tissue=$([ "$tissues" = 5 ] && echo all || echo liver)
name=weights-${column//_/}
keep=docs/results/ablation/$name
rm -rf "$keep"
for spec in "$@"; do
  run=${spec%%:*}; mode=${spec##*:}
  te=""; [ "$mode" = ensemble ] && te=_te
  last=out/ablation/$name/$run-$mode
  [ -f "$last/report.json" ] || mact eval --policy "$work/runs/$run-$column" --weights last --task "$task" \
    --tissue "$tissue" --episodes 50 --seed 1000 --execution "$mode" --pictures 0 --out "$last"
  demos=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['data'][0])" "$archive/runs/$run-$column/config.json")
  for which in best last; do
    dir=$keep/runs/${run}_$which
    mkdir -p "$dir/checkpoint" "$keep/eval/${run}_$which-$mode"
    cp "$archive/runs/$run-$column/config.json" "$archive/runs/$run-$column/metrics.csv" "$dir/"
    cp "$work/runs/$run-$column/checkpoint/state.json" "$dir/checkpoint/"
    cp "$demos/meta/info.json" "$keep/runs/${run}_$which.data.json"
  done
  cp "$archive/eval/$run$te-$column/report.json" "$keep/eval/${run}_best-$mode/"
  cp "$last/report.json" "$keep/eval/${run}_last-$mode/"
done
mact ablation-table "$keep" > "docs/ablation-$name.md"
cat "docs/ablation-$name.md"
