"""``hybrid-train calibrate``: the detection threshold of one aliked-family checkpoint, chosen on
validation sets against SIFT's correct matches on the same pairs (the rule of the calibrated
protocol, eval/protocol.py, for one model and thresholds only; ``hybrid-eval --calibrate``
calibrates every method's scale and threshold at once)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..geometry.cameras import camera_from_json
from ..io import InputError
from ..models import read_checkpoint
from ..models.aliked.model import HybridAliked
from ..shards import ShardSet
from . import metrics
from .evaluate import view_mapping
from .methods import MethodConfig, OpenCVMethod

DEFAULT_THRESHOLDS = (0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3)


def _kpd(f) -> tuple:
    """(keypoints, scores, descriptors) of an extract() dict or a ``Features``."""
    return (
        (f["keypoints"], f["scores"], f["descriptors"])
        if isinstance(f, dict)
        else (f.keypoints, f.scores, f.descriptors)
    )


def _pair(a, b, tp, tf) -> dict:
    """The pair's metrics at eps 3 with the protocol's 1000 / 300 keypoint budget (float descriptors)."""
    v, *_ = metrics.pair_metrics(*_kpd(a), *_kpd(b), tp, tf, (3.0,), False, 1000, 300)
    return v


def calibrate_threshold(
    checkpoint: str | Path,
    sets: list,
    out: str | Path,
    thresholds=DEFAULT_THRESHOLDS,
    limit: int = 0,
    min_correct_vs_sift: float = 1.2,
    half: bool = False,
    progress: bool = True,
) -> dict:
    """Choose the detection threshold of a fine-tuned checkpoint on validation sets; write ``out``.

    MMS divides correct matches by every keypoint in the shared region, so the threshold
    (the operating point) trades MMS against the number of matches. On the pairs of
    ``sets`` (training locations, never test scenes) this computes MMS@3 and correct
    matches per pair for every candidate threshold, and SIFT's correct matches on the same
    pairs, and keeps the threshold of highest MMS@3 among those with at least
    ``min_correct_vs_sift`` times SIFT's correct matches (the highest MMS overall if none
    qualifies). Returns the table; ``out`` is the checkpoint with that threshold.
    """
    ck = read_checkpoint(checkpoint)
    if ck["model_config"].get("family") != "aliked":
        raise InputError(f"{checkpoint}: threshold calibration is for aliked-family checkpoints")
    model = HybridAliked.from_checkpoint(ck, checkpoint)
    sift = OpenCVMethod("sift", MethodConfig())
    ths = sorted(float(t) for t in thresholds)
    rows: dict[float, list] = {t: [] for t in ths}
    sift_rows: list = []
    samples = []
    for sd in sets:
        ss = ShardSet(sd, kind="hybrid")
        n = len(ss) if limit <= 0 else min(limit, len(ss))
        samples += [(ss, i) for i in range(n)]
    for ss, i in tqdm(samples, desc="calibrate", unit="sample", disable=not progress):
        s = ss.sample(i)
        cam = camera_from_json(s["fisheye/camera"])
        fish = np.asarray(s["fisheye/image"])
        views = list(np.asarray(s["perspective/image"]))
        feats = model.extract_thresholds([fish, *views], ths, max_keypoints=5000, fisheye=[True] + [False] * len(views))
        sf = [sift.extract(im) for im in [fish, *views]]
        h, w = views[0].shape[:2]
        for k in range(len(views)):
            tp, tf = view_mapping(cam, s["perspective/K"][k], s["perspective/H"][k], (w, h))
            for j, t in enumerate(ths):
                rows[t].append(_pair(feats[0][j], feats[1 + k][j], tp, tf))
            sift_rows.append(_pair(sf[0], sf[1 + k], tp, tf))
    sift_correct = float(np.mean([r["correct@3"] for r in sift_rows]))
    table = []
    for t in ths:
        agg = metrics.aggregate(rows[t], (3.0,))
        table.append(
            {
                "threshold": t,
                "mms@3": agg["mms@3"],
                "correct@3": float(np.mean([r["correct@3"] for r in rows[t]])),
                "matches": agg["matches"],
            }
        )
    ok = [r for r in table if r["correct@3"] >= min_correct_vs_sift * sift_correct] or table
    best = max(ok, key=lambda r: r["mms@3"] or 0.0)
    model.inference = dataclasses.replace(model.inference, threshold=best["threshold"])
    result = {
        "checkpoint": str(checkpoint),
        "sets": [str(x) for x in sets],
        "pairs": len(sift_rows),
        "sift_correct@3": sift_correct,
        "sift_mms@3": metrics.aggregate(sift_rows, (3.0,))["mms@3"],
        "min_correct_vs_sift": min_correct_vs_sift,
        "table": table,
        "chosen": best["threshold"],
    }
    extra = (
        {"recipe": ck.get("recipe"), "calibration": result} if ck.get("recipe") is not None else {"calibration": result}
    )
    model.save(out, half=half, **extra)
    return result
