"""Virtual camera orientations for cube-map rendering.

Orientation (yaw, pitch, roll) in degrees:
``R_cube_from_cam = R_y(yaw) @ R_x(pitch) @ R_z(roll)`` where positive yaw turns the
camera right (its axis from +z towards +x), positive pitch turns it up (towards -y)
and positive roll turns it clockwise about its optical axis as seen from behind
(the camera's x axis towards +y; the scene then appears turned counter-clockwise).
Imports nothing from ``datagen``.
"""

from __future__ import annotations

import math

import numpy as np


def rotation_from_ypr(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """R_cube_from_cam (3, 3) for a virtual camera turned by yaw, pitch, roll (degrees).

    ``R = R_y(yaw) R_x(pitch) R_z(roll)``: yaw > 0 turns right (+z towards +x), pitch > 0
    turns up (+z towards -y), roll > 0 turns the camera clockwise about its axis as
    seen from behind (x towards +y).
    """
    a, b, c = (math.radians(float(v)) for v in (yaw_deg, pitch_deg, roll_deg))
    ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    return ry @ rx @ rz


def random_orientation(
    rng: np.random.Generator, max_tilt_deg: float, max_roll_deg: float
) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees: the optical axis uniform over the directions of the
    sphere whose elevation is within +-max_tilt_deg (yaw uniform, sin(pitch) uniform),
    roll uniform in [-max_roll_deg, max_roll_deg]. max_tilt_deg = 90: uniform over the sphere.
    """
    yaw = rng.uniform(-180.0, 180.0)
    s = math.sin(math.radians(max_tilt_deg))
    pitch = math.degrees(math.asin(rng.uniform(-s, s)))
    roll = rng.uniform(-max_roll_deg, max_roll_deg) if max_roll_deg > 0 else 0.0
    return float(yaw), float(pitch), float(roll)
