"""``hybrid-eval``: every method on every fisheye/perspective view pair of a ``hybrid`` set.

Two steps, as in glue-factory: features are exported once per image and method into
an ``.npz`` cache under ``<out>/features/`` (keyed by the set's index digest and the
method's identity: checkpoint sha256, OpenCV version, parameters), then scored. A
rerun, or a rerun with other metric settings (eps, budgets), reuses the cache and
only recomputes the metrics. Outputs: ``results.json``, ``report.md``,
``figures/*.png``; definitions in docs/evaluation.md.

``hybrid-eval --help`` imports this module (``EvalConfig`` holds the defaults it shows), so
geometry, shards, tqdm and cv2 are imported inside the functions that use them.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import to_dict, validate
from ..io import InputError, atomic_path, remove_temps, write_json_atomic, write_png_atomic, write_text_atomic
from . import metrics
from .figures import draw_matches, stack_rows
from .matching import build_matcher, check_matcher
from .methods import Features, Method, MethodConfig, build_method, parse_methods
from .report import render_report

SYNTHETIC_EPS = (3.0, 5.0)  # paper: GTAV-Hybrid and KITTI-360
REAL_EPS = (5.0, 10.0)  # paper: Evansdale (real rig, larger calibration error)


@dataclass
class EvalConfig:
    methods: str = "ours,sift,orb,akaze,brisk"  # comma list; LABEL=CHECKPOINT for extra models
    checkpoint: str = ""  # the checkpoint of "ours"
    max_fisheye: int = 1000  # fisheye keypoint budget after the shared-region restriction (paper)
    max_perspective: int = 300  # perspective keypoint budget (paper)
    eps: tuple[float, ...] = ()  # correct distances in perspective pixels; () = (3, 5) synthetic, (5, 10) real
    axis_edges: tuple[float, ...] = (
        30.0,
        60.0,
    )  # per-view groups by the view axis' angle off the fisheye axis (degrees)
    figures: int = 4  # pairs drawn as match figures (evenly spaced over the set, fixed)
    chunk: int = 32  # samples per feature-cache file (and per extraction round)
    limit: int = 0  # evaluate only the first N samples (0 = all)
    matcher: str = "mnn"  # mnn (mutual nearest neighbours, the paper's), ratio (Lowe 0.8 + mutual) or lightglue
    method: MethodConfig = field(default_factory=MethodConfig)

    def validate(self) -> EvalConfig:
        """InputError naming the key of the first value out of range; else self."""
        eps = tuple(float(e) for e in self.eps)
        if any(e <= 0 for e in eps):
            raise InputError(f"eps: values must be positive, got {eps}")
        for name in ("max_fisheye", "max_perspective", "chunk"):
            if getattr(self, name) < 1:
                raise InputError(f"{name}: must be at least 1, got {getattr(self, name)}")
        check_matcher(self.matcher)
        return self


def view_mapping(camera, K, H, size):
    """The ground-truth mappings of one view (see metrics.py): (to_perspective, to_fisheye)."""
    from ..geometry.mapping import fisheye_to_perspective, perspective_to_fisheye  # off the start-up path: geometry

    def to_perspective(x):
        return fisheye_to_perspective(x, camera, K, H, size)

    def to_fisheye(x):
        return perspective_to_fisheye(x, camera, K, H)

    return to_perspective, to_fisheye


def is_real_set(params: np.ndarray) -> bool:
    """Views made from a real rig (pack-pairs) store NaN homography parameters (design.md)."""
    return bool(np.all(np.isnan(np.asarray(params, dtype=np.float64))))


def axis_group(K, H, edges) -> str | None:
    """ "view<30", "view 30-60", "view>60": how far off the fisheye axis THIS view looks.

    (A set's own ``source/group`` is per fisheye image; datagen labels it by the
    largest angle among the image's views.)
    """
    if not edges:
        return None
    from ..geometry.mapping import difficulty_group, view_axis_angle_deg  # off the start-up path: geometry

    return difficulty_group(float(view_axis_angle_deg(K, H)), edges, prefix="view")


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        import cv2  # off the start-up path: cv2 (hybrid-eval --help imports evaluate for its defaults)

        return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    return image


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)[:120]


# -- the feature cache ---------------------------------------------------------------------


class FeatureCache:
    """Features of one method on one set, one ``chunk-<c>.npz`` per ``chunk`` samples.

    Order inside a chunk file: for each sample, the fisheye image, then views 0..K-1.
    """

    def __init__(self, root: Path, method: Method, set_digest: str, chunk: int):
        key = hashlib.sha256(f"{method.digest()}|{set_digest}|{chunk}".encode()).hexdigest()[:16]
        self.dir = root / f"{_safe(method.name)}-{key}"
        self.method = method

    def path(self, c: int) -> Path:
        return self.dir / f"chunk-{c:05d}.npz"

    def get(
        self, c: int, images: list[np.ndarray], fisheye: list[bool] | None = None, cameras: list | None = None
    ) -> list[Features]:
        """Features of ``images`` (in chunk order; ``fisheye`` flags the fisheye images,
        ``cameras`` holds their camera models), from the file or extracted and saved."""
        p = self.path(c)
        if p.is_file():
            with np.load(p) as z:
                counts = z["counts"]
                if len(counts) == len(images):
                    return _split(z["keypoints"], z["scores"], z["descriptors"], counts)
        feats = self._extract(images, fisheye or [False] * len(images), cameras or [None] * len(images))
        with atomic_path(p) as tmp, open(tmp, "wb") as fh:  # straight to the file: no copies of a chunk in memory
            np.savez(
                fh,
                keypoints=np.concatenate([f.keypoints for f in feats]),
                scores=np.concatenate([f.scores for f in feats]),
                descriptors=np.concatenate([f.descriptors for f in feats]),
                counts=np.array([len(f.keypoints) for f in feats], np.int64),
            )
        return feats

    def _extract(self, images: list[np.ndarray], fisheye: list[bool], cameras: list) -> list[Features]:
        # group images by kind and shape so a network sees full batches (fisheye and views differ in size)
        order = sorted(range(len(images)), key=lambda i: (fisheye[i], images[i].shape, i))
        got = self.method.extract_batch(
            [images[i] for i in order], [fisheye[i] for i in order], [cameras[i] for i in order]
        )
        out: list[Features | None] = [None] * len(images)
        for i, f in zip(order, got):
            out[i] = f
        return out  # type: ignore[return-value]


def chunk_images(samples: list[dict], camera_from_json) -> tuple[list, list, list]:
    """The images of a chunk in cache order (per sample: the fisheye image, then its views),
    their fisheye flags and cameras (the fisheye camera model, None for a view)."""
    images, fisheye, cameras = [], [], []
    for s in samples:
        n = len(s["perspective/image"])
        images += [_gray(s["fisheye/image"]), *(_gray(v) for v in s["perspective/image"])]
        fisheye += [True] + [False] * n
        cameras += [camera_from_json(s["fisheye/camera"])] + [None] * n
    return images, fisheye, cameras


def _split(kp, sc, de, counts) -> list[Features]:
    ends = np.cumsum(counts)
    starts = ends - counts
    return [Features(kp[a:b], sc[a:b], de[a:b]) for a, b in zip(starts, ends)]


# -- evaluation ----------------------------------------------------------------------------


def figure_selection(n: int, count: int) -> list[int]:
    """Samples drawn as figures: ``count`` evenly spaced indices over [0, n), fixed."""
    if count <= 0 or n <= 0:
        return []
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(count, n))})


def evaluate_set(set_dir: str | Path, out_dir: str | Path, cfg: EvalConfig | None = None) -> Path:
    """Evaluate ``cfg.methods`` on the hybrid set ``set_dir``; write results into ``out_dir``.

    Returns the path of ``results.json``.
    """
    from tqdm import tqdm  # off the start-up path: tqdm (hybrid-eval --help imports evaluate)

    from ..geometry.cameras import camera_from_json  # off the start-up path: geometry (hybrid-eval --help)
    from ..shards import ShardSet  # off the start-up path: shards (hybrid-eval --help imports evaluate)

    cfg = validate(cfg or EvalConfig())
    out_dir = Path(out_dir)
    specs = parse_methods(cfg.methods, cfg.checkpoint or None)
    ss = ShardSet(set_dir, kind="hybrid", max_open=1)  # read in order: one open shard bounds the memory
    n = len(ss) if cfg.limit <= 0 else min(cfg.limit, len(ss))
    if n == 0:
        raise InputError(f"{set_dir}: the set has no samples")
    first = ss.sample(0)
    real = is_real_set(first["perspective/params"])
    eps = tuple(float(e) for e in cfg.eps) or (REAL_EPS if real else SYNTHETIC_EPS)
    methods = [build_method(s, cfg.method) for s in specs]
    matchers = {m.name: build_matcher(cfg.matcher, m, cfg.method.device) for m in methods}  # refusals before any work
    set_digest = hashlib.sha256((Path(set_dir) / "index.json").read_bytes()).hexdigest()
    caches = [FeatureCache(out_dir / "features", m, set_digest, cfg.chunk) for m in methods]
    for d in (out_dir, out_dir / "figures", *(c.dir for c in caches)):  # what a killed run was writing
        remove_temps(d)
    fig_samples = set(figure_selection(n, cfg.figures))
    fig_rows: dict[str, list] = {}  # "<index>_<pair id>" -> one row per method

    rows: list[dict] = []
    bar = tqdm(total=n * len(methods), desc="evaluate", unit="sample", disable=None)
    for c, start in enumerate(range(0, n, cfg.chunk)):
        samples = [ss.sample(i) for i in range(start, min(start + cfg.chunk, n))]
        images, fisheye, cameras = chunk_images(samples, camera_from_json)
        for m, cache in zip(methods, caches):
            feats = cache.get(c, images, fisheye, cameras)
            pos = 0
            for s in samples:
                f1 = feats[pos]
                views = feats[pos + 1 : pos + 1 + len(s["perspective/image"])]
                pos += 1 + len(views)
                rows.extend(
                    _score_sample(
                        s,
                        f1,
                        views,
                        m,
                        eps,
                        cfg,
                        fig_samples,
                        fig_rows,
                        camera_from_json,
                        draw_matches,
                        matchers[m.name],
                    )
                )
            bar.update(len(samples))
    bar.close()
    ss.close()

    labels = [m.name for m in methods]
    results = {
        "config": {
            **to_dict(cfg),
            "eps": list(eps),
            "set": str(set_dir),
            "set_index_sha256": set_digest,
            "set_kind": "real" if real else "synthetic",
            "samples": n,
            "method_details": {m.name: m.describe() for m in methods},
            "matcher_details": {name: mt.describe() for name, mt in matchers.items()},
            "fisheye_size": [int(first["fisheye/image"].shape[1]), int(first["fisheye/image"].shape[0])],
            "perspective_size": [int(first["perspective/image"].shape[2]), int(first["perspective/image"].shape[1])],
        },
        "methods": {m.name: summarise([r for r in rows if r["method"] == m.name], eps) for m in methods},
        "pairs": sorted(rows, key=lambda r: (labels.index(r["method"]), r["sample"], r["view"])),
    }
    for pid, parts in sorted(fig_rows.items()):
        write_png_atomic(out_dir / "figures" / f"{_safe(pid)}.png", stack_rows(parts))
    results_path = out_dir / "results.json"
    write_json_atomic(results_path, _json_safe(results))
    write_text_atomic(out_dir / "report.md", render_report(_json_safe(results)))
    return results_path


def _score_sample(
    s, f1, views, method, eps, cfg, fig_samples, fig_rows, camera_from_json, draw_matches, matcher=None
) -> list[dict]:
    camera = camera_from_json(s["fisheye/camera"])
    fisheye_size = (s["fisheye/image"].shape[1], s["fisheye/image"].shape[0])
    out = []
    sid = str(s["source/id"])
    K_views = len(views)
    for k, f2 in enumerate(views):
        K, H = s["perspective/K"][k], s["perspective/H"][k]
        h, w = s["perspective/image"].shape[1:3]
        to_p, to_f = view_mapping(camera, K, H, (w, h))
        values, kept, matches, err = metrics.pair_metrics(
            f1.keypoints,
            f1.scores,
            f1.descriptors,
            f2.keypoints,
            f2.scores,
            f2.descriptors,
            to_p,
            to_f,
            eps,
            method.binary,
            cfg.max_fisheye,
            cfg.max_perspective,
            matcher=matcher,
            sizes=(fisheye_size, (w, h)),
        )
        groups = [g for g in (s.get("source/group"), axis_group(K, H, cfg.axis_edges)) if g]
        pid = f"{sid}#{k}"
        out.append({"id": pid, "method": method.name, "sample": int(s["index"]), "view": k, "groups": groups, **values})
        if int(s["index"]) in fig_samples and k == int(s["index"]) % K_views:
            e0 = eps[0]
            ok = err <= e0
            kp1 = f1.keypoints[kept.idx1[matches[:, 0]]] if len(matches) else np.zeros((0, 2))
            kp2 = f2.keypoints[kept.idx2[matches[:, 1]]] if len(matches) else np.zeros((0, 2))
            who = method.name if cfg.matcher == "mnn" else f"{method.name} ({cfg.matcher})"
            label = f"{who}: {int(ok.sum())}/{len(matches)} correct at eps={e0:g}px   ({pid})"
            fig_rows.setdefault(f"{int(s['index']):05d}_{pid}", []).append(
                draw_matches(s["fisheye/image"], s["perspective/image"][k], kp1, kp2, ok, label)
            )
    return out


def summarise(rows: list[dict], eps) -> dict:
    """{"all": aggregate, "<group>": aggregate, ...} for one method's rows."""
    out = {"all": metrics.aggregate(rows, eps)}
    names = sorted({g for r in rows for g in r["groups"]}, key=_group_order)
    for g in names:
        out[g] = metrics.aggregate([r for r in rows if g in r["groups"]], eps)
    return out


def _group_order(g: str):
    # the set's groups first, then the per-view groups; each by angle where the name has one
    view = g.startswith("view")
    m = re.match(r"^(?:view|axis)?\s*([<>]?)\s*(\d+(?:\.\d+)?)", g)
    angle = float(m.group(2)) + {"<": -0.5, "": 0.0, ">": 0.5}[m.group(1)] if m else math.inf
    return (view, angle, g)


def _json_safe(obj):
    """NaN and inf -> None (JSON has no NaN); numpy scalars -> Python."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj
