"""Data cards: ``DATACARD.md`` for every shard set, rendered from its config and statistics.

The card follows ``data_cards/TEMPLATE.md``: a YAML front matter block of machine-readable
facts (each value is written as JSON, which YAML 1.2 reads as is, so any YAML or JSON
parser gets the same values), then prose sections: summary, intended and out-of-scope
uses, structure, how it was made, limitations, citation.

Statistics come from reading the written shards back (no images are decompressed):
counts, image sizes, views per sample, fisheye camera models, the range of every
homography parameter actually drawn, perspective focal lengths, distinct sources and
groups, keypoints per image. A card is written before ``index.json`` and digests the
exact bytes ``index.json`` will have, so it cannot drift from the data. It holds no
timestamps: the same set gives the same card.

Generators pass extra facts as ``card_facts`` (all optional):
``name`` (str), ``summary`` (str), ``generator`` (the command line, str), ``licence``
(of the set, str), ``sources`` (list of ``{"name", "licence", "url"}``), ``seeds``
(anything JSON), ``splits`` (e.g. ``{"split": "train", "by": "source location"}``),
``intended_uses`` / ``out_of_scope`` / ``limitations`` (lists of str), ``notes`` (str).
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from pathlib import Path

import numpy as np

from hybridpoint.io import write_text_atomic
from hybridpoint.shards import CARD, PARAM_NAMES, config_to_json, index_bytes

FACT_KEYS = (
    "name",
    "summary",
    "generator",
    "licence",
    "sources",
    "seeds",
    "splits",
    "intended_uses",
    "out_of_scope",
    "limitations",
    "notes",
)

# The paper's venue and year are not in paper.tex; cite it by title and authors only.
CITATION = """@misc{meratrujillo_hybridpoint,
  title       = {Self-supervised Interest Point Detection and Description for Fisheye and Perspective Images},
  author      = {Mera-Trujillo, Marcela and Patel, Shivang and Gu, Yu and Doretto, Gianfranco},
  institution = {West Virginia University}
}"""

_DATASETS = {
    "hybrid": [
        ("fisheye/image", "(N, H, W) uint8", "fisheye image, grayscale unless the set is colour (N, H, W, 3)"),
        ("fisheye/camera", "(N,) UTF-8", "camera JSON of the fisheye image at the stored resolution"),
        ("perspective/image", "(N, K, h, w) uint8", "the K perspective views"),
        ("perspective/K", "(N, K, 3, 3) float64", "perspective intrinsics"),
        ("perspective/H", "(N, K, 3, 3) float64", "ray-space homography: x2 ~ K H r for a fisheye ray r"),
        ("perspective/params", "(N, K, 9) float64", "a, sx, sy, kx, ky, hx, hy, tx, ty (NaN for a real rig's view)"),
        ("source/id", "(N,) UTF-8", "source location / image id"),
        ("source/group", "(N,) UTF-8", "difficulty group (only when present)"),
    ],
    "images": [
        ("image", "(N, H, W) uint8", "perspective photo"),
        ("source/id", "(N,) UTF-8", "source image id"),
    ],
    "shapes": [
        ("image", "(N, H, W) uint8", "synthetic image of geometric primitives"),
        ("keypoints", "(N, M, 2) float32", "interest points (x, y), NaN-padded"),
        ("num_keypoints", "(N,) int32", "number of valid rows of keypoints"),
        ("source/id", "(N,) UTF-8", "sample id"),
    ],
}

_SUMMARY = {
    "hybrid": "Fisheye images, each with K perspective views synthesised from it by hybrid homographies "
    "(x2 ~ K H r, paper section 4), for training interest points that match across fisheye "
    "and perspective cameras.",
    "images": "Perspective photographs resized for Homographic Adaptation "
    "(pseudo-label generation, paper section 3.3).",
    "shapes": "Synthetic images of geometric primitives with their interest points (junctions, corners, "
    "blob centres), for pre-training the detector (paper section 3.3).",
}

_USES = {
    "hybrid": [
        "joint detector/descriptor training on fisheye/perspective pairs (paper eq. Loss)",
        "evaluation of repeatability and matching between fisheye and perspective views",
    ],
    "images": ["Homographic Adaptation: generating detector pseudo-labels on real perspective images"],
    "shapes": ["self-supervised pre-training of the interest point detector (MagicPoint-style)"],
}

_NO_IDENTIFICATION = "any identification of people, vehicles or places in the images"
_OUT_OF_SCOPE = {
    "hybrid": [
        "metric 3D reconstruction or depth: views are related by ray-space homographies of a central "
        "camera, not by real camera motion",
        _NO_IDENTIFICATION,
    ],
    "images": [
        "evaluation of fisheye/perspective matching: the set holds single perspective images without correspondences",
        _NO_IDENTIFICATION,
    ],
    "shapes": ["evaluating detectors on real images, or training descriptors (no correspondences)"],
}

_LIMITS = {
    "hybrid": [
        "perspective views are warped from the fisheye image (bilinear): they carry its blur and "
        "resolution, not those of a real perspective camera",
        "the hybrid homography assumes a shared projection centre (distant scene)",
    ],
    "images": ["images are resized without cropping; aspect ratios may change"],
    "shapes": ["synthetic primitives only: no texture, lighting or lens effects of real images"],
}


def _minmax(a: np.ndarray) -> list | None:
    a = a[np.isfinite(a)]
    return [float(a.min()), float(a.max())] if a.size else None


def set_statistics(set_dir: str | Path, index: dict) -> dict:
    """Facts of a written set, read from its shards (image data is not decompressed).

    Returns a dict: ``count``, ``num_shards``, ``bytes``, ``image_size`` ([w, h] of
    the (fisheye) image), ``colour``, and per kind: hybrid ``views_per_sample``,
    ``perspective_size`` [w, h], ``camera_models`` {model: samples}, ``fisheye_cameras``
    (distinct camera JSONs), ``parameter_ranges`` {name: [min, max] or None},
    ``synthetic_views`` / ``real_rig_views``, ``focal_range`` [min, max] of K's fx, fy;
    shapes ``keypoints_per_image`` {min, mean, max}; all ``sources`` (distinct
    ``source/id``) and ``groups`` {group: samples} when present.
    """
    import h5py  # off the start-up path: h5py (hybrid-datagen --help imports cards)

    set_dir = Path(set_dir)
    kind = index["kind"]
    models: Counter = Counter()
    cameras: set[str] = set()
    groups: Counter = Counter()
    ids: set[str] = set()
    params, focals, nkp = [], [], []
    image_shape = persp_shape = None
    for e in index["shards"]:
        with h5py.File(set_dir / e["name"], "r") as f:
            ids.update(f["source/id"].asstr()[()])
            if "source/group" in f:
                groups.update(f["source/group"].asstr()[()])
            img = f["fisheye/image" if kind == "hybrid" else "image"]
            image_shape = img.shape[1:]
            if kind == "hybrid":
                persp_shape = f["perspective/image"].shape[1:]
                for text in f["fisheye/camera"].asstr()[()]:
                    cameras.add(text)
                    models[json.loads(text).get("model", "?")] += 1
                params.append(f["perspective/params"][()].reshape(-1, len(PARAM_NAMES)))
                K = f["perspective/K"][()]
                focals.append(np.concatenate([K[..., 0, 0].ravel(), K[..., 1, 1].ravel()]))
            if kind == "shapes":
                nkp.append(f["num_keypoints"][()])
    stats = {
        "count": int(index["count"]),
        "num_shards": len(index["shards"]),
        "bytes": int(sum(e["bytes"] for e in index["shards"])),
        "image_size": [int(image_shape[1]), int(image_shape[0])],
        "colour": len(image_shape) == 3,
        "sources": len(ids),
    }
    if groups:
        stats["groups"] = dict(sorted(groups.items()))
    if kind == "hybrid":
        p = np.concatenate(params)
        real = np.isnan(p).all(axis=1)
        stats.update(
            {
                "views_per_sample": int(persp_shape[0]),
                "perspective_size": [int(persp_shape[2]), int(persp_shape[1])],
                "camera_models": dict(sorted(models.items())),
                "fisheye_cameras": len(cameras),
                "synthetic_views": int((~real).sum()),
                "real_rig_views": int(real.sum()),
                "parameter_ranges": {n: _minmax(p[~real, j]) for j, n in enumerate(PARAM_NAMES)},
                "focal_range": _minmax(np.concatenate(focals)),
            }
        )
    if kind == "shapes":
        n = np.concatenate(nkp)
        stats["keypoints_per_image"] = {"min": int(n.min()), "mean": round(float(n.mean()), 3), "max": int(n.max())}
    return stats


def front_matter(index: dict, stats: dict, facts: dict) -> dict:
    """The machine-readable facts of the card (the YAML front matter), in a fixed key order."""
    config = index["config"]
    fm = {
        "dataset_name": facts.get("name", f"{index['kind']} shard set"),
        "format": f"{index['format']} v{index['version']}",
        "kind": index["kind"],
        "generator": index["created_by"],
        "generator_command": facts.get("generator"),
        "config_sha256": hashlib.sha256(config_to_json(config).encode()).hexdigest(),
        "index_sha256": hashlib.sha256(index_bytes(index)).hexdigest(),
        "count": stats["count"],
        "num_shards": stats["num_shards"],
        "bytes": stats["bytes"],
        "image_size": stats["image_size"],
        "colour": stats["colour"],
    }
    for k in (
        "views_per_sample",
        "perspective_size",
        "camera_models",
        "fisheye_cameras",
        "synthetic_views",
        "real_rig_views",
        "parameter_ranges",
        "focal_range",
        "keypoints_per_image",
    ):
        if k in stats:
            fm[k] = stats[k]
    fm["distinct_sources"] = stats["sources"]
    if "groups" in stats:
        fm["groups"] = stats["groups"]
    fm["seeds"] = facts.get("seeds", config.get("seed"))
    fm["splits"] = facts.get("splits")
    fm["licence"] = facts.get("licence")
    fm["sources"] = facts.get("sources", [])
    return fm


def _yaml(fm: dict) -> str:
    # JSON values are valid YAML 1.2 flow scalars/collections: one key per line.
    return "\n".join(f"{k}: {json.dumps(v)}" for k, v in fm.items())


def parse_front_matter(text: str) -> dict:
    """Read back the front matter of a card written by ``render_card`` (keys -> values)."""
    lines = text.splitlines()
    if not lines or lines[0] != "---":
        raise ValueError("card has no front matter")
    out = {}
    for line in lines[1:]:
        if line == "---":
            return out
        key, _, value = line.partition(": ")
        out[key] = json.loads(value)
    raise ValueError("front matter is not closed")


def _bullets(items) -> str:
    return "\n".join(f"- {s}" for s in items)


def render_card(index: dict, stats: dict, facts: dict | None = None) -> str:
    """The text of ``DATACARD.md`` (front matter + prose sections of data_cards/TEMPLATE.md)."""
    facts = dict(facts or {})
    unknown = sorted(set(facts) - set(FACT_KEYS))
    if unknown:
        raise ValueError(f"card_facts: unknown keys {unknown} (known: {', '.join(FACT_KEYS)})")
    kind = index["kind"]
    fm = front_matter(index, stats, facts)
    w, h = stats["image_size"]
    size = f"{w}x{h}{' RGB' if stats['colour'] else ' grayscale'}"
    lines = [
        "---",
        _yaml(fm),
        "---",
        "",
        f"# {fm['dataset_name']}",
        "",
        "## Summary",
        "",
        facts.get("summary", _SUMMARY[kind]),
        "",
    ]
    what = {
        "hybrid": f"{stats['count']} fisheye images ({size}), each with {stats.get('views_per_sample')} "
        f"perspective views ({stats.get('perspective_size', [0, 0])[0]}x{stats.get('perspective_size', [0, 0])[1]})",
        "images": f"{stats['count']} images ({size})",
        "shapes": f"{stats['count']} images ({size}) with "
        f"{stats.get('keypoints_per_image', {}).get('mean')} keypoints per image on average",
    }[kind]
    lines += [
        f"{what}, from {stats['sources']} distinct sources, in {stats['num_shards']} shards ({stats['bytes']} bytes).",
        "",
    ]
    lines += [
        "## Intended uses",
        "",
        _bullets(facts.get("intended_uses", _USES[kind])),
        "",
        "## Out-of-scope uses",
        "",
        _bullets(facts.get("out_of_scope", _OUT_OF_SCOPE[kind])),
        "",
    ]
    lines += [
        "## Structure",
        "",
        "```",
        "index.json          shard list with counts, sizes, sha256; the config",
        "shard-00000.h5 ...  HDF5 shards (format hybridpoint-shard v1, see design.md)",
        "DATACARD.md         this card",
        "```",
        "",
        "| dataset | shape, type | content |",
        "| --- | --- | --- |",
    ]
    lines += [f"| `{n}` | {s} | {c} |" for n, s, c in _DATASETS[kind]]
    lines += ["", "Chunked one sample per chunk, deflate; root attributes format, version, kind, count, config.", ""]
    lines += ["## How it was made", ""]
    if facts.get("generator"):
        lines += [f"Command: `{facts['generator']}`", ""]
    lines += [
        f"Made by {index['created_by']} with this config (sha256 `{fm['config_sha256']}`):",
        "",
        "```json",
        json.dumps(index["config"], indent=2, sort_keys=True),
        "```",
        "",
    ]
    if kind == "hybrid" and stats.get("synthetic_views"):
        lines += [
            "Homography parameters actually drawn (min, max over all synthetic views):",
            "",
            "| parameter | min | max |",
            "| --- | --- | --- |",
        ]
        for n, r in stats["parameter_ranges"].items():
            lines.append(f"| {n} | {r[0]:.6g} | {r[1]:.6g} |" if r else f"| {n} | - | - |")
        lines.append("")
    if fm["sources"]:
        lines += ["Sources:", ""]
        lines += [
            f"- {s.get('name', '?')}: licence {s.get('licence', 'unknown')}" + (f", {s['url']}" if s.get("url") else "")
            for s in fm["sources"]
        ]
        lines.append("")
    if facts.get("notes"):
        lines += [facts["notes"], ""]
    lines += [
        "## Limitations",
        "",
        _bullets(list(facts.get("limitations", [])) + _LIMITS[kind]),
        "",
        "## Citation",
        "",
        "```bibtex",
        CITATION,
        "```",
        "",
    ]
    return "\n".join(lines)


def write_card(set_dir: str | Path, index: dict, facts: dict | None = None) -> Path:
    """Write ``<set>/DATACARD.md`` for ``index`` (the card writer ``generate_set`` calls)."""
    set_dir = Path(set_dir)
    text = render_card(index, set_statistics(set_dir, index), facts)
    write_text_atomic(set_dir / CARD, text)
    return set_dir / CARD
