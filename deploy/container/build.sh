#!/usr/bin/env bash
# The image's build stage (deploy/container/Dockerfile), also run by CI: the stripped `dist`
# binary of the GPU build (`vulkan`: SPIR-V on Vulkan adapters, WGSL on the others), and the
# shipped configs, laid out under STAGE as the runtime
# stage's root file system expects them.
# Usage: deploy/container/build.sh STAGE
set -euo pipefail
stage=${1:?usage: build.sh STAGE, the folder that becomes the image root}
cd "$(dirname "$0")/../.."
target=${CARGO_TARGET_DIR:-target}

cargo build --profile dist --locked -p scenemotion --features vulkan
install -D -m 0755 "$target/dist/scenemotion" "$stage/usr/local/bin/scenemotion"
install -d "$stage/usr/local/share/scenemotion/configs"
install -m 0644 configs/*.toml "$stage/usr/local/share/scenemotion/configs/"
# For headless nodes where the driver's GLX library will not start without a display: point
# the Vulkan loader at the driver's EGL library instead (VK_DRIVER_FILES, see docs/gpu.md).
install -D -m 0644 deploy/container/nvidia_icd_egl.json "$stage/usr/local/share/scenemotion/vulkan/nvidia_icd_egl.json"
echo "dist binary: $(stat -c %s "$stage/usr/local/bin/scenemotion") bytes"
