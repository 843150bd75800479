"""Helpers shared by test modules (importable as ``helpers``: pytest's pythonpath has tests/)."""

from __future__ import annotations

import pytest


def datagen_exit(*args) -> int:
    """Run ``hybrid-datagen ARGS`` in-process; its exit code."""
    from datagen.cli import main

    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return e.value.code


def synthetic_cameras() -> dict:
    """One camera per model (hybridpoint.geometry.cameras), off-centre and with unequal focals so
    that bugs in cx/fy show."""
    from hybridpoint.geometry.cameras import MODELS, DoubleSphere, KannalaBrandt, Mei, Pinhole

    W, H = 96, 80
    base = dict(width=W, height=H)
    f = dict(fx=30.0, fy=32.0, cx=49.3, cy=38.1)
    return {
        "pinhole": Pinhole(**base, fx=60.0, fy=64.0, cx=49.3, cy=38.1),
        "equidistant": MODELS["equidistant"](**base, **f, fov_deg=200.0),
        "equisolid": MODELS["equisolid"](**base, **f, fov_deg=220.0),
        "stereographic": MODELS["stereographic"](**base, fx=20.0, fy=22.0, cx=49.3, cy=38.1, fov_deg=200.0),
        "orthographic": MODELS["orthographic"](**base, fx=40.0, fy=38.0, cx=49.3, cy=38.1, fov_deg=180.0),
        "kannala_brandt": KannalaBrandt(**base, **f, k1=0.05, k2=-0.01, k3=0.002, k4=-0.0005, fov_deg=210.0),
        "mei": Mei(**base, xi=1.6, k1=0.05, k2=0.2, p1=1e-3, p2=-2e-3, gamma1=60.0, gamma2=62.0, u0=49.3, v0=38.1),
        "mei_fov": Mei(
            **base, xi=0.8, k1=-0.05, k2=0.01, p1=0.0, p2=0.0, gamma1=30.0, gamma2=31.0, u0=49.3, v0=38.1, fov_deg=190.0
        ),
        "double_sphere": DoubleSphere(**base, fx=22.0, fy=23.0, cx=49.3, cy=38.1, xi=-0.15, alpha=0.58),
        "double_sphere_fov": DoubleSphere(**base, fx=22.0, fy=23.0, cx=49.3, cy=38.1, xi=0.2, alpha=0.4, fov_deg=200.0),
    }
