#!/usr/bin/env bash
# System libraries the Python wheels need but do not ship: libusb for Open3D, libgomp for
# Open3D/numba's OpenMP layer. Installed through apt-get when running as root; otherwise a clear message.
set -euo pipefail
missing=()
for lib in libusb-1.0.so.0 libgomp.so.1; do
  if ! ldconfig -p 2>/dev/null | grep -q "$lib"; then missing+=("$lib"); fi
done
[ ${#missing[@]} -eq 0 ] && exit 0
pkgs=()
for lib in "${missing[@]}"; do
  case "$lib" in
    libusb-1.0.so.0) pkgs+=(libusb-1.0-0) ;;
    libgomp.so.1) pkgs+=(libgomp1) ;;
  esac
done
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing system packages: ${pkgs[*]}"
  apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${pkgs[@]}" >/dev/null
else
  echo "tunnelreport needs the system packages: ${pkgs[*]} (missing: ${missing[*]})." >&2
  echo "Install them, e.g. 'sudo apt-get install ${pkgs[*]}', then re-run make." >&2
  exit 1
fi
