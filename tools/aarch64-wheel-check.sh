#!/usr/bin/env bash
# Builds the Python package's Linux aarch64 wheel on an x86_64 Debian machine and runs its
# pytest suite on it under qemu-user, with Debian's own arm64 Python and NumPy: the check that
# nothing in the package is x86 only. Needs root (apt) and network for the packages; leaves the
# wheel in $OUT (default aarch64-wheel-out) and the arm64 root in $OUT/root.
#
# Usage, from the repository root: tools/aarch64-wheel-check.sh
set -euo pipefail

out=$(realpath -m "${OUT:-aarch64-wheel-out}")
root="$out/root"
mkdir -p "$out/debs" "$root" "$out/site"

dpkg --print-foreign-architectures | grep -qx arm64 || dpkg --add-architecture arm64
apt-get update -q >/dev/null
apt-get install -y -q gcc-aarch64-linux-gnu qemu-user >/dev/null
rustup target add aarch64-unknown-linux-gnu >/dev/null

# The wheel: zstd's C code and the link need the cross compiler.
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CC_aarch64_unknown_linux_gnu=aarch64-linux-gnu-gcc
(cd python && maturin build --release --locked --target aarch64-unknown-linux-gnu --out "$out")
wheel=$(ls "$out"/scenemotion-*-manylinux_*_aarch64.whl)

# Debian's arm64 Python, NumPy and the libraries they load, unpacked into a root qemu reads.
(cd "$out/debs" && apt-get download -q \
  python3.11-minimal:arm64 libpython3.11-minimal:arm64 libpython3.11-stdlib:arm64 python3-numpy:arm64 \
  libc6:arm64 libgcc-s1:arm64 libstdc++6:arm64 zlib1g:arm64 libexpat1:arm64 libffi8:arm64 libssl3:arm64 \
  libblas3:arm64 liblapack3:arm64 libgfortran5:arm64 libbz2-1.0:arm64 liblzma5:arm64 libuuid1:arm64 \
  libsqlite3-0:arm64 libncursesw6:arm64 libtinfo6:arm64 libreadline8:arm64 libdb5.3:arm64 libcrypt1:arm64 \
  libnsl2:arm64 libtirpc3:arm64)
for deb in "$out"/debs/*.deb; do dpkg -x "$deb" "$root"; done
# BLAS and LAPACK are chosen by Debian's alternatives, which an unpacked root has not run.
ln -sf blas/libblas.so.3 "$root/usr/lib/aarch64-linux-gnu/libblas.so.3"
ln -sf lapack/liblapack.so.3 "$root/usr/lib/aarch64-linux-gnu/liblapack.so.3"

# The wheel (unpacked: this machine's pip refuses another platform's) and pytest (pure Python)
# on the arm64 Python's path.
python3 -m zipfile -e "$wheel" "$out/site"
python3 -m pip install --quiet --root-user-action=ignore --no-deps --target "$out/site" \
  pytest==9.2.0 iniconfig==2.3.1 packaging==26.4 pluggy==1.7.0 pygments==2.21.0
export QEMU_LD_PREFIX="$root"
qemu-aarch64 "$root/usr/bin/python3.11" -c \
  'import platform, numpy; print("python", platform.python_version(), platform.machine(), "numpy", numpy.__version__)'
PYTHONPATH="$out/site" qemu-aarch64 "$root/usr/bin/python3.11" -m pytest -q -p no:cacheprovider python/tests
