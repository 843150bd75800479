"""Homographic Adaptation throughput: images labelled per second at N homographies per image.

Times ``hybridpoint.training.adaptation.label_set`` (batched: warps by ``grid_sample`` on the
device, the detector on chunks of warped views, heatmaps warped back and averaged on
the device) on a small ``images`` set, against a baseline measured in the same run
that does the same work one view at a time on the CPU: ``cv2.warpPerspective`` of
the image, one detector forward per view, ``cv2.warpPerspective`` of the heatmap and
of the visibility mask back, accumulated in numpy. Prints images/s of both and the
speed-up. Both use the same homographies and model (``tiny`` preset by default).

\b
Example:
    OMP_NUM_THREADS=2 python bench/adaptation.py --images 4 --num-homographies 100
    python bench/adaptation.py --device cuda --images 64 --preset paper
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from _ratio import report  # bench/_ratio.py: the line make bench collects

from hybridpoint.config import merge
from hybridpoint.models.paper.model import HybridPoint
from hybridpoint.models.paper.net import build_model
from hybridpoint.models.postprocess import logits_to_heatmap
from hybridpoint.shards import generate_set
from hybridpoint.training.adaptation import AdaptationConfig, homographies_for, label_set, pixel_homography


def photo(index: int, size: int) -> dict:
    """A textured test image: blurred noise plus a few rectangles."""
    rng = np.random.default_rng([1, index])
    img = cv2.GaussianBlur((rng.random((size, size)) * 255).astype(np.uint8), (0, 0), 2.0)
    for _ in range(5):
        x0, y0 = rng.integers(0, size - 40, 2)
        img[y0 : y0 + 40, x0 : x0 + 60] = rng.integers(0, 255)
    return {"image": img, "source/id": f"photo{index}"}


@torch.no_grad()
def one_by_one(net, img: np.ndarray, Hs: np.ndarray) -> np.ndarray:
    """Baseline: per homography, warp on the CPU, one forward, warp the heatmap back."""
    h, w = img.shape
    f = img.astype(np.float32) / 255
    acc, cnt = np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
    ones = np.ones((h, w), np.float32)
    for H in Hs:
        Hp = pixel_homography(H, w, h)
        warped = cv2.warpPerspective(f, Hp, (w, h), flags=cv2.INTER_LINEAR)
        seen = cv2.warpPerspective(ones, Hp, (w, h), flags=cv2.INTER_NEAREST)
        heat = logits_to_heatmap(net(torch.from_numpy(warped)[None, None])["logits"])[0].numpy()
        back = cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR
        acc += cv2.warpPerspective(heat * seen, Hp, (w, h), flags=back)
        cnt += cv2.warpPerspective(seen, Hp, (w, h), flags=back)
    return acc / np.maximum(cnt, 1e-6)


def best(fn, repeats: int) -> float:
    """The shortest of ``repeats`` timed calls ``fn(r)``, seconds."""
    times = []
    for r in range(repeats):
        t = time.perf_counter()
        fn(r)
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--images", type=int, default=4)
    ap.add_argument("--size", type=int, default=320)
    ap.add_argument("--num-homographies", type=int, default=100)
    ap.add_argument("--chunk", type=int, default=0, help="warped views per forward pass (0: auto, 2 on CPU)")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--baseline-images", type=int, default=1, help="images timed for the one-by-one baseline")
    ap.add_argument("--repeats", type=int, default=2, help="timed repetitions; the best counts")
    args = ap.parse_args()
    cfg = merge(
        AdaptationConfig(),
        {"num_homographies": args.num_homographies, "chunk": args.chunk, "device": args.device, "images_per_batch": 1},
    )
    torch.manual_seed(0)
    net = build_model(args.preset).eval()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ckpt = tmp / "det.pt"
        HybridPoint(net).save(ckpt)
        generate_set(
            tmp / "images",
            "images",
            args.images,
            lambda i: photo(i, args.size),
            {"bench": 1},
            samples_per_shard=args.images,
        )
        # best of --repeats: the machine may be shared, the minimum is the least disturbed run
        batched = args.images / best(lambda r: label_set(ckpt, tmp / "images", tmp / f"labels{r}", cfg), args.repeats)
    chunk = args.chunk or (64 if args.device == "cuda" else 2)
    x = torch.rand(chunk, 1, args.size, args.size, device=args.device)
    net = net.to(args.device)

    @torch.no_grad()
    def forwards(_):
        for _ in range(0, args.num_homographies, chunk):
            net(x)
        if args.device == "cuda":
            torch.cuda.synchronize()

    forwards(0)
    fwd = 1 / best(forwards, args.repeats)
    net = net.cpu()
    imgs = [photo(i, args.size)["image"] for i in range(args.baseline_images)]
    base = args.baseline_images / best(
        lambda _: [one_by_one(net, im, homographies_for(i, 0, cfg)) for i, im in enumerate(imgs)], args.repeats
    )
    print(
        f"{args.preset} preset, {args.size}x{args.size}, N = {args.num_homographies}, device {args.device} "
        f"({torch.get_num_threads()} threads)",
        file=sys.stderr,
    )
    print(f"batched (label_set, grid_sample)            : {batched:8.3f} images/s")
    print(f"one by one (cv2.warpPerspective, 1 view per forward): {base:8.3f} images/s")
    print(f"detector forwards alone (N views, chunks of {chunk}):    {fwd:8.3f} images/s")
    print(f"speed-up over one by one: {batched / base:.2f}x")
    report("adaptation", batched / base, "batched label_set images/s over one view per forward")


if __name__ == "__main__":
    main()
