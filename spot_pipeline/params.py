"""Stage parameters: defaults < manifest `params:` < CLI `--set stage.field=value`."""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any

import yaml

from spot_pipeline.errors import InputError


def parse_set_options(options: list[str]) -> dict[str, dict[str, Any]]:
    """Parse `stage.field=value` strings; values are read as YAML scalars or lists."""
    overrides: dict[str, dict[str, Any]] = {}
    for option in options:
        key, sep, text = option.partition("=")
        stage, dot, name = key.strip().partition(".")
        if not sep or not dot or not stage or not name:
            raise InputError(None, f"--set {option!r}: expected STAGE.PARAM=VALUE")
        try:
            value = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError:
            value = text
        overrides.setdefault(stage, {})[name] = value
    return overrides


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, arg, where)
            except InputError as exc:
                errors.append(exc)
        raise errors[0]
    if origin is typing.Literal:
        if value in args:
            return value
        raise InputError(None, f"{where}: must be one of {', '.join(map(repr, args))}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise InputError(None, f"{where}: expected a list, got {value!r}")
        item = args[0] if args else Any
        items = [_coerce(v, item, where) for v in value]
        return tuple(items) if origin is tuple else items
    if annotation is bool:
        if isinstance(value, bool):
            return value
    elif annotation is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif annotation is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif annotation is str:
        if isinstance(value, (str, int, float)) and not isinstance(value, bool):
            return str(value)
    else:
        return value
    name = getattr(annotation, "__name__", str(annotation))
    raise InputError(None, f"{where}: expected {name}, got {value!r}")


def build_params(params_type: type, stage: str, layers: list[tuple[str, Mapping[str, Any]]]) -> Any:
    """Apply override layers (source name, {field: value}) to a Params dataclass, in order."""
    hints = typing.get_type_hints(params_type)
    fields = {f.name for f in dataclasses.fields(params_type)}
    values: dict[str, Any] = {}
    for source, overrides in layers:
        for name, value in overrides.items():
            where = f"{source}: {stage}.{name}"
            if name not in fields:
                known = ", ".join(sorted(fields)) or "none"
                raise InputError(None, f"{where}: unknown parameter (known: {known})")
            values[name] = _coerce(value, hints[name], where)
    return params_type(**values)
