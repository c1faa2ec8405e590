#!/usr/bin/env bash
# Installs what TissueScan needs on a fresh Debian machine and builds the workspace.
# Idempotent: re-running only does what is missing. Sourced by run-all.sh and test-all.sh.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

# System packages (root on our machines; sudo elsewhere).
# mesa-vulkan-drivers: lavapipe, the CPU Vulkan driver the renderer uses when there is no GPU.
packages=(pkg-config python3-venv mesa-vulkan-drivers)
missing=()
for p in "${packages[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  sudo_cmd=""; [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq "${missing[@]}"
fi

# One shared build directory, reused across clones when it exists (compile time is scarce).
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/tissuescan/target}"
mkdir -p "$CARGO_TARGET_DIR"
# Each clone links its own test executables (about 1 GB each) into the shared folder; those no
# build has rewritten for two days belong to clones that are gone: they filled this disk once.
find "$CARGO_TARGET_DIR/debug/deps" -maxdepth 1 -type f ! -name '*.*' -mtime +2 -delete 2>/dev/null || true

cd "$repo"
cargo build --workspace --locked --bins
export PATH="$CARGO_TARGET_DIR/debug:$PATH"

# Python: a venv with the gymnasium package installed from its wheel (the native extension, the
# server binary and the tissue models inside, as a user gets it) and its test tools.
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
pip=(.venv/bin/pip install -q --disable-pip-version-check)
"${pip[@]}" "maturin==1.16.0"
wheel="$(bash scripts/build-wheel.sh)"
"${pip[@]}" "$wheel[test]"
# The same version again: replace what an earlier build installed.
"${pip[@]}" --force-reinstall --no-deps "$wheel"
