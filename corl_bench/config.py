"""Dataclass configs: presets, `--set key=value` overrides, JSON round trips.

Every algorithm (and the harness) has one config dataclass with a docstring per field; the CLI
and `--help` are built from it, and presets are named instances of it, not scattered branches.
One convention for all of them: frozen dataclasses that check themselves in `__post_init__`
(so `dataclasses.replace` and every override are checked too), and unknown keys refused, in
`--set` overrides and in records read back alike.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from typing import Any, TypeVar

C = TypeVar("C")


def _coerce(value: str, annotation: Any) -> Any:
    """Turn the text of `--set key=value` into the field's type."""
    if isinstance(annotation, str):
        annotation = eval(annotation, {"typing": typing}, {})  # noqa: S307 - annotations are ours
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value.lower() in ("none", "null"):
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg)
            except (ValueError, TypeError):
                continue
        raise ValueError(f"cannot read {value!r} as {annotation}")
    if origin is tuple:
        parts = [p for p in value.strip("()[] ").split(",") if p.strip()]
        inner = args[0] if args else str
        return tuple(_coerce(p.strip(), inner) for p in parts)
    if origin is list:
        parts = [p for p in value.strip("()[] ").split(",") if p.strip()]
        inner = args[0] if args else str
        return [_coerce(p.strip(), inner) for p in parts]
    if annotation is bool:
        low = value.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"cannot read {value!r} as a boolean (use true/false)")
    if annotation is int:
        return int(float(value)) if "e" in value.lower() else int(value)
    if annotation is float:
        return float(value)
    if annotation is str:
        return value
    return json.loads(value)


def field_docs(cls: type) -> dict[str, str]:
    """Per-field documentation: the `doc` entry of each field's metadata."""
    return {f.name: f.metadata.get("doc", "") for f in dataclasses.fields(cls)}


def doc_field(default: Any, doc: str) -> Any:
    """A dataclass field with a default and a line of documentation (shown by `--help`)."""
    if isinstance(default, (list, dict, set)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata={"doc": doc})
    return dataclasses.field(default=default, metadata={"doc": doc})


def apply_overrides(config: C, overrides: dict[str, str] | list[str] | None) -> C:
    """A copy of `config` with `key=value` overrides applied; unknown keys suggest close ones."""
    if not overrides:
        return config
    if isinstance(overrides, list):
        pairs: dict[str, str] = {}
        for item in overrides:
            if "=" not in item:
                raise ValueError(f"override {item!r} is not of the form key=value")
            k, v = item.split("=", 1)
            pairs[k.strip()] = v.strip()
        overrides = pairs
    hints = typing.get_type_hints(type(config))
    names = {f.name for f in dataclasses.fields(config)}
    changes = {}
    for key, value in overrides.items():
        if key not in names:
            from corl_bench.naming import unknown_name_error

            raise unknown_name_error(f"{type(config).__name__} field", key, sorted(names))
        changes[key] = _coerce(value, hints[key]) if isinstance(value, str) else value
    return dataclasses.replace(config, **changes)


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def from_dict(cls: type[C], data: dict[str, Any]) -> C:
    """Rebuild a config from `to_dict` output; tuples are restored from lists.

    A key the dataclass does not have is refused (a record written by other code, or a typo, must
    not be half-read silently); a missing key takes the field's default."""
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"{cls.__name__} has no field {', '.join(map(repr, unknown))}: the record was written by "
                         "other code (another corl-bench version?) or edited; remove the key or use the code "
                         "that wrote it")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        v = data[f.name]
        if typing.get_origin(hints[f.name]) is tuple and isinstance(v, list):
            v = tuple(v)
        kwargs[f.name] = v
    return cls(**kwargs)


def describe(cls: type, values: Any = None) -> str:
    """A help text listing every field, its value (from `values`, else the default) and its doc."""
    lines = []
    for f in dataclasses.fields(cls):
        if values is not None:
            value = getattr(values, f.name)
        elif f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            value = f.default_factory()  # type: ignore[misc]
        else:
            value = "?"
        lines.append(f"  {f.name} = {value!r}\n      {f.metadata.get('doc', '')}")
    return "\n".join(lines)
