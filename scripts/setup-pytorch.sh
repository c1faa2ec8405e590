#!/usr/bin/env bash
# Creates .venv-torch at the repository root with PyTorch and NumPy (from PyPI), for
# scripts/pytorch_twin.py, the PyTorch twin of the `cpu` preset network (the yardstick for
# burn's training speed). Idempotent: does nothing when torch already imports in the venv.
#   bash scripts/setup-pytorch.sh            # then: .venv-torch/bin/python scripts/pytorch_twin.py --help
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$repo/.venv-torch"
cd "$repo"

if [ -x "$venv/bin/python" ] && "$venv/bin/python" -c 'import torch, numpy' >/dev/null 2>&1; then
  echo "torch $("$venv/bin/python" -c 'import torch; print(torch.__version__)') already in $venv"
  exit 0
fi

if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
# The default PyPI wheel (large: it pulls the CUDA runtime wheels on Linux x86_64); it runs on CPU too.
"$venv/bin/pip" install --disable-pip-version-check --progress-bar off torch numpy
"$venv/bin/python" -c 'import torch, numpy; print("torch", torch.__version__, "numpy", numpy.__version__, "threads", torch.get_num_threads())'
