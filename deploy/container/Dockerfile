# syntax=docker/dockerfile:1
# The scenemotion image, ghcr.io/scenemotion/scenemotion:0.1.0 (the tag is the workspace
# version; deploy/k8s and deploy/compose.yaml run this name). From the repository root:
#   docker build -f deploy/container/Dockerfile -t ghcr.io/scenemotion/scenemotion:0.1.0 .
# Without a container engine, deploy/container/check-rootfs.sh checks the runtime stage in a
# clean Debian root file system.

FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY . .
RUN deploy/container/build.sh /stage

# Debian slim with the Vulkan loader. The NVIDIA container runtime mounts the driver's
# libraries and, given the graphics capability, its Vulkan ICD file (/etc/vulkan/icd.d);
# libGLX_nvidia, which that file names, needs glvnd's dispatcher and the X client libraries
# (loaded, not connected to: no display is used).
FROM debian:bookworm-slim AS runtime
COPY deploy/container/runtime-packages.txt /tmp/runtime-packages.txt
RUN apt-get update \
    && xargs -a /tmp/runtime-packages.txt apt-get install -y --no-install-recommends \
    && rm -rf /var/lib/apt/lists/* /tmp/runtime-packages.txt
COPY --from=build /stage/ /
ENV NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics
WORKDIR /scenemotion
ENTRYPOINT ["scenemotion"]
CMD ["--help"]
