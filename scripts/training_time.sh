#!/usr/bin/env bash
# Whole trainings of two configs alternated, ROUNDS times (default 2), the same binary:
#   scripts/training_time.sh [ROUNDS] [CONFIG_A CONFIG_B]
# (default mnist.toml and mnist-discrete.toml, data ../shared/data/mnist). Per run: wall
# time, the summed epoch seconds of its metrics.jsonl (training and evaluation passes, no
# start-up), the final test accuracy and weight average's; at the end, whether the rounds of
# each config trained byte-identically (the same seed: they must). CDEQ (default
# target/release/cdeq), DATA (default ../shared/data/mnist), OUT (default a temporary folder).
set -euo pipefail
cd "$(dirname "$0")/.."
CDEQ=${CDEQ:-target/release/cdeq}
DATA=${DATA:-../shared/data/mnist}
ROUNDS=${1:-2}
A=${2:-train/configs/mnist.toml}
B=${3:-train/configs/mnist-discrete.toml}
OUT=${OUT:-$(mktemp -d)}
mkdir -p "$OUT"
echo "# $(date -u +%F) $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores; $($CDEQ --version); runs in $OUT"
for round in $(seq 1 "$ROUNDS"); do
  for cfg in "$A" "$B"; do
    name=$(basename "$cfg" .toml)
    dir="$OUT/$name-$round"
    start=$(date +%s.%N)
    "$CDEQ" train --config "$cfg" --data-dir "$DATA" --out "$dir" --no-plots --force > "$dir.log" 2>&1
    end=$(date +%s.%N)
    python3 - "$dir/metrics.jsonl" "$round" "$name" "$start" "$end" <<'PY'
import json, sys
m = [json.loads(l) for l in open(sys.argv[1])]
wall = float(sys.argv[5]) - float(sys.argv[4])
last = m[-1]
print(f"round {sys.argv[2]} {sys.argv[3]}: wall {wall:.1f} s, epochs {len(m)}, epoch seconds {sum(d['epoch_seconds'] for d in m):.1f}, "
      f"final test {100 * last['test_accuracy']:.2f}%, weight average {100 * last.get('ema_test_accuracy', float('nan')):.2f}%, "
      f"solver steps {last['train_mean_steps']:.1f}")
PY
  done
done
for cfg in "$A" "$B"; do
  name=$(basename "$cfg" .toml)
  for round in $(seq 2 "$ROUNDS"); do
    if cmp -s "$OUT/$name-1/last/weights.safetensors" "$OUT/$name-$round/last/weights.safetensors"; then
      echo "$name: round $round's weights identical to round 1's"
    else
      echo "$name: round $round's weights DIFFERENT from round 1's"
    fi
  done
done
