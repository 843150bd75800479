"""Small valid inputs for the robustness tests, built once per session through the public commands.

``robust_base`` is a read-only tree that each case copies from and then corrupts:

- ``cubes/hall`` (one location, six 256x256 faces) and ``cubes2`` (hall and park);
- ``fe``: ``cubemap2fisheye cubes2 fe`` at 64x64 (two fisheye images);
- ``hy`` and ``hy2``: two hybrid sets (``sample-perspectives --k 2 --size 32``, one sample per
  shard, seeds 0 and 1: the same shard names, other digests), each with labels ``labels/l``;
- ``sh``: a shapes set (4 images of 32x32, two shards); ``sh36``: 2 images of 36x36;
- ``det``: a one-step tiny detector run on ``sh`` (``det/checkpoint.pt``, ``det/config.json``);
- ``pairs``: ``pairs.jsonl`` with one real pair (``data/examples``) for ``pack-pairs``;
- ``photos``: two perspective photos (one in a subfolder) for ``pack-images``;
- ``k360/calibration/image_02.yaml``: the KITTI-360 calibration the repository ships;
- ``g2d``: a G2D dataset folder (pose list of one capture, a placeholder image);
- ``cam``: a 64x64 equidistant camera.json (the base of the camera-file cases).

Everything runs as subprocesses (``python -m <cli module>``), the interface that stays stable
while the modules behind it move.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from robustness.commands import DATA, run_ok  # tests/ is on sys.path (pytest's pythonpath)

EQUIDISTANT_64 = {
    "model": "equidistant",
    "width": 64,
    "height": 64,
    "fx": 19.821242642363615,
    "fy": 19.821242642363615,
    "cx": 31.5,
    "cy": 31.5,
    "fov_deg": 185.0,
}


@pytest.fixture(scope="session")
def robust_base(tmp_path_factory) -> Path:
    b = tmp_path_factory.mktemp("robust-base")
    (b / "cubes").mkdir()
    shutil.copytree(DATA / "cubemaps" / "hall", b / "cubes" / "hall")
    (b / "cubes2").mkdir()
    for loc in ("hall", "park"):
        shutil.copytree(DATA / "cubemaps" / loc, b / "cubes2" / loc)
    run_ok("hybrid-datagen", "cubemap2fisheye", b / "cubes2", b / "fe", "--layout", "faces", "--size", "64", cwd=b)
    for name, seed in (("hy", 0), ("hy2", 1)):
        run_ok(
            "hybrid-datagen", "sample-perspectives", b / "fe", b / name, "--k", "2", "--size", "32",
            "--samples-per-shard", "1", "--seed", seed, cwd=b,
        )  # fmt: skip
    run_ok(
        "hybrid-datagen", "synthetic-shapes", b / "sh", "--count", "4", "--size", "32", "--samples-per-shard", "2",
        cwd=b,
    )  # fmt: skip
    run_ok(
        "hybrid-datagen", "synthetic-shapes", b / "sh36", "--count", "2", "--size", "36", cwd=b,
    )  # fmt: skip
    run_ok(
        "hybrid-train", "--shards", b / "sh", "--labels", "", "--model", "tiny", "--steps", "1", "--batch-size", "2",
        "--workers", "0", "--out", b / "det", cwd=b,
    )  # fmt: skip
    for name in ("hy", "hy2"):
        run_ok(
            "hybrid-train", "label", b / name, "--checkpoint", b / "det" / "checkpoint.pt", "--num-homographies", "2",
            "--name", "l", cwd=b,
        )  # fmt: skip

    pairs = b / "pairs"
    pairs.mkdir()
    for f in ("fisheye.png", "perspective.png", "camera.json"):
        shutil.copy(DATA / "examples" / f, pairs / f)
    K = json.loads((DATA / "examples" / "view.json").read_text())["K"]
    pair = {
        "id": "p0",
        "fisheye": "fisheye.png",
        "perspective": "perspective.png",
        "fisheye_camera": "camera.json",
        "K": K,
        "R_persp_from_fisheye": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    }
    (pairs / "pairs.jsonl").write_text(json.dumps(pair) + "\n")

    photos = b / "photos"
    (photos / "sub").mkdir(parents=True)
    shutil.copy(DATA / "examples" / "perspective.png", photos / "a.png")
    shutil.copy(DATA / "examples" / "fisheye.png", photos / "sub" / "b.png")

    (b / "k360" / "calibration").mkdir(parents=True)
    shutil.copy(DATA / "calib" / "kitti360" / "image_02.yaml", b / "k360" / "calibration" / "image_02.yaml")

    (b / "g2d" / "images").mkdir(parents=True)
    (b / "g2d" / "images" / "0.jpg").write_bytes(b"placeholder: the pose list is parsed before any image is read")
    (b / "g2d" / "6dpose_list.txt").write_text("0 1.0 2.0 3.0 0.0 0.0 45.0\n")

    (b / "cam").mkdir()
    (b / "cam" / "camera.json").write_text(json.dumps(EQUIDISTANT_64))
    shutil.copy(DATA / "calib" / "ocamcalib" / "calib_results.txt", b / "cam" / "calib_results.txt")
    return b
