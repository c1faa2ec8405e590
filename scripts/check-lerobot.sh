#!/usr/bin/env bash
# Opens our datasets with LeRobot's own loader (lerobot's `LeRobotDataset`): a recorded
# demonstration set and a DAgger set, compared frame for frame with what pyarrow and Pillow read
# (python/tests/test_lerobot.py). lerobot pulls PyTorch (several GB), so it lives in a venv of
# its own, outside the default test command:
#   bash scripts/check-lerobot.sh                          # creates .venv-lerobot (lerobot 0.4.4)
#   LEROBOT_VENV=.venv-torch bash scripts/check-lerobot.sh # or adds to a venv you already have
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$repo"
venv="${LEROBOT_VENV:-$repo/.venv-lerobot}"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
pip=("$venv/bin/pip" install -q --disable-pip-version-check)
"$venv/bin/python" -c 'import lerobot' 2>/dev/null || "${pip[@]}" "lerobot==0.4.4"
"$venv/bin/python" -c 'import tissue_scan_gym, pytest, pyarrow, PIL' 2>/dev/null || "${pip[@]}" -e ./python pytest pyarrow pillow
echo "lerobot $("$venv/bin/python" -c 'import importlib.metadata as m; print(m.version("lerobot"))'), torch $("$venv/bin/python" -c 'import torch; print(torch.__version__)')"
# Offline: the datasets are local (root=...), nothing is fetched from the Hub.
TISSUESCAN_REQUIRE_LEROBOT=1 HF_HUB_OFFLINE=1 "$venv/bin/python" -m pytest -q -p no:cacheprovider python/tests/test_lerobot.py
