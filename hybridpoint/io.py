"""Input errors, atomic outputs and image I/O shared by every command.

Every output is written under a temporary name in its final folder and renamed
when complete, so an interrupted run never leaves a half-written file under a
final name, and a rerun can treat "the final name exists" as "this part is done".
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import stat
import struct
import tempfile
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np


class InputError(ValueError):
    """Bad user input (a file, an option, a value). Commands print it as one line and exit 2.

    The message should name the file (or option) and the problem, e.g.
    ``InputError("cubes/loc1/F.png: face is 256x200, faces must be square")``.
    """


def os_error_line(e: OSError) -> str:
    """An OSError as one line, ``<file>: <reason>`` (what ``run_cli`` prints)."""
    reason = e.strerror or (str(e).strip().splitlines() or [type(e).__name__])[0]
    if e.errno and ("\n" in reason or len(reason) > 200):  # a C library's long report (HDF5)
        reason = os.strerror(e.errno)
    return f"{e.filename}: {reason}" if e.filename else reason


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    On an exception the temporary file is removed and ``path`` is untouched; an OSError
    that names no file (a write that failed: a full disk) is raised again naming ``path``. The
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
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.filename is None:  # a failed write (full disk) names no file: name the output
            raise OSError(e.errno, e.strerror or str(e), str(path)) from None
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# the temporaries' names, made by atomic_path above and parsed here (what an interrupted run leaves)


def temp_pattern(final: str | os.PathLike) -> re.Pattern:
    """The names ``atomic_path`` gives the temporaries of ``final``:
    ``.<stem>.<random>.tmp<suffix>`` (``random`` has no dot, so ``index.json``'s
    temporaries are told apart from ``index.part-0-of-4.json``'s)."""
    p = Path(final)
    return re.compile(rf"^\.{re.escape(p.stem)}\.[^./]+\.tmp{re.escape(p.suffix)}$")


def is_temp(path: str | os.PathLike) -> bool:
    """Whether a file name is one of ``atomic_path``'s temporaries (``.<stem>.<random>.tmp<suffix>``)."""
    return _TEMP.match(Path(path).name) is not None


_TEMP = re.compile(r"^\..+\.[^./]+\.tmp")


def remove_temps(folder: str | os.PathLike, finals=None) -> list[Path]:
    """Remove the temporaries of ``atomic_path`` in ``folder`` (not recursive): of the
    final names ``finals`` (file names), or all (``.*.tmp*``) when None. Returns them."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    pats = None if finals is None else [temp_pattern(f) for f in finals]
    gone = []
    for p in folder.glob(".*.tmp*"):
        if (pats is None and is_temp(p)) or (pats is not None and any(r.match(p.name) for r in pats)):
            p.unlink(missing_ok=True)
            gone.append(p)
    return gone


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


#: Images whose header claims more pixels than this are refused before decoding (a
#: "decompression bomb": a few bytes that would decode to gigabytes). 2^29: a 32768 x 16384
#: panorama (1.6 GB as RGB); the environment variable HYBRIDPOINT_MAX_IMAGE_PIXELS sets another.
MAX_IMAGE_PIXELS = 1 << 29

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # the last 12 bytes of every complete PNG
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def check_file(path: str | os.PathLike, what: str = "file") -> Path:
    """``path`` as a Path if it is a regular file (symlinks followed); InputError naming the
    problem otherwise: not found, a folder, a broken symlink or a symlink loop."""
    path = Path(path)
    try:
        st = os.stat(path)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise InputError(f"{path}: symlink loop (the link never reaches a file)") from None
        if path.is_symlink():
            raise InputError(f"{path}: broken symlink (to {os.readlink(path)})") from None
        raise InputError(f"{path}: {what} not found") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{path}: not a {what} (a folder or a device)")
    return path


def _refuse_pixels(path: Path, kind: str, w: int, h: int) -> None:
    if w < 1 or h < 1:
        raise InputError(f"{path}: {kind} header gives an empty image ({w}x{h})")
    limit = int(os.environ.get("HYBRIDPOINT_MAX_IMAGE_PIXELS") or MAX_IMAGE_PIXELS)
    if w * h > limit:
        raise InputError(
            f"{path}: {kind} header claims {w}x{h} pixels, more than the {limit} this reads "
            "(refused before decoding; HYBRIDPOINT_MAX_IMAGE_PIXELS raises the limit)"
        )


def _png_header(path: Path, head: bytes, tail: bytes) -> tuple[int, int]:
    """(width, height) of a PNG from its first 26 and last 12 bytes; InputError for what we don't read."""
    if len(head) < 26 or head[12:16] != b"IHDR":
        raise InputError(f"{path}: truncated PNG (no IHDR chunk)")
    w, h, depth, colour = struct.unpack(">IIBB", head[16:26])
    _refuse_pixels(path, "PNG", w, h)
    if depth == 16:
        raise InputError(f"{path}: 16-bit PNG; images must have 8 bits per channel (convert it)")
    if colour == 3:
        raise InputError(f"{path}: palette PNG; images must be 8-bit grayscale or RGB (convert it)")
    if colour in (4, 6):
        raise InputError(f"{path}: PNG with an alpha channel; images must be 8-bit grayscale or RGB (drop the alpha)")
    if tail != _PNG_IEND:
        raise InputError(f"{path}: truncated PNG (it does not end with an IEND chunk)")
    return w, h


def _png_chunks(path: Path, data: bytes) -> None:
    """InputError for a PNG whose chunks do not all reach IEND with correct CRCs."""
    pos = 8
    while pos + 12 <= len(data):
        n, kind = struct.unpack(">I4s", data[pos : pos + 8])
        end = pos + 12 + n
        if end > len(data):
            break
        if zlib.crc32(data[pos + 4 : end - 4]) != struct.unpack(">I", data[end - 4 : end])[0]:
            raise InputError(f"{path}: corrupt PNG (CRC error in its {kind.decode('latin-1')!r} chunk)")
        if kind == b"IEND":
            return
        pos = end
    raise InputError(f"{path}: truncated PNG (its chunks end before IEND)")


def _jpeg_header(path: Path, read) -> tuple[int, int]:
    """(width, height) of a JPEG from its first frame header; ``read(offset, n)`` gives bytes."""
    pos = 2
    while True:
        m = read(pos, 4)
        if len(m) < 4 or m[0] != 0xFF:
            raise InputError(f"{path}: truncated or corrupt JPEG (no frame header)")
        marker = m[1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        if marker in (0xD9, 0xDA):
            raise InputError(f"{path}: corrupt JPEG (no frame header before its image data)")
        if marker in _JPEG_SOF:
            sof = read(pos + 4, 6)
            if len(sof) < 6:
                raise InputError(f"{path}: truncated JPEG (in its frame header)")
            precision, h, w, components = struct.unpack(">BHHB", sof)
            _refuse_pixels(path, "JPEG", w, h)
            if precision != 8:
                raise InputError(f"{path}: {precision}-bit JPEG; images must have 8 bits per channel")
            if components == 4:
                raise InputError(f"{path}: CMYK JPEG (4 components); images must be grayscale or RGB (convert it)")
            if components not in (1, 3):
                raise InputError(f"{path}: JPEG with {components} components; images must be grayscale or RGB")
            return w, h
        pos += 2 + struct.unpack(">H", m[2:4])[0]


def _header_size(path: Path, read, size: int) -> tuple[int, int] | None:
    """(width, height) of a PNG or JPEG from its header (checked: see ``read_image``); None for
    other formats; InputError for an empty file or a .png/.jpg file that is not one."""
    if size == 0:
        raise InputError(f"{path}: empty file (0 bytes), not an image")
    head = read(0, 26)
    suffix = path.suffix.lower()
    if head.startswith(_PNG_SIGNATURE):
        return _png_header(path, head, read(max(size - 12, 0), 12))
    if head.startswith(b"\xff\xd8"):
        return _jpeg_header(path, read)
    if suffix == ".png":
        raise InputError(f"{path}: not a PNG image (it does not start with the PNG signature)")
    if suffix in (".jpg", ".jpeg"):
        raise InputError(f"{path}: not a JPEG image (it does not start with a JPEG marker)")
    return None


def read_image(path: str | os.PathLike, grayscale: bool = False) -> np.ndarray:
    """Read an 8-bit image as (H, W) or (H, W, 3) RGB uint8; InputError naming the file if it can't.

    Refused with one line, before decoding where the header tells: a missing file, a symlink
    loop, an empty or truncated file, a file that is not an image, more than
    ``MAX_IMAGE_PIXELS`` pixels, 16-bit samples, an alpha channel, a palette PNG, a CMYK
    JPEG. PNG chunks are CRC-checked, so a corrupt file is named here, not by the decoder.
    """
    import cv2  # off the start-up path: cv2 (every CLI imports io, through clikit)

    path = check_file(path)
    data = path.read_bytes()
    size = _header_size(path, lambda off, n: data[off : off + n], len(data))
    if size is not None and data.startswith(_PNG_SIGNATURE):
        _png_chunks(path, data)
    buf = np.frombuffer(data, dtype=np.uint8)
    if size is None:  # BMP, TIFF, WebP ...: what the file holds, before converting it
        raw = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise InputError(f"{path}: cannot decode image (not a PNG, JPEG, BMP, TIFF or WebP image?)")
        if raw.dtype != np.uint8:
            raise InputError(f"{path}: expected an 8-bit image, got {raw.dtype}")
        if raw.ndim == 3 and raw.shape[2] not in (1, 3):
            raise InputError(f"{path}: image with {raw.shape[2]} channels; images must be 8-bit grayscale or RGB")
    flag = cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR
    img = cv2.imdecode(buf, flag)
    if img is None:
        raise InputError(f"{path}: cannot decode image")
    if img.dtype != np.uint8:
        raise InputError(f"{path}: expected an 8-bit image, got {img.dtype}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def png_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """(width, height) from a PNG header without decoding; None if not a PNG."""
    with open(path, "rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", head[16:24])


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of an image file: PNG and JPEG from their headers, which are checked as
    ``read_image`` checks them (so a bad file is refused without decoding it); others decoded."""
    path = check_file(path)
    with open(path, "rb") as f:

        def read(off: int, n: int) -> bytes:
            f.seek(off)
            return f.read(n)

        s = _header_size(path, read, os.fstat(f.fileno()).st_size)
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
    import cv2  # off the start-up path: cv2 (every CLI imports io, through clikit)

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
    import cv2  # off the start-up path: cv2 (every CLI imports io, through clikit)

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
