#!/usr/bin/env bash
# The graph iteration against plain PyTorch on seeded random graphs (about 10 edges a node,
# m = 32, f32, 2 threads), alternated in the same minutes:
#   scripts/graph_vs_pytorch.sh [ROUNDS] [NODES...]      (default: 2 rounds of 1e4 1e5 1e6)
# cdeq: `cdeq bench` on train/configs/random-scale.toml (its "iteration" line: the certified
# loop per iteration, the proof apart; "solve memory": the process's peak through graph
# building and a solve); PyTorch: scripts/pytorch_graph.py, relu(A H W^T + B) with A a
# GCN-normalized CSR tensor (its iteration and the process's peak likewise).
# CDEQ (default target/release/cdeq) and PYTHON (default python3, with torch, numpy, scipy).
set -euo pipefail
cd "$(dirname "$0")/.."
CDEQ=${CDEQ:-target/release/cdeq}
PYTHON=${PYTHON:-python3}
ROUNDS=${1:-2}
shift || true
NODES=("$@")
[ ${#NODES[@]} -eq 0 ] && NODES=(10000 100000 1000000)
echo "# $(date -u +%F) $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores; $($CDEQ --version)"
for round in $(seq 1 "$ROUNDS"); do
  for n in "${NODES[@]}"; do
    echo "# round $round, $n nodes, cdeq $(date -u +%T)"
    "$CDEQ" bench --config train/configs/random-scale.toml --set data.nodes="$n" --set model.deq.init_scale=1.0 --runs 3
    echo "# round $round, $n nodes, pytorch $(date -u +%T)"
    "$PYTHON" scripts/pytorch_graph.py --nodes "$n" --runs 3
  done
done
