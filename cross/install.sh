#!/usr/bin/env bash
# Installs the Debian cross toolchain for aarch64 and armv7 (see docs/CROSS.md).
# Idempotent: does nothing when every package is already installed.
set -euo pipefail

packages=(
    rustc-web cargo-web
    libstd-rust-web-dev:arm64 libstd-rust-web-dev:armhf
    gcc-aarch64-linux-gnu gcc-arm-linux-gnueabihf
    libc6-dev-arm64-cross libc6-dev-armhf-cross
    qemu-user
)

missing=()
for p in "${packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then
    echo "cross toolchain: already installed"
    exit 0
fi

SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
$SUDO dpkg --add-architecture arm64
$SUDO dpkg --add-architecture armhf
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
echo "cross toolchain: installed ${missing[*]}"
