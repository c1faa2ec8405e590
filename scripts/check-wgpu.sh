#!/usr/bin/env bash
# The agent's GPU path, built and run (not part of the test command: burn's wgpu backend adds
# cubecl and a second feature set of the tree: ~30 minutes of compiling on 2 cores the first time): builds
# the workspace with `mact`'s `wgpu` feature and runs agent/tests/wgpu.rs, 3 training steps and
# 10 policy steps on burn's wgpu backend. Without a GPU it runs on Mesa's lavapipe (installed by
# setup.sh). burn 0.22.1's cubecl-wgpu 0.11.3 asks for wgpu ^30, the version the renderer pins
# (30.0.2): the tree still holds one wgpu, checked below (small crates do come twice: 43 duplicate
# lines in `cargo tree -d` against 17 without the feature).
#   bash scripts/check-wgpu.sh
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$repo"
# The wgpu build leaves its binaries in the shared build folder's debug/; put the default ones
# back when done (cargo re-links a binary only when it rebuilds it), whatever happens.
restore() {
  touch agent/src/main.rs env-server/src/main.rs
  cargo build --workspace --locked --bins
}
trap restore EXIT
cargo build --workspace --locked --features mact/wgpu
if cargo tree --workspace --features mact/wgpu -d -e normal 2>/dev/null | grep -E '^wgpu v'; then
  echo "two versions of wgpu in the tree" >&2
  exit 1
fi
cargo test --workspace --locked --features mact/wgpu --test wgpu -- --nocapture
