#!/usr/bin/env bash
# The image models against the paper's model in PyTorch (scripts/pytorch_reference.py), in
# the same minutes, alternated ROUNDS times (default 3):
#   scripts/images_vs_pytorch.sh [ROUNDS]
# Each round: `cdeq bench` (5 runs of 60 steps) of mnist.toml, mnist-discrete.toml and cifar10-aug.toml (training
# and evaluation images/s, the process's peak memory over the training steps and a step's
# share of it), then the PyTorch reference on MNIST and CIFAR-10 (the same figures, measured
# the same way); at the end, the training ratios of each round (from the medians and from
# the fastest runs) and their median. CDEQ (default target/release/cdeq), PYTHON (default python3, with torch,
# numpy, pillow), DATA (default ../shared/data). CIFAR-10's JPEG folder for PyTorch is the
# one `cdeq` unpacks into ~/.cache/contractive-deq (run any cdeq command on CIFAR-10 first).
set -euo pipefail
cd "$(dirname "$0")/.."
CDEQ=${CDEQ:-target/release/cdeq}
PYTHON=${PYTHON:-python3}
DATA=${DATA:-../shared/data}
ROUNDS=${1:-3}
cifar_jpeg=$(ls -d "$HOME"/.cache/contractive-deq/cifar10/cifar10-jpeg-*/cifar10-jpeg 2>/dev/null | head -1)
[ -n "$cifar_jpeg" ] || { echo "no unpacked CIFAR-10 folder under ~/.cache/contractive-deq: run cdeq bench on cifar10-aug.toml once" >&2; exit 1; }
echo "# $(date -u +%F) $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores; $($CDEQ --version); $($PYTHON -c 'import torch; print("torch", torch.__version__)')"
log=$(mktemp)
trap 'rm -f "$log"' EXIT
for round in $(seq 1 "$ROUNDS"); do
  for cfg in mnist mnist-discrete cifar10-aug; do
    case $cfg in cifar10*) dir=cifar10 ;; *) dir=mnist ;; esac
    echo "# round $round $cfg cdeq $(date -u +%T)"
    # 60 steps a run: about the second a PyTorch run of 10 steps lasts, so that both sides'
    # medians cover spans of the machine's drifting speed of the same length.
    "$CDEQ" bench --config "train/configs/$cfg.toml" --data-dir "$DATA/$dir" --runs 5 --steps 60 | grep -E "^batch|^CPU kernels|peak|mean solver"
  done
  echo "# round $round mnist pytorch $(date -u +%T)"
  "$PYTHON" scripts/pytorch_reference.py --data mnist --source "$DATA/mnist" --runs 5
  echo "# round $round cifar10 pytorch $(date -u +%T)"
  "$PYTHON" scripts/pytorch_reference.py --data cifar10 --source "$cifar_jpeg" --runs 5
done | tee "$log"
# Per round: cdeq over PyTorch (and the discrete-time model over mnist.toml), from the
# medians and from the fastest runs (on a shared machine the fastest run is the least
# disturbed one); then the median of the rounds.
python3 - "$log" <<'PY'
import re, statistics, sys
rounds, key = {}, None
for line in open(sys.argv[1]):
    m = re.match(r"# round (\d+) (\S+) (cdeq|pytorch)", line)
    if m:
        key = (int(m[1]), m[2], m[3])
        continue
    m = re.search(r"training (\d+) images/s \(runs (\d+)-(\d+)\)", line)
    if m and key:
        rounds.setdefault(key[0], {})[(key[1], key[2])] = (float(m[1]), float(m[3]))
pairs = [("MNIST", ("mnist", "cdeq"), ("mnist", "pytorch")),
         ("CIFAR-10", ("cifar10-aug", "cdeq"), ("cifar10", "pytorch")),
         ("discrete / continuous", ("mnist-discrete", "cdeq"), ("mnist", "cdeq"))]
print("# training ratios per round: median runs, fastest runs")
for name, a, b in pairs:
    med, fast = [], []
    for r in sorted(rounds):
        if a in rounds[r] and b in rounds[r]:
            med.append(rounds[r][a][0] / rounds[r][b][0])
            fast.append(rounds[r][a][1] / rounds[r][b][1])
    if med:
        print(f"{name}: medians " + " / ".join(f"{x:.2f}" for x in med)
              + f" (median {statistics.median(med):.2f}); fastest " + " / ".join(f"{x:.2f}" for x in fast)
              + f" (median {statistics.median(fast):.2f})")
PY
