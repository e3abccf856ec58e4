#!/usr/bin/env bash
# Installs the Debian packages the build and the headless renderer need, when run as root;
# otherwise names the missing ones and stops. Also checks for the Rust toolchain.
set -euo pipefail

packages=(build-essential pkg-config mesa-vulkan-drivers libvulkan1 libegl1)

if ! command -v cargo >/dev/null 2>&1; then
  echo "error: cargo not found. Install Rust 1.89 or newer (https://rustup.rs) and re-run." >&2
  exit 1
fi

if ! command -v dpkg-query >/dev/null 2>&1; then
  echo "note: not a Debian-based system; make sure these (or their equivalents) are installed:"
  echo "      ${packages[*]}"
  exit 0
fi

missing=()
for p in "${packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done
[ ${#missing[@]} -eq 0 ] && exit 0

if [ "$(id -u)" -eq 0 ]; then
  echo "installing system packages: ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
  echo "error: missing system packages: ${missing[*]}" >&2
  echo "       install them with: sudo apt-get install ${missing[*]}" >&2
  exit 1
fi
