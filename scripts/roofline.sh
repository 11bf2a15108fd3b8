#!/usr/bin/env bash
# The roofline table of docs/performance.md: this machine's limits
# (`cargo bench --bench machine_peak`), then `cdeq bench` of the MNIST and CIFAR-10 models and
# scripts/roofline.py's table for each. Data in ../shared/data (CDEQ_SHARED_DATA overrides),
# the binary target/release/cdeq (CDEQ overrides).
#   scripts/roofline.sh
set -euo pipefail
cd "$(dirname "$0")/.."
data=${CDEQ_SHARED_DATA:-../shared/data}
cdeq=${CDEQ:-target/release/cdeq}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
cargo bench --bench machine_peak 2>/dev/null | tail -1 >"$tmp/peak.json"
for pair in "mnist mnist" "cifar10-aug cifar10"; do
  set -- $pair
  "$cdeq" bench --config "train/configs/$1.toml" --data-dir "$data/$2" --json 2>/dev/null >"$tmp/$1.json"
  echo "## $1.toml"
  python3 scripts/roofline.py "train/configs/$1.toml" "$tmp/$1.json" "$tmp/peak.json"
  echo
done
