"""hybrid-datagen kitti360 on a fake KITTI-360 tree, checked against brute-force selections."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import datagen_exit

from datagen.kitti360 import Kitti360Config, subsample_kitti360

SEQS = {  # name -> (frames, first posed frame, pose gaps [start, stop), stops [start, stop))
    "2013_05_28_drive_0000_sync": (150, 5, [(60, 75)], [(20, 45)]),
    "2013_05_28_drive_0002_sync": (120, 0, [(100, 120)], [(30, 40), (80, 95)]),
    "2013_05_28_drive_0003_sync": (90, 10, [], [(50, 70)]),
}
MISSING = ("2013_05_28_drive_0000_sync", "image_03", 5)  # image missing at a frame that is always kept
FE_SIZE, PERSP_SIZE = 16, (16, 8)

YAML = """%YAML:1.0
model_type: MEI
camera_name: {name}
image_width: {w}
image_height: {w}
mirror_parameters:
   xi: {xi:.16e}
distortion_parameters:
   k1: {k1:.16e}
   k2: {k2:.16e}
   p1: {p1:.16e}
   p2: {p2:.16e}
projection_parameters:
   gamma1: {g1:.16e}
   gamma2: {g2:.16e}
   u0: {u0:.16e}
   v0: {v0:.16e}
"""
# KITTI-360 image_02 / image_03 values (shared/data/calib/kitti360), scaled from 1400 px to FE_SIZE
CALIB = {
    "image_02": dict(
        xi=2.2134047507854890,
        k1=1.6798235660113681e-02,
        k2=1.6548773243373522,
        p1=4.2223943394772046e-04,
        p2=4.2462134260997584e-04,
        g1=1336.3220825849971,
        g2=1335.7883350012958,
        u0=716.94323510126321,
        v0=705.76498308221585,
    ),
    "image_03": dict(
        xi=2.5535139132482758,
        k1=4.9370396274089505e-02,
        k2=4.5068455478645308,
        p1=1.3477698472982495e-03,
        p2=-7.0340482615055284e-04,
        g1=1485.4388981875156,
        g2=1484.9477411748708,
        u0=698.88316784030962,
        v0=698.14541887723055,
    ),
}


def _write_yaml(path: Path, cam: str, width: int) -> None:
    s = width / 1400
    c = dict(CALIB[cam])
    c.update(g1=c["g1"] * s, g2=c["g2"] * s, u0=(c["u0"] + 0.5) * s - 0.5, v0=(c["v0"] + 0.5) * s - 0.5)
    path.write_text(YAML.format(name=cam, w=width, **c))


def _trajectory(rng, n: int, stops) -> np.ndarray:
    """(n, 3) positions: random speeds (no exact ties), standing still during the stops."""
    speed = rng.uniform(0.4, 1.6, n)
    for a, b in stops:
        speed[a:b] = 0.0
    yaw = np.cumsum(rng.normal(0, 0.05, n))
    step = np.stack([np.cos(yaw), np.sin(yaw), rng.normal(0, 0.01, n)], axis=1) * speed[:, None]
    step[0] = 0
    return np.cumsum(step, axis=0) + [100.0, -50.0, 3.0], yaw


def _build_tree(root: Path, seqs=SEQS, fe_size=FE_SIZE, missing=MISSING, calib=True) -> dict:
    """The fake tree; returns the truth: seq -> {"poses": {frame: (12,)}, "stamps": [...]}."""
    truth = {}
    for k, (seq, (n, first, gaps, stops)) in enumerate(sorted(seqs.items())):
        rng = np.random.default_rng([7, k])
        base = root / "data_2d_raw" / seq
        stamps = [f"2013-05-28 08:{46 + k:02d}:{(i * 0.1) % 60:012.9f}" for i in range(n)]
        for cam in ("image_00", "image_02", "image_03"):
            sub = base / cam / ("data_rect" if cam == "image_00" else "data_rgb")
            sub.mkdir(parents=True)
            (base / cam / "timestamps.txt").write_text("".join(s + "\n" for s in stamps))
            for f in range(n):
                if (seq, cam, f) == missing:
                    continue
                shape = (PERSP_SIZE[1], PERSP_SIZE[0]) if cam == "image_00" else (fe_size, fe_size)
                ys, xs = np.mgrid[: shape[0], : shape[1]]
                img = ((xs * (f % 5) + ys * (f % 7) * 3 + f * 7 + k * 50) % 256).astype(np.uint8)
                img = np.repeat(img[..., None], 3, axis=2)
                cv2.imwrite(str(sub / f"{f:010d}.png"), img)
        pos, yaw = _trajectory(rng, n, stops)
        poses = {}
        lines = []
        for f in range(first, n):
            if any(a <= f < b for a, b in gaps):
                continue
            c, s = math.cos(yaw[f]), math.sin(yaw[f])
            m = np.array([[c, -s, 0, pos[f, 0]], [s, c, 0, pos[f, 1]], [0, 0, 1, pos[f, 2]]])
            poses[f] = m.ravel()
            lines.append(f"{f} " + " ".join(f"{v:.9f}" for v in m.ravel()))
        (root / "data_poses" / seq).mkdir(parents=True)
        (root / "data_poses" / seq / "poses.txt").write_text("\n".join(lines) + "\n")
        # the file's own (rounded) numbers are what the command sees
        truth[seq] = {
            "poses": {f: np.array([float(v) for v in l.split()[1:]]) for f, l in zip(poses, lines)},
            "stamps": stamps,
            "n": n,
        }
    if calib:
        (root / "calibration").mkdir()
        for cam in ("image_02", "image_03"):
            _write_yaml(root / "calibration" / f"{cam}.yaml", cam, fe_size)
    return truth


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti360") / "KITTI-360"
    truth = _build_tree(root)
    return root, truth


def _snapshot(root: Path) -> dict:
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


def _manifest(folder: Path) -> list[dict]:
    return [json.loads(l) for l in (folder / "manifest.jsonl").read_text().splitlines()]


# -- the brute-force reference, written from the documented rules only -------------------


def _has_image(root, seq, cam, f):
    return (root / "data_2d_raw" / seq / cam / "data_rgb" / f"{f:010d}.png").is_file()


def ref_distance(root, truth, min_distance, cams=("image_02", "image_03")):
    out = {}
    for seq in sorted(truth):
        poses = truth[seq]["poses"]
        arc, total, prev = {}, 0.0, None
        for f in sorted(poses):
            p = poses[f][[3, 7, 11]]
            if prev is not None:
                total += math.dist(p, prev)
            arc[f], prev = total, p
        kept = []
        for f in range(truth[seq]["n"]):
            if f not in poses or not any(_has_image(root, seq, c, f) for c in cams):
                continue
            if not kept or arc[f] - arc[kept[-1]] >= min_distance:
                kept.append(f)
        out[seq] = kept
    return out


def ref_split(selected: dict, block: int, fraction: float) -> set:
    held, g = set(), 0
    for seq in sorted(selected):
        frames = selected[seq]
        for start in range(0, len(frames), block):
            if math.floor((g + 1) * fraction + 1e-9) > math.floor(g * fraction + 1e-9):
                held |= {(seq, f) for f in frames[start : start + block]}
            g += 1
    return held


def ref_fps(points: list, k: int) -> list:
    """Brute-force farthest-point selection: full distance matrix, explicit loops."""
    n = len(points)
    if k >= n:
        return list(range(n))
    centroid = [sum(p[d] for p in points) / n for d in range(len(points[0]))]
    far = [math.dist(p, centroid) for p in points]
    chosen = [far.index(max(far))]
    D = [[math.dist(a, b) for b in points] for a in points]
    while len(chosen) < k:
        best, best_d = None, -1.0
        for i in range(n):
            d = min(D[i][j] for j in chosen)
            if d > best_d:
                best, best_d = i, d
        chosen.append(best)
    return chosen


def _feature(pose, heading_weight):
    m = np.asarray(pose).reshape(3, 4)
    return list(m[:, 3]) + list(heading_weight * m[:, 0])


# -- tests --------------------------------------------------------------------------------


def test_distance_sampling_split_and_test_match_brute_force(tree, tmp_path):
    root, truth = tree
    before = _snapshot(root)
    cfg = Kitti360Config(min_distance=3.0, split_block=4, held_out_fraction=0.25, test_count=9, heading_weight=10.0)
    out = tmp_path / "out"
    report = subsample_kitti360(root, out, cfg, progress=False)
    assert _snapshot(root) == before  # the source tree is never modified

    selected = ref_distance(root, truth, 3.0)
    held = ref_split(selected, 4, 0.25)
    assert any(len(v) > 10 for v in selected.values()) and held
    for cam, k in (("image_02", 5), ("image_03", 4)):
        train = {(m["sequence"], m["frame"]) for m in _manifest(out / cam / "train")}
        want_train = {
            (s, f) for s, fs in selected.items() for f in fs if (s, f) not in held and _has_image(root, s, cam, f)
        }
        assert train == want_train
        pool = sorted((s, f) for s, f in held if _has_image(root, s, cam, f))
        pick = ref_fps([_feature(truth[s]["poses"][f], 10.0) for s, f in pool], k)
        test = {(m["sequence"], m["frame"]) for m in _manifest(out / cam / "test")}
        assert test == {pool[i] for i in pick}
        # the farthest-point property: every held-out image is within the chosen set's spacing
        feats = np.array([_feature(truth[s]["poses"][f], 10.0) for s, f in pool])
        sel = feats[pick]
        spacing = min(np.linalg.norm(a - b) for i, a in enumerate(sel) for b in sel[i + 1 :])
        cover = max(min(np.linalg.norm(p - q) for q in sel) for p in feats)
        assert cover <= spacing + 1e-9
    # the missing image: reported, and the other camera's image of that frame kept
    seq, cam, f = MISSING
    assert f in selected[seq]
    entry = [e for e in report["skipped"] if e["camera"] == cam and e["sequence"] == seq and "missing" in e["reason"]]
    assert entry and f in entry[0]["frames"]
    assert any(
        m["frame"] == f and m["sequence"] == seq
        for m in _manifest(out / "image_02" / "train") + _manifest(out / "image_02" / "test")
    )
    # frames with images but no pose are reported as skipped
    nopose = {e["sequence"]: e["count"] for e in report["skipped"] if e["reason"].startswith("no pose")}
    assert nopose["2013_05_28_drive_0000_sync"] == 5 + 15 and nopose["2013_05_28_drive_0002_sync"] == 20


def test_output_folders_are_ready_for_sample_perspectives(tree, tmp_path):
    from datagen.perspectives import list_images, read_fisheye_folder
    from hybridpoint.geometry.cameras import load_camera

    root, truth = tree
    out = tmp_path / "out"
    subsample_kitti360(root, out, Kitti360Config(min_distance=3.0, split_block=4, test_count=6), progress=False)
    for cam in ("image_02", "image_03"):
        for split in ("train", "test"):
            folder = out / cam / split
            camera, entries = read_fisheye_folder(folder)  # the reader of sample-perspectives
            assert camera.to_dict() == load_camera(root / "calibration" / f"{cam}.yaml").to_dict()
            assert camera.model == "mei" and (camera.width, camera.height) == (FE_SIZE, FE_SIZE)
            for m in _manifest(folder):
                src = root / "data_2d_raw" / m["sequence"] / cam / "data_rgb" / f"{m['frame']:010d}.png"
                dst = folder / m["image"]
                assert dst.read_bytes() == src.read_bytes()
                assert os.stat(dst).st_ino == os.stat(src).st_ino  # hard link on the same file system
                assert m["source"] == f"{m['sequence']}/{m['frame']:010d}" and m["split"] == split
                assert m["timestamp"] == truth[m["sequence"]]["stamps"][m["frame"]]
                np.testing.assert_allclose(m["pose"], truth[m["sequence"]]["poses"][m["frame"]], rtol=0, atol=0)
    # the perspective frames of the same locations, for pack-images
    fe = {
        (m["sequence"], m["frame"])
        for m in _manifest(out / "image_02" / "train") + _manifest(out / "image_03" / "train")
    }
    persp = _manifest(out / "perspective" / "train")
    assert {(m["sequence"], m["frame"]) for m in persp} == fe
    assert len(list_images(out / "perspective" / "train")) == len(persp)
    assert not (out / "perspective" / "train" / "camera.json").exists()
    # every output folder records KITTI-360's licence for the data cards downstream
    for folder in ("image_02/train", "perspective/train"):
        (src,) = json.loads((out / folder / "sources.json").read_text())
        assert src["licence"] == "CC BY-NC-SA 3.0"


def test_stride_sampling_keeps_unposed_frames(tree, tmp_path):
    root, truth = tree
    out = tmp_path / "out"
    subsample_kitti360(
        root, out, Kitti360Config(sampling="stride", stride=10, held_out_fraction=0.0, perspective=""), progress=False
    )
    for cam in ("image_02", "image_03"):
        got = {(m["sequence"], m["frame"]): m["pose"] for m in _manifest(out / cam / "train")}
        want = {(s, f) for s in truth for f in range(0, truth[s]["n"], 10) if _has_image(root, s, cam, f)}
        assert set(got) == want
        for (s, f), pose in got.items():
            assert (pose is None) == (f not in truth[s]["poses"])
        assert _manifest(out / cam / "test") == []
    assert not (out / "perspective").exists()


def test_sequence_split(tree, tmp_path):
    root, truth = tree
    out = tmp_path / "out"
    cfg = Kitti360Config(
        min_distance=3.0, split="sequence", held_out_sequences=("0003",), test_count=1000, perspective=""
    )
    subsample_kitti360(root, out, cfg, progress=False)
    selected = ref_distance(root, truth, 3.0)
    for cam in ("image_02", "image_03"):
        assert {m["sequence"] for m in _manifest(out / cam / "test")} == {"2013_05_28_drive_0003_sync"}
        test = [m["frame"] for m in _manifest(out / cam / "test")]
        assert test == selected["2013_05_28_drive_0003_sync"]  # fewer held-out images than test_count: all kept
        assert "2013_05_28_drive_0003_sync" not in {m["sequence"] for m in _manifest(out / cam / "train")}


def test_rerun_resumes_with_the_same_files(tree, tmp_path):
    root, _ = tree
    out = tmp_path / "out"
    cfg = Kitti360Config(min_distance=5.0, test_count=4, link=False)
    subsample_kitti360(root, out, cfg, progress=False)
    files = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    # an interrupted run: the report and some images missing, a temporary file left behind
    (out / "report.json").unlink()
    victims = sorted((out / "image_02" / "train" / "images").glob("*.png"))[:3]
    for v in victims:
        v.unlink()
    (out / "image_02" / "train" / "images" / ".x.abc.tmp.png").write_bytes(b"partial")
    subsample_kitti360(root, out, cfg, progress=False)
    assert {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()} == files
    with pytest.raises(Exception, match="another config"):
        subsample_kitti360(root, out, Kitti360Config(min_distance=6.0), progress=False)


def test_cli_errors_exit_2_and_write_nothing(tmp_path, capsys):
    root = tmp_path / "k"
    _build_tree(root, seqs={"2013_05_28_drive_0000_sync": (30, 0, [], [])}, missing=None, calib=False)
    out = tmp_path / "out"
    assert datagen_exit("kitti360", str(root), str(out)) == 2
    assert "image_02.yaml: missing calibration" in capsys.readouterr().err
    (root / "calibration").mkdir()
    _write_yaml(root / "calibration" / "image_02.yaml", "image_02", FE_SIZE)
    (root / "calibration" / "image_03.yaml").write_text("%YAML:1.0\nmodel_type: MEI\nimage_width: 16\n")
    assert datagen_exit("kitti360", str(root), str(out)) == 2
    assert "image_03.yaml" in capsys.readouterr().err
    # nothing usable: the only camera with calibration has no images at all
    for p in (root / "data_2d_raw" / "2013_05_28_drive_0000_sync" / "image_02" / "data_rgb").iterdir():
        p.unlink()
    assert datagen_exit("kitti360", str(root), str(out), "--cameras", "image_02") == 2
    err = capsys.readouterr().err
    assert "nothing usable" in err and "image missing" not in err.split("error:")[1]
    assert not out.exists()
    assert datagen_exit("kitti360", str(root), str(root / "inside")) == 2
    assert "must not lie inside" in capsys.readouterr().err
    poses = root / "data_poses" / "2013_05_28_drive_0000_sync" / "poses.txt"
    lines = poses.read_text().splitlines()
    poses.write_text("\n".join(lines[:2] + [" ".join(lines[2].split()[:12])] + lines[3:]) + "\n")
    assert datagen_exit("kitti360", str(root), str(out), "--cameras", "image_02") == 2
    assert "poses.txt:3: expected a frame number and 12 numbers" in capsys.readouterr().err
    assert not out.exists()


def test_cli_runs_and_reports(tree, tmp_path, capsys):
    root, _ = tree
    out = tmp_path / "out"
    assert (
        datagen_exit(
            "kitti360", str(root), str(out), "--min-distance", "3", "--test-count", "4", "--sequences", "0000,0002"
        )
        == 0
    )
    err = capsys.readouterr().err
    assert "2013_05_28_drive_0000_sync: 150 frames, 130 with pose" in err
    assert "no pose (distance sampling needs one)" in err
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["sequences"]) == {"2013_05_28_drive_0000_sync", "2013_05_28_drive_0002_sync"}
    assert datagen_exit("kitti360", "--help") == 0
    assert "Example" in capsys.readouterr().out


def test_cli_flags_given_beat_the_config_file(tree, tmp_path):
    """One config path (issue 10): defaults, then --config, then only the flags given."""
    root, _ = tree
    cfg_file = tmp_path / "k.toml"
    cfg_file.write_text('sampling = "stride"\nstride = 50\ntest_count = 3\nlink = false\nperspective = ""\n')
    out = tmp_path / "out"
    args = ("kitti360", root, out, "--config", cfg_file, "--stride", "25", "--cameras", "image_02")
    assert datagen_exit(*args, "--held-out-fraction", "0.25") == 0  # 0.25: the default, given
    cfg = json.loads((out / "config.json").read_text())["kitti360"]
    assert (cfg["stride"], cfg["cameras"], cfg["held_out_fraction"]) == (25, ["image_02"], 0.25)  # the flags
    assert (cfg["sampling"], cfg["test_count"], cfg["link"], cfg["perspective"]) == ("stride", 3, False, "")  # file
    assert cfg["split_block"] == Kitti360Config.split_block  # neither


def test_real_kitti360_calibration(shared_dir, tmp_path):
    """The real yaml files: camera.json carries KITTI-360's MEI numbers (data README)."""
    root = tmp_path / "k"
    _build_tree(root, seqs={"2013_05_28_drive_0000_sync": (4, 0, [], [])}, fe_size=1400, missing=None, calib=False)
    (root / "calibration").mkdir()
    for cam in ("image_02", "image_03"):
        (root / "calibration" / f"{cam}.yaml").write_bytes(
            (shared_dir / "data" / "calib" / "kitti360" / f"{cam}.yaml").read_bytes()
        )
    out = tmp_path / "out"
    subsample_kitti360(root, out, Kitti360Config(sampling="stride", stride=1, held_out_fraction=0.0), progress=False)
    cam = json.loads((out / "image_02" / "train" / "camera.json").read_text())
    want = dict(
        model="mei",
        width=1400,
        height=1400,
        xi=2.2134047507854890,
        k1=1.6798235660113681e-02,
        k2=1.6548773243373522,
        p1=4.2223943394772046e-04,
        p2=4.2462134260997584e-04,
        gamma1=1336.3220825849971,
        gamma2=1335.7883350012958,
        u0=716.94323510126321,
        v0=705.76498308221585,
    )
    assert {k: cam[k] for k in want} == want
    assert len(_manifest(out / "image_03" / "train")) == 4


def test_content_term_in_the_test_selection(tree, tmp_path):
    root, truth = tree

    def thumb(path):
        g = (
            cv2.resize(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), (16, 16), interpolation=cv2.INTER_AREA)
            .astype(float)
            .ravel()
        )
        g -= g.mean()
        return list(g / np.linalg.norm(g)) if np.linalg.norm(g) > 0 else list(g)

    picks = {}
    for weight in (0.0, 50.0):
        out = tmp_path / f"w{weight:g}"
        cfg = Kitti360Config(min_distance=3.0, split_block=4, test_count=8, content_weight=weight, perspective="")
        subsample_kitti360(root, out, cfg, progress=False)
        held = ref_split(ref_distance(root, truth, 3.0), 4, 0.25)
        pool = sorted((s, f) for s, f in held if _has_image(root, s, "image_02", f))
        feats = [
            _feature(truth[s]["poses"][f], 10.0)
            + [weight * v for v in thumb(root / "data_2d_raw" / s / "image_02" / "data_rgb" / f"{f:010d}.png")]
            for s, f in pool
        ]
        want = {pool[i] for i in ref_fps(feats, 4)}
        picks[weight] = {(m["sequence"], m["frame"]) for m in _manifest(out / "image_02" / "test")}
        assert picks[weight] == want
    assert picks[0.0] != picks[50.0]
