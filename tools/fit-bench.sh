#!/usr/bin/env bash
# The fit figures of issue 12's closing note: `tpg-sim fit` on lab identification records of three
# hidden plants far from the defaults (crates/tpg-sim/tests/fit.rs `far_plants`): per-parameter
# error against the truth with its 1σ, the replay's RMS position and pressure error (fitted, true
# plant, start), evaluations and fit wall time on this machine's threads (both cores).
# usage: tools/fit-bench.sh            (release build; ~2–3 min on 2 cores)
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_INCREMENTAL="${CARGO_INCREMENTAL:-0}"
cargo test -q --release -p tpg-sim --test fit -- --ignored --nocapture --test-threads 1 fit_bench
