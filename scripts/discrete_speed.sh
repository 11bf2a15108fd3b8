#!/usr/bin/env bash
# The forward-iteration (discrete-time) model against the continuous one, and against an
# older binary, in the same minutes: `cdeq bench` training and evaluation images/s of
# mnist-discrete.toml (OLD and NEW binaries) and of mnist.toml (NEW), alternated ROUNDS times,
# with each run's step split. Prints one line a run and the medians.
#   scripts/discrete_speed.sh OLD_CDEQ NEW_CDEQ [ROUNDS]      (data in ../shared/data)
set -euo pipefail
old=$1 new=$2 rounds=${3:-3}
data=${CDEQ_SHARED_DATA:-../shared/data}/mnist
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for r in $(seq 1 "$rounds"); do
  for run in "old discrete" "new discrete" "new continuous"; do
    set -- $run
    bin=${!1}
    cfg=train/configs/mnist-discrete.toml
    [ "$2" = continuous ] && cfg=train/configs/mnist.toml
    "$bin" bench --config "$cfg" --data-dir "$data" ${BENCH_ARGS:-} --json 2>/dev/null >"$tmp/out.json"
    python3 - "$r" "$1" "$2" "$tmp/out.json" "$tmp/rows" <<'PY'
import json, sys
r, binary, model, path, rows = sys.argv[1:]
d = json.load(open(path))
split = ", ".join(f"{k.split(' (')[0]} {1e3 * v:.2f}" for k, v in d["split"] if v >= 5e-5)
print(f"round {r} {binary:>3} {model:<10} train {d['train_images_per_s']:6.0f} img/s  eval {d['eval_images_per_s']:6.0f} img/s  steps {d['mean_solver_steps']:.1f} | ms: {split}")
open(rows, "a").write(f"{binary} {model} {d['train_images_per_s']} {d['eval_images_per_s']}\n")
PY
  done
done
python3 - "$tmp/rows" <<'PY'
import sys, statistics
rows = {}
for line in open(sys.argv[1]):
    b, m, t, e = line.split()
    rows.setdefault((b, m), []).append((float(t), float(e)))
for (b, m), v in rows.items():
    print(f"median {b:>3} {m:<10} train {statistics.median(x for x, _ in v):6.0f} img/s  eval {statistics.median(y for _, y in v):6.0f} img/s")
PY
