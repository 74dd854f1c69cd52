#!/bin/bash
# Benchmark of `tpg-sim tune --plant` (issue 12): on three plants far from the defaults (those of
# config/examples/commission-sim.toml), the IAE on the true plant of gains tuned (a) around the
# true plant with a small sigma and (b) around a fitted plant with a realistic fit error, side by
# side with the daemon's default gains, plus the validation pass rates and the wall time of each
# tune (examples/tune_plant_bench.rs says exactly what is drawn).
# Usage: tools/tune-plant-bench.sh [--budget small|rig] [--particles P --iterations I]
#        [--plants N] [--validation-plants N] [--fitted DIR]
# --fitted DIR: the real fits of the wizard (plant-finger{0,1,2}.toml) instead of synthetic ones;
# `E2E_COMMISSION_KEEP=DIR cargo test --release --test e2e_commission a_hidden -- --ignored --nocapture`
# leaves them in DIR.
set -euo pipefail
cd "$(dirname "$0")/.."
echo "load before: $(uptime)"
TIMEFORMAT='wall %R s, user %U s, sys %S s'
time nice -n 10 cargo run -q --release --example tune_plant_bench -- "$@"
echo "load after:  $(uptime)"
