"""The wheel carries its licences (issue 21): the project's MIT LICENSE in its .dist-info, and
beside every data file it bundles (the shipped weights above all) the third-party notice it needs.

The wheel is built once, offline (``pip wheel --no-deps --no-build-isolation --no-index``,
with the build backend the dev extra installs), from a copy of the working tree in a
temporary folder: a build in the repository would write build/ and *.egg-info there and
could ship stale files left in build/lib.
"""

from __future__ import annotations

import fnmatch
import importlib.util
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path, PurePosixPath

import pytest

REPO = Path(__file__).resolve().parents[1]
# what never goes into a build's source tree (the .gitignore's entries and git's own folder)
SKIP = (".git", ".venv", "build", "runs", "*.egg-info", "__pycache__", ".pytest_cache", "*.tmp")
WEIGHTS = (".pt", ".pth", ".onnx")
NOTICES = ("NOTICE", "LICENSE")
CODE = (".py", ".pyi")


def _source_files() -> list[str]:
    """The working tree's files as git sees them (tracked and untracked, ignored ones left out);
    without git, every file outside ``SKIP``."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
            cwd=REPO,
            capture_output=True,
            check=True,
        ).stdout
        names = [n for n in out.decode("utf-8").split("\0") if n]
    except (OSError, subprocess.CalledProcessError):
        names = []
        for root, dirs, files in os.walk(REPO):
            dirs[:] = [d for d in dirs if not any(fnmatch.fnmatch(d, p) for p in SKIP)]
            names += [str((Path(root) / f).relative_to(REPO)) for f in files]
    return [n for n in names if (REPO / n).is_file()]  # a tracked file deleted in the tree is not built


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    if importlib.util.find_spec("setuptools") is None:
        pytest.fail("the build backend setuptools is missing: pip install -e '.[dev]' (the dev extra has it)")
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    for name in _source_files():
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, src / name)
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q"]
    cmd += ["--disable-pip-version-check", "-w", str(out), str(src)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"wheel build failed:\n{r.stdout}\n{r.stderr}"
    (whl,) = out.glob("hybridpoint-*.whl")
    with zipfile.ZipFile(whl) as z:
        yield z


def _dist_info(z: zipfile.ZipFile) -> str:
    (d,) = {n.split("/")[0] for n in z.namelist() if n.split("/")[0].endswith(".dist-info")}
    return d


def test_the_wheel_carries_the_mit_licence(wheel):
    d = _dist_info(wheel)
    text = wheel.read(f"{d}/licenses/LICENSE").decode("utf-8")
    assert text == (REPO / "LICENSE").read_text(encoding="utf-8")
    assert text.startswith("MIT License\n") and "Copyright (c) 2026 the hybridpoint authors" in text
    assert "Permission is hereby granted, free of charge" in text and 'THE SOFTWARE IS PROVIDED "AS IS"' in text
    meta = wheel.read(f"{d}/METADATA").decode("utf-8").split("\n\n")[0].splitlines()
    assert "License-Expression: MIT" in meta and "License-File: LICENSE" in meta


def test_every_bundled_data_file_has_a_notice_beside_it(wheel):
    d = _dist_info(wheel)
    data = [
        PurePosixPath(n)
        for n in wheel.namelist()
        if not n.endswith("/") and not n.startswith(f"{d}/") and not n.endswith(CODE) and n.split("/")[-1] != "py.typed"
    ]
    names = set(wheel.namelist())
    weights = [p for p in data if p.suffix in WEIGHTS]
    assert PurePosixPath("hybridpoint/weights/hybridpoint-aliked-n16.pt") in weights  # the test is not vacuous
    bare = [str(p) for p in data if p.name not in NOTICES and not any(str(p.parent / n) in names for n in NOTICES)]
    assert not bare, f"data files in the wheel without a NOTICE or LICENSE in their folder: {bare}"


def test_the_weights_notice_names_aliked_and_the_licences(wheel):
    text = wheel.read("hybridpoint/weights/NOTICE").decode("utf-8")
    assert text == (REPO / "hybridpoint" / "weights" / "NOTICE").read_text(encoding="utf-8")
    # the weights: ALIKED's own licence (MIT) and the one LightGlue lists (BSD-3-Clause)
    for s in ("ALIKED", "Copyright (c) 2022 Zhao Xiaoming", "MIT License", "BSD-3-Clause", "Permission is hereby"):
        assert s in text, s
    # the training images: Open3D's (MIT / Expat) and Humus's (CC BY 3.0, attribution and licence link)
    for s in (
        "Open3D",
        "www.open3d.org",
        "Expat (MIT)",
        "Emil Persson",
        "CC BY 3.0",
        "creativecommons.org/licenses/by/3.0",
    ):
        assert s in text, s
    # and the copy in .dist-info/licenses/ (License-File) is the same text
    d = _dist_info(wheel)
    assert wheel.read(f"{d}/licenses/hybridpoint/weights/NOTICE").decode("utf-8") == text
