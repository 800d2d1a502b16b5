"""Config dataclasses from their JSON form, every field checked against its annotated type.

Checkpoints and run records store configs as JSON (``dataclasses.asdict``); reading one back must refuse a
malformed field with a ``ValueError`` that names it by its path (``config.dit.width must be int, got 'big'``),
not fail later with an ``AttributeError`` or load a wrong value silently. Continuing stored work (a dataset, a
training run, an agent run) compares its stored settings with the requested ones by :func:`setting_differences`.
"""

from __future__ import annotations

import json
import math
import typing
from collections.abc import Iterable, Mapping
from dataclasses import asdict, fields, is_dataclass, replace
from types import NoneType, UnionType
from typing import Any


def with_given(config: Any, **values: Any) -> Any:
    """``config`` (a dataclass) with the fields of ``values`` that are not None replaced; ``config`` itself when
    every value is None (an option left unset keeps the config's own setting)."""
    given = {name: value for name, value in values.items() if value is not None}
    return replace(config, **given) if given else config


def from_json(cls: type, value: Any, where: str, legacy: Mapping[str, Any] | None = None) -> Any:
    """The config dataclass ``cls`` from its JSON form, each field type-checked by :func:`check_json`.

    Args:
        cls: the dataclass; nested dataclass fields are decoded the same way.
        value: its JSON form (a dict).
        where: the path of ``value`` in its file, used in messages and as the prefix of ``legacy``'s keys.
        legacy: what a field lacking from ``value`` means, by its path (``config.dit.stack_context``), for
            fields added after files were written; any other missing field is an error.

    Raises:
        ValueError: ``value`` is not an object, lacks or adds keys, or a field is malformed; the message names
            the keys or the field by its path under ``where``.
    """
    if not isinstance(value, dict):
        raise ValueError(f"{where} must be a JSON object, got {value!r}")
    names = [f.name for f in fields(cls) if f.init]
    legacy = {} if legacy is None else legacy
    missing = [n for n in names if n not in value and f"{where}.{n}" not in legacy]
    unknown = sorted(set(value) - set(names))
    if missing or unknown:
        raise ValueError(f"{where} has missing keys {missing} and unknown keys {unknown} (keys: {names})")
    hints = typing.get_type_hints(cls)
    kwargs = {n: check_json(hints[n], value[n], f"{where}.{n}", legacy) if n in value else legacy[f"{where}.{n}"]
              for n in names}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from exc


_JSON_TYPES: dict[type, tuple[type, ...]] = {bool: (bool,), int: (int,), float: (int, float), str: (str,)}


def check_json(hint: Any, value: Any, where: str, legacy: Mapping[str, Any] | None = None) -> Any:
    """``value`` read from JSON (or ``dataclasses.asdict``) as the annotated type ``hint``: lists become
    tuples, ints become floats, dataclasses are decoded by :func:`from_json` (with ``legacy``).

    Raises:
        ValueError: ``value`` is not of that type (a bool is no number, and floats must be finite); the
            message names ``where``.
    """
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if is_dataclass(hint):
        return from_json(hint, value, where, legacy)
    if origin is UnionType or origin is typing.Union:  # X | None, the only unions of the configs
        if value is None and NoneType in args:
            return None
        (inner,) = (a for a in args if a is not NoneType)
        return check_json(inner, value, where, legacy)
    if origin is typing.Literal:
        if isinstance(value, str) and value in args:
            return value
        raise ValueError(f"{where} must be one of {list(args)}, got {value!r}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where} must be a list, got {value!r}")
        items = args[:1] * len(value) if args[-1:] == (Ellipsis,) else args
        if len(value) != len(items):
            raise ValueError(f"{where} must be a list of {len(items)} items, got {value!r}")
        return tuple(check_json(item, v, f"{where}[{i}]", legacy) for i, (item, v) in enumerate(zip(items, value)))
    if origin is dict:
        if not isinstance(value, dict):
            raise ValueError(f"{where} must be a JSON object, got {value!r}")
        return value
    types = _JSON_TYPES.get(hint)
    if types is None:
        raise TypeError(f"{where} is annotated {hint}, which has no JSON form here")
    if not isinstance(value, types) or (isinstance(value, bool) and hint is not bool):
        raise ValueError(f"{where} must be {hint.__name__}, got {value!r}")
    if hint is float:
        if not math.isfinite(value):
            raise ValueError(f"{where} must be a finite number, got {value!r}")
        return float(value)
    return value


def setting_differences(
    stored: Mapping[str, Any], requested: Mapping[str, Any], ignore: Iterable[str] = ()
) -> list[str]:
    """The settings two JSON-ready records disagree on, as ``"key: stored vs requested"`` lines (``repr`` values),
    compared in their JSON form, nested keys dotted (``vae_stage.steps: 4 vs 8``), in key order.

    Args:
        stored: the record on disk (a dataset's protocol, a run's settings).
        requested: the record of the run that wants to continue it.
        ignore: top-level keys whose values may differ (and their nested keys).
    """
    ignored = set(ignore)
    old, new = dict(_flatten(json.loads(json.dumps(stored)))), dict(_flatten(json.loads(json.dumps(requested))))
    return [f"{key}: {old.get(key, '<unset>')!r} vs {new.get(key, '<unset>')!r}"
            for key in sorted(old.keys() | new.keys())
            if old.get(key) != new.get(key) and key.split(".")[0] not in ignored]


def json_record(config: Any) -> dict[str, Any]:
    """The config dataclass ``config`` as its JSON-ready record (paths and other values JSON lacks as strings)."""
    return json.loads(json.dumps(asdict(config), default=str))


def with_defaults(stored: Mapping[str, Any], defaults: Mapping[str, Any]) -> dict[str, Any]:
    """``stored`` with every setting it lacks, nested ones too, taken from ``defaults`` (a record written before
    those settings existed, when they were at their defaults)."""
    merged = dict(defaults)
    for key, value in stored.items():
        nested = isinstance(value, Mapping) and isinstance(defaults.get(key), Mapping)
        merged[key] = with_defaults(value, defaults[key]) if nested else value
    return merged


def check_same_run(stored: Mapping[str, Any], requested: Mapping[str, Any], ignore: Iterable[str], where: Any) -> None:
    """Refuse to continue the run stored at ``where`` with other settings than its own.

    Raises:
        ValueError: the records differ outside ``ignore``; the message lists the differences (see
            :func:`setting_differences`).
    """
    differ = setting_differences(stored, requested, ignore=ignore)
    if differ:
        raise ValueError(f"{where} holds a run with other settings (saved vs given): {'; '.join(differ)}; rerun with "
                         "the saved settings to resume it, or use another out")


def _flatten(record: dict, prefix: str = "") -> list[tuple[str, Any]]:
    """Nested settings as ``("vae_stage.steps", 4)`` pairs."""
    pairs = []
    for key, value in record.items():
        if isinstance(value, dict) and value:
            pairs += _flatten(value, f"{prefix}{key}.")
        else:
            pairs.append((f"{prefix}{key}", value))
    return pairs
