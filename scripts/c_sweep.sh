#!/usr/bin/env bash
# The contraction rate c against accuracy and solver iterations, and an end-to-end training
# with plain (damped) forward iteration: 3-epoch MNIST runs of train/configs/mnist.toml.
# Usage: scripts/c_sweep.sh DATA_DIR [OUT_DIR]   (about 2 minutes per run on 2 cores;
# ONLY=NAME runs one of them)
set -euo pipefail
cd "$(dirname "$0")/.."
data=${1:?data folder with the MNIST files}
out=${2:-runs/c-sweep}
mkdir -p "$out"
cdeq=target/release/cdeq
run() { # name c method damping max_iter
  if [ -n "${ONLY:-}" ] && [ "$ONLY" != "$1" ]; then return; fi
  "$cdeq" train --config train/configs/mnist.toml --data-dir "$data" --out "$out/$1" --no-plots \
    --force --epochs 3 \
    --set "model.deq.param.c=$2" --set "model.deq.solver.method=\"$3\"" \
    --set "model.deq.solver.damping=$4" --set "model.deq.solver.max_iter=$5" 2> "$out/$1.log"
  python3 - "$out/$1" "$1" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1] + "/metrics.jsonl")]
last = rows[-1]
print(f"{sys.argv[2]:<28} test acc {100*last['test_accuracy']:.2f}%  train steps {last['train_mean_steps']:.1f}  test steps {last['test_mean_steps']:.1f}  converged train {100*last['train_converged']:.2f}% test {100*last['test_converged']:.2f}%  {last['epoch_seconds']:.0f} s/epoch")
PY
}
# c = 0.01 with Anderson is train/configs/mnist.toml itself (see results/mnist/metrics.jsonl).
run anderson-c0.1 0.1 anderson 1.0 50
run anderson-c0.5 0.5 anderson 1.0 50
run forward-c0.5-damping0.3 0.5 forward_iteration 0.3 150
