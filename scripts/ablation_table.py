"""The ablation table of scripts/ablate.sh, made from the reports on disk (never by hand).

    python3 scripts/ablation_table.py out/ablation/raster

One row per trained variant: its training config (T, steps, window group, augmentation) and the
mean score (95% CI half-width) of each execution mode on the held-out seeds.
"""
import csv
import json
import pathlib
import sys

root = pathlib.Path(sys.argv[1])
modes = ["first", "chunk", "ensemble"]
print(f"# Recipe ablations, {root.name}\n")
print("Made by `scripts/ablation_table.py` from the reports in `docs/results/ablation/` (kept there by "
      "`scripts/ablate.sh`). Each variant is one training run (seed 0 unless named) of the `cpu` preset on "
      "the same 50 expert demonstrations (liver, 240 px recordings, 64 px input), the same number of "
      "optimiser steps, evaluated with its last weights on 20 held-out seeds from 1000 with each "
      "execution: first (the newest chunk's first action, a chunk every step), chunk (ACT's open loop, "
      "a chunk every K steps), ensemble (temporal ensemble, alpha 0.01). Mean score ± half the 95% "
      "confidence interval over the episodes; the training seed's own spread is not in it (see the "
      "`_seed1` rows).\n")
print("| variant | T | steps | window group | augment | " + " | ".join(modes)
      + " | validation rollouts (10 seeds from 700, ensemble) by step | train windows/s |")
print("|---|---|---|---|---|" + "---|" * len(modes) + "---|---|")
for run in sorted((root / "runs").iterdir()):
    if not (run / "config.json").exists():
        continue
    config = json.loads((run / "config.json").read_text())
    state_file = run / "checkpoint" / "state.json"
    state = json.loads(state_file.read_text()) if state_file.exists() else {"step": "training"}
    augment = f"{config['augment']} per {config.get('augment_scope', 'Frame').lower()}" if config["augment"] else "none"
    cells = []
    for mode in modes:
        report = root / "eval" / f"{run.name}-{mode}" / "report.json"
        if report.exists():
            r = json.loads(report.read_text())
            cells.append(f"{r['mean_score']:.1f} ± {(r['ci95']['score']['high'] - r['ci95']['score']['low']) / 2:.1f}")
        else:
            cells.append("pending")
    with open(run / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    checks = ", ".join(f"{r['step']}: {float(r['rollout_score']):.1f}" for r in rows if r.get("rollout_score"))
    summary = run.parent / (run.name + ".train.json")  # not with_suffix: a name may hold a dot (aug_0.25)
    lines = summary.read_text().splitlines() if summary.exists() else []
    rate = f"{json.loads(lines[-1])['samples_per_s']:.0f}" if lines else "-"
    print(f"| {run.name} | {config['model']['history']} | {state['step']} | {config['window_group']} | {augment} | "
          + " | ".join(cells) + f" | {checks or '-'} | {rate} |")
