#!/usr/bin/env bash
# Mesa 25's lavapipe (Vulkan on the CPU) for the simulator, unpacked into a folder of the project's.
#
# SAPIEN (ManiSkill3's renderer) needs Vulkan even for state-only runs. Debian 12's own Mesa 22.3.6
# lavapipe is rejected ("Failed to find a supported physical device"); Mesa 25 from Debian's
# bookworm-backports suite works. This script adds that suite in a private apt state (its own sources
# list, lists and cache under DEST/apt: the system's apt sources and its Mesa are not touched),
# `apt-get download`s mesa-vulkan-drivers with the libraries of the same suite it needs, unpacks them
# with `dpkg-deb -x` into DEST/root and writes DEST/lvp_icd.json, the ICD file that VK_ICD_FILENAMES
# names (conla.sim.vulkan sets it when it is unset).
#
#   tools/fetch_vulkan.sh [DEST]      (default .cache/vulkan; `make install` runs it)
set -euo pipefail
DEST=$(realpath -m "${1:-.cache/vulkan}")
SUITE=bookworm-backports
MIRROR=${CONLA_DEBIAN_MIRROR:-http://deb.debian.org/debian}
# mesa-vulkan-drivers' own libraries that Debian 12 has only in older versions.
PACKAGES=(mesa-vulkan-drivers libdrm2 libdrm-amdgpu1 ${CONLA_VULKAN_EXTRA_PACKAGES:-})

if [ "$(dpkg --print-architecture)" != amd64 ]; then
  echo "fetch_vulkan.sh: only amd64 is set up (got $(dpkg --print-architecture))" >&2
  exit 1
fi
APT="$DEST/apt"
mkdir -p "$APT/lists/partial" "$APT/cache/archives/partial" "$APT/debs" "$DEST/root"
cat > "$APT/sources.list" <<SRC
deb [signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] $MIRROR bookworm main
deb [signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] $MIRROR $SUITE main
SRC
: > "$APT/status"
OPTS=(
  -o "Dir::Etc::SourceList=$APT/sources.list"
  -o "Dir::Etc::SourceParts=-"
  -o "Dir::State=$APT"
  -o "Dir::State::Lists=$APT/lists"
  -o "Dir::State::status=$APT/status"
  -o "Dir::Cache=$APT/cache"
  -o "Debug::NoLocking=1"
  -o "APT::Sandbox::User=root"
)
apt-get "${OPTS[@]}" -qq update
cd "$APT/debs"
apt-get "${OPTS[@]}" -qq download "${PACKAGES[@]/%//$SUITE}"
for deb in "$APT"/debs/*.deb; do
  dpkg-deb -x "$deb" "$DEST/root"
done
LIB=$(find "$DEST/root" -name libvulkan_lvp.so | head -n1)
if [ -z "$LIB" ]; then
  echo "fetch_vulkan.sh: libvulkan_lvp.so not found in the unpacked packages" >&2
  exit 1
fi
cat > "$DEST/lvp_icd.json" <<JSON
{
    "file_format_version": "1.0.1",
    "ICD": {
        "library_path": "$LIB",
        "api_version": "1.4.305"
    }
}
JSON
ls "$APT"/debs/*.deb | xargs -n1 basename > "$DEST/packages.txt"
echo "lavapipe: $LIB ($(tr '\n' ' ' < "$DEST/packages.txt"))"
