#!/usr/bin/env bash
# The agent's GPU path, built and run (the test command's last step): builds `mact` with its
# `wgpu` feature (burn's wgpu backend, cubecl) and runs agent/tests/wgpu.rs, 3 training steps and
# 10 policy steps on burn's wgpu device. Without a GPU that is Mesa's lavapipe (installed by
# setup.sh); the same code runs on any Vulkan GPU. burn 0.22.1's cubecl-wgpu 0.11.3 asks for
# wgpu ^30, the version the renderer pins (30.0.2): the tree still holds one wgpu, checked below.
#   bash scripts/check-wgpu.sh
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$repo"
# Building mact's tests with the feature re-links the shared build folder's debug/mact with it;
# put the default binary back when done, whatever happens (cargo re-links a binary only when it
# rebuilds it).
restore() {
  touch agent/src/main.rs
  cargo build --workspace --locked --bins
}
trap restore EXIT
# `--workspace`: the features of every other crate resolve as in the default build, so only the
# crates the feature adds or changes are compiled.
if cargo tree --workspace --features mact/wgpu -d -e normal --locked 2>/dev/null | grep -E '^wgpu v'; then
  echo "two versions of wgpu in the tree" >&2
  exit 1
fi
# Every crate both builds share must have the same features in both (workspace-hack/Cargo.toml
# turns them on in the default build), or cargo compiles it, and all above it, a second time.
features() {
  cargo tree --workspace --locked -e normal,build -f '{p} [{f}]' --prefix none "$@" |
    sed 's/ (\*)//; s/ (proc-macro)//' | sort -u
}
changed=$(comm -23 <(features) <(features --features mact/wgpu) | grep -vE '^(burn|burn-[a-z-]+|mact) v' || true)
if [ -n "$changed" ]; then
  printf 'the wgpu feature changes the features of shared crates (add them to workspace-hack/Cargo.toml):\n%s\n' "$changed" >&2
  exit 1
fi
cargo test --workspace --locked --features mact/wgpu --test wgpu -- --nocapture
