"""Where data came from: ``sources.json`` travels with every folder the generators make.

A folder of inputs (a cube-map tree, a fisheye folder, a photo folder) may hold
``sources.json``: a JSON list of ``{"name", "licence", "url"}``. Every command that
turns one folder into another copies it along (``cubemap2fisheye``, ``kitti360``), and
every set's data card lists it (``sample-perspectives``, ``pack-images``), so the
licence of the raw data is still on the card of the shards trained on. A folder
without it gives a card that says the source is unknown.
"""

from __future__ import annotations

from pathlib import Path

from hybridpoint.io import InputError, read_json, write_json_atomic

FILE = "sources.json"
KEYS = {"name", "licence", "url"}


def read_sources(folder: str | Path) -> list[dict]:
    """The sources recorded in ``folder/sources.json`` ([] when absent); InputError if malformed."""
    path = Path(folder) / FILE
    if not path.is_file():
        return []
    data = read_json(path)
    if not isinstance(data, list) or not all(isinstance(d, dict) and "name" in d and set(d) <= KEYS for d in data):
        raise InputError(f"{path}: expected a list of objects with 'name' and optional 'licence', 'url'")
    return data


def write_sources(folder: str | Path, sources: list[dict]) -> None:
    if sources:
        write_json_atomic(Path(folder) / FILE, sources)


def card_facts(folder: str | Path) -> dict:
    """Data-card facts (``sources``, and ``licence`` when all sources share one) of an input folder."""
    sources = read_sources(folder)
    if not sources:
        return {}
    facts: dict = {"sources": sources}
    licences = {s.get("licence") for s in sources}
    if len(licences) == 1 and None not in licences:
        facts["licence"] = f"{licences.pop()} (that of its source data)"
    return facts
