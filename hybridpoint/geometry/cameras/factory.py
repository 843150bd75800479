"""Cameras by model name for the data generators: :func:`fisheye_like` and :func:`fov_limit_deg`.

Both look the model up in the registry (:data:`MODELS`) and defer to the class's own
hooks (``_limit_deg``, ``_fov_open``, ``_centred``), so a newly registered model is
offered here without an edit; models without ``_centred`` (ocam) are refused by
:func:`fisheye_like` with the list of those that have one.
"""

from __future__ import annotations

import numpy as np

from .base import FISHEYE_DEFAULTS, MODELS, CameraError, CameraModel, _check_fov


def fov_limit_deg(model: str, **params) -> float:
    """Widest full FOV (degrees) that ``model`` supports with these parameters.

    ``params`` are the model's parameters other than fx/fy/cx/cy/fov_deg that the
    limit depends on (kannala_brandt: k1..k4; mei: xi, k1, k2; double_sphere: xi,
    alpha; ocam: the whole camera including width/height). Radial models and
    pinhole have fixed limits (pinhole, stereographic: open bounds 180 / 360).
    """
    cls = MODELS.get(model)
    if cls is None:
        raise CameraError(f"unknown camera model {model!r} (known: {', '.join(sorted(MODELS))})")
    return float(cls._limit_deg(params))


def fisheye_like(model: str, size, fov_deg: float, **params) -> CameraModel:
    """A centred camera of ``model`` whose ray at ``fov_deg`` / 2 touches the image border.

    Args:
        model: a name of :data:`MODELS` whose class has ``_centred`` (not ``ocam``,
            which has no analytic form).
        size: ``S`` (square) or ``(width, height)``; the principal point is the image
            centre ((W - 1) / 2, (H - 1) / 2) and the image circle has radius
            min(W, H) / 2 pixels, so it touches the nearer pair of borders.
        fov_deg: full field of view; CameraError if beyond the model's limit.
        params: model parameters overriding :data:`FISHEYE_DEFAULTS`.
    Returns:
        The camera, with ``fov_deg`` set (also for mei / double_sphere) so that its
        valid region is exactly that circle. Focal lengths are equal (square pixels).
    """
    cls = MODELS.get(model)
    if cls is None or not cls.has_centred():
        known = ", ".join(sorted(m for m, c in MODELS.items() if c.has_centred()))
        raise CameraError(f"fisheye_like: unsupported model {model!r} (known: {known})")
    w, h = (int(size), int(size)) if np.ndim(size) == 0 else (int(size[0]), int(size[1]))
    p = {**FISHEYE_DEFAULTS.get(model, {}), **params}
    limit = fov_limit_deg(model, **p)
    _check_fov(model, float(fov_deg), limit, strict=cls._fov_open(p))
    return cls._centred(w, h, float(fov_deg), p)
