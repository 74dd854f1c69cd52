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
