#!/usr/bin/env bash
# Recipe ablations at equal optimiser steps, judged by rollout score on held-out seeds: one
# training per variant on the same 50 demonstrations, each evaluated with every execution mode
# (first, chunk, ensemble). Resumable: a finished run or report is kept. Each finished variant's
# small files (reports, config, metrics, state; no weights) are copied to
# docs/results/ablation/TASK/, and the table is made from them into docs/ablation-TASK.md
# (`mact ablation-table DIR`).
#
#   bash scripts/ablate.sh [TASK] [STEPS] [VARIANT ...]     (defaults: raster 1000, all variants)
#
# A variant is NAME=FLAGS (flags of `mact train`); the built-in ones are below. `--demos N` and
# `--action-noise SIGMA` among a variant's flags are `mact collect`'s (its `--episodes` and
# `--action-noise`): the variant trains on a dataset of its own, collected with them (default: 50
# demonstrations without noise, shared by all such variants). A variant whose
# flags hold their own `--max-steps N` trains N steps instead of STEPS, and one with
# `--max-minutes M` trains M minutes of this machine (equal compute: every variant the same
# minutes). EPISODES (default 20) held-out episodes per evaluation, MODES (default "first chunk
# ensemble") the executions evaluated; TISSUE
# (default liver; `all` for five tissues); NAME (default TASK) names the ablation's folders and
# its table, docs/ablation-NAME.md. STAGES (e.g. "12000 13000 14000") trains each variant in
# stages to these step counts instead, one run resumed (exactly: the same weights as one
# uninterrupted run), and evaluates the last weights of every stage as a row of its own,
# VARIANT_stepN: how far the score of one run moves between neighbouring checkpoints. Not for
# `--lr-schedule cosine`, whose schedule is fixed by the budget (--max-steps) it starts with.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$repo"
task="${1:-raster}"; steps="${2:-1000}"; shift 2 || true
name="${NAME:-$task}"; tissue="${TISSUE:-liver}"
root="out/ablation/$name"
variants=("$@")
if [ ${#variants[@]} -eq 0 ]; then
  variants=(
    "mact5=--T 5"
    "mact5_aug_frame=--T 5 --augment-scope frame"
    "mact5_aug_none=--T 5 --augment 0"
    "mact5_group4=--T 5 --window-group 4"
    "act=--T 1"
  )
fi
mkdir -p "$root/runs"
episodes="${EPISODES:-20}"
for v in "${variants[@]}"; do
  variant="${v%%=*}"; flags="${v#*=}"
  # With STAGES the run trains outside runs/, which holds one copy of it per stage.
  run="$root/runs/$variant"; [ -n "${STAGES:-}" ] && run="$root/staged/$variant" && mkdir -p "$root/staged"
  demos=$(sed -nE 's/.*--demos[ =]([0-9]+).*/\1/p' <<<"$flags")
  noise=$(sed -nE 's/.*--action-noise[ =]([0-9.]+).*/\1/p' <<<"$flags")
  flags=$(sed -E 's/--(demos|action-noise)[ =][0-9.]+//g' <<<"$flags")
  data="$root/data"
  [ -n "$demos$noise" ] && data="$root/data-${demos:-50}-noise${noise:-0}"
  mact collect --task "$task" --tissue "$tissue" --episodes "${demos:-50}" --action-noise "${noise:-0}" \
    --image-size 240 --out "$data"
  cp "$data/meta/info.json" "$run.data.json"
  own=$(sed -nE 's/.*--max-steps[ =]([0-9]+).*/\1/p' <<<"$flags")
  minutes=$(sed -nE 's/.*--max-minutes[ =]([0-9.]+).*/\1/p' <<<"$flags")
  # One (stage) run per row: the run itself, or a copy of its weights at each stage.
  rows=("$variant")
  [ -n "${STAGES:-}" ] && rows=() && for n in $STAGES; do rows+=("${variant}_step$n"); done
  for row in "${rows[@]}"; do
    goal=${own:-$steps}; row_flags=$flags
    if [ "$row" != "$variant" ]; then
      goal=${row##*_step}; row_flags="$(sed -E 's/--max-steps[ =][0-9]+//' <<<"$flags") --max-steps $goal"
    elif [ -z "$own$minutes" ]; then
      row_flags="$flags --max-steps $steps"
    fi
    # Done: the steps asked for, or (a time budget) the minutes.
    done_test="s['step'] >= $goal"
    [ -n "$minutes" ] && [ "$row" = "$variant" ] && done_test="s['seconds'] >= $minutes * 60"
    if [ -f "$root/runs/$row/checkpoint/state.json" ] &&
      python3 -c "import json,sys; s = json.load(open('$root/runs/$row/checkpoint/state.json')); sys.exit(not ($done_test))"; then
      echo "kept $root/runs/$row"
    else
      resume=""; [ -f "$run/config.json" ] && resume="--resume"
      # shellcheck disable=SC2086
      mact train --data "$data" --out "$run" --preset cpu $row_flags $resume --json | tee "$root/runs/$row.train.json"
      if [ "$row" != "$variant" ]; then
        python3 -c "import json,sys; s = json.load(open('$run/checkpoint/state.json')); sys.exit(s['step'] != $goal)" ||
          { echo "$run is past step $goal: its stage copy cannot be made" >&2; exit 1; }
        mkdir -p "$root/runs/$row/checkpoint"
        cp "$run/config.json" "$run/metrics.csv" "$root/runs/$row/"
        cp "$run"/checkpoint/{model.bpk,state.json} "$root/runs/$row/checkpoint/"
        [ -f "$run/checkpoint/ema.bpk" ] && cp "$run/checkpoint/ema.bpk" "$root/runs/$row/checkpoint/"
        cp "$run.data.json" "$root/runs/$row.data.json"
      fi
    fi
    for e in ${MODES:-first chunk ensemble}; do
      out="$root/eval/$row-$e"
      [ -f "$out/report.json" ] && { echo "kept $out"; continue; }
      mact eval --policy "$root/runs/$row" --task "$task" --tissue "$tissue" --episodes "$episodes" --seed 1000 \
        --weights last --execution "$e" --pictures 0 --out "$out"
    done
  done
done
# Keep the small files in the repository and make the table from them.
keep="docs/results/ablation/$name"
(cd "$root" && find runs eval -name report.json -o -name config.json -o -name metrics.csv -o -name state.json -o -name best.json -o -name '*.train.json' -o -name '*.data.json') |
  while read -r f; do mkdir -p "$keep/$(dirname "$f")"; cp "$root/$f" "$keep/$f"; done
mact ablation-table "$keep" > "docs/ablation-$name.md"
cat "docs/ablation-$name.md"
