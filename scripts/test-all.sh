#!/usr/bin/env bash
# Every check and test: formatting, lints, module cycles, Rust (unit, integration, compliance, then
# the slow expert acceptance test), Python (gymnasium package).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$repo"
cargo fmt --all -- --check
cargo clippy --workspace --all-targets --locked -- -D warnings
python3 scripts/check-module-cycles.py
if command -v cargo-machete >/dev/null; then
  cargo machete
else
  echo "cargo-machete not installed (cargo install cargo-machete): unused-dependency check skipped"
fi
cargo test --workspace --locked
# The expert acceptance test is #[ignore]d (slow); run it explicitly, printing its score table.
cargo test --workspace --locked --test expert -- --ignored --nocapture
.venv/bin/python -m pytest -q python/tests
