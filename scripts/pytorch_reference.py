#!/usr/bin/env python3
"""The paper's model in PyTorch, written from the facts in ../shared/spec/reference.md, to
time the reference on the machine at hand (the figures in reference.md come from another
machine): training and evaluation images/s at batch 128 on 2 threads, measured as
`cdeq bench` measures (median of runs of 10 steps, after warm-up).

    python3 scripts/pytorch_reference.py --data mnist --source ../shared/data/mnist
    python3 scripts/pytorch_reference.py --data cifar10 \
        --source ~/.cache/contractive-deq/cifar10/cifar10-jpeg/cifar10-jpeg   # unpacked by cdeq

Needs torch, numpy and pillow. Not the paper's own
code (which this project does not hold): the same layers, parameterization, solver
(Peaceman-Rachford, alpha 0.5, tolerance 1e-4 on the batch's change) and implicit
backward (a dense solve per sample), so that its speed stands for the reference's.
"""
import argparse
import gzip
import math
import os
import statistics
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image

N, EPS, C = 32, 1e-3, 1e-3
MEAN = {"cifar10": (0.4914, 0.4822, 0.4465), "mnist": (0.1307,)}
STD = {"cifar10": (0.2023, 0.1994, 0.2010), "mnist": (0.3081,)}


def mlp(h, out):
    last = nn.Linear(16, out)
    nn.init.uniform_(last.weight, -0.01, 0.01)
    nn.init.zeros_(last.bias)
    return nn.Sequential(nn.Linear(h, 16), nn.ReLU(), nn.Linear(16, 16), nn.ReLU(), last)


class Equilibrium(torch.autograd.Function):
    """z* = relu(W z* + b) by Peaceman-Rachford; backward by implicit differentiation."""

    iterations = []

    @staticmethod
    def forward(ctx, w, b, alpha, max_iter, tol):
        eye = torch.eye(w.shape[-1], dtype=w.dtype).expand_as(w)
        resolvent = torch.linalg.inv((1 + alpha) * eye - alpha * w)
        z = torch.zeros_like(b)
        u = torch.zeros_like(b)
        iters = 0
        for iters in range(1, max_iter + 1):
            u_half = 2 * z - u
            z_half = torch.bmm(resolvent, (u_half + alpha * b).unsqueeze(-1)).squeeze(-1)
            u = 2 * z_half - u_half
            z_new = F.relu(u)
            change = torch.linalg.norm(z_new - z)
            z = z_new
            if change < tol:
                break
        ctx.save_for_backward(w, b, z)
        Equilibrium.iterations.append(iters)
        return z

    @staticmethod
    def backward(ctx, dz):
        w, b, z = ctx.saved_tensors
        j = ((torch.bmm(w, z.unsqueeze(-1)).squeeze(-1) + b) > 0).to(w.dtype)
        eye = torch.eye(w.shape[-1], dtype=w.dtype).expand_as(w)
        a = eye - j.unsqueeze(-1) * w
        g = torch.linalg.solve(a.transpose(1, 2), dz.unsqueeze(-1)).squeeze(-1)
        jg = j * g
        return torch.bmm(jg.unsqueeze(-1), z.unsqueeze(1)), jg, None, None, None


class Model(nn.Module):
    def __init__(self, cin, h, max_iter):
        super().__init__()
        self.trunk = nn.Sequential(
            nn.Conv2d(cin, 32, 3, padding=1), nn.BatchNorm2d(32), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(32, 32, 3, padding=1, groups=32), nn.Conv2d(32, 64, 1),
            nn.BatchNorm2d(64), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(64, 64, 3, padding=1, groups=64), nn.Conv2d(64, 64, 1),
            nn.BatchNorm2d(64), nn.ReLU(), nn.MaxPool2d(2),
            nn.Flatten(), nn.Dropout(0.3), nn.Linear(1024, h), nn.ReLU(),
        )
        self.q, self.z, self.y = mlp(h, N), mlp(h, N * N), mlp(h, N * N)
        self.v, self.b = mlp(h, N * N), mlp(h, N)
        self.head = nn.Linear(N, 10)
        self.max_iter = max_iter

    def synaptic(self, u):
        bs = u.shape[0]
        eye = torch.eye(N, dtype=u.dtype).expand(bs, N, N)
        z = self.z(u).view(bs, N, N)
        y = self.y(u).view(bs, N, N)
        v = self.v(u).view(bs, N, N)
        q = self.q(u).clamp(min=1e-5)
        m = z.transpose(1, 2) @ z + EPS * eye + (y - y.transpose(1, 2))
        s = torch.linalg.solve(eye + m, eye - m)
        r = v.transpose(1, 2) @ v + EPS * eye
        return 2 * math.sqrt(1 - C) * q.unsqueeze(-1) * (s @ r) - (q * q).unsqueeze(-1) * (r @ r)

    def forward(self, x):
        u = self.trunk(x)
        w = self.synaptic(u)
        z = Equilibrium.apply(w, self.b(u), 0.5, self.max_iter, 1e-4)
        return self.head(z)


def load(source, data, count):
    """`count` training images, normalized as the reference does, with their labels."""
    if data == "mnist":
        with gzip.open(os.path.join(source, "train-images-idx3-ubyte.gz")) as f:
            raw = np.frombuffer(f.read(), dtype=np.uint8, offset=16)
        with gzip.open(os.path.join(source, "train-labels-idx1-ubyte.gz")) as f:
            labels = np.frombuffer(f.read(), dtype=np.uint8, offset=8)
        x = torch.from_numpy(raw.reshape(-1, 1, 28, 28)[:count].astype(np.float32) / 255.0)
        x = F.interpolate(x, size=(32, 32), mode="bilinear", align_corners=False)
        y = torch.from_numpy(labels[:count].astype(np.int64))
    else:
        train = os.path.join(source, "train")
        classes = sorted(os.listdir(train))
        per_class = [sorted(os.listdir(os.path.join(train, c))) for c in classes]
        images, y = [], []
        for i in range(count):
            k = i % len(classes)
            f = os.path.join(train, classes[k], per_class[k][i // len(classes)])
            images.append(np.asarray(Image.open(f).convert("RGB"), dtype=np.float32) / 255.0)
            y.append(k)
        x = torch.from_numpy(np.stack(images).transpose(0, 3, 1, 2).copy())
        y = torch.tensor(y)
    mean = torch.tensor(MEAN[data]).view(1, -1, 1, 1)
    std = torch.tensor(STD[data]).view(1, -1, 1, 1)
    return (x - mean) / std, y


def status_bytes(field):
    """A /proc/self/status field in bytes (Linux; 0 elsewhere)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def reset_peak():
    """Resets the peak resident size to what is resident now, as `cdeq bench` does
    (Linux's clear_refs); returns that resident size in bytes."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
    return status_bytes("VmRSS:")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", choices=["cifar10", "mnist"], required=True)
    p.add_argument("--source", required=True,
                   help="MNIST: the folder of the IDX .gz files; CIFAR-10: the unpacked "
                   "image folder (holding train/<class>/)")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--steps", type=int, default=10)
    a = p.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(42)
    batch = 128
    x, y = load(a.source, a.data, batch * 4)
    cin = x.shape[1]
    model = Model(cin, 64 if a.data == "cifar10" else 24, 50 if a.data == "cifar10" else 30)
    if a.data == "cifar10":
        opt = torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.95, weight_decay=5e-4)
    else:
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    batches = [(x[i:i + batch], y[i:i + batch]) for i in range(0, x.shape[0], batch)]

    def train_steps(n):
        model.train()
        for i in range(n):
            xb, yb = batches[i % len(batches)]
            opt.zero_grad()
            loss = F.cross_entropy(model(xb), yb)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()

    def eval_steps(n):
        model.eval()
        with torch.no_grad():
            for i in range(n):
                model(batches[i % len(batches)][0])

    def rate(f):
        f(2)
        out = []
        for _ in range(a.runs):
            t = time.perf_counter()
            f(a.steps)
            out.append(batch * a.steps / (time.perf_counter() - t))
        return statistics.median(out), min(out), max(out)

    params = sum(p.numel() for p in model.parameters())
    resident = reset_peak()
    tr = rate(train_steps)
    peak = status_bytes("VmHWM:")
    ev = rate(eval_steps)
    print(f"pytorch {torch.__version__}, {a.data}, {params} parameters, batch {batch}, "
          f"{torch.get_num_threads()} threads, mean solver iterations "
          f"{statistics.mean(Equilibrium.iterations):.1f}")
    print(f"training {tr[0]:.0f} images/s (runs {tr[1]:.0f}-{tr[2]:.0f}), "
          f"evaluation {ev[0]:.0f} images/s (runs {ev[1]:.0f}-{ev[2]:.0f}), "
          f"median of {a.runs} runs of {a.steps} steps")
    mib = 1024 * 1024
    print(f"peak resident memory over the training steps: {peak / mib:.0f} MiB, "
          f"of which a step: {(peak - resident) / mib:.0f} MiB")


if __name__ == "__main__":
    main()
