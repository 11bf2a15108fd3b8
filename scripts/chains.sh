#!/bin/bash
# The chains table: test accuracy at the best validation epoch against chain length.
#   scripts/chains.sh OUT_PREFIX [LENGTHS...]   (default 10 50 100 200)
# Extra overrides for every run in CHAINS_SET, for example
#   CHAINS_SET="--set data.directed=false" scripts/chains.sh runs/undirected
set -euo pipefail
prefix=$1; shift
lengths=${*:-10 50 100 200}
bin=${CDEQ:-target/release/cdeq}
for l in $lengths; do
  "$bin" train --config train/configs/chains.toml --set data.length=$l ${CHAINS_SET:-} --out "$prefix-$l" --force 2> "$prefix-$l.log" | true
  python3 - "$prefix-$l" $l <<'PY'
import json, sys
st = json.load(open(sys.argv[1] + "/best/state.json"))
r = st["history"][st["best_epoch"] - 1]
L = int(sys.argv[2])
hop2 = min(3, L) / L  # nodes within 2 hops of their chain's head
print(f"length {L}: test {100*r['test_accuracy']:.1f}% (best validation epoch {r['epoch']}, validation {100*r['validation_accuracy']:.1f}%), "
      f"forward iterations {r['test_mean_steps']:.0f}, converged {all(h['test_converged'] == 1.0 and h['train_converged'] == 1.0 for h in st['history'])}; "
      f"2-layer message passing at most {100*(hop2 + (1-hop2)/2):.1f}%")
PY
done
