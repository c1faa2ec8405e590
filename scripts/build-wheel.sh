#!/usr/bin/env bash
# Builds the Python wheel (tissue_scan_gym with its native extension, the `tissue-scan` server
# binary and the tissue models) into $CARGO_TARGET_DIR/wheels/ and prints its path. Expects the
# workspace built (scripts/setup.sh does both) and maturin in .venv.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"
: "${CARGO_TARGET_DIR:?set by scripts/setup.sh}"
package=python/tissue_scan_gym
# The server for the gRPC backend's embedded server, without its debug info (300 MB with it).
mkdir -p "$package/bin"
strip --strip-debug -o "$package/bin/tissue-scan" "$CARGO_TARGET_DIR/debug/tissue-scan"
chmod 755 "$package/bin/tissue-scan"
rm -rf "$package/assets" && mkdir -p "$package/assets" && cp -r assets/tissues "$package/assets/"
# A stale in-place extension (an earlier build's) would go into the wheel beside the new one.
rm -f "$package"/_native*.so
rm -rf "$CARGO_TARGET_DIR/wheels"
(cd python && ../.venv/bin/maturin build --quiet --out "$CARGO_TARGET_DIR/wheels" >&2)
ls "$CARGO_TARGET_DIR"/wheels/tissue_scan_gym-*.whl
