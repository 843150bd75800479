"""Input errors, atomic outputs and image I/O shared by every command.

Every output is written under a temporary name in its final folder and renamed
when complete, so an interrupted run never leaves a half-written file under a
final name, and a rerun can treat "the final name exists" as "this part is done".
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np


class InputError(ValueError):
    """Bad user input (a file, an option, a value). Commands print it as one line and exit 2.

    The message should name the file (or option) and the problem, e.g.
    ``InputError("cubes/loc1/F.png: face is 256x200, faces must be square")``.
    """


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    On an exception the temporary file is removed and ``path`` is untouched. The
    temporary name keeps the final suffix (so writers that look at the extension,
    like OpenCV's imwrite, still work) and ends in ``.tmp`` before it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix if suffix is None else suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | os.PathLike, obj, indent: int | None = 2) -> None:
    write_text_atomic(path, json.dumps(obj, indent=indent, sort_keys=False) + "\n")


def read_json(path: str | os.PathLike):
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def read_image(path: str | os.PathLike, grayscale: bool = False) -> np.ndarray:
    """Read an 8-bit image as (H, W) or (H, W, 3) RGB uint8; InputError naming the file if it can't."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    flag = cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR
    img = cv2.imread(str(path), flag)
    if img is None:
        raise InputError(f"{path}: cannot decode image")
    if img.dtype != np.uint8:
        raise InputError(f"{path}: expected an 8-bit image, got {img.dtype}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def png_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """(width, height) from a PNG header without decoding; None if not a PNG."""
    import struct

    with open(path, "rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", head[16:24])


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of an image file (PNG: from the header; others: decoded)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    s = png_size(path)
    if s is not None:
        return s
    img = read_image(path, grayscale=True)
    return img.shape[1], img.shape[0]


def write_png_atomic(path: str | os.PathLike, image: np.ndarray, compression: int = 3) -> None:
    """Write (H, W) gray or (H, W, 3) RGB uint8 as PNG, atomically. Same input, same bytes."""
    import cv2

    img = image
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, compression])
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    write_bytes_atomic(path, buf.tobytes())


def truncate_metrics(path: Path, keep_until: int) -> None:
    """Drop rows after step ``keep_until`` (written by a run that died after its last checkpoint)."""
    if not path.exists():
        return
    rows = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    kept = [ln for ln in rows if json.loads(ln)["step"] <= keep_until]
    if len(kept) != len(rows) or keep_until == 0:
        with atomic_path(path) as tmp:
            tmp.write_text("".join(ln + "\n" for ln in kept) if keep_until else "", encoding="utf-8")
