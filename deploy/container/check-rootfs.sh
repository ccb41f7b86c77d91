#!/usr/bin/env bash
# The image's runtime stage checked without a container engine: a clean Debian bookworm root
# file system (debootstrap's minbase variant, from which debian:bookworm-slim is made), the
# stage's packages (runtime-packages.txt), the build stage's output; inside it, with nothing of
# this machine visible but /proc and /dev: `scenemotion --help`, `scenemotion devices`, and the
# CPU smoke run (about 2 minutes on 2 cores; it fails unless the model learned). With
# --software-vulkan the check also installs Mesa's software Vulkan into its copy (not the
# image) and requires `devices` to find an adapter through the image's loader. Needs root (debootstrap, chroot, mounts) and Debian's package mirror.
# Usage: deploy/container/check-rootfs.sh STAGE [--software-vulkan]
#   STAGE: the folder deploy/container/build.sh filled.
set -euo pipefail
stage=$(realpath "${1:?usage: check-rootfs.sh STAGE [--software-vulkan]}")
software_vulkan=${2:-}
here=$(cd "$(dirname "$0")" && pwd)
# The mirror this machine's apt uses, where it names one; Debian's own otherwise.
mirror=${DEBIAN_MIRROR:-$(sed -n 's|^URIs: *\([^ ]*/debian\)$|\1|p' /etc/apt/sources.list.d/debian.sources 2>/dev/null | head -n 1)}
mirror=${mirror:-http://deb.debian.org/debian}
cache=${SCENEMOTION_ROOTFS_CACHE:-$HOME/.cache/scenemotion/rootfs}
[ -x "$stage/usr/local/bin/scenemotion" ] || { echo "no binary in $stage: run deploy/container/build.sh $stage first" >&2; exit 2; }
[ "$(id -u)" -eq 0 ] || { echo "check-rootfs.sh needs root (debootstrap, chroot)" >&2; exit 2; }
command -v debootstrap >/dev/null || DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends debootstrap >/dev/null

# The base (minbase and the stage's packages) is kept between runs, keyed by the package list.
packages=$(tr '\n' ' ' < "$here/runtime-packages.txt")
[ "$software_vulkan" = --software-vulkan ] && packages="$packages mesa-vulkan-drivers"
key=$(echo "bookworm $packages" | sha256sum | cut -c1-16)
base="$cache/bookworm-$key"
if [ ! -e "$base/.complete" ]; then
  rm -rf "$base" && mkdir -p "$base"
  debootstrap --variant=minbase bookworm "$base" "$mirror" > "$cache/debootstrap-$key.log" 2>&1 \
    || { tail -n 20 "$cache/debootstrap-$key.log"; exit 1; }
  # shellcheck disable=SC2086
  chroot "$base" /bin/sh -c "apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $packages && rm -rf /var/lib/apt/lists/*" \
    >> "$cache/debootstrap-$key.log" 2>&1 || { tail -n 20 "$cache/debootstrap-$key.log"; exit 1; }
  touch "$base/.complete"
fi

root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT
cp -a "$base/." "$root/"
cp -a "$stage/." "$root/"
mkdir -p "$root/scenemotion" "$root/tmp/xdg"
echo "root file system: $(du -sh --exclude=proc --exclude=dev "$root" | cut -f1), binary $(stat -c %s "$root/usr/local/bin/scenemotion") bytes"

# A private mount namespace: the mounts go when the check ends, whatever happens.
unshare --mount --fork /bin/sh -eu -c '
  root=$1
  mount -t proc proc "$root/proc"
  mount --rbind /dev "$root/dev"
  mount -t tmpfs tmpfs "$root/dev/shm"
  run() { chroot "$root" /usr/bin/env -i PATH=/usr/local/bin:/usr/bin:/bin HOME=/scenemotion XDG_RUNTIME_DIR=/tmp/xdg /bin/sh -c "cd /scenemotion && $1"; }
  run "scenemotion --help" > /dev/null
  echo "in the clean root: scenemotion --help: ok"
  run "scenemotion devices --json devices.json"
  if [ "$2" = --software-vulkan ]; then
    grep -q "\"name\"" "$root/scenemotion/devices.json" || { echo "no wgpu adapter through the image loader" >&2; exit 1; }
    echo "in the clean root: wgpu finds an adapter through the image loader: ok"
  fi
  if ! run "scenemotion smoke --out smoke" > "$root/scenemotion/smoke.log" 2>&1; then
    tail -n 30 "$root/scenemotion/smoke.log"
    exit 1
  fi
  grep -E "^smoke run:|lead over|learned:" "$root/scenemotion/smoke.log"
  echo "in the clean root: the CPU smoke run: ok"
' check "$root" "$software_vulkan"
