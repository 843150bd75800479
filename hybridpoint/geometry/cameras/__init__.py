"""Camera models: project / unproject over any leading shape, JSON round trip, resizing.

The package: ``base`` (the :class:`CameraModel` contract, conventions and validity rule,
the registry :data:`MODELS` and :func:`camera_from_dict`), one module per model family
(``pinhole``; ``radial``: equidistant, equisolid, stereographic, orthographic;
``kannala_brandt`` (OpenCV fisheye); ``mei`` (unified, camodocal / KITTI-360);
``double_sphere`` (Usenko et al. 2018); ``ocam`` (Scaramuzza / OCamCalib)), ``readers``
(camera JSON, :func:`read_ocam_calib`, :func:`read_kitti360_yaml`, :func:`load_camera`)
and ``factory`` (:func:`fisheye_like`, :func:`fov_limit_deg`).

A new model is one new module here: a frozen dataclass subclass of :class:`CameraModel`
decorated with ``@register``. Every module of the package is imported below (found by
``pkgutil``), so its model is in :data:`MODELS`, readable from JSON and offered by
:func:`fisheye_like` (if it implements ``_centred``), and the coverage test of
tests/hybridpoint/geometry/test_cameras.py runs over it.
"""

from __future__ import annotations

import importlib
import pkgutil

from .base import FISHEYE_DEFAULTS, MODELS, CameraError, CameraModel, camera_from_dict, normalize, register
from .double_sphere import DoubleSphere
from .factory import fisheye_like, fov_limit_deg
from .kannala_brandt import KannalaBrandt
from .mei import Mei
from .ocam import OCAM_INVPOL_TOL_PX, OCam
from .pinhole import Pinhole
from .radial import Equidistant, Equisolid, Orthographic, Stereographic
from .readers import camera_from_json, load_camera, read_kitti360_yaml, read_ocam_calib, save_camera

# the model modules not named above (a new model file) register themselves on import
for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")
del _module

__all__ = [
    "FISHEYE_DEFAULTS",
    "MODELS",
    "OCAM_INVPOL_TOL_PX",
    "CameraError",
    "CameraModel",
    "DoubleSphere",
    "Equidistant",
    "Equisolid",
    "KannalaBrandt",
    "Mei",
    "OCam",
    "Orthographic",
    "Pinhole",
    "Stereographic",
    "camera_from_dict",
    "camera_from_json",
    "fisheye_like",
    "fov_limit_deg",
    "load_camera",
    "normalize",
    "read_kitti360_yaml",
    "read_ocam_calib",
    "register",
    "save_camera",
]
