"""Descriptor matching: mutual nearest neighbours, L2 for float, Hamming for packed binary.

The same matcher serves every method (ours, OpenCV, learned baselines) in
``hybrid-eval`` and ``hybrid-match``. Plain numpy with index-order tie-breaking, so
the matches are deterministic (tests check it against cv2.BFMatcher with crossCheck).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


def _hamming_distances(d1: np.ndarray, d2: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """(N1, N2) Hamming distances between packed uint8 descriptors (N1, B), (N2, B).

    The bytes are zero-padded to whole 64-bit words (zeros XOR to zeros) and compared a
    word at a time with a hardware popcount (``np.bitwise_count``): 8x fewer elements
    than a per-byte table lookup (ORB 1000 x 300: ~15x faster).
    """
    b = d1.shape[1]
    words = -(-b // 8)

    def as_words(d):
        padded = np.zeros((len(d), words * 8), dtype=np.uint8)
        padded[:, :b] = d
        return padded.view(np.uint64)  # (N, words)

    w1, w2 = as_words(d1), as_words(d2)
    out = np.zeros((len(d1), len(d2)), dtype=np.int32)
    for s in range(0, len(d1), chunk):  # chunks bound the (n, N2) temporaries
        acc = out[s : s + chunk]
        for k in range(words):
            acc += np.bitwise_count(np.bitwise_xor(w1[s : s + chunk, k, None], w2[None, :, k]))
    return out


def descriptor_distances(d1: np.ndarray, d2: np.ndarray, binary: bool) -> np.ndarray:
    """(N1, N2) descriptor distances: Hamming for packed binary uint8, L2 for float."""
    if binary:
        d1, d2 = np.asarray(d1), np.asarray(d2)
        if d1.dtype != np.uint8 or d2.dtype != np.uint8:
            raise ValueError("binary descriptors must be packed uint8")
        return _hamming_distances(d1, d2)
    a = np.asarray(d1, dtype=np.float64)
    b = np.asarray(d2, dtype=np.float64)
    sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.sqrt(np.maximum(sq, 0.0))


def mutual_nearest_neighbours(d1: np.ndarray, d2: np.ndarray, binary: bool) -> np.ndarray:
    """(M, 2) index pairs (i, j) where j is i's nearest neighbour and i is j's.

    Ties go to the lower index (argmin), so the result is deterministic. Sorted by i.
    """
    if len(d1) == 0 or len(d2) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    return mutual_nearest_from_distances(descriptor_distances(d1, d2, binary))


def mutual_nearest_from_distances(dist: np.ndarray) -> np.ndarray:
    """``mutual_nearest_neighbours`` from a ready (N1, N2) distance matrix (N1, N2 >= 1)."""
    nn12 = dist.argmin(axis=1)
    nn21 = dist.argmin(axis=0)
    i = np.flatnonzero(nn21[nn12] == np.arange(dist.shape[0]))
    return np.stack([i, nn12[i]], axis=1).astype(np.int64)


# -- hybrid-match: one user pair --------------------------------------------------------------


@dataclass
class MatchConfig:
    method: str = "ours"  # ours (needs checkpoint), sift, orb, akaze, brisk, lg-*, or LABEL=CHECKPOINT
    checkpoint: str = ""  # the checkpoint of "ours"
    max_fisheye: int = 1000  # top fisheye keypoints by score (paper's budget)
    max_perspective: int = 300  # top perspective keypoints by score
    estimate: bool = False  # also fit the ray-space homography / rotation with RANSAC
    estimate_cfg: Any = None  # an estimate.EstimateConfig; None = its defaults
    fisheye_scale: float | None = None  # override of the checkpoint's fisheye upsampling (aliked family)
    detection_threshold: float | None = None  # override of the checkpoint's detection threshold


def parse_K(text: str) -> np.ndarray:
    """Perspective intrinsics from "fx,fy,cx,cy" or a JSON file (3x3 list, {"K": 3x3}, or a pinhole camera JSON)."""
    from ..io import InputError, read_json

    p = Path(text)
    if p.suffix == ".json" or p.is_file():
        d = read_json(p)
        if isinstance(d, dict) and "K" in d:
            d = d["K"]
        if isinstance(d, dict) and d.get("model") == "pinhole":
            d = [[d["fx"], 0, d["cx"]], [0, d["fy"], d["cy"]], [0, 0, 1]]
        try:
            K = np.array(d, dtype=np.float64)
        except (TypeError, ValueError):
            K = np.zeros(0)
        if K.shape != (3, 3):
            raise InputError(f'{p}: expected a 3x3 K, {{"K": 3x3}} or a pinhole camera JSON')
    else:
        try:
            fx, fy, cx, cy = (float(v) for v in text.split(","))
        except ValueError:
            raise InputError(f"--perspective-K: expected fx,fy,cx,cy or a JSON file, got {text!r}") from None
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0 and abs(np.linalg.det(K)) > 0):
        raise InputError(f"--perspective-K: not a valid intrinsics matrix: {K.tolist()}")
    return K


def apply_overrides(method, spec, fisheye_scale: float | None = None, threshold: float | None = None):
    """``method`` (built from ``spec``) with the checkpoint's inference rule overridden; returns it.

    aliked family (the model has ``inference``): ``inference.fisheye_scale`` and
    ``inference.threshold`` replaced. Paper family: the threshold is the method's
    ``MethodConfig.threshold``; it has no fisheye rule, so ``fisheye_scale`` is refused
    (``--method ours@S`` upsamples its fisheye image). Other methods, and a fisheye scale
    on top of ``METHOD@S`` / ``METHOD@rect``, are refused.
    """
    from ..io import InputError
    from .methods import HybridPointMethod

    if fisheye_scale is None and threshold is None:
        return method
    given = " and ".join(
        f for f, v in (("--fisheye-scale", fisheye_scale), ("--detection-threshold", threshold)) if v is not None
    )
    target = method
    while not isinstance(target, HybridPointMethod) and hasattr(target, "base"):
        target = target.base  # METHOD@S, METHOD@rect: the wrapped method
    if not isinstance(target, HybridPointMethod):
        raise InputError(
            f"{given}: method {spec.label} is not a HybridPoint checkpoint "
            "(they apply to --method ours or LABEL=CHECKPOINT)"
        )
    if fisheye_scale is not None and ({"fisheye_scale", "rect_scale"} & set(spec.extra)):
        raise InputError(
            f"--fisheye-scale: --method {spec.label} sets the fisheye image's scale already; give one of them"
        )
    inference = getattr(target.model, "inference", None)
    if inference is not None:
        changes = {"fisheye_scale": fisheye_scale, "threshold": threshold}
        target.model.inference = dataclasses.replace(inference, **{k: v for k, v in changes.items() if v is not None})
        return method
    if fisheye_scale is not None:
        raise InputError(
            f"--fisheye-scale: {target.checkpoint} is a paper-family checkpoint, which has no fisheye rule to override "
            "(METHOD@S upsamples any method's fisheye image by S, e.g. --method ours@2 with --checkpoint)"
        )
    target.cfg = dataclasses.replace(target.cfg, threshold=threshold)
    return method


def match_images(
    fisheye: str | Path,
    perspective: str | Path,
    camera_path: str | Path,
    out_dir: str | Path,
    cfg: MatchConfig,
    K: np.ndarray | None = None,
    timings: dict | None = None,
) -> dict:
    """Detect, describe and match one fisheye/perspective pair; write matches.json and matches.png.

    Keypoints: the top ``max_fisheye`` / ``max_perspective`` by score (no shared region
    is known for a user's pair), fisheye ones only where the camera has a valid ray;
    matching: mutual nearest neighbours. With
    ``cfg.estimate`` (needs K) the ray-space homography or rotation is fitted with RANSAC
    on rays and the figure shows inliers green, outliers red. Returns the JSON written.

    ``timings``, if given, receives the seconds (perf_counter) of each stage: ``load``
    (method / checkpoint), ``read`` (camera and images), ``extract``, ``match``,
    ``estimate`` (0 without it), ``figure`` and ``write`` (bench/match.py prints them).
    """
    from ..geometry.cameras import load_camera
    from ..io import InputError, atomic_path, read_image, write_png_atomic
    from .estimate import EstimateConfig, estimate_between_cameras
    from .figures import draw_matches
    from .methods import build_method, parse_methods

    clock = _Stages(timings)
    out_dir = Path(out_dir)
    if cfg.estimate and K is None:
        raise InputError("--estimate needs --perspective-K")
    specs = parse_methods(cfg.method, cfg.checkpoint or None)
    if len(specs) != 1:
        raise InputError(f"--method: give exactly one method, got {cfg.method!r}")
    camera = load_camera(camera_path)
    img1 = read_image(fisheye, grayscale=True)
    img2 = read_image(perspective, grayscale=True)
    if img1.shape != (camera.height, camera.width):
        raise InputError(
            f"{fisheye}: image is {img1.shape[1]}x{img1.shape[0]}, "
            f"the camera {camera_path} is {camera.width}x{camera.height}"
        )
    clock.lap("read")
    method = apply_overrides(build_method(specs[0]), specs[0], cfg.fisheye_scale, cfg.detection_threshold)
    clock.lap("load")
    f1, f2 = method.extract_batch([img1, img2], [True, False])  # the first is the fisheye image
    clock.lap("extract")
    # fisheye keypoints without a valid ray (outside the image circle) can never match
    # anything: drop them before the budget, as hybrid-eval's shared-region restriction does
    keep1 = np.flatnonzero(camera.unproject(f1.keypoints.astype(np.float64))[1])[: cfg.max_fisheye]
    n1, n2 = len(keep1), min(len(f2.keypoints), cfg.max_perspective)
    kp1, kp2 = f1.keypoints[keep1], f2.keypoints[:n2]  # Method features are sorted by score
    d1 = f1.descriptors[keep1]
    if n1 and n2:
        dist_all = descriptor_distances(d1, f2.descriptors[:n2], method.binary)  # once, for matching and the JSON
        m = mutual_nearest_from_distances(dist_all)
        dist = dist_all[m[:, 0], m[:, 1]]
    else:
        m, dist = np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    x1, x2 = kp1[m[:, 0]].astype(np.float64), kp2[m[:, 1]].astype(np.float64)
    result = {
        "fisheye": str(fisheye),
        "perspective": str(perspective),
        "camera": camera.to_dict(),
        "method": method.describe(),
        "keypoints": [int(n1), int(n2)],
        "num_matches": int(len(m)),
        "matches": np.column_stack([x1, x2, dist]).tolist() if len(m) else [],
        "matches_columns": ["x1", "y1", "x2", "y2", "descriptor_distance"],
    }
    clock.lap("match")
    correct = None
    if cfg.estimate:
        est = estimate_between_cameras(x1, x2, camera, K, cfg.estimate_cfg or EstimateConfig())
        result["K"] = np.asarray(K).tolist()
        result["estimate"] = est.to_dict()
        correct = est.inliers
    clock.lap("estimate")
    figure = draw_matches(img1, img2, x1, x2, correct, f"{method.name}: {len(m)} matches")
    clock.lap("figure")
    # both or neither: the figure is renamed into place inside the JSON's temporary block, so
    # a failed write (full disk) removes the JSON's temporary file too
    with atomic_path(out_dir / "matches.json") as tmp:
        tmp.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
        write_png_atomic(out_dir / "matches.png", figure)
    clock.lap("write")
    return result


class _Stages:
    """Stage stopwatch: ``lap(name)`` adds the seconds since the previous lap to ``timings[name]``."""

    def __init__(self, timings: dict | None):
        import time

        self._now = time.perf_counter
        self.timings = timings
        self.t = self._now()

    def lap(self, name: str) -> None:
        t = self._now()
        if self.timings is not None:
            self.timings[name] = self.timings.get(name, 0.0) + (t - self.t)
        self.t = t
