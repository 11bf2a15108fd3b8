#!/bin/bash
# Trains a graph config on several seeds and prints the test accuracy at the best
# validation epoch of each, with the mean and the standard deviation.
#   scripts/graph_seeds.sh CONFIG DATA_DIR OUT_PREFIX [SEEDS...]   (default seeds 0..9)
# e.g. scripts/graph_seeds.sh train/configs/cora.toml ../shared/data/planetoid runs/cora
# SUMMARY_ONLY=1 prints the summary of runs already there.
set -euo pipefail
cfg=$1; data=$2; prefix=$3; shift 3
seeds=${*:-0 1 2 3 4 5 6 7 8 9}
bin=${CDEQ:-target/release/cdeq}
for s in $seeds; do
  [ -n "${SUMMARY_ONLY:-}" ] && continue
  "$bin" train --config "$cfg" --data-dir "$data" --seed "$s" --out "$prefix-s$s" --force 2> "$prefix-s$s.log" | true
  tail -1 "$prefix-s$s.log"
done
python3 - "$prefix" $seeds <<'PY'
import json, statistics, sys
prefix, seeds = sys.argv[1], sys.argv[2:]
accs = []
for s in seeds:
    st = json.load(open(f"{prefix}-s{s}/last/state.json"))
    rec = st["history"][st["best_epoch"] - 1]
    conv = all(r["train_converged"] == 1.0 and r["test_converged"] == 1.0 for r in st["history"])
    accs.append(rec["test_accuracy"])
    print(f"seed {s}: best validation epoch {rec['epoch']}, validation {100*rec['validation_accuracy']:.2f}%, test {100*rec['test_accuracy']:.2f}%; final epoch test {100*st['history'][-1]['test_accuracy']:.2f}%; every equilibrium converged: {conv}; mean forward iterations {sum(r['train_mean_steps'] for r in st['history'])/len(st['history']):.1f}")
sd = statistics.stdev(accs) if len(accs) > 1 else 0.0
print(f"test accuracy at the best validation epoch: {100*statistics.mean(accs):.2f}% +- {100*sd:.2f} ({len(accs)} seeds)")
PY
