"""pipelines.fetch_panoramas without the network: the face mapping's seam check on a cube map
whose orientation is known independently (data/cubemaps, canonical faces), and the listing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import REPO

from pipelines import fetch_panoramas as fp


def gl_files(name: str) -> dict:
    """A canonical cube map written back as three.js files by the inverse of the mapping."""
    d = REPO / "data" / "cubemaps" / name
    return {fp.GL_TO_CANONICAL[f]: cv2.imread(str(d / f"{f}.png")) for f in fp.FACES}


@pytest.mark.parametrize("name", ["hall", "park"])
def test_seam_check_accepts_the_right_mapping(name):
    res = fp.check_seams(gl_files(name), name)
    c = res["chosen"]
    assert c["mean"] <= 1.5 * c["inner_step"] + 1.0
    assert min(res["wrong"].values()) >= 2 * c["mean"]


def test_seam_check_refuses_a_mirrored_cube():
    gl = gl_files("hall")
    mirrored = {k: np.ascontiguousarray(v[:, ::-1]) for k, v in gl.items()}
    with pytest.raises(fp.VerifyError, match="seam check failed"):
        fp.check_seams(mirrored, "mirrored")
    swapped = dict(gl, posx=gl["negx"], negx=gl["posx"])
    with pytest.raises(fp.VerifyError):
        fp.check_seams(swapped, "swapped")


def test_list_needs_no_network(capsys):
    assert fp.main(["--list", "unused"]) == 0
    out = capsys.readouterr().out
    assert "humus_yokohama3" in out and "CC BY 3.0" in out
