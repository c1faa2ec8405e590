#!/usr/bin/env bash
# Every check and test: formatting, lints, module and folder cycles, docs that describe the
# present, Rust (unit, integration, compliance, then the slow expert acceptance test), Python
# (gymnasium package, the command reference), and the agent's GPU path (wgpu on lavapipe).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$repo"
cargo fmt --all -- --check
cargo clippy --workspace --all-targets --locked -- -D warnings
python3 scripts/check-module-cycles.py
python3 scripts/check-present-tense.py
if command -v cargo-machete >/dev/null; then
  cargo machete
else
  echo "cargo-machete not installed (cargo install cargo-machete): unused-dependency check skipped"
fi
cargo test --workspace --locked
# The slow and load-sensitive tests are #[ignore]d so that a plain `cargo test` stays green on a
# loaded machine; run them here explicitly: the expert acceptance test (printing its score
# table), then the compliance suite's soak and many-client memory tests.
cargo test --workspace --locked --test expert -- --ignored --nocapture
cargo test --workspace --locked --test compliance -- --ignored
# -rs: every skipped test is listed with its reason (how to run it).
.venv/bin/python -m pytest -q -rs python/tests
# Last: burn's wgpu backend, built and run on lavapipe (its own feature set: compiled after
# everything else has passed, so a broken default build fails fast).
bash scripts/check-wgpu.sh
