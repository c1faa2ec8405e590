#!/usr/bin/env bash
# The main job on built-in defaults. Until the agent exists: start a local TissueScan server,
# drive the scripted expert through it (gRPC, via the gymnasium package) on the paper's
# simulated tasks and their dynamic variants, print its scores, and save example images
# (wrist frames and overviews in out/expert, plan-view figures in out/figures).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$repo"
episodes="${EPISODES:-20}"
log=$(mktemp)
tissue-scan serve --addr 127.0.0.1:0 --log-level warn > "$log" &
server=$!
trap 'kill $server 2>/dev/null || true; rm -f "$log"' EXIT
for _ in $(seq 100); do grep -q "listening on" "$log" && break; sleep 0.1; done
address=$(sed -n 's/^listening on //p' "$log")
echo "TissueScan server on $address; scripted expert, $episodes episodes per task (paper's expert: 95.9 contour, 88.1 / 85.2 raster 1 / 5 tissues)"
.venv/bin/python scripts/expert_over_grpc.py --address "$address" --episodes "$episodes" --out out/expert
tissue-scan figures --out out/figures > /dev/null
echo "plan-view figures in out/figures/"
