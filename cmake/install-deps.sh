#!/usr/bin/env bash
# Installs drrlab's build and test dependencies (Debian 12 packages). Idempotent: when
# everything is present it returns at once without touching apt.
#   bash cmake/install-deps.sh          build + test dependencies
#   bash cmake/install-deps.sh --bench  also plastimatch, the peer of `drrlab bench`
set -euo pipefail
packages=(build-essential cmake ninja-build pkg-config zlib1g-dev libpng-dev libtbb-dev libeigen3-dev libopenexr-dev
          libopencv-dev libgtest-dev nlohmann-json3-dev libcli11-dev clang-format
          libosmesa6-dev libgl-dev libegl-dev libegl-mesa0 libceres-dev libnlopt-cxx-dev
          libembree-dev)
[[ "${1:-}" == "--bench" ]] && packages+=(plastimatch)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  sudo=""
  [[ $(id -u) -ne 0 ]] && sudo="sudo"
  echo "installing: ${missing[*]}"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi
