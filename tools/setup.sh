#!/usr/bin/env bash
# Installs what tpgd's build, tests and tools need on a fresh Debian machine (idempotent).
set -euo pipefail
need=()
for p in pkg-config; do
  dpkg -s "$p" >/dev/null 2>&1 || need+=("$p")
done
# systemd-analyze, for tests/systemd_units.rs (verify and security on the unit files).
command -v systemd-analyze >/dev/null 2>&1 || need+=(systemd)
if [ "${#need[@]}" -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}"
fi
rustup component list --installed 2>/dev/null | grep -q clippy || rustup component add clippy rustfmt

# --- Python test packages (tools/python-requirements.txt) -------------------------------------------
# A venv in ~/.cache/tpgd-py with the pinned packages the tests use as independent readers (the
# `mcap` package for tests/record_mcap_python.rs); the tests look there (or at $TPGD_PYTHON).
py_venv="$HOME/.cache/tpgd-py"
if ! "$py_venv/bin/python3" -c 'import sys' 2>/dev/null; then
  python3 -m venv "$py_venv" 2>/dev/null || {
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq python3-venv
    python3 -m venv "$py_venv"
  }
fi
"$py_venv/bin/pip" install -q --disable-pip-version-check -r "$(dirname "${BASH_SOURCE[0]}")/python-requirements.txt"
# --- end Python test packages -------------------------------------------------------------------------
# --- Python test clients (owner: tests/foxglove/client.py) ----------------------------------------
# The live-view tests drive tpgd with an independent Foxglove client in Python (`websockets`).
# pip where the interpreter allows it, else Debian's package (an externally managed python3).
if ! python3 -c 'import websockets' 2>/dev/null; then
  python3 -m pip install --quiet websockets 2>/dev/null || {
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq python3-websockets
  }
  python3 -c 'import websockets' || { echo "tools/setup.sh: python3 websockets could not be installed" >&2; exit 1; }
fi
# --- end Python test clients ----------------------------------------------------------------------

# --- vcan VM (owner: tools/vcan-vm.sh) -------------------------------------------------------------
# The CAN tests run inside a qemu VM (this kernel has no CAN): install qemu, busybox-static, cpio,
# kmod, xz-utils and can-utils, fetch Debian's 6.1 kernel once into ~/.cache/tpgd-vcan-vm and build
# the initramfs, so that tools/test.sh only boots.
bash "$(dirname "${BASH_SOURCE[0]}")/vcan-vm.sh" --prepare
# --- end vcan VM ---------------------------------------------------------------------------------

# --- real-systemd check (owner: tools/systemd-nspawn.sh) -------------------------------------------
# debootstrap and systemd-container (systemd-nspawn), and the cached Debian root with systemd that
# tools/test.sh boots (~/.cache/tpgd-nspawn): made once, in about 2.5 minutes.
bash "$(dirname "${BASH_SOURCE[0]}")/systemd-nspawn.sh" --prepare
# --- end real-systemd check -------------------------------------------------------------------------
