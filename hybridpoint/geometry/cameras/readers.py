"""Camera files: camera JSON (read and write), OCamCalib ``calib_results.txt`` and KITTI-360 /
camodocal MEI yaml; :func:`load_camera` recognises which by the file's content.

Every reader raises :class:`CameraError` naming the file and what is wrong with it;
the cameras it returns are checked by their model's constructor.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from ...io import read_json, write_json_atomic
from .base import CameraError, CameraModel, camera_from_dict
from .mei import Mei
from .ocam import OCam


def camera_from_json(text: str) -> CameraModel:
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise CameraError(f"camera JSON: not valid JSON ({e.msg} at line {e.lineno})") from None
    return camera_from_dict(d)


def save_camera(camera: CameraModel, path: str | Path) -> None:
    write_json_atomic(path, camera.to_dict())


_NUM = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def _numbers(path, header: str, lines: list[str]) -> list[float]:
    toks = " ".join(lines).split()
    bad = [t for t in toks if not _NUM.match(t)]
    if bad:
        raise CameraError(f"{path}: section '#{header}' holds a non-number {bad[0]!r}")
    return [float(t) for t in toks]


def read_ocam_calib(path: str | Path, width: int | None = None, height: int | None = None) -> OCam:
    """Read OCamCalib's ``calib_results.txt`` into an :class:`OCam` camera.

    Sections are found by their ``#`` headers (pol: "DIRECT mapping", invpol:
    "inverse mapping", "center", "affine", "image size"); others (e.g.
    pyomniunwarp's ROI and crop sections) are ignored. The polynomials start with
    their length. The image size comes from the file (height then width); where the
    file has none, ``width``/``height`` must be given; where both exist they must
    agree (use ``camera.resized`` for another size).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise CameraError(f"{path}: cannot read ({e.strerror})") from None
    sections: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("#"):
            current = s[1:].strip()
            sections[current] = []
        elif s:
            if current is None:
                raise CameraError(f"{path}: not an OCamCalib calib_results.txt (text before the first '#' header)")
            sections[current].append(s)

    def find(*keys, required=True):
        for h in sections:
            if all(k.lower() in h.lower() for k in keys):
                return h, _numbers(path, h, sections[h])
        if required:
            raise CameraError(
                f"{path}: no '#... {' '.join(keys)} ...' section (is this an OCamCalib calib_results.txt?)"
            )
        return None, None

    def poly(keys):
        h, v = find(*keys)
        n = int(v[0]) if v and v[0] == int(v[0]) else -1
        if n < 1 or len(v) != n + 1:
            raise CameraError(
                f"{path}: section '#{h}' must hold its length and then that many coefficients, got {len(v)} numbers"
            )
        return tuple(v[1:])

    pol, invpol = poly(("direct", "mapping")), poly(("inverse", "mapping"))
    h, centre = find("center")
    if len(centre) != 2:
        raise CameraError(f"{path}: section '#{h}' must hold 2 numbers (row, column), got {len(centre)}")
    h, aff = find("affine")
    if len(aff) != 3:
        raise CameraError(f"{path}: section '#{h}' must hold 3 numbers (c, d, e), got {len(aff)}")
    h, sz = find("image size", required=False)
    if sz is not None:
        if len(sz) != 2 or any(v != int(v) or v <= 0 for v in sz):
            raise CameraError(f"{path}: section '#{h}' must hold 2 positive integers (height, width), got {sz}")
        fh, fw = int(sz[0]), int(sz[1])
        if (width is not None and width != fw) or (height is not None and height != fh):
            raise CameraError(
                f"{path}: the file's image size is {fw}x{fh}, not {width}x{height} "
                "(use camera.resized for another size)"
            )
        width, height = fw, fh
    if width is None or height is None:
        raise CameraError(f"{path}: no image size section; pass width and height")
    try:
        return OCam(
            width=int(width),
            height=int(height),
            pol=pol,
            invpol=invpol,
            xc=centre[0],
            yc=centre[1],
            c=aff[0],
            d=aff[1],
            e=aff[2],
        )
    except CameraError as e:
        raise CameraError(f"{path}: {e}") from None


def _parse_opencv_yaml(path, text: str) -> dict:
    """The subset of OpenCV FileStorage YAML that camodocal writes: nested maps of scalars."""
    lines = text.splitlines()
    if not lines or not lines[0].startswith("%YAML"):
        raise CameraError(f"{path}: not an OpenCV YAML file (first line must be %YAML:1.0)")
    root: dict = {}
    stack = [(-1, root)]
    for no, line in enumerate(lines[1:], start=2):
        s = line.split("#", 1)[0].rstrip()
        if not s.strip() or s.strip() == "---":
            continue
        indent = len(s) - len(s.lstrip(" "))
        key, sep, value = s.strip().partition(":")
        if not sep or not key:
            raise CameraError(f"{path}: line {no}: expected 'key: value', got {line.strip()!r}")
        while stack[-1][0] >= indent:
            stack.pop()
        parent = stack[-1][1]
        value = value.strip()
        if not value:
            parent[key] = {}
            stack.append((indent, parent[key]))
        else:
            if value.startswith(("!!", "[", "{")):
                raise CameraError(f"{path}: line {no}: unsupported value {value!r}")
            parent[key] = float(value) if _NUM.match(value) else value.strip("\"'")
    return root


_MEI_KEYS = {
    None: ("image_width", "image_height", "mirror_parameters", "distortion_parameters", "projection_parameters"),
    "mirror_parameters": ("xi",),
    "distortion_parameters": ("k1", "k2", "p1", "p2"),
    "projection_parameters": ("gamma1", "gamma2", "u0", "v0"),
}


def read_kitti360_yaml(path: str | Path) -> Mei:
    """Read a KITTI-360 / camodocal MEI calibration (``image_02.yaml``) into :class:`Mei`.

    Expects ``model_type: MEI``, ``image_width``, ``image_height``,
    ``mirror_parameters: xi``, ``distortion_parameters: k1 k2 p1 p2`` and
    ``projection_parameters: gamma1 gamma2 u0 v0``; the first line is ``%YAML:1.0``
    (a ``---`` line after it is accepted).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise CameraError(f"{path}: cannot read ({e.strerror})") from None
    y = _parse_opencv_yaml(path, text)
    if str(y.get("model_type", "MEI")).upper() != "MEI":
        raise CameraError(f"{path}: model_type is {y['model_type']!r}, only MEI is supported")

    def get(section, key):
        v = (
            y.get(key)
            if section is None
            else (y.get(section) or {}).get(key)
            if isinstance(y.get(section, {}), dict)
            else None
        )
        if not isinstance(v, float):
            where = key if section is None else f"{section}.{key}"
            raise CameraError(f"{path}: missing or non-numeric {where}")
        return v

    w, h = get(None, "image_width"), get(None, "image_height")
    if w != int(w) or h != int(h):
        raise CameraError(f"{path}: image_width/image_height must be integers, got {w:g}, {h:g}")
    params = dict(xi=get("mirror_parameters", "xi"))
    params.update({k: get("distortion_parameters", k) for k in ("k1", "k2", "p1", "p2")})
    params.update({k: get("projection_parameters", k) for k in ("gamma1", "gamma2", "u0", "v0")})
    for section, keys in _MEI_KEYS.items():  # a key MEI does not have (k3, a typo) would be ignored
        where = y if section is None else y.get(section)
        if isinstance(where, dict):
            extra = sorted(set(where) - set(keys) - ({"model_type", "camera_name"} if section is None else set()))
            if extra:
                at = "" if section is None else f" in {section}"
                raise CameraError(
                    f"{path}: unknown key(s) {', '.join(extra)}{at} (an MEI calibration has {', '.join(keys)})"
                )
    try:
        return Mei(width=int(w), height=int(h), **params)
    except CameraError as e:
        raise CameraError(f"{path}: {e}") from None


def load_camera(path: str | Path, width: int | None = None, height: int | None = None) -> CameraModel:
    """Load a camera file, recognised by its content: camera JSON (``{``), KITTI-360 /
    OpenCV YAML (``%YAML``), or OCamCalib ``calib_results.txt`` (``#`` sections;
    ``width``/``height`` only for files without an image size section)."""
    path = Path(path)
    try:
        head = path.read_text(encoding="utf-8", errors="replace").lstrip()[:200]
    except OSError as e:
        raise CameraError(f"{path}: cannot read ({e.strerror or e})") from None
    if head.startswith("{"):
        try:
            return camera_from_dict(read_json(path))
        except CameraError as e:
            raise CameraError(f"{path}: {e}") from None
    if head.startswith("%YAML"):
        return read_kitti360_yaml(path)
    if head.startswith("#"):
        return read_ocam_calib(path, width, height)
    raise CameraError(
        f"{path}: not a camera file (expected camera JSON, a %YAML KITTI-360 file or OCamCalib calib_results.txt)"
    )
