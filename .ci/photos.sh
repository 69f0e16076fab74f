#!/usr/bin/env bash
# The real photographs of the camera-angle evaluation (export/photos.py): the training source
# (plasma-workspace-wallpapers + mate-backgrounds) and the disjoint test source (lomiri-wallpapers-16.04/-20.04),
# from Debian's packages. Without them the photo tests skip, naming this line.
set -euo pipefail
PACKAGES=(plasma-workspace-wallpapers mate-backgrounds lomiri-wallpapers-16.04 lomiri-wallpapers-20.04)
missing=()
for p in "${PACKAGES[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
[ ${#missing[@]} -eq 0 ] && exit 0
sudo=(); [ "$(id -u)" -eq 0 ] || sudo=(sudo -n)
echo ".ci/photos.sh: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
"${sudo[@]}" apt-get install -y -q --no-install-recommends "${missing[@]}" >/dev/null 2>&1 \
    || { "${sudo[@]}" apt-get update -q >/dev/null && "${sudo[@]}" apt-get install -y -q --no-install-recommends "${missing[@]}" >/dev/null; }
