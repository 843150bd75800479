"""`hybrid-datagen cubemap2fisheye`: parse options, build the camera and config, call datagen.cubemap.

The config is ``CubemapConfig`` (its defaults, then ``--config``, then the options given:
``hybridpoint.config.resolve``); the camera comes from ``--camera`` or ``--model/--size/--fov/--param``.
"""

from __future__ import annotations

import click

from datagen.cubemap import LAYOUTS, CubemapConfig
from datagen.cubemap import cubemap2fisheye as run
from hybridpoint.clikit import config_option, given_flags, parse_size, show_value
from hybridpoint.config import resolve
from hybridpoint.geometry import cameras
from hybridpoint.io import InputError


def _params(items: tuple[str, ...]) -> dict[str, float]:
    out = {}
    for item in items:
        key, sep, val = item.partition("=")
        try:
            if not sep or not key:
                raise ValueError
            out[key.strip()] = float(val)
        except ValueError:
            raise InputError(f"--param: expected NAME=NUMBER, got {item!r}") from None
    return out


def _orientation(text: str) -> tuple[float, float, float]:
    try:
        vals = tuple(float(v) for v in text.split(","))
        if len(vals) != 3:
            raise ValueError
    except ValueError:
        raise InputError(f"--orientation: expected YAW,PITCH,ROLL in degrees, got {text!r}") from None
    return vals


def build_camera(camera_file, model: str, size: str, fov: float, params: tuple[str, ...]):
    """The output camera: a camera file as is, or ``fisheye_like(model, size, fov, **params)``."""
    if camera_file is not None:
        return cameras.load_camera(camera_file)
    try:
        return cameras.fisheye_like(model, parse_size(size, min_side=1), fov, **_params(params))
    except TypeError as e:  # an unknown --param name
        raise InputError(f"--param: {e}") from None
    except InputError as e:
        raise InputError(f"--model/--fov/--param: {e}") from None


def _face_names(text: str) -> dict:
    return {"face_names": [n.strip() for n in text.split(",")]}


def _orientations(items: tuple[str, ...]) -> dict:
    return {"orientations": [list(_orientation(o)) for o in items]}


def _show_orientations(value) -> str:
    return " ".join(",".join(f"{v:g}" for v in o) for o in value)


CFG = CubemapConfig


@click.command("cubemap2fisheye", context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("input", type=click.Path(path_type=str))
@click.argument("out", type=click.Path(path_type=str))
@config_option(
    "--layout",
    config=CFG,
    key="layout",
    required=True,
    type=click.Choice(LAYOUTS),
    help="Input layout (never guessed).",
)
@config_option(
    "--face-names",
    config=CFG,
    key="face_names",
    to_config=_face_names,
    show=lambda v: show_value(v) or None,
    help="Face file names in the layout's order, comma separated (faces: F,R,B,L,U,D; "
    "opengl: posx,negx,posy,negy,posz,negz; omniscv: 1,...,6). A name without extension matches .png/.jpg/...",
)
@click.option(
    "--camera",
    "camera_file",
    type=click.Path(path_type=str),
    default=None,
    help="Output camera file (camera.json, calib_results.txt, KITTI-360 yaml); replaces --model/--size/--fov/--param.",
)
@click.option(
    "--model",
    default="equidistant",
    show_default=True,
    help="Camera model (design.md names) for a centred camera whose FOV circle touches the border.",
)
@click.option("--size", default="640", show_default=True, help="Output size S or WxH in pixels.")
@click.option("--fov", type=float, default=185.0, show_default=True, help="Full field of view in degrees.")
@click.option(
    "--param", "params", multiple=True, help="Model parameter NAME=VALUE (e.g. k1=0.05, xi=0.8, alpha=0.6); repeatable."
)
@config_option(
    "--rotations",
    config=CFG,
    key="rotations",
    type=int,
    help="N random virtual-camera orientations per location (seeded); 0: the fixed --orientation.",
)
@config_option(
    "--orientation",
    "orientations",
    config=CFG,
    key="orientations",
    multiple=True,
    to_config=_orientations,
    show=_show_orientations,
    help="Fixed YAW,PITCH,ROLL in degrees (yaw > 0 right, pitch > 0 up, roll > 0 clockwise); "
    "repeatable, one image each.",
)
@config_option(
    "--max-tilt",
    config=CFG,
    key="max_tilt_deg",
    type=float,
    help="Random orientations: optical axis uniform over directions within this elevation of the horizon "
    "(90 = whole sphere).",
)
@config_option(
    "--max-roll",
    config=CFG,
    key="max_roll_deg",
    type=float,
    help="Random orientations: roll uniform in [-max, max] degrees.",
)
@config_option("--seed", config=CFG, key="seed", type=int, help="Seed of the random orientations.")
@config_option("--grayscale/--colour", config=CFG, key="grayscale", help="Write 8-bit gray or RGB PNGs.")
@config_option(
    "--g2d-position-tol",
    config=CFG,
    key="g2d_position_tol",
    type=float,
    help="g2d: captures within this distance (game units) are one location.",
)
@config_option(
    "--g2d-angle-tol",
    config=CFG,
    key="g2d_angle_tol_deg",
    type=float,
    help="g2d: tolerance in degrees of a capture's rotation to a cube face direction.",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(path_type=str),
    default=None,
    help="TOML/JSON file with CubemapConfig keys, over the defaults; the options given override it.",
)
@click.option(
    "--workers",
    type=int,
    default=1,
    show_default=True,
    help="Processes (over locations); the output bytes do not depend on it.",
)
def cubemap2fisheye(input, out, camera_file, model, size, fov, params, orientations, config_file, workers, **_):
    """Convert cube maps (or panoramas, or G2D captures) in INPUT into fisheye images in OUT.

    OUT gets images/<location>_<k>.png, camera.json (the exact calibration; pixels
    outside its valid mask are black), cubemap2fisheye.json (the options) and, last,
    manifest.jsonl (one line per image: location, input files, rotation). Interrupted
    runs resume; rerunning into a non-empty OUT with other options is an error.

    \b
    Layouts: faces (a folder per location with F,R,B,L,U,D images), opengl
    (+X -X +Y -Y +Z -Z files), omniscv (1..6 = F B L R U D), dice (4x3 cross),
    horizon (6:1 strip F R B L U D), equirect (2:1 panorama, centre column = F),
    g2d (a G2D dataset folder with 6dpose_list.txt and images/).

    \b
    Examples:
      hybrid-datagen cubemap2fisheye data/cubemaps runs/fe --layout faces --model equidistant --fov 185 --size 640
      hybrid-datagen cubemap2fisheye g2d/dataset runs/gta --layout g2d --model kannala_brandt --param k1=0.02 \\
          --rotations 3 --max-tilt 30 --workers 8
      hybrid-datagen cubemap2fisheye panos/ runs/pano --layout equirect --camera camera.json \\
          --orientation 0,0,0 --orientation 90,0,0
    """
    cfg = resolve(CubemapConfig(), config_file, given_flags())
    if orientations and cfg.rotations > 0:
        raise InputError("--orientation: not with --rotations (random orientations)")
    if workers < 1:
        raise InputError(f"--workers: must be >= 1, got {workers}")
    camera = build_camera(camera_file, model, size, fov, params)
    path = run(input, out, camera, cfg, workers=workers)
    click.echo(f"wrote {path}", err=True)
