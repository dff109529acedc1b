#!/usr/bin/env bash
# Installs the system packages isopipe needs (Debian): OpenCV 4.6 for the opencv crate,
# libclang/clang for the binding generators, PROJ 9 for the [crs] conversions; with `--test`
# also Chromium, the real browser the HTML report's test opens, and Slurm with munge, the
# one-node cluster of the sharded stages' test (scripts/slurm-local.sh). As root it installs what is
# missing with apt-get; otherwise it says exactly what to install.
set -eu
packages=(libopencv-dev libproj-dev libclang-dev clang pkg-config)
[ "${1:-}" = "--test" ] && packages+=(chromium slurm-wlm munge)
need=()
for p in "${packages[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || need+=("$p")
done
if ! command -v cargo >/dev/null 2>&1; then
  echo "cargo not found: install the Rust toolchain (https://rustup.rs) and retry" >&2
  exit 1
fi
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ]; then
  echo "installing: ${need[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
else
  echo "missing system packages: ${need[*]}" >&2
  echo "install them with: sudo apt-get install -y ${need[*]}" >&2
  exit 1
fi
