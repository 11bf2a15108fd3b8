#!/usr/bin/env bash
# Compares two cdeq binaries on this machine, in the same minutes:
#  1. the same short training runs (MNIST 30 steps, CIFAR-10 20 steps, MNIST discrete-time 30 steps,
#     MNIST unconstrained 20 steps, chains and Cora quick) must give byte-identical
#     weights, optimizer state and weight average;
#  2. `cdeq bench` from the trained checkpoints, the two binaries alternated ROUNDS times.
# Usage: [BENCH_ARGS="--steps 30 --runs 5"] scripts/ab_binaries.sh OLD_CDEQ NEW_CDEQ [ROUNDS] (data in ../shared/data).
set -euo pipefail
old=$1 new=$2 rounds=${3:-9}
data=${CDEQ_SHARED_DATA:-../shared/data}
tmp=$(mktemp -d)
for v in old new; do
  bin=${!v}
  "$bin" train --config train/configs/mnist-quick.toml --data-dir "$data/mnist" --out "$tmp/m-$v" --max-steps 30 --no-plots 2>/dev/null
  "$bin" train --config train/configs/cifar10-aug-quick.toml --data-dir "$data/cifar10" --out "$tmp/c-$v" --max-steps 20 --no-plots 2>/dev/null
  "$bin" train --config train/configs/mnist-quick-discrete.toml --data-dir "$data/mnist" --out "$tmp/d-$v" --max-steps 30 --no-plots 2>/dev/null
  "$bin" train --config train/configs/mnist-unconstrained.toml --data-dir "$data/mnist" --out "$tmp/u-$v" --max-steps 20 --no-plots 2>/dev/null
  "$bin" train --config train/configs/chains-quick.toml --out "$tmp/ch-$v" --no-plots 2>/dev/null
  "$bin" train --config train/configs/cora-quick.toml --data-dir "$data/planetoid" --out "$tmp/co-$v" --no-plots 2>/dev/null
done
for run in m c d u ch co; do
  for f in weights optimizer ema; do
    [ -f "$tmp/$run-old/last/$f.safetensors" ] || continue
    if cmp -s "$tmp/$run-old/last/$f.safetensors" "$tmp/$run-new/last/$f.safetensors"; then
      echo "$run $f: identical"
    else
      echo "$run $f: DIFFERENT"
    fi
  done
done
for r in $(seq 1 "$rounds"); do
  if [ $((r % 2)) = 0 ]; then order="new old"; else order="old new"; fi
  for v in $order; do
    bin=${!v}
    for m in mnist cifar10; do
      ck=results/mnist/best; [ $m = cifar10 ] && ck=results/cifar10-aug-200/best
      "$bin" bench --checkpoint $ck --data-dir "$data/$m" ${BENCH_ARGS:-} --json 2>/dev/null |
        python3 -c 'import json,sys; d=json.load(sys.stdin); print("round '"$r $v $m"' train %.0f eval %.0f steps %.1f" % (d["train_images_per_s"], d["eval_images_per_s"], d["mean_solver_steps"]))'
    done
  done
done
rm -rf "$tmp"
