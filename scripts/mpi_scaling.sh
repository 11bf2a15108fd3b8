#!/usr/bin/env bash
# 1 vs 2 MPI ranks, one thread each, on this machine: training images/s of one epoch
# (MNIST and CIFAR-10, data-parallel) and `certify --search` samples/s, alternated
# (1 rank, 2 ranks, 1 rank, 2 ranks, ...) so that both see the same machine. Prints a
# markdown table (docs/distributed.md).
#
#   scripts/mpi_scaling.sh [ROUNDS]        (default 2)
#
# Needs Open MPI and the binary built with the feature:
#   cargo build --release -p contractive-deq-train --features mpi --target-dir target/mpi
# CDEQ=path/to/cdeq overrides the binary, DATA the data folder (default ../shared/data),
# TRAIN_IMAGES the training images of an epoch (default 10240), SEARCH_SAMPLES the samples
# searched (default 256).
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-2}
cdeq=${CDEQ:-target/mpi/release/cdeq}
data=${DATA:-../shared/data}
images=${TRAIN_IMAGES:-10240}
samples=${SEARCH_SAMPLES:-256}
[ -x "$cdeq" ] || { echo "no binary at $cdeq (build it with --features mpi)" >&2; exit 1; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mpi=(mpirun --oversubscribe --bind-to none -x RAYON_NUM_THREADS=1 -x OMPI_MCA_btl=self,vader)
[ "$(id -u)" = 0 ] && mpi+=(--allow-run-as-root)

# ranks, then the cdeq arguments
launch() {
  local np=$1; shift
  if [ "$np" = 1 ]; then RAYON_NUM_THREADS=1 "$cdeq" "$@"; else "${mpi[@]}" -np "$np" "$cdeq" "$@"; fi
}

# Training images/s of one epoch of CONFIG on DATASET over NP ranks (from metrics.jsonl).
train_rate() {
  local np=$1 config=$2 dataset=$3 out="$work/run-$np-$(basename "$2" .toml)"
  rm -rf "$out"
  launch "$np" train --config "$config" --data-dir "$data/$dataset" --out "$out" --no-plots \
    --epochs 1 --set data.validation=500 --set "data.train_limit=$((images + 500))" \
    --set data.test_limit=1000 >/dev/null 2>"$out.log" || { cat "$out.log" >&2; exit 1; }
  python3 -c "import json,sys; print(json.loads(open(sys.argv[1]).readline())['train_images_per_s'])" "$out/metrics.jsonl"
}

# Samples/s of the certificate search on the committed MNIST checkpoint over NP ranks (the
# report's own seconds: the search and the merge, without start-up and data loading).
search_rate() {
  local np=$1
  launch "$np" certify --checkpoint results/mnist/best --data-dir "$data/mnist" --search \
    --limit "$samples" --json >"$work/search.json" 2>"$work/search.log" || { cat "$work/search.log" >&2; exit 1; }
  python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(r['samples'] / r['seconds'])" "$work/search.json"
}

declare -A rate
for r in $(seq "$rounds"); do
  for np in 1 2; do
    rate[mnist,$np]+="$(train_rate $np train/configs/mnist.toml mnist) "
    rate[cifar,$np]+="$(train_rate $np train/configs/cifar10-aug.toml cifar10) "
    rate[search,$np]+="$(search_rate $np) "
    echo "round $r, $np rank(s): done" >&2
  done
done

row() {
  python3 - "$1" "$2" "$3" <<'PY'
import sys
name, one, two = sys.argv[1], [float(v) for v in sys.argv[2].split()], [float(v) for v in sys.argv[3].split()]
a, b = max(one), max(two)
print(f"| {name} | {' / '.join(f'{v:,.0f}' if v >= 10 else f'{v:.2f}' for v in one)} | "
      f"{' / '.join(f'{v:,.0f}' if v >= 10 else f'{v:.2f}' for v in two)} | {b / a:.2f}x | {100 * b / a / 2:.0f}% |")
PY
}
echo "| work (one thread a rank) | 1 rank | 2 ranks | speedup (best of each) | efficiency |"
echo "| --- | --- | --- | --- | --- |"
row "MNIST training, \`mnist.toml\`, images/s" "${rate[mnist,1]}" "${rate[mnist,2]}"
row "CIFAR-10 training, \`cifar10-aug.toml\`, images/s" "${rate[cifar,1]}" "${rate[cifar,2]}"
row "\`certify --search\`, results/mnist/best, samples/s" "${rate[search,1]}" "${rate[search,2]}"
