"""Detector and descriptor metrics for one fisheye/perspective view pair (paper section 6.3).

Everything here takes plain arrays and two mapping functions, so it can be tested
without shards, cameras or models:

- ``to_perspective(x1 (N, 2)) -> (x2 (N, 2), valid (N,))``: fisheye pixels to
  perspective pixels through the ground truth (x2 ~ K H r); valid = the fisheye
  pixel sees a valid ray, the ray is in front of the perspective camera and x2
  lies inside the perspective image.
- ``to_fisheye(x2 (N, 2)) -> (x1 (N, 2), valid (N,))``: perspective pixels back to
  the fisheye image; valid = x1 lies inside the fisheye valid region.

Pixel coordinates are (x, y) with pixel centres at integers (design.md). All
distances are measured in the PERSPECTIVE image, in perspective pixels, in both
directions (fisheye points are mapped into the perspective image, perspective
points are compared with those mapped fisheye points), so eps means the same
thing for every score. The exact definitions are in docs/evaluation.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .matching import mutual_nearest_neighbours

Mapping = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

# Per-pair keys written for each eps (see pair_metrics).
METRIC_NAMES = ("rep", "mms", "precision")
FAILURE_IS_ZERO = ("rep", "mms")  # aggregate(): a pair with no kept shared keypoint scores 0


@dataclass
class PairKeypoints:
    """The shared-region, top-k keypoints of one view pair, ready for scoring.

    idx1 / idx2 index into the method's full keypoint arrays of the fisheye /
    perspective image; x1_in_2 (N1, 2) are the kept fisheye points mapped into the
    perspective image, x2 (N2, 2) the kept perspective points.
    """

    idx1: np.ndarray
    idx2: np.ndarray
    x1_in_2: np.ndarray
    x2: np.ndarray


def top_k(scores: np.ndarray, k: int, mask: np.ndarray | None = None) -> np.ndarray:
    """Indices of the ``k`` highest ``scores`` among ``mask`` (descending; ties keep index order)."""
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    cand = np.arange(scores.size) if mask is None else np.flatnonzero(mask)
    order = np.argsort(-scores[cand], kind="stable")
    return cand[order[: max(int(k), 0)]]


def shared_keypoints(
    kp1: np.ndarray,
    s1: np.ndarray,
    kp2: np.ndarray,
    s2: np.ndarray,
    to_perspective: Mapping,
    to_fisheye: Mapping,
    max1: int = 1000,
    max2: int = 300,
) -> PairKeypoints:
    """Restrict both keypoint sets to the region both images see, then keep the top k.

    Args:
        kp1: (N1, 2) fisheye keypoints (x, y); s1: (N1,) their scores.
        kp2: (N2, 2) perspective keypoints; s2: (N2,) scores.
        max1, max2: keypoint budgets applied AFTER the restriction (paper: 1000 / 300).
    """
    kp1 = np.asarray(kp1, dtype=np.float64).reshape(-1, 2)
    kp2 = np.asarray(kp2, dtype=np.float64).reshape(-1, 2)
    x12, ok1 = to_perspective(kp1)
    _, ok2 = to_fisheye(kp2)
    ok1 = np.asarray(ok1, dtype=bool) & np.all(np.isfinite(x12), axis=-1)
    idx1 = top_k(s1, max1, ok1)
    idx2 = top_k(s2, max2, np.asarray(ok2, dtype=bool))
    return PairKeypoints(idx1, idx2, np.asarray(x12, dtype=np.float64)[idx1], kp2[idx2])


def pairwise_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(Na, Nb) Euclidean distances between (Na, 2) and (Nb, 2) points."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
    dx = a[:, None, 0] - b[None, :, 0]  # per coordinate: no (Na, Nb, 2) temporary
    dy = a[:, None, 1] - b[None, :, 1]
    return np.sqrt(dx * dx + dy * dy)


def nearest_distances(x1_in_2: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N1,) distance from each mapped fisheye point to its nearest perspective point and
    (N2,) the reverse; empty when either set is (one distance matrix serves every eps)."""
    if len(x1_in_2) == 0 or len(x2) == 0:
        return np.zeros(0), np.zeros(0)
    d = pairwise_distances(x1_in_2, x2)
    return d.min(axis=1), d.min(axis=0)


def repeatability(x1_in_2: np.ndarray, x2: np.ndarray, eps: float, nearest=None) -> float:
    """SuperPoint's repeatability: (N1 repeated + N2 repeated) / (N1 + N2).

    A fisheye point repeats if a perspective point lies within ``eps`` (<=) of its
    mapping; a perspective point repeats if a mapped fisheye point lies within eps.
    NaN when both sets are empty. ``nearest``: ``nearest_distances(x1_in_2, x2)`` if
    already computed.
    """
    n1, n2 = len(x1_in_2), len(x2)
    if n1 + n2 == 0:
        return float("nan")
    if n1 == 0 or n2 == 0:
        return 0.0
    near1, near2 = nearest if nearest is not None else nearest_distances(x1_in_2, x2)
    rep1 = int((near1 <= eps).sum())
    rep2 = int((near2 <= eps).sum())
    return (rep1 + rep2) / (n1 + n2)


def match_errors(matches: np.ndarray, x1_in_2: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """(M,) reprojection error in perspective pixels of each match (i, j): |map(x1_i) - x2_j|."""
    if len(matches) == 0:
        return np.zeros(0)
    return np.linalg.norm(x1_in_2[matches[:, 0]] - x2[matches[:, 1]], axis=1)


def matching_score(num_correct: int, n1: int, n2: int) -> float:
    """SuperPoint-style MMS, the mean of both directions: (C / N1 + C / N2) / 2.

    N1 / N2 are the kept keypoints of the fisheye / perspective image in the shared
    region; a direction with no keypoints contributes 0 (C is 0 then anyway). NaN
    when both are empty.
    """
    if n1 + n2 == 0:
        return float("nan")
    return 0.5 * (num_correct / max(n1, 1) + num_correct / max(n2, 1))


def pair_metrics(
    kp1,
    s1,
    d1,
    kp2,
    s2,
    d2,
    to_perspective: Mapping,
    to_fisheye: Mapping,
    eps: tuple[float, ...],
    binary: bool,
    max1: int = 1000,
    max2: int = 300,
    matcher=None,
    sizes=None,
) -> tuple[dict, PairKeypoints, np.ndarray, np.ndarray]:
    """All metrics of one view pair.

    ``matcher``: a matcher of ``matching.build_matcher`` (None: mutual nearest neighbours,
    the paper's protocol); it matches the kept keypoints (their pixel positions, descriptors
    and ``sizes`` = ((w1, h1), (w2, h2)), the sizes of the fisheye and perspective images,
    which LightGlue needs). The metrics are the same for every matcher.

    Returns (values, kept, matches, errors): ``values`` has ``n1``, ``n2`` (kept
    shared-region keypoints), ``matches`` and per eps ``rep@e``, ``mms@e``,
    ``precision@e`` (NaN where undefined: no keypoints / no matches) and
    ``correct@e``; ``matches`` (M, 2) indexes into kept.idx1 / kept.idx2; ``errors``
    (M,) perspective-pixel errors.
    """
    kept = shared_keypoints(kp1, s1, kp2, s2, to_perspective, to_fisheye, max1, max2)
    d1 = np.asarray(d1)[kept.idx1]
    d2 = np.asarray(d2)[kept.idx2]
    if matcher is None or getattr(matcher, "name", "") == "mnn":  # the paper's matcher, scores not needed
        matches = mutual_nearest_neighbours(d1, d2, binary)
    else:
        size1, size2 = sizes if sizes is not None else (None, None)
        kp1_kept = np.asarray(kp1, dtype=np.float64).reshape(-1, 2)[kept.idx1]
        kp2_kept = np.asarray(kp2, dtype=np.float64).reshape(-1, 2)[kept.idx2]
        matches, _ = matcher.match(kp1_kept, d1, size1, kp2_kept, d2, size2, binary)
    err = match_errors(matches, kept.x1_in_2, kept.x2)
    n1, n2, m = len(kept.idx1), len(kept.idx2), len(matches)
    values: dict = {"n1": n1, "n2": n2, "matches": m}
    nearest = nearest_distances(kept.x1_in_2, kept.x2)  # one (N1, N2) distance matrix for all eps
    for e in eps:
        tag = format_eps(e)
        correct = int((err <= e).sum())
        values[f"rep@{tag}"] = repeatability(kept.x1_in_2, kept.x2, e, nearest)
        values[f"mms@{tag}"] = matching_score(correct, n1, n2)
        values[f"precision@{tag}"] = correct / m if m else float("nan")
        values[f"correct@{tag}"] = correct
    return values, kept, matches, err


def format_eps(e: float) -> str:
    """3.0 -> "3", 2.5 -> "2.5": the eps as written in result keys."""
    return f"{float(e):g}"


def aggregate(rows: list[dict], eps: tuple[float, ...]) -> dict:
    """Mean over pairs: ``pairs``, ``rep@e``, ``mms@e``, ``precision@e``, ``matches``.

    A pair where the method kept no keypoint in the shared region (rep and mms NaN)
    counts 0 in the rep and mms means: it found nothing to repeat or match there, a
    failure, as a failed rotation estimate counts as an error above every threshold
    (leaving such pairs out would reward a method, or a threshold, for detecting
    nothing on the hard pairs). Precision is undefined where there is no match and
    those pairs are left out of its mean. A value with no defined pair is None.
    """
    out: dict = {"pairs": len(rows)}
    for name in METRIC_NAMES:
        for e in eps:
            key = f"{name}@{format_eps(e)}"
            values = [r[key] for r in rows]
            if name in FAILURE_IS_ZERO:
                values = [failure_is_zero(v) for v in values]
            out[key] = _nanmean(values)
    out["matches"] = _nanmean([r["matches"] for r in rows])
    return out


def failure_is_zero(value) -> float:
    """A pair's rep or mms for a mean: undefined (None / NaN: no kept shared keypoint) is 0."""
    return 0.0 if value is None or not math.isfinite(value) else value


def _nanmean(values) -> float | None:
    v = np.array([np.nan if x is None else x for x in values], dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else None
