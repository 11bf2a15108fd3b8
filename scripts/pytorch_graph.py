#!/usr/bin/env python3
"""The graph iteration in plain PyTorch, the peer of `cdeq bench` on a random graph: one
iteration H <- relu(A H W^T + B) with A the GCN-normalized adjacency (self loops added,
D^-1/2 (A + I) D^-1/2) as a CSR tensor, `torch.sparse.mm(A, H) @ W.T + B`, m = 32, f32, 2
threads. The graph is drawn as `cdeq`'s random graph is (nodes x degree / 2 uniform random
pairs, both directions, duplicates and self pairs dropped), from numpy's generator, so the
same statistics rather than the same edges.

    python3 scripts/pytorch_graph.py --nodes 1000000 [--degree 10] [--m 32] [--iterations 7] [--runs 3]

Prints the median seconds of one iteration (each run times `--iterations` iterations from
zero) and the process's peak resident memory through building the graph and iterating
(Linux's VmHWM, as `cdeq bench` reports its "solve memory"), with the resident size before
the iterations. Needs torch, numpy and scipy.
"""
import argparse
import warnings
import statistics
import time

import numpy as np
import scipy.sparse as sp
import torch


def status_bytes(field):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1]) * 1024
    return 0


def gcn_adjacency(nodes, degree, seed):
    rng = np.random.default_rng(seed)
    pairs = rng.integers(0, nodes, size=(nodes * degree // 2, 2), dtype=np.int64)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    rows = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(nodes)])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(nodes)])
    a = sp.csr_matrix((np.ones(rows.shape[0], dtype=np.float32), (rows, cols)),
                      shape=(nodes, nodes))
    a.data[:] = 1.0  # duplicates summed by scipy: back to 0/1
    d = np.asarray(a.sum(axis=1)).ravel()
    s = sp.diags((1.0 / np.sqrt(d)).astype(np.float32))
    a = (s @ a @ s).tocsr()
    a.sort_indices()
    return torch.sparse_csr_tensor(
        torch.from_numpy(a.indptr.astype(np.int64)),
        torch.from_numpy(a.indices.astype(np.int64)),
        torch.from_numpy(a.data.astype(np.float32)),
        size=(nodes, nodes),
    )


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--nodes", type=int, required=True)
    p.add_argument("--degree", type=int, default=10)
    p.add_argument("--m", type=int, default=32)
    p.add_argument("--iterations", type=int, default=7)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args()
    warnings.filterwarnings("ignore", message="Sparse")  # CSR support is beta; invariants are ours
    torch.set_num_threads(2)
    torch.manual_seed(a.seed)
    adj = gcn_adjacency(a.nodes, a.degree, a.seed)
    w = torch.randn(a.m, a.m) * (0.9 / a.m ** 0.5)
    b = torch.randn(a.nodes, a.m)

    def solve():
        h = torch.zeros(a.nodes, a.m)
        for _ in range(a.iterations):
            h = torch.relu(torch.sparse.mm(adj, h) @ w.T + b)
        return h

    with torch.no_grad():
        resident = status_bytes("VmRSS:")
        solve()  # warm-up
        times = []
        for _ in range(a.runs):
            t = time.perf_counter()
            solve()
            times.append((time.perf_counter() - t) / a.iterations)
        peak = status_bytes("VmHWM:")
    mib = 1024 * 1024
    print(f"pytorch {torch.__version__}, {a.nodes} nodes, {adj.values().shape[0]} stored "
          f"entries, m = {a.m}, {torch.get_num_threads()} threads")
    print(f"iteration {statistics.median(times):.4f} s (runs {min(times):.4f}-{max(times):.4f}, "
          f"median of {a.runs} runs of {a.iterations})")
    print(f"peak resident memory {peak / mib:.1f} MiB (the process through graph building "
          f"and the iterations), {resident / mib:.1f} MiB resident before the iterations")


if __name__ == "__main__":
    main()
