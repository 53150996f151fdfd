"""Turn pydantic validation errors into messages for people editing TOML files.

Each problem becomes one line ``<file>: <key path>: <what was expected>, got <value>``,
with key paths written as in the file (``cameras[1].width``) and, for an unknown key,
the keys allowed at that place and the closest match.
"""

from __future__ import annotations

import difflib
import typing
from typing import Any

from pydantic import BaseModel, ValidationError


def format_key_path(loc: tuple[Any, ...]) -> str:
    """Render a pydantic error location as a TOML key path (``cameras[1].sim.focal_length_px``)."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def _model_classes(annotation: Any) -> list[type[BaseModel]]:
    """All pydantic model classes reachable in one type annotation (through Optional, list, dict...)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    found: list[type[BaseModel]] = []
    for arg in typing.get_args(annotation):
        found.extend(_model_classes(arg))
    return found


def _models_at(root: type[BaseModel], loc: tuple[Any, ...]) -> list[type[BaseModel]]:
    """The model classes that may describe the table at ``loc`` (empty when not a model)."""
    current: list[type[BaseModel]] = [root]
    for part in loc:
        if isinstance(part, int):
            continue  # list index: same element models
        nxt: list[type[BaseModel]] = []
        for model in current:
            info = model.model_fields.get(str(part))
            if info is not None:
                nxt.extend(_model_classes(info.annotation))
        if not nxt:
            # a dict key or a union tag: keep looking below it with the same candidates
            for model in current:
                for info in model.model_fields.values():
                    origin = typing.get_origin(info.annotation)
                    if origin is dict:
                        nxt.extend(_model_classes(typing.get_args(info.annotation)[1]))
        current = nxt
        if not current:
            return []
    return current


def _value(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


_TYPE_WORDS = {
    "float": "a number", "int": "an integer", "string": "a string", "bool": "true or false",
    "tuple": "an array", "list": "an array", "dict": "a table", "model": "a table",
}


def _expectation(error: dict[str, Any]) -> str:
    kind = error["type"]
    ctx = error.get("ctx") or {}
    msg: str = error["msg"]
    if kind == "missing":
        return "required key is missing"
    if kind == "literal_error":
        return f"expected one of {ctx.get('expected', msg)}"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        sign = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<",
                "less_than_equal": "<="}[kind]
        bound = next(iter(ctx.values()), "?")
        return f"expected a number {sign} {bound}"
    if kind == "value_error":
        return msg.removeprefix("Value error, ")
    for prefix, words in _TYPE_WORDS.items():
        if kind.startswith(prefix) and (kind.endswith("_type") or kind.endswith("_parsing")):
            return f"expected {words}"
    if kind.endswith("_type") or kind.endswith("_parsing"):
        return "expected " + msg.removeprefix("Input should be ").removeprefix("a valid ")
    return msg[0].lower() + msg[1:] if msg else kind


def describe_validation_error(error: ValidationError, source: str, model: type[BaseModel]) -> str:
    """One line per problem: file, key path, expectation and the value found.

    Alternatives of one union that all failed at the same key are merged into one line
    ("expected a number or one of 'free', '>=0'").

    Parameters
    ----------
    error
        The pydantic error raised while validating ``model``.
    source
        The file name to start each line with.
    model
        The root model class, used to list the allowed keys for unknown ones.

    Returns
    -------
    str
        A multi-line message (a header line when there are several problems).
    """
    problems: dict[str, dict[str, Any]] = {}
    for item in error.errors(include_url=False):
        loc = tuple(p for p in item["loc"] if not _is_union_tag(p))
        path = format_key_path(loc)
        entry = problems.setdefault(path, {"expected": [], "value": _MISSING, "fixed": None})
        if item["type"] == "extra_forbidden":
            allowed: set[str] = set()
            for candidate in _models_at(model, loc[:-1]):
                allowed.update(candidate.model_fields)
            key = str(loc[-1]) if loc else ""
            text = "unknown key"
            if allowed:
                text += f"; allowed keys here: {', '.join(sorted(allowed))}"
                close = difflib.get_close_matches(key, sorted(allowed), n=1)
                if close:
                    text += f" (did you mean '{close[0]}'?)"
            entry["fixed"] = text
            continue
        expectation = _expectation(item)
        if expectation not in entry["expected"]:
            entry["expected"].append(expectation)
        value = item.get("input", _MISSING)
        if item["type"] != "missing" and not isinstance(value, dict) and "got " not in expectation:
            entry["value"] = value
    lines = []
    for path, entry in problems.items():
        if entry["fixed"] is not None:
            text = entry["fixed"]
        else:
            parts = entry["expected"]
            text = parts[0] if len(parts) == 1 else parts[0] + " or " + " or ".join(
                p.removeprefix("expected ") for p in parts[1:])
            if entry["value"] is not _MISSING:
                text += f", got {_value(entry['value'])}"
        lines.append(f"{source}: {path}: {text}")
    if len(lines) > 1:
        return f"{source}: {len(lines)} problems:\n" + "\n".join(lines)
    return lines[0] if lines else f"{source}: invalid"


_MISSING = object()


def _is_union_tag(part: Any) -> bool:
    # pydantic inserts the union member's name (e.g. 'float', 'tuple[float, float]',
    # 'LinearAllometry') into locations; users never wrote those.
    if not isinstance(part, str):
        return False
    return (part[:1].isupper() and part.isidentifier()) or "[" in part or part in (
        "float", "int", "str", "bool")


__all__ = ["describe_validation_error", "format_key_path"]
