#!/usr/bin/env bash
# The whole test suite on a fresh Debian machine: installs what it needs, then checks formatting
# and lints, runs every test (host and, inside a qemu VM, the vcan ones) and compiles the benches.
set -euo pipefail
cd "$(dirname "$0")/.."

bash tools/setup.sh

# A one-off build gains nothing from incremental caches, and they double the target directory.
# A developer who wants them back sets CARGO_INCREMENTAL=1.
export CARGO_INCREMENTAL="${CARGO_INCREMENTAL:-0}"
target_dir="${CARGO_TARGET_DIR:-target}"
disk() { echo "   disk: $(df -h --output=avail . | tail -n1 | tr -d ' ') free, target $(du -sh "$target_dir" 2>/dev/null | cut -f1)"; }
disk

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy"
cargo clippy --all-targets -- -D warnings
echo "== no module imports one that imports it back: tools/module-cycles.py"
python3 tools/module-cycles.py
echo "== cargo bench --no-run"
cargo bench --no-run
disk
echo "== cargo test"
# tools/setup.sh installed the Python packages (the MCAP reader, the Foxglove client): a test
# that needs one fails rather than skips.
export TPGD_REQUIRE_PYTHON_MCAP=1 TPGD_REQUIRE_LIVE_CLIENT=1
cargo test --all-targets
# --- release-only tests ----------------------------------------------------------------------------
# Tests too slow unoptimised skip themselves in debug builds (`cfg_attr(debug_assertions, ignore)`,
# saying so) and run here: the fitter's tolerance test on three hidden plants.
echo "== release-only tests: cargo test --release -p tpg-sim --test fit"
cargo test --release -p tpg-sim --test fit
# --- end release-only tests ------------------------------------------------------------------------
echo "== cargo test --doc"
cargo test --doc
disk

bash tools/examples.sh

# --- vcan VM (owner: tools/vcan-tests.sh) ----------------------------------------------------------
# Every tests/*vcan*.rs binary again, for real this time: inside one qemu VM boot with vcan0/vcan1
# up (TPGD_REQUIRE_VCAN=1 there, so a missing interface fails instead of skipping).
echo "== CAN tests inside the vcan VM"
bash tools/vcan-tests.sh -- --show-output
# --- end vcan VM ---------------------------------------------------------------------------------

# --- real-systemd check (owner: tools/systemd-nspawn.sh) -------------------------------------------
# The units, the daemon's notifications, watchdog, reload, instances and journal output under
# systemd 252 as PID 1, in a container booted from the cached root, with the debug binaries that
# `cargo test` above built.
echo "== real-systemd check: bash tools/systemd-nspawn.sh"
bash tools/systemd-nspawn.sh
# --- end real-systemd check -------------------------------------------------------------------------

# --- the README's first command ------------------------------------------------------------------
# Exactly as README.md writes it, from a clean checkout of what is committed (a relative socket or
# output path that only works from a developer's tree fails here), sharing this build's target dir.
echo "== README's first command in a clean clone: bash tools/demo.sh"
if git rev-parse --git-dir >/dev/null 2>&1; then
  abs_target=$(cd "$target_dir" && pwd)
  clone=$(mktemp -d)
  git clone -q . "$clone/tpgd"
  (cd "$clone/tpgd" && CARGO_TARGET_DIR="$abs_target" bash tools/demo.sh)
  rm -rf "$clone"
else
  echo "   not a git checkout: running it here instead"
  bash tools/demo.sh
fi
# --- end README's first command --------------------------------------------------------------------

# --- a release build has no test hooks (tools/release-no-hooks.sh) ---------------------------------
echo "== release build without test hooks: bash tools/release-no-hooks.sh"
bash tools/release-no-hooks.sh "$(cd "$target_dir" && pwd)/release/tpgd"
# --- end release build without test hooks ----------------------------------------------------------
