#!/usr/bin/env bash
# Install the CUDA toolkit pieces that `cargo build --release --features cuda` needs, from PyPI,
# on any x86_64 Linux machine with or without a GPU (docs/gpu.md):
#   nvcc, ptxas, the C runtime headers (crt), libnvvm, the runtime headers and libcudart, CCCL.
# cuBLAS, cuRAND, NVRTC and the driver are not needed to build: candle's CUDA backend (cudarc)
# loads them when a GPU run starts (vendor/candle-core uses cudarc's `dynamic-loading`).
#
#   scripts/cuda-toolkit.sh [PREFIX]            # default PREFIX: $HOME/.cache/nbagent/cuda-13.0
#   scripts/cuda-toolkit.sh --runtime [PREFIX]  # also the libraries a GPU run opens (below)
#   source PREFIX/env.sh                        # CUDA_ROOT, PATH, LIBRARY_PATH, LD_LIBRARY_PATH
#
# `--runtime` adds, for a GPU machine that lacks them, the libraries candle opens when a run starts:
# cuBLAS and cuBLASLt, cuRAND, NVRTC (CUDA 13.0's) and NCCL 2.30 (`--gpus`). The driver itself
# (libcuda, 580 or later for CUDA 13) comes with the GPU machine, never from here.
#
# CUDA 13.0 is the newest version the pinned cudarc (0.19.10) knows and the oldest CUDA 13, so
# the driver it needs (580 or later) is the smallest one a CUDA 13 build can ask for.
set -euo pipefail
RUNTIME=0
if [ "${1:-}" = "--runtime" ]; then RUNTIME=1; shift; fi
PREFIX="${1:-$HOME/.cache/nbagent/cuda-13.0}"
PY="${PYTHON:-python3}"
mkdir -p "$PREFIX"
PKGS=(nvidia-cuda-nvcc==13.0.88 nvidia-cuda-crt==13.0.88 nvidia-nvvm==13.0.88
  nvidia-cuda-runtime==13.0.96 nvidia-cuda-cccl==13.0.85)
if [ "$RUNTIME" = 1 ]; then
  PKGS+=(nvidia-cublas==13.0.2.14 nvidia-curand==10.4.0.35 nvidia-cuda-nvrtc==13.0.88 nvidia-nccl-cu13==2.30.7)
fi
# one pip call: with --target, a second call would skip (or, with --upgrade, replace) nvidia/
rm -rf "$PREFIX/wheels"
"$PY" -m pip install --quiet --no-deps --target "$PREFIX/wheels" "${PKGS[@]}"
CU="$PREFIX/wheels/nvidia/cu13"
[ -x "$CU/bin/nvcc" ] || { echo "error: $CU/bin/nvcc missing after the install" >&2; exit 1; }
# one CUDA_ROOT the way the toolkit installer lays it out: bin/, include/, lib64/, nvvm/
ln -sfn "$CU/bin" "$PREFIX/bin"
ln -sfn "$CU/include" "$PREFIX/include"
ln -sfn "$CU/nvvm" "$PREFIX/nvvm"
mkdir -p "$PREFIX/lib64"
for f in "$CU"/lib/* "$PREFIX"/wheels/nvidia/*/lib/lib*.so*; do
  if [ -e "$f" ]; then ln -sfn "$f" "$PREFIX/lib64/$(basename "$f")"; fi
done
# the linker looks for the unversioned name
[ -e "$PREFIX/lib64/libcudart.so" ] || ln -sfn "$(ls "$CU"/lib/libcudart.so.* | head -n 1)" "$PREFIX/lib64/libcudart.so"
cat > "$PREFIX/env.sh" <<ENV
export CUDA_ROOT="$PREFIX"
export CUDA_HOME="$PREFIX"
export PATH="$PREFIX/bin:\$PATH"
export LIBRARY_PATH="$PREFIX/lib64\${LIBRARY_PATH:+:\$LIBRARY_PATH}"
export LD_LIBRARY_PATH="$PREFIX/lib64\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
# no GPU to ask: build for Ampere (sm_80); the PTX is compiled again by the driver on newer cards
export CUDA_COMPUTE_CAP="\${CUDA_COMPUTE_CAP:-80}"
ENV
"$PREFIX/bin/nvcc" --version | tail -n 2
echo "installed: source $PREFIX/env.sh"
