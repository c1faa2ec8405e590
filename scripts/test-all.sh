#!/usr/bin/env bash
# Every test: Rust (unit, integration, acceptance) and, once the Python package exists, Python.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$repo"
cargo test --workspace --locked -- --skip expert_scores_meet_the_acceptance_bounds
# The expert acceptance test prints its score table.
cargo test -p env-server --locked --test expert -- --nocapture
