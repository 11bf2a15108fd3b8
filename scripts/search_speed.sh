#!/usr/bin/env bash
# Certificate search with two cdeq binaries, alternated in the same minutes: `cdeq certify
# --search` on the first LIMIT MNIST test samples of results/mnist/best, ROUNDS rounds; prints
# each run's summary rows of the searched conditions and its wall and user time, then
# whether the two binaries' JSON lines give the same certified fractions and rates.
# Usage: scripts/search_speed.sh OLD_CDEQ NEW_CDEQ [ROUNDS] [LIMIT]   (data in ../shared/data)
set -euo pipefail
old=$1 new=$2 rounds=${3:-2} limit=${4:-200}
data=${CDEQ_SHARED_DATA:-../shared/data}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
echo "# cdeq certify --checkpoint results/mnist/best --data-dir $data/mnist --search --limit $limit"
echo "# $(date -u +%F) $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores"
for r in $(seq 1 "$rounds"); do
  for v in old new; do
    bin=${!v}
    start=$(date +%s.%N)
    /usr/bin/time -f "%U" -o "$tmp/user" "$bin" certify --checkpoint results/mnist/best \
      --data-dir "$data/mnist" --search --limit "$limit" --output "$tmp/$v.jsonl" 2>/dev/null \
      | grep -E "^(fr|h)_" | grep -v "ruled out"
    end=$(date +%s.%N)
    printf '%s round %d: %.2f s wall %.2f s user\n' "$v" "$r" "$(echo "$end - $start" | bc)" "$(cat "$tmp/user")"
  done
done
python3 - "$tmp/old.jsonl" "$tmp/new.jsonl" <<'EOF'
import json, sys
def load(p):
    return {(r["sample"], r["condition"]): r for r in map(json.loads, open(p))}
old, new = load(sys.argv[1]), load(sys.argv[2])
for cond in sorted({c for _, c in old}):
    keys = [k for k in old if k[1] == cond and old[k]["status"] != "ruled_out"]
    if not keys:
        continue
    both = [k for k in keys if old[k]["certified"] and new[k]["certified"]]
    diff = max((abs(old[k]["rate"] - new[k]["rate"]) for k in both), default=0.0)
    print(f"{cond}: certified old {sum(old[k]['certified'] for k in keys)} new "
          f"{sum(new[k]['certified'] for k in keys)} of {len(keys)}, "
          f"largest rate difference {diff:.2e}")
EOF
