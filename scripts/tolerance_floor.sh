#!/usr/bin/env bash
# The measurement behind solver::tolerance_floor (docs/design.md "What certified means"):
# the fraction of samples whose proven bound meets a certified forward tolerance near the
# floor u / (1 - rho). Each checkpoint is copied with only its forward tolerance (and budget)
# changed; the copy's record of its training config is dropped, since that is the edit.
# Tolerances below the floor are refused by the layer, so the table starts at 1x.
# Usage: scripts/tolerance_floor.sh [CDEQ] (data in ../shared/data).
set -euo pipefail
bin=${1:-target/release/cdeq}
data=${CDEQ_SHARED_DATA:-../shared/data}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
measure() { # checkpoint data-dir max_iter tolerances...
  local ck=$1 dd=$2 iters=$3; shift 3
  for tol in "$@"; do
    local d="$tmp/ck"; rm -rf "$d"; cp -r "results/$ck/best" "$d"
    python3 - "$d" "$tol" "$iters" <<'PY'
import json, re, sys
d, tol, iters = sys.argv[1:]
s = json.load(open(d + "/state.json")); s.pop("trained_config", None)
json.dump(s, open(d + "/state.json", "w"))
c = open(d + "/config.toml").read()
for key, value in (("tol", tol), ("max_iter", iters)):
    c = re.sub(r"(\[model\.deq\.solver\][^\[]*?)" + key + r" = [^\n]*",
               lambda m: m.group(1) + key + " = " + value, c, count=1, flags=re.S)
open(d + "/config.toml", "w").write(c)
PY
    "$bin" eval --checkpoint "$d" --data-dir "$dd" --json 2>/dev/null | python3 -c '
import json, sys
d = json.load(sys.stdin)
print("'"$ck"' tol '"$tol"': converged %.4f of %d, max proven bound %.3e, mean steps %.1f"
      % (d["converged"], d["samples"], d["max_error_bound"], d["mean_steps"]))'
  done
}
# rho = 0.9: floor 5.96e-7 in f32.
measure mnist-discrete "$data" 1000 6e-7 1.2e-6 2.4e-6 5e-6
# rho = 0.99: floor 5.96e-6.
measure chains/length-200 "$data/planetoid" 30000 6e-6 1.2e-5 2.4e-5
