#!/usr/bin/env python3
"""The roofline of a training step (docs/performance.md): for each part of a step its
floating-point operations and the bytes it must move per image (a model of the code, below),
the rates `cdeq bench` achieved, and the share of this machine's limit they reach
(`cargo bench --bench machine_peak`: FMA peak and STREAM-triad bandwidth, all threads).

    python3 scripts/roofline.py CONFIG.toml BENCH.json PEAK.json

BENCH.json: `cdeq bench --config CONFIG.toml --json` (the split of a step, ms by part);
PEAK.json: the one line `cargo bench --bench machine_peak` prints. The counts are of the
reference classifier (trunk conv 3x3 -> 2 depthwise-separable blocks -> linear, the DEQ's
hypernetworks and the continuous-time Cayley parameterization), f32.

Operations: a multiply-add is 2 flops; batch norm, ReLU and pooling 4 flops an element each
way; a backward twice its forward. Bytes: a model of the memory traffic of what the code
keeps (each activation the trunk stores for its backward written once and read once each
way, the free variables, W and the kept matrices once, the solver's iterates in cache,
parameters once a batch), not a measurement: a part above 100% of its roof moves less than
the model says (it keeps more in cache), or the triad ran slower than the part's reads.
"""
import json
import sys
import tomllib


def counts(cfg, steps, batch):
    m, d = cfg["model"], cfg["model"]["deq"]
    c_in, s, feat = m["in_channels"], m["image_size"], m["features"]
    n, hidden = d["n"], d["hidden"]
    f4 = 4  # bytes of an f32
    # Trunk: (channels out, spatial side, multiply-adds per output element) per stage.
    stages = [
        (32, s, 9 * c_in),  # conv 3x3
        (32, s // 2, 9),  # depthwise 3x3
        (64, s // 2, 32),  # pointwise
        (64, s // 4, 9),  # depthwise
        (64, s // 4, 64),  # pointwise
    ]
    conv = sum(2 * co * side * side * k for co, side, k in stages)
    elementwise = 4 * (32 * s * s + 64 * (s // 2) ** 2 + 64 * (s // 4) ** 2)
    flat = 64 * (s // 8) ** 2
    fc = 2 * flat * feat
    trunk_fwd = conv + elementwise + fc
    acts = sum(co * side * side for co, side, _ in stages) + 32 * (s // 2) ** 2 + 64 * (s // 4) ** 2 + flat
    trunk_bytes = f4 * (c_in * s * s + 2 * acts + feat)
    # Hypernetworks: d, Z, Y, V (n, n^2, n^2, n^2) and B(u) (n), each feat -> hidden -> out.
    outs = [n, n * n, n * n, n * n, n]
    layers = lambda o: [feat] + hidden + [o]
    hyper = sum(2 * sum(a * b for a, b in zip(layers(o)[:-1], layers(o)[1:])) for o in outs)
    hyper_params = sum(sum(a * b + b for a, b in zip(layers(o)[:-1], layers(o)[1:])) for o in outs)
    hyper_bytes = f4 * (sum(outs) * 2 + hyper_params / batch)
    # Parameterization (param.rs): forward 5 products and one inversion (2 n^3 each);
    # backward 8 products. Reads the free variables, writes W and six kept n x n matrices.
    param_fwd, param_bwd = 12 * n**3, 16 * n**3
    param_bytes = f4 * (3 * n * n + n + n * n + 6 * n * n)
    # Anderson on x = relu(W x + b): a product and the mixing (memory 5) per iteration.
    solve = steps * (2 * n * n + 4 * 5 * n + 6 * n)
    solve_bytes = f4 * (n * n + 2 * n)
    # The direct adjoint: LU of I - W^T J and one solve.
    adjoint = 2 * n**3 // 3 + 2 * n * n
    adjoint_bytes = f4 * (n * n + 2 * n)
    params = 89_474 if c_in == 1 else 134_250
    # Adam: about 12 flops a parameter, once a batch; reads p, g, m, v, writes p, m, v.
    opt, opt_bytes = 12 * params / batch, 7 * f4 * params / batch
    return [
        ("trunk forward", trunk_fwd, trunk_bytes, ["trunk_forward"]),
        ("trunk backward", 2 * trunk_fwd, 2 * trunk_bytes, ["trunk_backward (fused kernels)"]),
        ("hypernetworks forward", hyper, hyper_bytes, ["hypernetworks_forward"]),
        ("hypernetworks backward", 2 * hyper, 2 * hyper_bytes, ["hypernetworks_backward"]),
        ("parameterization forward", param_fwd, param_bytes, ["parameterization_forward"]),
        ("parameterization backward", param_bwd, param_bytes, ["parameterization_backward"]),
        ("equilibrium solve", solve, solve_bytes, ["equilibrium_solve"]),
        ("adjoint solve", adjoint, adjoint_bytes, ["adjoint_solve"]),
        ("optimizer", opt, opt_bytes, ["optimizer (clip + update)"]),
    ]


def main():
    cfg = tomllib.load(open(sys.argv[1], "rb"))
    param = cfg["model"]["deq"].get("param", {})
    if param.get("time", "continuous") != "continuous" or param.get("s_form", "cayley") != "cayley":
        sys.exit(f"{sys.argv[1]}: the counts here are of the continuous-time Cayley parameterization")
    bench = json.load(open(sys.argv[2]))
    peak = json.loads(open(sys.argv[3]).read().strip().splitlines()[-1])
    batch = bench["batch_size"]
    split = dict(bench["split"])
    flops_peak, bw_peak = peak["fma_gflops_all_threads"], peak["triad_gbps_all_threads"]
    print(f"machine: {flops_peak:.0f} GFLOP/s FMA peak ({peak.get('fma_width', 'avx2')}), {bw_peak:.1f} GB/s triad ({peak['threads']} threads); "
          f"ridge point {flops_peak / bw_peak:.1f} flop/byte; batch {batch}, {bench['mean_solver_steps']:.1f} solver iterations")
    print("| part | MFLOP / image | KB / image | flop / byte | ms / step | GFLOP/s | GB/s | share of its roof |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    total_ms = 0.0
    for name, flops, bytes_, keys in counts(cfg, bench["mean_solver_steps"], batch):
        secs = sum(split.get(k, 0.0) for k in keys)
        total_ms += 1e3 * secs
        gflops = flops * batch / secs / 1e9 if secs > 0 else float("nan")
        gbps = bytes_ * batch / secs / 1e9 if secs > 0 else float("nan")
        ai = flops / bytes_
        roof = min(flops_peak, ai * bw_peak)
        print(f"| {name} | {flops / 1e6:.3f} | {bytes_ / 1e3:.1f} | {ai:.1f} | {1e3 * secs:.2f} | "
              f"{gflops:.1f} | {gbps:.2f} | {100 * gflops / roof:.1f}% of {roof:.0f} GFLOP/s |")
    print(f"(parts above: {total_ms:.1f} ms of the {1e3 * bench['train_step_seconds']:.1f} ms step)")


if __name__ == "__main__":
    main()
