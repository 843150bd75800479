"""Benchmark of the cube map -> fisheye conversion, all measured in one run on the same inputs.

Prints fisheye images per second for
  (a) ours, fixed orientation: what the command does per image (the location's atlas is
      built once per location, the cached table, one remap),
  (b) the naive way: datagen.cubemap.convert with the rays and the table rebuilt per image,
  (c) the lower bound: a bare cv2.remap of a ready atlas through ready float maps,
  (d) ours, a new orientation per image (``--rotations N``): a table per image from the
      camera's cached rays, then the remap,
the ratios (a)/(c) (goal <= 1.5) and (d)/(c) (goal <= 3), (d)/(c) again with both at one
OpenCV thread (how each worker of ``--workers N`` runs: the table is numpy on one thread
either way, and on these 2-vCPU machines the bare remap gains about 1.9x from OpenCV's
second thread while the table's arithmetic gains nothing from a second thread), and,
apart, the atlas that a
location costs once: ``convert`` builds it on every call, which is the command's cost per
image where a location gives a single image (its ratio is printed too). Then the PNG costs of one
location: decoding its 6 faces against encoding the fisheye image with the encoder the
command uses (png_mode "fast") and with zlib levels 1..3 (png_mode "level": 3 was the
default before), with their sizes: the ratio encode / decode (goal <= 1: the command
writes no slower than it reads) and the size of the command's PNGs over level 3's.
File reads and writes are excluded (decoding and encoding only).

    python bench/cubemap2fisheye.py            # 6 x 512 x 512 faces -> 1024 x 1024, RGB
    python bench/cubemap2fisheye.py --quick    # 6 x 64 x 64 -> 128 x 128
    python bench/cubemap2fisheye.py --threads 1  # as in --workers N (one OpenCV thread each)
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
from hybridpoint.io import encode_png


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
    atlas = cm.cube_atlas(faces)  # render_location: once per location

    def ours():
        return cm.render(atlas, cm.remap_table(cam, R, env))

    def naive():
        cm.camera_rays.cache_clear()
        remap._table_rays.cache_clear()
        remap._cached_table.cache_clear()
        return cm.convert(env, cam, R)

    table = cm.cube_table(cam, R, n, fixed_point=False)

    def bare():
        return cv2.remap(atlas, table.map1, table.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    rng = np.random.default_rng(0)

    def random_orientation():
        Rk = cm.rotation_from_ypr(*cm.random_orientation(rng, 90.0, 0.0))
        return cm.render(atlas, cm.cube_table(cam, Rk, n))

    def table_only():
        return cm.cube_table(cam, R, n)

    def convert():  # atlas + cached table + remap, per call
        return cm.convert(env, cam, R)

    assert np.array_equal(ours(), bare()) and np.array_equal(convert(), bare()), "converter and bare remap disagree"
    t = per_image({"a": ours, "c": bare, "d": random_orientation, "table": table_only}, repeat)
    t_a, t_c, t_d, t_table = t["a"], t["c"], t["d"], t["table"]
    # the same two at one OpenCV thread: how each worker of --workers N runs (the table is
    # numpy on one thread either way; the bare remap's second thread is what OpenCV adds)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    one = per_image({"c": bare, "d": random_orientation}, repeat)
    cv2.setNumThreads(threads)
    slow = per_image({"b": naive, "conv": convert, "atlas": lambda: cm.cube_atlas(faces)}, max(3, repeat // 4))
    t_b, t_conv, t_atlas = slow["b"], slow["conv"], slow["atlas"]

    img = ours()
    pngs = [cv2.imencode(".png", faces[f], [cv2.IMWRITE_PNG_COMPRESSION, 3])[1] for f in range(6)]
    mode = cm.CubemapConfig().png_mode
    encoders = {f"{mode} (the command's)": (3, mode), **{f"level {k}": (k, "level") for k in (1, 2, 3)}}
    sizes = {k: len(encode_png(img, *p)) for k, p in encoders.items()}
    io = per_image(
        {
            "dec": lambda: [cv2.imdecode(b, cv2.IMREAD_COLOR) for b in pngs],
            **{k: (lambda p=p: encode_png(img, *p)) for k, p in encoders.items()},
        },
        max(3, repeat // 4),
    )
    t_dec, ours_png = io["dec"], next(iter(encoders))
    t_enc = io[ours_png]

    print(
        f"6 x {n}x{n} RGB faces -> {size}x{size} equidistant fisheye, "
        f"cv2 threads {cv2.getNumThreads()}, median of {repeat} calls"
    )
    print(f"(a) ours, fixed orientation (cached table + remap): {1 / t_a:7.1f} images/s  ({t_a * 1e3:7.2f} ms)")
    print(f"(b) naive (rays and table rebuilt per image):       {1 / t_b:7.1f} images/s  ({t_b * 1e3:7.2f} ms)")
    print(f"(c) bare cv2.remap lower bound:                     {1 / t_c:7.1f} images/s  ({t_c * 1e3:7.2f} ms)")
    print(f"(d) ours, new orientation (table per image + remap):{1 / t_d:7.1f} images/s  ({t_d * 1e3:7.2f} ms)")
    print(f"    of which the table alone: {t_table * 1e3:.2f} ms")
    print(
        f"    once per location: the atlas {t_atlas * 1e3:.2f} ms "
        f"(convert(), which builds it on every call: {t_conv * 1e3:.2f} ms, {t_conv / t_c:.2f}x the remap)"
    )
    print(
        f"ratio (a)/(c): {t_a / t_c:.2f} (goal <= 1.5); (d)/(c): {t_d / t_c:.2f} (goal <= 3); (b)/(a): {t_b / t_a:.1f}x"
    )
    print(
        f"at 1 OpenCV thread (a --workers N worker): (c) {one['c'] * 1e3:.2f} ms, (d) {one['d'] * 1e3:.2f} ms, "
        f"(d)/(c) {one['d'] / one['c']:.2f}"
    )
    print(
        f"PNG decode of the 6 faces (level 3 files): {t_dec * 1e3:.2f} ms; encode of the {size}x{size} fisheye image:"
    )
    base = sizes["level 3"]
    for k in encoders:
        print(
            f"    {k:22s} {io[k] * 1e3:7.2f} ms ({io[k] / t_dec:.2f}x the decode)  "
            f"{sizes[k]:9d} bytes ({sizes[k] / base - 1:+.1%} vs level 3)"
        )
    report("cubemap2fisheye", t_a / t_c, "time per image, ours over bare cv2.remap (fixed orientation)", "<= 1.5")
    report(
        "cubemap2fisheye-convert", t_conv / t_c, "time per image, convert() (atlas built per image) over bare cv2.remap"
    )
    report(
        "cubemap2fisheye-random",
        t_d / t_c,
        f"time per image, new orientation per image over bare cv2.remap ({threads} OpenCV threads)",
        "<= 3",
    )
    report(
        "cubemap2fisheye-random-1thread",
        one["d"] / one["c"],
        "the same at 1 OpenCV thread (each worker of --workers N)",
        "<= 3",
    )
    report(
        "cubemap2fisheye-png",
        t_enc / t_dec,
        f"PNG encode ({mode}) of a fisheye image over decode of its 6 faces",
        "<= 1",
    )
    report("cubemap2fisheye-png-size", sizes[ours_png] / base, f"PNG size, {mode} over zlib level 3 (the old default)")


if __name__ == "__main__":
    main()
