"""hybrid-datagen inspect: contact sheets of hybrid, images and shapes sets."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
from helpers import datagen_exit

from datagen.sheets import GAP, PALETTE, hybrid_row
from hybridpoint.geometry import homography as hg
from hybridpoint.geometry.cameras import fisheye_like, save_camera
from hybridpoint.shards import generate_set


def test_outline_lies_where_the_view_border_maps():
    cam = fisheye_like("equidistant", 200, 185.0)
    K = hg.perspective_K(90.0, (64, 64))
    view = np.full((64, 64), 255, np.uint8)
    sample = {
        "fisheye/image": np.zeros((200, 200), np.uint8),
        "fisheye/camera": cam.to_json(),
        "perspective/image": view[None],
        "perspective/K": K[None],
        "perspective/H": np.eye(3)[None],
    }
    sheet = hybrid_row(sample, n_matches=0)
    assert sheet.shape == (200, 200 + GAP + 200 + GAP, 3)
    # H = I, 90 degrees: the middle of each border is 45 degrees off-axis, at radius
    # f * pi / 4 from the centre of the equidistant image (closed form)
    f = 100 / math.radians(92.5)
    rad = f * math.pi / 4
    c = 99.5
    color = np.array(PALETTE[0])
    for x, y in [(c, c - rad), (c, c + rad), (c - rad, c), (c + rad, c)]:
        patch = (
            sheet[int(round(y)) - 1 : int(round(y)) + 2, int(round(x)) - 1 : int(round(x)) + 2]
            .reshape(-1, 3)
            .astype(float)
        )
        best = patch[patch.sum(1).argmax()]
        assert best.sum() > 0.5 * color.sum()
        assert np.argmax(best) == np.argmax(color)  # the view's colour (blue-dominant)
    # nothing drawn at the centre or outside the outline's radius
    assert sheet[100, 100].sum() == 0 and sheet[100, 100 - int(rad * 1.6)].sum() == 0
    # the view tile sits beside the fisheye, framed in the same colour
    tile = sheet[:, 200 + GAP : 200 + GAP + 200]
    assert np.all(tile[10:-10, 10:-10] == 255)
    assert np.allclose(tile[0, 100], color)


def test_inspect_cli_all_kinds(tmp_path):
    rng = np.random.default_rng(0)
    # a hybrid set from a tiny synthetic fisheye folder
    fe = tmp_path / "fe"
    fe.mkdir()
    cam = fisheye_like("equisolid", 96, 180.0)
    save_camera(cam, fe / "camera.json")
    for i in range(3):
        cv2.imwrite(str(fe / f"im{i}.png"), cv2.GaussianBlur(rng.integers(0, 255, (96, 96), dtype=np.uint8), (5, 5), 2))
    (fe / "manifest.jsonl").write_text(
        "".join(json.dumps({"image": f"im{i}.png", "source": f"loc{i}"}) + "\n" for i in range(3))
    )
    assert datagen_exit("sample-perspectives", fe, tmp_path / "h", "--k", 3, "--size", 48) == 0
    assert datagen_exit("inspect", tmp_path / "h", "--out", tmp_path / "h.png", "--n", 2) == 0
    sheet = cv2.imread(str(tmp_path / "h.png"))
    assert sheet.shape[0] == 2 * 48 + GAP
    # an images set: a grid of the images
    ph = tmp_path / "photos"
    ph.mkdir()
    for i in range(5):
        cv2.imwrite(str(ph / f"p{i}.png"), np.full((40, 40), 40 * i, np.uint8))
    assert datagen_exit("pack-images", ph, tmp_path / "im", "--size", 32) == 0
    assert datagen_exit("inspect", tmp_path / "im", "--out", tmp_path / "im.png") == 0
    grid = cv2.imread(str(tmp_path / "im.png"), cv2.IMREAD_GRAYSCALE)
    assert grid.shape == (2 * 32 + GAP, 4 * 32 + 3 * GAP)
    assert grid[16, 3 * (32 + GAP) + 16] == 120 and grid[32 + GAP + 16, 16] == 160
    # a shapes set: keypoints drawn as red circles of radius 2
    generate_set(tmp_path / "sh", "shapes", 2, shapes_sample, {"seed": 0}, samples_per_shard=2)
    assert datagen_exit("inspect", tmp_path / "sh", "--out", tmp_path / "sh.png") == 0
    rgb = cv2.cvtColor(cv2.imread(str(tmp_path / "sh.png")), cv2.COLOR_BGR2RGB).astype(int)
    assert rgb[12, 12, 0] > 150 and rgb[12, 12, 1] < 120  # on the circle around (10, 12)
    assert rgb[12, 10].tolist() == [50, 50, 50]  # its centre untouched
    # bad input: not a set; not a PNG name
    assert datagen_exit("inspect", tmp_path / "fe", "--out", tmp_path / "x.png") == 2
    assert datagen_exit("inspect", tmp_path / "im", "--out", tmp_path / "x.jpg") == 2
    assert not (tmp_path / "x.png").exists()


def shapes_sample(index: int) -> dict:
    return {
        "image": np.full((32, 32), 50, np.uint8),
        "keypoints": np.array([[10.0, 12.0], [25.0, 5.0]], np.float32),
        "num_keypoints": np.int32(2),
        "source/id": f"s{index}",
    }


def test_default_sheet_path(tmp_path):
    generate_set(tmp_path / "sh", "shapes", 1, shapes_sample, {"seed": 0}, samples_per_shard=1)
    assert datagen_exit("inspect", tmp_path / "sh") == 0
    assert (tmp_path / "sh-sheet.png").is_file()
