#!/bin/bash
# Trains one config with each gradient mode (implicit, as configured; jacobian_free; phantom)
# and prints docs/results.md's training table: test accuracy at the best validation epoch,
# mean epoch time, and the largest gradient bounds the runs reported (proven, a priori).
#   scripts/gradient_table.sh CONFIG DATA_DIR OUT_PREFIX [EPOCHS]
# e.g. scripts/gradient_table.sh train/configs/mnist-discrete.toml ../shared/data/mnist runs/grad 15
# A stopped run is resumed, a finished one kept; SUMMARY_ONLY=1: the table alone
set -euo pipefail
cfg=$1; data=$2; prefix=$3; epochs=${4:-}
bin=${CDEQ:-target/release/cdeq}
ep=(); [ -n "$epochs" ] && ep=(--epochs "$epochs")
run() { # NAME SET...
  local name=$1; shift
  local out="$prefix-$name"
  [ -n "${SUMMARY_ONLY:-}" ] && return 0
  local sets=(); for s in "$@"; do sets+=(--set "$s"); done
  if [ -f "$out/last/state.json" ]; then
    "$bin" train --resume --out "$out" --data-dir "$data" "${ep[@]}" --no-plots 2>> "$out.log" || true
  else
    "$bin" train --config "$cfg" --data-dir "$data" --out "$out" "${ep[@]}" --force --no-plots "${sets[@]}" 2> "$out.log" || true
  fi
  tail -1 "$out.log"
}
run implicit
run jacobian_free 'model.deq.gradient="jacobian_free"'
run phantom 'model.deq.gradient="phantom"'
python3 - "$prefix" <<'PY'
import json, statistics, sys
prefix = sys.argv[1]
print("| gradient | test accuracy (best validation epoch) | mean epoch s | adjoint steps | largest proven adjoint error | largest a-priori bound |")
print("| --- | --- | --- | --- | --- | --- |")
for name in ["implicit", "jacobian_free", "phantom"]:
    try:
        st = json.load(open(f"{prefix}-{name}/last/state.json"))
    except FileNotFoundError:
        print(f"| {name} | (not run) | | | | |"); continue
    h = st["history"]
    rec = h[st["best_epoch"] - 1]
    secs = statistics.mean(r["epoch_seconds"] for r in h)
    steps = statistics.mean(r["train_adjoint_steps"] for r in h)
    proven = [r.get("train_adjoint_error_bound") for r in h if r.get("train_adjoint_error_bound") is not None]
    apriori = [r.get("train_adjoint_apriori_bound") for r in h if r.get("train_adjoint_apriori_bound") is not None]
    f = lambda v: f"{max(v):.2e}" if v else "-"
    print(f"| {name} | {100*rec['test_accuracy']:.2f}% (epoch {rec['epoch']} of {len(h)}) | {secs:.2f} | {steps:.1f} | {f(proven)} | {f(apriori)} |")
PY
