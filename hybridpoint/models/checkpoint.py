"""What every model family's checkpoints share: the format tag and version, the shipped
checkpoint's path, the wrapper prefixes a DDP or ``torch.compile`` state dict carries, and
the conversion of one input image to a (1, H, W) float tensor. A leaf of
``hybridpoint.models``: ``paper.model`` (the paper's family) and ``aliked.model`` (the
shipped family) both import it, and neither imports the other at module level.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import torch

from ..io import InputError, write_bytes_atomic

CHECKPOINT_FORMAT = "hybridpoint-checkpoint"
CHECKPOINT_VERSION = 1
_WRAPPER_PREFIXES = ("module.", "_orig_mod.")


SHIPPED_NAME = "hybridpoint-aliked-n16.pt"


def save_checkpoint(obj, path: str | Path) -> None:
    """``torch.save`` of ``obj`` to ``path``, atomically and with the same bytes for the same
    ``obj``: serialised in memory first (a file's zip archive would be named after its
    temporary name), then written under a temporary name and renamed (a full disk fails as
    an OSError naming ``path``)."""
    write_bytes_atomic(path, checkpoint_bytes(obj))


def checkpoint_bytes(obj) -> bytes:
    """The bytes ``save_checkpoint`` writes for ``obj`` (``torch.save`` in memory)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def shipped_checkpoint() -> Path:
    """The shipped model's checkpoint: ``hybridpoint/weights/hybridpoint-aliked-n16.pt`` (package data)."""
    path = Path(__file__).resolve().parent.parent / "weights" / SHIPPED_NAME
    if not path.is_file():
        raise InputError(
            f"{path}: the shipped model is missing from this install (reinstall hybridpoint, or pass a checkpoint)"
        )
    return path


def strip_prefixes(state: dict) -> dict:
    out = {}
    for k, v in state.items():
        changed = True
        while changed:
            changed = False
            for p in _WRAPPER_PREFIXES:
                if k.startswith(p):
                    k, changed = k[len(p) :], True
        out[k] = v
    return out


def to_float_image(img, where: str) -> torch.Tensor:
    """One image -> (1, H, W) float32 tensor in [0, 1]."""
    if isinstance(img, torch.Tensor):
        t = img.detach()
        if t.ndim == 3 and t.shape[0] == 1:
            t = t[0]
    else:
        a = np.asarray(img)
        if a.ndim == 3 and a.shape[-1] == 1:
            a = a[..., 0]
        if a.ndim != 2:
            raise InputError(f"{where}: expected a grayscale (H, W) image, got shape {a.shape}")
        if a.dtype == np.uint8:
            t = torch.from_numpy(a.astype(np.float32) / 255.0)
        elif np.issubdtype(a.dtype, np.floating):
            t = torch.from_numpy(a.astype(np.float32))
        else:
            raise InputError(f"{where}: expected uint8 or float (in [0, 1]) pixels, got {a.dtype}")
    if t.ndim != 2:
        raise InputError(f"{where}: expected a grayscale (H, W) image, got shape {tuple(t.shape)}")
    if not t.is_floating_point():
        t = t.float() / 255.0 if t.dtype == torch.uint8 else t.float()
    if t.shape[0] < 1 or t.shape[1] < 1:
        raise InputError(f"{where}: empty image {tuple(t.shape)}")
    t = t.float()
    lo, hi = float(t.min()), float(t.max())
    if lo < 0 or hi > 1 or hi != hi:
        raise InputError(f"{where}: float pixels must lie in [0, 1], got [{lo:g}, {hi:g}] (pass uint8 for 0..255)")
    return t[None]
