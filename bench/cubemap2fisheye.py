"""Benchmark of the cube map -> fisheye conversion, all measured in one run on the same inputs.

Prints fisheye images per second for
  (a) our converter: datagen.cubemap.convert (padded atlas + cached table + one remap),
  (b) the naive way: the same, with the rays and the table rebuilt for every image,
  (c) the lower bound: a bare cv2.remap of a ready atlas through ready float maps,
and the ratio of the time per image (a)/(c) (goal: <= 1.5). For context it also prints
(d) random orientations (a table per image, from cached rays) and the PNG costs of one
location: decoding its 6 faces and encoding the fisheye image (compression 3), which
bound the command as a whole. File decoding is excluded from (a)-(d).

    python bench/cubemap2fisheye.py            # 6 x 512 x 512 faces -> 1024 x 1024, RGB
    python bench/cubemap2fisheye.py --quick    # 6 x 64 x 64 -> 128 x 128
"""

from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np
from _ratio import report  # bench/_ratio.py: the line make bench collects

from datagen import cubemap as cm
from datagen import remap
from hybridpoint.geometry.cameras import fisheye_like


def synthetic_faces(n: int, channels: int, seed: int = 0) -> np.ndarray:
    """(6, n, n, C) uint8 faces with photo-like content (smooth structure plus fine noise)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:n, 0:n] / n
    faces = []
    for f in range(6):
        chans = []
        for c in range(channels):
            k = rng.uniform(2, 12, 4)
            v = 0.5 + 0.2 * np.sin(k[0] * x + k[1] * y + f) + 0.15 * np.cos(k[2] * x * y * 6 + k[3] + c)
            chans.append(v + rng.normal(0, 0.03, (n, n)))
        faces.append(np.stack(chans, -1))
    return np.clip(np.rint(np.stack(faces) * 255), 0, 255).astype(np.uint8)


def per_image(fns: dict, repeat: int) -> dict:
    """Median seconds per call of each function, calls interleaved round by round so that
    every variant sees the same machine load (after one warm-up call each)."""
    for fn in fns.values():
        fn()
    times = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in times.items()}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (6 x 64^2 faces -> 128^2)")
    ap.add_argument("--face", type=int, default=None, help="face size (default 512, quick 64)")
    ap.add_argument("--size", type=int, default=None, help="fisheye size (default 1024, quick 128)")
    ap.add_argument("--repeat", type=int, default=None, help="timed calls per variant (default 20, quick 50)")
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads (default: OpenCV's own choice)")
    args = ap.parse_args(argv)
    n = args.face or (64 if args.quick else 512)
    size = args.size or (128 if args.quick else 1024)
    repeat = args.repeat or (50 if args.quick else 20)
    if args.threads is not None:
        cv2.setNumThreads(args.threads)

    faces = synthetic_faces(n, 3)
    env = cm.Environment("cube", faces)
    cam = fisheye_like("equidistant", size, 190.0)
    R = cm.rotation_from_ypr(20.0, 10.0, 0.0)

    def ours():
        return cm.convert(env, cam, R)

    def naive():
        cm.camera_rays.cache_clear()
        remap._cached_table.cache_clear()
        return cm.convert(env, cam, R)

    atlas = cm.cube_atlas(faces)
    table = cm.cube_table(cam, R, n, fixed_point=False)

    def bare():
        return cv2.remap(atlas, table.map1, table.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    rng = np.random.default_rng(0)

    def random_orientation():
        Rk = cm.rotation_from_ypr(*cm.random_orientation(rng, 90.0, 0.0))
        return cm.render(cm.cube_atlas(faces), cm.cube_table(cam, Rk, n))

    assert np.array_equal(ours(), bare()), "converter and bare remap disagree"
    t = per_image({"a": ours, "c": bare}, repeat)
    t_a, t_c = t["a"], t["c"]
    slow = per_image({"b": naive, "d": random_orientation}, max(3, repeat // 4))
    t_b, t_d = slow["b"], slow["d"]
    img = ours()
    pngs = [cv2.imencode(".png", faces[f], [cv2.IMWRITE_PNG_COMPRESSION, 3])[1] for f in range(6)]
    io = per_image(
        {
            "dec": lambda: [cv2.imdecode(b, cv2.IMREAD_COLOR) for b in pngs],
            "enc": lambda: cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3]),
        },
        max(3, repeat // 4),
    )
    t_dec, t_enc = io["dec"], io["enc"]

    print(
        f"6 x {n}x{n} RGB faces -> {size}x{size} equidistant fisheye, "
        f"cv2 threads {cv2.getNumThreads()}, median of {repeat} calls"
    )
    print(f"(a) ours (atlas + cached table + remap): {1 / t_a:9.1f} images/s  ({t_a * 1e3:7.2f} ms)")
    print(f"(b) naive (table rebuilt per image):     {1 / t_b:9.1f} images/s  ({t_b * 1e3:7.2f} ms)")
    print(f"(c) bare cv2.remap lower bound:          {1 / t_c:9.1f} images/s  ({t_c * 1e3:7.2f} ms)")
    print(f"(d) random orientation (table per image):{1 / t_d:9.1f} images/s  ({t_d * 1e3:7.2f} ms)")
    print(f"    PNG decode of 6 faces {t_dec * 1e3:.2f} ms, PNG encode of the fisheye image {t_enc * 1e3:.2f} ms")
    print(f"ratio (a)/(c) time per image: {t_a / t_c:.2f} (goal <= 1.5); (b)/(a): {t_b / t_a:.1f}x slower")
    report("cubemap2fisheye", t_a / t_c, "time per image, ours over bare cv2.remap (fixed orientation)", "<= 1.5")
    report("cubemap2fisheye-random", t_d / t_c, "time per image, new orientation per image over bare cv2.remap")


if __name__ == "__main__":
    main()
