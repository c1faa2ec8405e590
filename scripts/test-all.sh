#!/usr/bin/env bash
# Every test: Rust (unit, integration, acceptance, compliance) and Python (gymnasium package).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$repo"
cargo test --workspace --locked -- --skip expert_scores_meet_the_acceptance_bounds
# The expert acceptance test prints its score table.
cargo test --workspace --locked --test expert -- --nocapture
.venv/bin/python -m pytest -q python/tests
