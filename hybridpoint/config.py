"""Strict dataclass configs and the one config path of every command.

A command's config is a dataclass whose field defaults (with a comment each) are the
only home of its defaults. Every command builds it the same way, ``resolve``:

1. the dataclass defaults (or a resumed run's saved config.json),
2. then ``--config FILE`` (TOML or JSON; unknown keys are an error naming the file),
3. then only the flags the user gave (``hybridpoint.clikit.config_option`` and
   ``given_flags``: a flag left at its default never overrides the file),
4. then ``validate``: the config's own ``validate()`` method (and those of the configs
   nested in it), the one place its values are checked.

Usage::

    @dataclass
    class TrainConfig:
        lr: float = 1e-3          # Adam learning rate (paper: 1e-3)
        det: DetectorLossConfig = field(default_factory=DetectorLossConfig)

    cfg = merge(TrainConfig(), load_toml("exp.toml"))   # InputError on a typo
    cfg = resolve(TrainConfig(), "exp.toml", {"lr": 0.01})  # file, then flags, then validate
    to_dict(cfg)                                          # plain JSON-able dict, saved with every run
"""

from __future__ import annotations

import dataclasses
import json
import sys
import typing
from pathlib import Path
from typing import Any, TypeVar

from .io import InputError, read_json

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

T = TypeVar("T")


def to_dict(cfg: Any) -> Any:
    """A dataclass (nested) as plain dicts/lists, JSON-serialisable."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    return cfg


def merge(base: T, overrides: dict | None, where: str = "config") -> T:
    """Return a copy of dataclass ``base`` with ``overrides`` applied recursively.

    Unknown keys raise InputError naming the dotted key and ``where`` (e.g. the file).
    Values are converted to the field's type where that is unambiguous (int -> float,
    list -> tuple); a value of the wrong kind is an error.
    """
    if not overrides:
        return dataclasses.replace(base)
    if not isinstance(overrides, dict):
        raise InputError(f"{where}: expected a table, got {type(overrides).__name__}")
    hints = typing.get_type_hints(type(base))
    fields = {f.name: f for f in dataclasses.fields(base)}
    changes = {}
    for key, value in overrides.items():
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise InputError(f"{where}: unknown key '{key}' (known: {known})")
        current = getattr(base, key)
        if dataclasses.is_dataclass(current):
            changes[key] = merge(current, value, f"{where}.{key}")
        else:
            changes[key] = _coerce(value, hints.get(key), f"{where}.{key}")
    return dataclasses.replace(base, **changes)


def _coerce(value: Any, hint: Any, where: str) -> Any:
    if hint is None:
        return value
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except InputError:
                continue
        raise InputError(f"{where}: value {value!r} does not match {hint}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise InputError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, where) for v, a in zip(value, args))
        inner = args[0] if args else None
        out = [_coerce(v, inner, where) for v in value]
        return tuple(out) if origin is tuple else out
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise InputError(f"{where}: expected true/false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise InputError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def load_toml(path: str | Path) -> dict:
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: invalid TOML ({e})") from None


def from_file(base: T, path: str | Path) -> T:
    """Merge a TOML or JSON file over ``base``."""
    path = Path(path)
    data = read_json(path) if path.suffix == ".json" else load_toml(path)
    return merge(base, data, str(path))


def validate(cfg: T) -> T:
    """Run the checks of a config: the ``validate()`` method of each nested config (inner
    first) and then its own, where they have one. Returns ``cfg``; InputError naming the
    option or key of the first bad value."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            validate(value)
    check = getattr(cfg, "validate", None)
    if callable(check):
        check()
    return cfg


def resolve(base: T, config_file: str | Path | None = None, flags: dict | None = None, where="command line") -> T:
    """The one config path of every command: ``base`` (the dataclass defaults, or a resumed
    run's saved config merged over them), then ``config_file`` (TOML/JSON), then ``flags``
    (a nested dict of only the options the user gave), then ``validate``."""
    cfg = merge(from_file(base, config_file) if config_file else base, flags, where)
    try:
        return validate(cfg)
    except InputError as e:
        if config_file is None or str(e).startswith(str(config_file)):
            raise
        try:  # name the file when its values are what fails (the same flags pass without it)
            validate(merge(base, flags, where))
        except InputError:
            raise e from None
        raise InputError(f"{config_file}: {e}") from None


def nested(flat: dict[str, Any]) -> dict:
    """{"a.b": 1, "c": 2} -> {"a": {"b": 1}, "c": 2} (dotted keys into nested tables)."""
    out: dict = {}
    for key, value in flat.items():
        *parents, last = key.split(".")
        d = out
        for p in parents:
            d = d.setdefault(p, {})
        d[last] = value
    return out


def default_of(cls: type, key: str) -> Any:
    """The default of a (dotted) key of config dataclass ``cls``, e.g. ``default_of(TrainConfig, "data.workers")``."""
    value: Any = cls()
    for part in key.split("."):
        value = getattr(value, part)
    return value


def config_json(cfg: Any) -> str:
    """Canonical JSON of a config (sorted keys): what digests and shard attributes store."""
    return json.dumps(to_dict(cfg), sort_keys=True, separators=(",", ":"))
