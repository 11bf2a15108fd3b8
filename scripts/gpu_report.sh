#!/usr/bin/env bash
# For a machine with an NVIDIA GPU: builds with CUDA, runs the CUDA tests (tests/cuda.rs:
# the layers on the GPU against the CPU) and the tensor-op tests (tests/backend.rs), then
# `cdeq bench --device cuda` against `--device cpu` on both image models and the graph
# layer, and writes a short report to ${OUT:-results/performance}/cuda-report.txt.
#   scripts/gpu_report.sh                  # builds here (cargo and nvcc, or the wheels of
#                                          # scripts/cuda_check.sh)
#   CDEQ_CUDA=DIR scripts/gpu_report.sh    # a machine without cargo: DIR holds cdeq and the
#                                          # test binaries built elsewhere with the cuda features
# Data: ../shared/data (MNIST); the graph bench makes its own random graph.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-results/performance}
mkdir -p "$out"
report="$out/cuda-report.txt"
data=${DATA_DIR:-../shared/data}
{
  echo "# scripts/gpu_report.sh, $(date -u +%Y-%m-%dT%H:%MZ)"
  nvidia-smi --query-gpu=name,driver_version,memory.total,compute_cap --format=csv,noheader
} > "$report" || { echo "no GPU (nvidia-smi failed)" | tee -a "$report"; exit 1; }
cap=$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader | head -1 | tr -d .)
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-$cap}
if [ -n "${CDEQ_CUDA:-}" ]; then
  bin=$CDEQ_CUDA/cdeq
  tests=("$CDEQ_CUDA"/cuda-* "$CDEQ_CUDA"/backend-*)
else
  if ! command -v nvcc >/dev/null; then
    sdk=${CUDA_SDK:-$PWD/target/cuda-sdk}
    export CUDA_HOME="$sdk/nvidia/cu13" CUDA_PATH="$sdk/nvidia/cu13" PATH="$sdk/nvidia/cu13/bin:$PATH"
  fi
  export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$PWD/target/cuda-release}
  cargo build --release -p contractive-deq-train --features contractive-deq-train/cuda || exit 1
  bin=$CARGO_TARGET_DIR/release/cdeq
  cargo test --release --features contractive-deq/cuda --no-run --test cuda --test backend || exit 1
  tests=("$CARGO_TARGET_DIR"/release/deps/cuda-* "$CARGO_TARGET_DIR"/release/deps/backend-*)
fi
echo "## tests" >> "$report"
for t in "${tests[@]}"; do
  [ -x "$t" ] && [ -f "$t" ] || continue
  "$t" 2>&1 | grep -E "^test |skipped|test result" >> "$report"
done
echo "## cdeq bench (training and evaluation images/s; graph: seconds an iteration)" >> "$report"
for cfg in mnist mnist-discrete; do
  for dev in cuda cpu; do
    echo "### $cfg, --device $dev" >> "$report"
    "$bin" bench --config "train/configs/$cfg.toml" --data-dir "$data/mnist" --device "$dev" \
      --steps 20 --runs 3 2>&1 | head -3 >> "$report"
  done
done
for dev in cuda cpu; do
  echo "### random graph, 10^5 nodes, --device $dev" >> "$report"
  "$bin" bench --config train/configs/random-scale.toml --set data.nodes=100000 --device "$dev" \
    2>&1 | head -6 >> "$report"
done
cat "$report"
