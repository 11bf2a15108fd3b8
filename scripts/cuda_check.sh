#!/usr/bin/env bash
# Compiles the CUDA build (`--features cuda`) on a machine without a GPU, as CI does.
# nvcc comes from NVIDIA's CUDA 13.0 wheels on PyPI (pinned below, about 130 MB, installed
# once into $CUDA_SDK, default target/cuda-sdk); the check has its own target folder
# (target/cuda-check) so that it does not rebuild the CPU build. About 14 minutes from an
# empty target folder on one core, most of it candle-kernels' build script.
#   scripts/cuda_check.sh            # cargo check of every target with the cuda features
set -euo pipefail
cd "$(dirname "$0")/.."
sdk=${CUDA_SDK:-$PWD/target/cuda-sdk}
# 13.0: the driver's CUDA version on the GPU machines this project may be lent.
wheels=(nvidia-cuda-nvcc==13.0.88 nvidia-nvvm==13.0.88 nvidia-cuda-runtime==13.0.96
        nvidia-cuda-crt==13.0.88 nvidia-cuda-cccl==13.0.85)
if ! [ -x "$sdk/nvidia/cu13/bin/nvcc" ]; then
  if ! python3 -m pip --version >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1; then
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q python3-pip >/dev/null
  fi
  python3 -m pip install --quiet --no-deps --target "$sdk" "${wheels[@]}"
fi
export CUDA_HOME="$sdk/nvidia/cu13" CUDA_PATH="$sdk/nvidia/cu13"
export PATH="$CUDA_HOME/bin:$PATH"
# Without it candle-kernels asks nvidia-smi, which a GPU-less machine does not have.
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
nvcc --version | tail -1
CARGO_TARGET_DIR=${CUDA_TARGET_DIR:-$PWD/target/cuda-check} \
  cargo check --workspace --all-targets --release \
  --features contractive-deq/cuda,contractive-deq-train/cuda
echo "the CUDA build compiles"
