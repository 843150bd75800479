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


#: PNG encoders (``mode`` of ``encode_png``/``write_png_atomic``). "level": zlib at the
#: given level with libpng's adaptive filter choice per row (what OpenCV does for an
#: explicit level; the encoder of every version before issue 13). "fast": zlib's
#: run-length strategy (Z_RLE) with the fast filters only (none, sub, up, chosen per row):
#: about 2.5x faster to write than level 3 at about the same size (bench/cubemap2fisheye.py
#: prints both); under Z_RLE the levels 1..9 give the same bytes and 0 stores. Either way
#: the same image and settings give the same bytes, and the decoded pixels are the image's.
PNG_MODES = ("level", "fast")


def png_params(compression: int = 3, mode: str = "level") -> list[int]:
    """``cv2.imencode`` parameters of a PNG encoder (see ``PNG_MODES``)."""
    import cv2

    if mode not in PNG_MODES:
        raise ValueError(f"PNG mode must be one of {', '.join(PNG_MODES)}, got {mode!r}")
    # the level first: OpenCV resets the strategy when it reads the level
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(compression)]
    if mode == "fast":
        params += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
        if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV >= 4.11; before, libpng's adaptive choice
            params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FAST_FILTERS]
    return params


def encode_png(image: np.ndarray, compression: int = 3, mode: str = "level") -> bytes:
    """(H, W) gray or (H, W, 3) RGB uint8 -> PNG bytes. Same input, same bytes.

    Releases the GIL while it encodes (``cv2.imencode``), so it can run in a thread."""
    import cv2

    img = image
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img, png_params(compression, mode))
    if not ok:
        raise OSError("PNG encoding failed")
    return buf.tobytes()


def write_png_atomic(path: str | os.PathLike, image: np.ndarray, compression: int = 3, mode: str = "level") -> None:
    """Write (H, W) gray or (H, W, 3) RGB uint8 as PNG, atomically. Same input, same bytes."""
    try:
        data = encode_png(image, compression, mode)
    except OSError as e:
        raise OSError(f"{path}: {e}") from None
    write_bytes_atomic(path, data)


def truncate_metrics(path: Path, keep_until: int) -> None:
    """Drop rows after step ``keep_until`` (written by a run that died after its last checkpoint)."""
    if not path.exists():
        return
    rows = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    kept = [ln for ln in rows if json.loads(ln)["step"] <= keep_until]
    if len(kept) != len(rows) or keep_until == 0:
        with atomic_path(path) as tmp:
            tmp.write_text("".join(ln + "\n" for ln in kept) if keep_until else "", encoding="utf-8")
