"""`--set key=value`: the one parser of the command lines (train: TrainConfig fields; evaluate: EnvParams).

    config = apply_overrides(get_config("cpu"), ["lr=3e-4", "replay.n_step=5", "exploration.off_step=none"])
    parse_fields(EnvParams, {"grid_shape": "(16, 16, 24)"}, "EnvParams")   # {"grid_shape": (16, 16, 24)}

Values are parsed by the field's annotation (`parse_value`), so the same text
means the same thing on every command line.
"""

from __future__ import annotations

import ast
import dataclasses
import types
import typing
from typing import Any, Literal

from agents.config import PARTS, TrainConfig
from agents.legacy import LEGACY_FIELDS, LEGACY_ZERO_IS_NONE


def parse_value(name: str, kind: Any, text: str) -> Any:
    """`text` as a value of the annotated type `kind`; ValueError naming `name` if it is not one.

    Optional fields take none/off/null; bools true/false/yes/no/on/off/1/0;
    ints accept 1_000 and 1e6 (if integral); floats accept inf; tuples a
    Python literal such as (16, 16, 24).
    """
    text = text.strip()
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.lower() in ("none", "off", "null"):
            return None
        return parse_value(name, next(a for a in args if a is not type(None)), text)
    if origin is Literal:
        if text not in args:
            raise ValueError(f"{name} must be one of {', '.join(map(str, args))}, got {text!r}")
        return text
    if kind is bool:
        lowered = text.lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{name} expects a boolean (true/false), got {text!r}")
    if kind is int:
        try:
            value = float(text.replace("_", ""))
        except ValueError:
            raise ValueError(f"{name} expects an integer, got {text!r}") from None
        if not value.is_integer():
            raise ValueError(f"{name} expects an integer, got {text!r}")
        return int(value)
    if kind is float:
        try:
            return float(text.replace("_", ""))
        except ValueError:
            raise ValueError(f"{name} expects a number, got {text!r}") from None
    if origin is tuple:
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            raise ValueError(f"{name} expects a tuple such as (1, 2), got {text!r}") from None
        return tuple(value) if isinstance(value, (tuple, list)) else (value,)
    return text


def split_assignment(assignment: str) -> tuple[str, str]:
    if "=" not in assignment:
        raise ValueError(f"--set expects key=value, got {assignment!r}")
    key, text = assignment.split("=", 1)
    return key.strip(), text


def parse_fields(cls: type, assignments: dict[str, str], what: str) -> dict[str, Any]:
    """{field: value} of the dataclass `cls`, each text parsed by the field's annotated type."""
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(assignments) - set(hints))
    if unknown:
        raise ValueError(f"unknown {what} field {unknown[0]!r}; known: {', '.join(sorted(hints))}")
    return {k: parse_value(k, hints[k], v) for k, v in assignments.items()}


def _resolve_key(key: str) -> tuple[str, str]:
    """(part, field) of `part.field`, or of a bare field name (unique across parts, or an old flat name)."""
    if "." in key:
        part, field = key.split(".", 1)
        if part in PARTS and field in {f.name for f in dataclasses.fields(PARTS[part])}:
            return part, field
        raise ValueError(f"unknown config field {key!r}")
    owners = [part for part, cls in PARTS.items() if key in {f.name for f in dataclasses.fields(cls)}]
    if len(owners) == 1:
        return owners[0], key
    if key in LEGACY_FIELDS:
        return LEGACY_FIELDS[key]
    known = sorted(f"{p}.{f.name}" for p, cls in PARTS.items() for f in dataclasses.fields(cls))
    raise ValueError(f"unknown config field {key!r}; known: name, seed, {', '.join(known)}")


def apply_overrides(config: TrainConfig, assignments: list[str] | tuple[str, ...]) -> TrainConfig:
    """Apply `key=value` strings (the CLI's `--set`) to `config`; validates the result.

    key is `part.field` (`replay.n_step`), a field name that only one part has
    (`n_step`), an old flat name (`per_scheme`), `name` or `seed`.
    """
    top: dict[str, Any] = {}
    per_part: dict[str, dict[str, str]] = {}
    for assignment in assignments:
        key, text = split_assignment(assignment)
        if key in ("name", "seed"):
            top[key] = parse_value(key, str if key == "name" else int, text)
            continue
        part, field = _resolve_key(key)
        if key in LEGACY_ZERO_IS_NONE and text.strip() == "0":
            text = "none"
        per_part.setdefault(part, {})[field] = text
    problems, parts = [], {}
    for part, fields in per_part.items():
        try:
            parts[part] = dataclasses.replace(getattr(config, part), **parse_fields(PARTS[part], fields, part))
        except ValueError as error:
            problems.append(str(error))
    if problems:
        raise ValueError("; ".join(problems))
    return dataclasses.replace(config, **top, **parts)
