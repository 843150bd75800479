"""Benchmark of ``hybrid-match`` on one 640x640 fisheye / perspective pair, per stage,
with SIFT as the baseline measured in the same run on the same images.

Inputs are made here: a 640x640 equidistant fisheye (185 deg) rendered from a cube
map of the repository's data/cubemaps, and a 640x640 perspective view (90 deg FOV,
tilted 20 deg up) rendered from it; checkpoints of the presets are freshly initialised
(``HybridPoint(build_model(preset)).save``), which is the worst case for
post-processing: an untrained heatmap clears the threshold almost everywhere, so the
5000-keypoint extraction cap is always reached (the cost of the convolutions does not
depend on the weights). ``--checkpoint`` adds a trained model.

Stages, in seconds (median over ``--repeat`` in-process calls of
``hybridpoint.eval.matching.match_images``, methods interleaved round by round so each
sees the same machine load): import (python + hybridpoint + cv2, and torch for
learned methods, in a fresh interpreter), load (method / checkpoint), read, extract
(both images), match (mutual NN), estimate (RANSAC on rays, homography), figure,
write. ``total`` = their sum; ``cli`` = wall time of the whole command
``python -m hybridpoint.cli.match ... --estimate`` in a subprocess (one run). Ratios
ours / SIFT are of ``total`` and ``cli``.

    python bench/match.py                       # tiny, small, paper + SIFT, 3 repeats
    python bench/match.py --presets tiny --repeat 1 --no-cli
    python bench/match.py --checkpoint runs/train/last.pt
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _ratio import report  # bench/_ratio.py: the line make bench collects

REPO = Path(__file__).resolve().parents[1]
STAGES = ("import", "load", "read", "extract", "match", "estimate", "figure", "write")


def make_inputs(folder: Path, location: str, size: int) -> tuple[Path, Path, Path, str]:
    """Fisheye PNG, perspective PNG, camera JSON and "fx,fy,cx,cy" of the perspective view."""
    from datagen import cubemap as cm
    from hybridpoint.geometry.cameras import fisheye_like, save_camera
    from hybridpoint.geometry.homography import perspective_K
    from hybridpoint.geometry.warp import render_perspective
    from hybridpoint.io import read_image, write_png_atomic

    faces = np.stack([read_image(REPO / "data" / "cubemaps" / location / f"{f}.png", grayscale=True) for f in "FRBLUD"])
    cam = fisheye_like("equidistant", size, 185.0)
    fisheye = cm.convert(cm.Environment("cube", faces), cam)
    K = perspective_K(90.0, (size, size))
    a = math.radians(-20.0)  # the view looks 20 deg up, off the fisheye axis, at the building
    H = np.array([[1.0, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    persp = render_perspective(fisheye, cam, K, H, (size, size))
    paths = folder / "fisheye.png", folder / "perspective.png", folder / "camera.json"
    write_png_atomic(paths[0], fisheye)
    write_png_atomic(paths[1], persp)
    save_camera(cam, paths[2])
    return *paths, f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"


def import_seconds(learned: bool) -> float:
    """Seconds to import what ``hybrid-match`` needs, in a fresh interpreter."""
    mods = (
        "import click, cv2, hybridpoint.cli.match, hybridpoint.eval.matching, hybridpoint.eval.methods, "
        "hybridpoint.eval.estimate"
    )
    if learned:
        mods += ", torch, hybridpoint.models"
    code = f"import time; t = time.perf_counter(); {mods}; print(time.perf_counter() - t)"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=REPO)
    return float(out.stdout.strip())


def cli_seconds(args_cli: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "hybridpoint.cli.match", *args_cli], check=True, capture_output=True, cwd=REPO
    )
    return time.perf_counter() - t


def load_line() -> str:
    la = os.getloadavg()
    return f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} on {os.cpu_count()} CPUs"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--presets", default="tiny,small,paper", help="comma list of model presets (default tiny,small,paper)"
    )
    ap.add_argument("--checkpoint", action="append", default=[], help="also a trained checkpoint (repeatable)")
    ap.add_argument("--location", default="konzerthaus", help="cube map under data/cubemaps (default konzerthaus)")
    ap.add_argument("--size", type=int, default=640, help="fisheye and perspective size (default 640)")
    ap.add_argument("--repeat", type=int, default=3, help="in-process calls per method (default 3)")
    ap.add_argument(
        "--threads", type=int, default=0, help="torch threads, as hybrid-match --threads (default 0 = auto)"
    )
    ap.add_argument("--no-cli", action="store_true", help="skip the end-to-end subprocess runs")
    args = ap.parse_args(argv)

    import torch

    from hybridpoint.eval.estimate import EstimateConfig
    from hybridpoint.eval.matching import MatchConfig, match_images, parse_K
    from hybridpoint.eval.methods import configure_torch_threads
    from hybridpoint.models import HybridPoint, build_model

    threads = configure_torch_threads(args.threads)
    print(f"start: {load_line()}; torch threads {threads}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        fe, pe, camera, k_text = make_inputs(tmp, args.location, args.size)
        K = parse_K(k_text)
        methods: dict[str, str] = {"sift": ""}
        for p in [p.strip() for p in args.presets.split(",") if p.strip()]:
            torch.manual_seed(0)  # the same random weights every run
            HybridPoint(build_model(p)).save(tmp / f"{p}.pt")
            methods[p] = str(tmp / f"{p}.pt")
        for i, c in enumerate(args.checkpoint):
            methods[f"ckpt{i}:{Path(c).name}"] = c

        def cfg_of(label):
            return MatchConfig(
                method="sift" if label == "sift" else "ours",
                checkpoint=methods[label],
                estimate=True,
                estimate_cfg=EstimateConfig(model="homography"),
            )

        # one warm-up call each (file caches, oneDNN kernel selection), then interleaved rounds
        counts = {}
        for label in methods:
            res = match_images(fe, pe, camera, tmp / "out" / label, cfg_of(label), K)
            counts[label] = (res["keypoints"], res["num_matches"], res["estimate"]["inliers"])
        times: dict[str, dict[str, list[float]]] = {m: {s: [] for s in STAGES} for m in methods}
        for _ in range(max(args.repeat, 1)):
            for label in methods:
                t: dict = {}
                match_images(fe, pe, camera, tmp / "out" / label, cfg_of(label), K, timings=t)
                for s in STAGES[1:]:
                    times[label][s].append(t[s])
        for label in methods:
            times[label]["import"] = [import_seconds(label != "sift")]
        cli = {}
        if not args.no_cli:
            for label in methods:
                extra = (
                    ["--method", "sift"]
                    if label == "sift"
                    else ["--checkpoint", methods[label], "--threads", str(threads)]
                )
                cli[label] = cli_seconds(
                    [
                        str(fe),
                        str(pe),
                        "--camera",
                        str(camera),
                        "--perspective-K",
                        k_text,
                        "--estimate",
                        "--out",
                        str(tmp / "cli" / label),
                        *extra,
                    ]
                )

    med = {m: {s: statistics.median(v) for s, v in st.items()} for m, st in times.items()}
    for m in med:
        med[m]["total"] = sum(med[m][s] for s in STAGES)
    print(
        f"{args.size}x{args.size} fisheye + {args.size}x{args.size} perspective ({args.location}), "
        f"seconds, median of {args.repeat}"
    )
    head = (
        f"{'method':<14}"
        + "".join(f"{s:>9}" for s in (*STAGES, "total"))
        + (f"{'cli':>8}" if cli else "")
        + "  ours/SIFT (total, cli)   keypoints  matches  inliers"
    )
    print(head)
    base = med["sift"]["total"]
    for m in methods:
        row = f"{m[:14]:<14}" + "".join(f"{med[m][s]:9.3f}" for s in (*STAGES, "total"))
        if cli:
            row += f"{cli[m]:8.2f}"
        ratio = f"{med[m]['total'] / base:6.2f}" + (f", {cli[m] / cli['sift']:6.2f}" if cli else "")
        kp, nm, ni = counts[m]
        print(row + f"  {ratio:<22}  {kp[0]:>4}/{kp[1]:<4}  {nm:>7}  {ni:>7}")
    print(f"end: {load_line()}")
    for m in methods:
        if m != "sift":
            name = Path(m.split(":", 1)[-1]).stem
            report(f"match-{name}", med[m]["total"] / base, f"hybrid-match stages, {name} time over SIFT's")


if __name__ == "__main__":
    main()
