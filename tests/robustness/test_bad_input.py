"""Corrupt and hostile input (issue 11, section 2): every command refuses it the same way.

Each case of ``CASES`` runs one command as a subprocess (``python -m <cli module>``, so the
exit code and stderr are the real ones) on a copy of the small valid inputs of
``conftest.robust_base``, with one thing broken. The expectation is the same for all:

- exit code 2;
- stderr is ONE line (besides click's ``Usage:``/``Try`` lines for usage errors), without a
  traceback, and that line names the file (``name``, a regex) and the problem (``problem``,
  a case-insensitive regex), matched with the work folder, the fixtures and data/ written as
  ``W``, ``B`` and ``D`` (the work folder's own name holds the case id);
- nothing written: every file under the case's work folder is as it was before the command
  (no new file, no partial shard, no temporary file; new empty folders are allowed), except
  the files a case lists in ``allow_new``;
- for the pickles that would run code: their marker file does not exist afterwards.

Modes (``mode``):

- ``readonly``: the output lies in a folder of mode 0o555. As root (who writes anywhere) the
  command runs under ``setpriv --bounding-set=-dac_override,-dac_read_search``, which makes
  root obey the permission bits; skipped where that is impossible.
- ``tmpfs``: a disk that fills mid-write, for real: the output folder is a tmpfs of ``limit``
  bytes, mounted in a user + mount namespace (``unshare -rm``, no privileges needed where
  unprivileged user namespaces are enabled); skipped where mounting fails.
- ``fsize``: a write error injected without privileges: ``RLIMIT_FSIZE`` = ``limit`` bytes and
  SIGXFSZ ignored, so the write that passes the limit fails with EFBIG ("File too large"),
  in Python and in C libraries (HDF5, libpng, torch's zip writer) alike.
- ``aslimit``: ``RLIMIT_AS`` = 1 GiB, so an image that were decoded instead of refused from
  its header (the 30000x30000 PNG: 2.7 GB) could not be.

``make test`` runs the first case of each group (the id's first word: shard, index, label,
ckpt, cfg, cam, face, write, out, ...), each kind of bad input once; ``make soak`` (which CI
runs too) runs every case.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import resource
import shlex
import shutil
import signal
import struct
import subprocess
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from robustness.commands import DATA, cli_env, python_argv

Step = Callable[[Path, Path], None]  # (base, work) -> None


# -- preparation steps ------------------------------------------------------------------------


def cp(*names: str) -> Step:
    """Copy base/NAME (file or folder, symlinks kept) to work/NAME."""

    def step(b: Path, w: Path) -> None:
        for n in names:
            src, dst = b / n, w / n
            dst.parent.mkdir(parents=True, exist_ok=True)
            if src.is_dir():
                shutil.copytree(src, dst, symlinks=True)
            else:
                shutil.copy2(src, dst)

    return step


def cut(rel: str, frac: float = 0.5) -> Step:
    def step(b: Path, w: Path) -> None:
        p = w / rel
        data = p.read_bytes()
        p.write_bytes(data[: int(len(data) * frac)])

    return step


def flip(rel: str, dataset: str | None = None) -> Step:
    """Flip one bit: in the middle of the file, or in the middle of chunk 0 of an HDF5 dataset."""

    def step(b: Path, w: Path) -> None:
        p = w / rel
        if dataset is None:
            off = p.stat().st_size // 2
        else:
            import h5py

            with h5py.File(p, "r") as f:
                info = f[dataset].id.get_chunk_info(0)
            off = info.byte_offset + info.size // 2
        data = bytearray(p.read_bytes())
        data[off] ^= 0x10
        p.write_bytes(bytes(data))

    return step


def swap(a: str, c: str) -> Step:
    def step(b: Path, w: Path) -> None:
        tmp = w / (a + ".swap")
        os.replace(w / a, tmp)
        os.replace(w / c, w / a)
        os.replace(tmp, w / c)

    return step


def rm(rel: str) -> Step:
    def step(b: Path, w: Path) -> None:
        (w / rel).unlink()

    return step


def put(rel: str, data: bytes | str | Callable[[Path, Path], bytes]) -> Step:
    def step(b: Path, w: Path) -> None:
        p = w / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        v = data(b, w) if callable(data) else data
        p.write_bytes(v.encode() if isinstance(v, str) else v)

    return step


def edit_json(rel: str, fn: Callable[[dict], None]) -> Step:
    def step(b: Path, w: Path) -> None:
        p = w / rel
        d = json.loads(p.read_text())
        fn(d)
        p.write_text(json.dumps(d, indent=2, allow_nan=True))

    return step


def edit_jsonl(rel: str, fn: Callable[[dict], None]) -> Step:
    def step(b: Path, w: Path) -> None:
        p = w / rel
        rows = [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
        fn(rows[0])
        p.write_text("".join(json.dumps(r) + "\n" for r in rows))

    return step


def edit_text(rel: str, fn: Callable[[str], str]) -> Step:
    def step(b: Path, w: Path) -> None:
        p = w / rel
        p.write_text(fn(p.read_text()))

    return step


def symlink(rel: str, target: str) -> Step:
    """work/REL becomes a symlink to TARGET (relative to REL's folder)."""

    def step(b: Path, w: Path) -> None:
        p = w / rel
        if p.exists() or p.is_symlink():
            p.unlink()
        p.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(target, p)

    return step


def mkdir(rel: str, mode: int = 0o755) -> Step:
    def step(b: Path, w: Path) -> None:
        (w / rel).mkdir(parents=True, exist_ok=True)
        os.chmod(w / rel, mode)

    return step


def image(rel: str, kind: str, src: str | None = None) -> Step:
    """Write work/REL as a variant of base/SRC (default: REL): resized, 16-bit, alpha, palette, CMYK JPEG."""

    def step(b: Path, w: Path) -> None:
        import cv2
        import numpy as np

        img = cv2.imread(str(b / (src or rel)), cv2.IMREAD_COLOR)
        out = w / rel
        out.parent.mkdir(parents=True, exist_ok=True)
        if kind.startswith("size="):
            ww, hh = (int(v) for v in kind[5:].split("x"))
            cv2.imwrite(str(out), cv2.resize(img, (ww, hh), interpolation=cv2.INTER_AREA))
        elif kind == "16bit":
            cv2.imwrite(str(out), img.astype(np.uint16) * 257)
        elif kind == "alpha":
            cv2.imwrite(str(out), np.dstack([img, np.full(img.shape[:2], 200, np.uint8)]))
        elif kind in ("palette", "cmyk"):
            from PIL import Image

            pil = Image.fromarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
            if kind == "palette":
                pil.convert("P", palette=Image.Palette.ADAPTIVE, colors=64).save(out, format="PNG")
            else:
                pil.convert("CMYK").save(out, format="JPEG", quality=90)
        else:
            raise ValueError(kind)

    return step


def png_header_only(width: int, height: int) -> bytes:
    """A valid PNG signature and IHDR chunk (8-bit RGB) claiming width x height, nothing else."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))


class _RunsCode:
    """Unpickling this calls exec(), which creates the marker file: what weights_only must prevent."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').close()",))


MARKER = "PWNED"  # the file a malicious pickle creates, relative to the work folder


def evil_pickle(kind: str = "zip") -> Callable[[Path, Path], bytes]:
    """A checkpoint-looking file whose unpickling runs code: torch's zip format or a bare pickle."""

    def make(b: Path, w: Path) -> bytes:
        payload = _RunsCode(w / MARKER)
        if kind == "pickle":
            return pickle.dumps(payload)
        import io

        import torch

        buf = io.BytesIO()
        torch.save({"format": "hybridpoint-checkpoint", "version": 1, "model": {}, "x": payload}, buf)
        return buf.getvalue()

    return make


def state_dict_only(b: Path, w: Path) -> bytes:
    import io

    import torch

    buf = io.BytesIO()
    torch.save({"conv.weight": torch.zeros(2, 2)}, buf)
    return buf.getvalue()


def digest_fix(set_rel: str, shard: str) -> Step:
    """Make index.json agree with SHARD's current bytes and sha256 (an index that lies consistently)."""

    def step(b: Path, w: Path) -> None:
        import hashlib

        p = w / set_rel / shard
        data = p.read_bytes()
        idx_path = w / set_rel / "index.json"
        idx = json.loads(idx_path.read_text())
        for e in idx["shards"]:
            if e["name"] == shard:
                e["bytes"], e["sha256"] = len(data), hashlib.sha256(data).hexdigest()
        idx_path.write_text(json.dumps(idx, indent=2))

    return step


def replace_from(rel: str, src_rel: str) -> Step:
    def step(b: Path, w: Path) -> None:
        shutil.copy2(b / src_rel, w / rel)

    return step


def set_key(path: list, value) -> Callable[[dict], None]:
    def fn(d: dict) -> None:
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value

    return fn


def del_key(key: str) -> Callable[[dict], None]:
    def fn(d: dict) -> None:
        del d[key]

    return fn


def cam_json(**over) -> Callable[[Path, Path], bytes]:
    def make(b: Path, w: Path) -> bytes:
        d = json.loads((b / "cam" / "camera.json").read_text())
        d.update(over)
        for k, v in list(d.items()):
            if v is None:
                del d[k]
        return json.dumps(d, allow_nan=True).encode()

    return make


# -- the commands (templates: {W} work folder, {B} base fixtures, {D} the repository's data/) -----

EVAL = "hybrid-eval {W}/hy --methods sift --out {W}/out --figures 0"
JOINT = (
    "hybrid-train --shards {W}/hy --labels {W}/hy/labels/l --stage joint --model tiny --steps 1 --batch-size 1 "
    "--workers 0 --out {W}/run"
)
DETECTOR = "hybrid-train --shards {W}/sh --labels '' --model tiny --steps 1 --batch-size 2 --workers 0 --out {W}/run"
LABEL = "hybrid-train label {W}/hy --checkpoint {B}/det/checkpoint.pt --num-homographies 2 --name x"
CUBE = "hybrid-datagen cubemap2fisheye {W}/cubes {W}/fe --layout faces --size 64"
CUBE_CAM = "hybrid-datagen cubemap2fisheye {B}/cubes {W}/fe --layout faces --camera {W}/%s"
SP = "hybrid-datagen sample-perspectives {W}/fe {W}/out --k 2 --size 32 --samples-per-shard 1"
PAIRS = "hybrid-datagen pack-pairs {W}/pairs/pairs.jsonl {W}/out"
K360 = "hybrid-datagen kitti360 {W}/k360 {W}/out --cameras image_02 --perspective ''"
G2D = "hybrid-datagen cubemap2fisheye {W}/g2d {W}/fe --layout g2d --size 64"
MATCH = "hybrid-match {FE} {PE} --camera {CAM} --method sift --out {W}/out"
MATCH_OURS = (
    "hybrid-match {D}/examples/fisheye.png {D}/examples/perspective.png --camera {D}/examples/camera.json "
    "--checkpoint {W}/%s --threads 1 --out {W}/out"
)


def match(fe="{D}/examples/fisheye.png", pe="{D}/examples/perspective.png", cam="{D}/examples/camera.json") -> str:
    return MATCH.replace("{FE}", fe).replace("{PE}", pe).replace("{CAM}", cam)


@dataclass(frozen=True)
class Case:
    id: str
    category: str
    cmd: str  # the command line (template)
    bad: str  # what is broken
    name: str  # regex: the one line names this file (or option)
    problem: str  # regex (case-insensitive): ... and says this
    prep: tuple[Step, ...] = ()
    mode: str | None = None  # None, "readonly", "tmpfs", "fsize", "aslimit"
    limit: int = 0  # bytes, for tmpfs / fsize
    allow_new: tuple[str, ...] = ()  # files (relative to the work folder) the command may leave
    marker: bool = False  # a pickle that would create MARKER
    xfail: str | None = None


SHARD0 = r"shard-00000\.h5"
SHARD01 = r"shard-0000[01]\.h5"
YAML = "k360/calibration/image_02.yaml"
POSES = "g2d/6dpose_list.txt"
GOOD_POSE = "0 1.0 2.0 3.0 0.0 0.0 45.0\n"

CASES: list[Case] = [
    # -- shard sets ------------------------------------------------------------------------------------
    Case("shard-truncated", "shards", EVAL, "shard-00000.h5 cut to half its length", SHARD0,
         r"truncat|size|bytes|sha256|corrupt", (cp("hy"), cut("hy/shard-00000.h5"))),
    Case("shard-bitflip", "shards", EVAL, "one bit flipped in the middle of shard-00000.h5", SHARD0,
         r"sha256|digest|corrupt", (cp("hy"), flip("hy/shard-00000.h5"))),
    Case("shards-swapped", "shards", EVAL, "shard-00000.h5 and shard-00001.h5 swapped", SHARD01,
         r"sha256|digest|corrupt|replaced", (cp("hy"), swap("hy/shard-00000.h5", "hy/shard-00001.h5"))),
    Case("shard-missing", "shards", EVAL, "shard-00001.h5 deleted", r"shard-00001\.h5", r"missing|not found",
         (cp("hy"), rm("hy/shard-00001.h5"))),
    Case("shard-not-hdf5", "shards", EVAL, "shard-00000.h5 replaced by junk, index digest updated to match", SHARD0,
         r"HDF5|not a .*shard|cannot|unreadable",
         (cp("hy"), put("hy/shard-00000.h5", b"\x00junk" * 4000), digest_fix("hy", "shard-00000.h5"))),
    Case("shard-other-kind", "shards", EVAL,
         "shard-00000.h5 replaced by a shapes shard, index digest updated to match", SHARD0, r"kind|shapes",
         (cp("hy"), replace_from("hy/shard-00000.h5", "sh/shard-00000.h5"), digest_fix("hy", "shard-00000.h5"))),
    Case("index-total-count", "index.json", EVAL, "index.json count 3, its shards hold 2", r"index\.json",
         r"count", (cp("hy"), edit_json("hy/index.json", set_key(["count"], 3)))),
    Case("index-shard-count", "index.json", EVAL,
         "index.json says shard-00000.h5 holds 2 samples (total 3, consistent), the file holds 1",
         SHARD0 + r"|index\.json", r"count|samples", (cp("hy"), edit_json("hy/index.json", set_key(["count"], 3)),
                                                       edit_json("hy/index.json", set_key(["shards", 0, "count"], 2)))),
    Case("index-digest", "index.json", EVAL, "index.json sha256 of shard-00000.h5 replaced", SHARD0,
         r"sha256|digest", (cp("hy"), edit_json("hy/index.json", set_key(["shards", 0, "sha256"], "ab" * 32)))),
    Case("index-bytes", "index.json", EVAL, "index.json bytes of shard-00000.h5 off by one", SHARD0,
         r"bytes|size|truncat", (cp("hy"), edit_json("hy/index.json", lambda d: d["shards"][0].update(
             bytes=d["shards"][0]["bytes"] + 1)))),
    Case("index-kind", "index.json", LABEL, "index.json of a hybrid set says kind 'images' (label accepts both)",
         SHARD0 + r"|index\.json", r"kind|hybrid", (cp("hy"), edit_json("hy/index.json", set_key(["kind"], "images")))),
    Case("index-version", "index.json", EVAL, "index.json version 2", r"index\.json", r"version",
         (cp("hy"), edit_json("hy/index.json", set_key(["version"], 2)))),
    Case("index-not-json", "index.json", EVAL, "index.json cut to 100 bytes", r"index\.json", r"JSON",
         (cp("hy"), cut("hy/index.json", 0.05))),
    Case("index-missing", "index.json", EVAL, "index.json deleted (an incomplete set)", r"index\.json",
         r"missing|incomplete|not found", (cp("hy"), rm("hy/index.json"))),
    # -- label folders (hybrid-train --labels) ---------------------------------------------------------
    Case("label-truncated", "labels", JOINT, "labels/l/shard-00000.h5 cut to half", r"labels/l/shard-00000\.h5",
         r"HDF5|truncat|read|corrupt", (cp("hy"), cut("hy/labels/l/shard-00000.h5"))),
    Case("label-bitflip", "labels", JOINT, "one bit flipped inside the first compressed chunk of a label file",
         r"labels/l/shard-00000\.h5", r"corrupt|read|HDF5|checksum|decompress",
         (cp("hy"), flip("hy/labels/l/shard-00000.h5", "perspective/keypoints"))),
    Case("labels-swapped", "labels", JOINT, "the two label files swapped", r"labels/l/" + SHARD01,
         r"sha256|made for|another|belong", (cp("hy"), swap("hy/labels/l/shard-00000.h5",
                                                            "hy/labels/l/shard-00001.h5"))),
    Case("labels-other-set", "labels", JOINT.replace("{W}/hy/labels/l", "{W}/hy2/labels/l"),
         "--labels: the label folder of another set (same shard names)", r"labels/l/" + SHARD01,
         r"sha256|made for|another|belong", (cp("hy"), cp("hy2"))),
    Case("label-missing", "labels", JOINT, "labels/l/shard-00001.h5 deleted", r"labels/l/shard-00001\.h5",
         r"missing|not found", (cp("hy"), rm("hy/labels/l/shard-00001.h5"))),
    Case("label-not-hdf5", "labels", JOINT, "labels/l/shard-00000.h5 is a text file", r"labels/l/shard-00000\.h5",
         r"HDF5|not a|read", (cp("hy"), put("hy/labels/l/shard-00000.h5", "not a label file\n"))),
    # -- images ------------------------------------------------------------------------------------------
    Case("face-empty", "images", CUBE, "cube face F.png is empty (0 bytes)", r"F\.png",
         r"empty|decode|not an image|0 bytes", (cp("cubes"), put("cubes/hall/F.png", b""))),
    Case("face-truncated", "images", CUBE, "cube face F.png cut to 60 %", r"F\.png",
         r"truncat|decode|corrupt|incomplete", (cp("cubes"), cut("cubes/hall/F.png", 0.6))),
    Case("faces-unequal", "images", CUBE, "cube face F.png is 128x128, the others 256x256", r"F\.png|hall",
         r"128|size", (cp("cubes"), image("cubes/hall/F.png", "size=128x128"))),
    Case("face-not-square", "images", CUBE, "cube face F.png is 256x200", r"F\.png|hall", r"square|256x200|size",
         (cp("cubes"), image("cubes/hall/F.png", "size=256x200"))),
    Case("face-16bit", "images", CUBE, "cube face F.png is a 16-bit RGB PNG", r"F\.png", r"16",
         (cp("cubes"), image("cubes/hall/F.png", "16bit"))),
    Case("face-alpha", "images", CUBE, "cube face F.png has an alpha channel (RGBA)", r"F\.png",
         r"alpha|RGBA|channel", (cp("cubes"), image("cubes/hall/F.png", "alpha"))),
    Case("face-palette", "images", CUBE, "cube face F.png is a palette PNG", r"F\.png", r"palette",
         (cp("cubes"), image("cubes/hall/F.png", "palette"))),
    Case("face-cmyk-jpeg", "images", CUBE, "cube face F is a CMYK JPEG (F.jpg)", r"F\.jpg", r"CMYK",
         (cp("cubes"), rm("cubes/hall/F.png"), image("cubes/hall/F.jpg", "cmyk", src="cubes/hall/F.png"))),
    Case("face-bomb", "images", CUBE, "cube face F.png: a PNG header + IHDR claiming 30000x30000 (run with 1 GiB of "
         "address space: decoding it would need 2.7 GB)", r"F\.png", r"30000",
         (cp("cubes"), put("cubes/hall/F.png", png_header_only(30000, 30000))), mode="aslimit"),
    Case("face-not-image", "images", CUBE, "cube face F.png holds text", r"F\.png",
         r"decode|not an? (PNG |JPEG )?image|format",
         (cp("cubes"), put("cubes/hall/F.png", "this is not an image\n" * 20))),
    Case("pairs-fisheye-wrong-size", "images", PAIRS, "pairs: fisheye.png is 200x200, its camera says 320x320",
         r"fisheye\.png|pairs\.jsonl", r"200|size", (cp("pairs"), image("pairs/fisheye.png", "size=200x200"))),
    Case("match-fisheye-empty", "images", match(fe="{W}/fe.png"), "hybrid-match: the fisheye image is empty",
         r"fe\.png", r"empty|decode|not an image|0 bytes", (put("fe.png", b""),)),
    Case("match-fisheye-wrong-size", "images", match(fe="{W}/fe.png"),
         "hybrid-match: fisheye image 200x200, --camera says 320x320", r"fe\.png|camera\.json", r"200|size",
         (image("fe.png", "size=200x200", src="pairs/fisheye.png"),)),
    Case("match-perspective-cmyk", "images", match(pe="{W}/pe.jpg"), "hybrid-match: the perspective image is a CMYK "
         "JPEG", r"pe\.jpg", r"CMYK", (image("pe.jpg", "cmyk", src="pairs/perspective.png"),)),
    # -- symlink loops -------------------------------------------------------------------------------
    Case("loop-pack-images", "symlinks", "hybrid-datagen pack-images {W}/photos {W}/out --size 32",
         "photos/sub/loop -> .. (a cycle in the input tree)", r"loop", r"loop|cycle|symlink",
         (cp("photos"), symlink("photos/sub/loop", ".."))),
    Case("loop-cube-face", "symlinks", CUBE, "cube face F.png is a symlink to itself", r"F\.png",
         r"loop|symlink", (cp("cubes"), symlink("cubes/hall/F.png", "F.png"))),
    Case("loop-fisheye-image", "symlinks", SP, "fisheye folder: images/hall_000.png is a symlink to itself",
         r"hall_000\.png", r"loop|symlink", (cp("fe"), symlink("fe/images/hall_000.png", "hall_000.png"))),
    # -- G2D pose lists ----------------------------------------------------------------------------------
    Case("g2d-short-line", "g2d", G2D, "6dpose_list.txt line 2 has 6 fields", r"6dpose_list\.txt:2",
         r"expected|fields", (cp("g2d"), put(POSES, GOOD_POSE + "1 1.0 2.0 3.0 0.0 90.0\n"))),
    Case("g2d-nan", "g2d", G2D, "6dpose_list.txt line 2 has a NaN coordinate", r"6dpose_list\.txt:2",
         r"expected|nan|finite", (cp("g2d"), put(POSES, GOOD_POSE + "1 1.0 nan 3.0 0.0 0.0 135.0\n"))),
    # -- camera files ------------------------------------------------------------------------------------
    Case("cam-missing-key", "cameras", CUBE_CAM % "c.json", "camera JSON without fx", r"c\.json", r"missing.*fx",
         (put("c.json", cam_json(fx=None)),)),
    Case("cam-nan", "cameras", CUBE_CAM % "c.json", "camera JSON fx = NaN", r"c\.json", r"finite|nan",
         (put("c.json", cam_json(fx=float("nan"))),)),
    Case("cam-inf", "cameras", CUBE_CAM % "c.json", "camera JSON fov_deg = Infinity", r"c\.json", r"finite|inf",
         (put("c.json", cam_json(fov_deg=float("inf"))),)),
    Case("cam-fov-beyond-model", "cameras", CUBE_CAM % "c.json", "equidistant camera with fov_deg 400 (model: <= 360)",
         r"c\.json", r"fov", (put("c.json", cam_json(fov_deg=400.0)),)),
    Case("cam-negative-focal", "cameras", match(cam="{W}/c.json"), "hybrid-match --camera: fx = -160 (the example "
         "camera)", r"c\.json", r"focal|positive",
         (put("c.json", lambda b, w: json.dumps({**json.loads((DATA / "examples/camera.json").read_text()),
                                                  "fx": -160.0})),)),
    Case("cam-kb-non-monotonic", "cameras", CUBE_CAM % "c.json",
         "kannala_brandt k1 = -0.5, fov 185: theta_d stops increasing at 47 degrees", r"c\.json", r"monoton",
         (put("c.json", cam_json(model="kannala_brandt", k1=-0.5, k2=0.0, k3=0.0, k4=0.0)),)),
    Case("cam-ocam-non-monotonic", "cameras", CUBE_CAM % "cam/calib_results.txt",
         "calib_results.txt: pol a2 = -0.05, theta(rho) turns back 73 px from the centre of a 1300x1080 image",
         r"calib_results\.txt", r"monoton|invert|polynomial",
         (cp("cam"), edit_text("cam/calib_results.txt",
                               lambda t: t.replace("1.220001e-03 -5.781730e-07 2.003631e-09", "-5.0e-02 0 0"))),
         ),
    Case("cam-ocam-missing-section", "cameras", CUBE_CAM % "cam/calib_results.txt",
         "calib_results.txt without its '#center' section", r"calib_results\.txt", r"center|section",
         (cp("cam"), edit_text("cam/calib_results.txt", lambda t: t.replace("#center", "#centre-removed")
                               .replace("545.872616 674.318875", "")))),
    Case("fisheye-folder-camera-nan", "cameras", SP, "fisheye folder: camera.json cx = NaN", r"camera\.json",
         r"finite|nan", (cp("fe"), edit_json("fe/camera.json", set_key(["cx"], float("nan"))))),
    Case("k360-no-yaml-line", "cameras", K360, "image_02.yaml without its %YAML:1.0 line", r"image_02\.yaml",
         r"%YAML", (cp("k360"), edit_text(YAML, lambda t: t.split("\n", 1)[1]))),
    Case("k360-extra-keys", "cameras", K360, "image_02.yaml with an extra distortion key k3 (not part of MEI)",
         r"image_02\.yaml", r"k3|unknown|extra|unexpected",
         (cp("k360"), edit_text(YAML, lambda t: t.replace("   p2:", "   k3: 1.0e-01\n   p2:")))),
    Case("k360-wrong-type", "cameras", K360, "image_02.yaml model_type KANNALA_BRANDT", r"image_02\.yaml",
         r"model_type|MEI", (cp("k360"), edit_text(YAML, lambda t: t.replace("model_type: MEI",
                                                                              "model_type: KANNALA_BRANDT")))),
    Case("k360-missing-key", "cameras", K360, "image_02.yaml without mirror_parameters.xi", r"image_02\.yaml",
         r"xi", (cp("k360"), edit_text(YAML, lambda t: re.sub(r"\n\s+xi: [^\n]*", "", t)))),
    # -- configs -----------------------------------------------------------------------------------------
    Case("cfg-unknown-key", "configs", SP + " --config {W}/c.toml", "[homography] trans_z (no such key)",
         r"c\.toml", r"unknown.*trans_z", (cp("fe"), put("c.toml", "[homography]\ntrans_z = [0.0, 1.0]\n"))),
    Case("cfg-unknown-key-cubemap", "configs", CUBE.replace("{W}/cubes", "{B}/cubes") + " --config {W}/c.toml",
         "cubemap2fisheye config with 'fvo' (typo of fov)", r"c\.toml", r"unknown.*fvo",
         (put("c.toml", "fvo = 185.0\n"),)),
    Case("cfg-wrong-type", "configs", DETECTOR + " --config {W}/c.toml", "[optim] lr = \"fast\"", r"c\.toml",
         r"lr.*number|number.*lr", (cp("sh"), put("c.toml", '[optim]\nlr = "fast"\n'))),
    Case("cfg-wrong-type-eval", "configs", EVAL + " --config {W}/c.json", "hybrid-eval config max_fisheye \"many\"",
         r"c\.json", r"max_fisheye.*integer", (cp("hy"), put("c.json", '{"max_fisheye": "many"}'))),
    Case("cfg-k-zero", "configs", SP.replace("--k 2", "--k 0"), "--k 0 (K = 0 views per image)", r"--k",
         r">= ?1|positive|at least", (cp("fe"),)),
    Case("cfg-k-zero-file", "configs", SP.replace("--k 2 ", "") + " --config {W}/c.toml", "config file k = 0",
         r"c\.toml", r"\bk\b.*(>= ?1|positive|at least)", (cp("fe"), put("c.toml", "k = 0\n"))),
    Case("cfg-homographies-zero", "configs", LABEL.replace("--num-homographies 2", "--num-homographies 0"),
         "hybrid-train label --num-homographies 0", r"homograph", r">= ?1|positive|at least", (cp("hy"),)),
    Case("cfg-size-not-multiple-of-8", "configs", DETECTOR.replace("{W}/sh", "{W}/sh36"),
         "training a tiny model (stride 8) on 36x36 images", r"sh36|36x36", r"multiple",
         (cp("sh36"),)),
    Case("cfg-size-too-small", "configs", SP.replace("--size 32", "--size 1"), "sample-perspectives --size 1",
         r"--size", r">= ?2|at least|too small", (cp("fe"),)),
    # -- checkpoints ---------------------------------------------------------------------------------------
    Case("ckpt-not-a-checkpoint", "checkpoints", MATCH_OURS % "x.pt", "hybrid-match --checkpoint: a text file",
         r"x\.pt", r"checkpoint", (put("x.pt", "not a checkpoint\n"),)),
    Case("ckpt-truncated", "checkpoints", EVAL.replace("sift", "ours") + " --checkpoint {W}/t.pt --threads 1",
         "hybrid-eval --checkpoint: the detector checkpoint cut to half", r"t\.pt", r"checkpoint|truncat|read",
         (cp("hy"), put("t.pt", lambda b, w: (b / "det/checkpoint.pt").read_bytes()[:1_000_000]))),
    Case("ckpt-state-dict-only", "checkpoints", LABEL.replace("{B}/det/checkpoint.pt", "{W}/sd.pt"),
         "hybrid-train label --checkpoint: a bare torch state dict", r"sd\.pt", r"not a hybridpoint checkpoint|format",
         (cp("hy"), put("sd.pt", state_dict_only))),
    Case("ckpt-pickle-match", "checkpoints", MATCH_OURS % "evil.pt",
         "hybrid-match --checkpoint: a torch checkpoint whose pickle calls exec()", r"evil\.pt", r"checkpoint|pickl",
         (put("evil.pt", evil_pickle()),), marker=True),
    Case("ckpt-pickle-init", "checkpoints", DETECTOR + " --init {W}/evil.pt",
         "hybrid-train --init: a bare pickle that calls exec()", r"evil\.pt", r"checkpoint|pickl",
         (cp("sh"), put("evil.pt", evil_pickle("pickle"))), marker=True),
    Case("ckpt-pickle-resume", "checkpoints", "hybrid-train --out {W}/run --resume --steps 2 --workers 0",
         "hybrid-train --resume: run/checkpoint.pt replaced by a pickle that calls exec()", r"checkpoint\.pt",
         r"checkpoint|pickl", (mkdir("run"), replace_from("run/config.json", "det/config.json"),
                               put("run/checkpoint.pt", evil_pickle())), marker=True),
    Case("ckpt-pickle-eval", "checkpoints", EVAL.replace("sift", "mine={W}/evil.pt") + " --threads 1",
         "hybrid-eval --methods LABEL=CHECKPOINT: a pickle that calls exec()", r"evil\.pt", r"checkpoint|pickl",
         (cp("hy"), put("evil.pt", evil_pickle())), marker=True),
    Case("ckpt-other-preset", "checkpoints", "hybrid-train --out {W}/run --resume --steps 2 --workers 0",
         "hybrid-train --resume: run/config.json says model 'small', its checkpoint.pt is a 'tiny' network",
         r"checkpoint\.pt", r"preset|tiny|small|architecture|match",
         (mkdir("run"), replace_from("run/checkpoint.pt", "det/checkpoint.pt"),
          replace_from("run/config.json", "det/config.json"),
          edit_json("run/config.json", set_key(["model"], "small")))),
    Case("ckpt-finetune-wrong-family", "checkpoints",
         "hybrid-train finetune --shards {W}/hy --init {B}/det/checkpoint.pt --steps 1 --threads 1 --out {W}/run",
         "hybrid-train finetune --init: a HybridPointNet (not ALIKED) checkpoint", r"checkpoint\.pt",
         r"aliked|family", (cp("hy"),)),
    # -- pairs.jsonl (pack-pairs) ----------------------------------------------------------------------------
    Case("pairs-missing-key", "pairs", PAIRS, "pairs.jsonl line 1 without 'K'", r"pairs\.jsonl:1", r"missing.*K",
         (cp("pairs"), edit_jsonl("pairs/pairs.jsonl", del_key("K")))),
    Case("pairs-not-rotation", "pairs", PAIRS, "R_persp_from_fisheye = diag(1, 2, 1)", r"pairs\.jsonl:1",
         r"rotation", (cp("pairs"), edit_jsonl("pairs/pairs.jsonl", set_key(
             ["R_persp_from_fisheye"], [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]])))),
    Case("pairs-image-escapes", "pairs", PAIRS, "fisheye '../outside.png' (exists, outside the set folder)",
         r"pairs\.jsonl:1", r"outside|escape|\.\./", (cp("pairs"), replace_from("outside.png", "pairs/fisheye.png"),
                                                      edit_jsonl("pairs/pairs.jsonl", set_key(["fisheye"],
                                                                                               "../outside.png")))),
    Case("pairs-camera-escapes", "pairs", PAIRS, "fisheye_camera '../cam.json' (exists, outside the set folder)",
         r"pairs\.jsonl:1", r"outside|escape|\.\./", (cp("pairs"), replace_from("cam.json", "pairs/camera.json"),
                                                      edit_jsonl("pairs/pairs.jsonl", set_key(["fisheye_camera"],
                                                                                               "../cam.json")))),
    Case("pairs-image-missing", "pairs", PAIRS, "perspective 'nope.png' does not exist", r"nope\.png",
         r"not found|missing|does not exist", (cp("pairs"), edit_jsonl("pairs/pairs.jsonl", set_key(["perspective"],
                                                                                                    "nope.png")))),
    Case("pairs-not-json", "pairs", PAIRS, "pairs.jsonl line 1 is '{\"id\": '", r"pairs\.jsonl:1", r"JSON",
         (cp("pairs"), put("pairs/pairs.jsonl", '{"id": \n'))),
    # -- outputs: read-only folder, full disk, write errors -------------------------------------------------------
    Case("out-readonly-datagen", "outputs", SP.replace("{W}/out", "{W}/ro/out"), "OUT inside a read-only folder",
         r"W/ro\b", r"writ|permission|read-only", (cp("fe"), mkdir("ro", 0o555)), mode="readonly"),
    Case("out-readonly-cubemap", "outputs", CUBE.replace("{W}/cubes", "{B}/cubes").replace("{W}/fe", "{W}/ro/fe"),
         "cubemap2fisheye OUT inside a read-only folder", r"W/ro\b", r"writ|permission|read-only",
         (mkdir("ro", 0o555),), mode="readonly"),
    Case("out-foreign-camera", "outputs", CUBE.replace("{W}/cubes", "{B}/cubes"),
         "cubemap2fisheye OUT holds only a camera.json of another camera (not ours to overwrite)", r"W/fe\b",
         r"not a cubemap2fisheye output", (put("fe/camera.json", '{"model": "pinhole", "width": 8}'),)),
    Case("out-readonly-train", "outputs", DETECTOR.replace("{W}/run", "{W}/ro/run"), "--out inside a read-only folder",
         r"W/ro\b", r"writ|permission|read-only", (cp("sh"), mkdir("ro", 0o555)), mode="readonly"),
    Case("out-readonly-match", "outputs", match().replace("{W}/out", "{W}/ro/out"),
         "hybrid-match --out inside a read-only folder", r"W/ro\b", r"writ|permission|read-only", (mkdir("ro", 0o555),),
         mode="readonly"),
    Case("disk-full-tmpfs", "outputs", SP, "OUT is a 16 KiB tmpfs: the first shard (38 KB) fills it mid-write",
         r"W/out\b", r"space|ENOSPC", (cp("fe"), mkdir("out")), mode="tmpfs", limit=16384),
    Case("write-error-shard", "outputs", SP, "RLIMIT_FSIZE 16 KiB: writing the first shard (38 KB) fails (EFBIG)",
         r"W/out\b", r"too large|EFBIG|space|cannot write", (cp("fe"),), mode="fsize", limit=16384),
    Case("write-error-png", "outputs", CUBE.replace("{W}/cubes", "{B}/cubes").replace("--size 64", "--size 128"),
         "RLIMIT_FSIZE 8 KiB: writing the first fisheye PNG fails; OUT's camera.json and cubemap2fisheye.json "
         "(written first: the options a rerun resumes with) may stay", r"W/fe\b", r"too large|EFBIG|space|cannot write",
         (), mode="fsize", limit=8192, allow_new=("fe/camera.json", "fe/cubemap2fisheye.json")),
    Case("write-error-match", "outputs", match(), "RLIMIT_FSIZE 16 KiB: writing matches.png fails", r"W/out\b",
         r"too large|EFBIG|space|cannot write", (), mode="fsize", limit=16384),
    Case("write-error-checkpoint", "outputs", DETECTOR,
         "RLIMIT_FSIZE 256 KiB: writing checkpoint.pt (2.5 MB) fails; the run's config.json and metrics.jsonl "
         "(its resumable state) may stay", r"checkpoint\.pt|W/run\b", r"too large|EFBIG|space|cannot write",
         (cp("sh"),), mode="fsize", limit=262144, allow_new=("run/config.json", "run/metrics.jsonl")),
]  # fmt: skip


# -- running and checking ---------------------------------------------------------------------------------


def snapshot(root: Path) -> dict[str, tuple]:
    """Files and symlinks under ``root`` (not followed): relative path -> (size, mtime) or link target."""
    out = {}
    for dirpath, _dirs, files in os.walk(root):
        for f in files + [d for d in _dirs if os.path.islink(os.path.join(dirpath, d))]:
            p = os.path.join(dirpath, f)
            rel = os.path.relpath(p, root)
            if os.path.islink(p):
                out[rel] = ("link", os.readlink(p))
            else:
                st = os.stat(p)
                out[rel] = (st.st_size, st.st_mtime_ns)
    return out


def message_lines(stderr: str) -> list[str]:
    """stderr's lines, less click's usage lines (only where click printed a usage error)."""
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    if any(ln.startswith("Usage:") for ln in lines):
        lines = [ln for ln in lines if not ln.startswith(("Usage:", "Try '"))]
    return lines


_PROBES: dict[str, bool] = {}


def _probe(name: str, argv: list[str]) -> bool:
    if name not in _PROBES:
        try:
            _PROBES[name] = subprocess.run(argv, capture_output=True, timeout=30).returncode == 0
        except (OSError, subprocess.SubprocessError):
            _PROBES[name] = False
    return _PROBES[name]


def _drop_dac() -> list[str]:
    """A prefix that makes the command obey permission bits (as root: drop CAP_DAC_OVERRIDE)."""
    if os.geteuid() != 0:
        return []
    prefix = ["setpriv", "--bounding-set=-dac_override,-dac_read_search"]
    if not shutil.which("setpriv") or not _probe("setpriv", [*prefix, "true"]):
        pytest.skip("running as root and setpriv cannot drop CAP_DAC_OVERRIDE: a read-only folder is writable")
    return prefix


TMPFS_SCRIPT = (
    'mnt=$1; lst=$2; size=$3; shift 3; mount -t tmpfs -o size="$size" tmpfs "$mnt" || exit 97; '
    '"$@"; rc=$?; (cd "$mnt" && find . -type f -o -type l) > "$lst"; exit $rc'
)


def run_case(case: Case, argv: list[str], work: Path, scratch: Path) -> tuple[subprocess.CompletedProcess, list]:
    cmd = python_argv(argv)
    preexec = None
    inside: list[str] = []
    if case.mode == "readonly":
        cmd = _drop_dac() + cmd
    elif case.mode == "tmpfs":
        probe_dir = scratch / "probe"
        probe_dir.mkdir()
        if not shutil.which("unshare") or not _probe(
            "tmpfs", ["unshare", "-rm", "sh", "-c", f"mount -t tmpfs -o size=16k tmpfs {probe_dir}"]
        ):
            pytest.skip("cannot mount a tmpfs in a user namespace here (unshare -rm); write-error cases cover ENOSPC")
        listing = scratch / "listing"
        cmd = ["unshare", "-rm", "sh", "-c", TMPFS_SCRIPT, "sh", str(work / "out"), str(listing), str(case.limit), *cmd]
    elif case.mode == "fsize":

        def preexec():
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (case.limit, case.limit))

    elif case.mode == "aslimit":

        def preexec():
            resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))

    r = subprocess.run(cmd, cwd=work, env=cli_env(), capture_output=True, text=True, timeout=300, preexec_fn=preexec)
    if case.mode == "tmpfs":
        if r.returncode == 97:
            pytest.skip(f"mounting the tmpfs failed: {r.stderr.strip()}")
        inside = [ln for ln in listing.read_text().splitlines() if ln.strip()] if listing.exists() else ["?"]
    return r, inside


def _group(case: Case) -> str:
    return case.id.split("-")[0]  # shard, index, label, ckpt, cfg, cam, face, write, out, ...


# make test runs the first case of each group (each kind of bad input once); make soak all of them
_FIRST = {}
for _c in CASES:
    _FIRST.setdefault(_group(_c), _c.id)


def _marks(case: Case):
    marks = [pytest.mark.xfail(strict=True, reason=case.xfail)] if case.xfail else []
    if _FIRST[_group(case)] != case.id:
        marks.append(pytest.mark.soak)
    return marks


@pytest.mark.parametrize("case", [pytest.param(c, id=c.id, marks=_marks(c)) for c in CASES])
def test_bad_input(case: Case, robust_base: Path, tmp_path: Path):
    work = tmp_path / "w"
    work.mkdir()
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    try:
        for step in case.prep:
            step(robust_base, work)
        before = snapshot(work)
        argv = shlex.split(case.cmd.format(W=work, B=robust_base, D=DATA))
        r, inside = run_case(case, argv, work, scratch)
        after = snapshot(work)
    finally:
        for dirpath, _dirs, _files in os.walk(work):
            if not os.path.islink(dirpath):
                os.chmod(dirpath, 0o755)  # read-only folders, so that tmp_path can be cleaned

    shown = f"command: {' '.join(argv)}\nexit {r.returncode}\nstderr:\n{r.stderr[-4000:]}"
    assert r.returncode == 2, shown
    assert "Traceback" not in r.stderr, shown
    lines = message_lines(r.stderr)
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}\n{shown}"
    # the paths of the work folder, the fixtures and data/ as W, B and D (the work folder's name holds the case id)
    line = lines[0].replace(str(work), "W").replace(str(robust_base), "B").replace(str(DATA), "D")
    assert re.search(case.name, line), f"the line does not name {case.name!r}: {line}"
    assert re.search(case.problem, line, re.IGNORECASE), f"the line does not say {case.problem!r}: {line}"
    new = sorted(set(after) - set(before) - set(case.allow_new))
    changed = sorted(k for k in set(before) & set(after) if before[k] != after[k])
    gone = sorted(set(before) - set(after))
    assert not new and not changed and not gone, f"files written: new {new}, changed {changed}, removed {gone}"
    assert not inside, f"files left on the full disk: {inside}"
    if case.marker:
        assert not (work / MARKER).exists(), "the pickle ran code: its marker file exists"


def test_table_is_large_enough():
    assert len(CASES) >= 45
    assert len({c.id for c in CASES}) == len(CASES)


def test_fixtures_are_valid(robust_base: Path, tmp_path: Path):
    """The good inputs the cases start from are accepted (so a refusal is due to the one thing broken)."""
    b, w = robust_base, tmp_path
    good = [
        f"hybrid-datagen verify {b}/hy",
        f"hybrid-datagen verify {b}/hy2",
        f"hybrid-datagen pack-pairs {b}/pairs/pairs.jsonl {w}/pairs-out",
        f"hybrid-datagen pack-images {b}/photos {w}/photos-out --size 32",
        f"hybrid-eval {b}/hy --methods sift --out {w}/eval --figures 0",
        f"hybrid-datagen cubemap2fisheye {b}/cubes {w}/fe --layout faces --camera {b}/cam/camera.json",
        match().format(D=DATA, W=w),
    ]
    for cmd in good:
        r = subprocess.run(python_argv(shlex.split(cmd)), cwd=w, env=cli_env(), capture_output=True, text=True)
        assert r.returncode == 0, f"{cmd}\n{r.stderr[-2000:]}"
