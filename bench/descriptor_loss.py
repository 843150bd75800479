"""Descriptor loss (InfoNCE over all cells of each view): batched methods vs a per-view loop.

Times forward + backward of ``hybridpoint.losses.descriptor_loss`` with method
"gather" (similarities only for the fisheye cells in D_k, padded) and "dense" (all
fisheye cells, masked), against a baseline that loops over samples and views with
one matrix product each. Prints seconds per call and the ratio to the baseline.

\b
Example:
    OMP_NUM_THREADS=2 python bench/descriptor_loss.py --batch 4 --views 5 --dim 256 --coverage 0.3
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F
from _ratio import report  # bench/_ratio.py: the line make bench collects

from hybridpoint.losses import descriptor_loss


def loop_loss(fd, pd, pos, tau):
    """Baseline: per sample, per view, gather D_k and one (M, D) x (D, N') product."""
    b, d = fd.shape[:2]
    fd, pd = fd.flatten(2), pd.flatten(3)
    samples = []
    for i in range(b):
        views = []
        for k in range(pos.shape[1]):
            rows = torch.nonzero(pos[i, k] >= 0)[:, 0]
            if len(rows) == 0:
                continue
            logits = fd[i][:, rows].T @ pd[i, k] / tau
            views.append(F.cross_entropy(logits, pos[i, k, rows]))
        if views:
            samples.append(torch.stack(views).mean())
    return torch.stack(samples).mean()


def make_inputs(args, device):
    g = torch.Generator().manual_seed(0)
    n, n2 = (args.size // 8) ** 2, (args.size * 3 // 4 // 8) * (args.size // 8)
    fd = F.normalize(torch.randn(args.batch, args.dim, args.size // 8, args.size // 8, generator=g), dim=1)
    pd = F.normalize(
        torch.randn(args.batch, args.views, args.dim, args.size * 3 // 4 // 8, args.size // 8, generator=g), dim=2
    )
    pos = torch.randint(0, n2, (args.batch, args.views, n), generator=g)
    pos[torch.rand(pos.shape, generator=g) > args.coverage] = -1
    return fd.to(device).requires_grad_(), pd.to(device).requires_grad_(), pos.to(device)


def timeit(fn, fd, pd, reps, device):
    for _ in range(2):
        fn().backward()
    if device.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(reps):
        fd.grad = pd.grad = None
        fn().backward()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t) / reps


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--size", type=int, default=320, help="fisheye side; views are 3/4 size x size")
    ap.add_argument("--coverage", type=float, default=0.3, help="fraction of fisheye cells in each D_k")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()
    device = torch.device(args.device)
    fd, pd, pos = make_inputs(args, device)
    ref = loop_loss(fd, pd, pos, 0.15)
    for m in ("gather", "dense"):
        torch.testing.assert_close(descriptor_loss(fd, pd, pos, 0.15, method=m), ref, rtol=1e-4, atol=1e-5)
    base = timeit(lambda: loop_loss(fd, pd, pos, 0.15), fd, pd, args.reps, device)
    print(f"device {device}, B={args.batch} K={args.views} D={args.dim} {args.size}px coverage {args.coverage}")
    print(f"loop (baseline)  {base * 1e3:8.1f} ms per forward+backward")
    for m in ("gather", "dense"):
        t = timeit(lambda m=m: descriptor_loss(fd, pd, pos, 0.15, method=m), fd, pd, args.reps, device)
        print(f"{m:<16} {t * 1e3:8.1f} ms   {base / t:5.2f}x the loop")
        if m == "gather":
            report("descriptor-loss", base / t, "per-view loop time over the batched (gather) InfoNCE")


if __name__ == "__main__":
    main()
