"""Reading and writing training checkpoints (one reader for every objective).

A training checkpoint is the model family's checkpoint dict (docs/architecture.md:
``format``, ``version``, ``model_config``, ``model``, ...) plus the loop's state:
``optimizer``, ``scheduler`` (where the schedule has state), ``step`` and ``rng``, and
what the objective adds (the cell objective: ``config`` and ``data_position``; the
fine-tuning objective: ``recipe`` and ``inference``). Plain types only, so every
checkpoint loads with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from ..io import InputError
from ..models.checkpoint import CHECKPOINT_FORMAT, save_checkpoint
from ..models.extractor import read_checkpoint as _read_model_checkpoint


def rng_state() -> dict:
    """Python, numpy, torch (and CUDA) generator states, as tensors and plain values."""
    npst = np.random.get_state(legacy=False)
    state = {
        "python": random.getstate(),
        "numpy": {
            "bit_generator": npst["bit_generator"],
            "key": torch.from_numpy(npst["state"]["key"].astype(np.int64)),
            "pos": int(npst["state"]["pos"]),
            "has_gauss": int(npst["has_gauss"]),
            "gauss": float(npst["gauss"]),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state(
        {
            "bit_generator": n["bit_generator"],
            "has_gauss": n["has_gauss"],
            "gauss": n["gauss"],
            "state": {"key": n["key"].numpy().astype(np.uint32), "pos": n["pos"]},
        }
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def read_checkpoint(path: str | Path) -> dict:
    """A checkpoint dict (format checked, loaded onto the CPU with weights_only=True); InputError if unreadable."""
    return _read_model_checkpoint(path)


def read_weights(path: str | Path) -> dict:
    """The state dict in ``path``: a hybridpoint checkpoint's ``model``, or a bare state dict
    (an ALIKED ``.pth``); InputError if the file is missing or is neither."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: initial weights not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unpickling, zip and I/O errors alike: the file is not weights
        raise InputError(f"{path}: not readable as weights ({type(e).__name__})") from None
    if isinstance(state, dict) and state.get("format") == CHECKPOINT_FORMAT:
        state = state.get("model")
    if not isinstance(state, dict):
        raise InputError(f"{path}: holds no state dict")
    return state


def write_checkpoint(path: Path, state: dict) -> None:
    """Written atomically (``models.checkpoint.save_checkpoint``: in memory first, then renamed),
    so a full disk fails as a plain OSError naming the file and a killed write leaves a temporary."""
    save_checkpoint(state, path)
