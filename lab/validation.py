"""Messages for people editing TOML files (rig files, skeleton definitions).

Pydantic validation errors become one line per problem,
``<file>: <key path>: <what was expected>, got <value>``, with key paths written as in the
file (``cameras[1].width``), the keys allowed at that place for an unknown key, the closest
match as a suggestion, and the options of a choice. Alternatives of one union that all failed
at the same key are merged into one line.

Cross-field checks inside model validators collect their problems in a :class:`Problems`
list and call :func:`raise_problems`, so several inconsistencies are reported together, each
with its own key path.
"""

from __future__ import annotations

import difflib
import re
import tomllib
import types
import typing
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ValidationError
from pydantic_core import PydanticCustomError

__all__ = [
    "Problems",
    "describe_toml_error",
    "describe_validation_error",
    "format_key_path",
    "format_number",
    "parse_toml_model",
    "raise_problems",
    "show_value",
    "suggest",
]

Loc = tuple[str | int, ...]
M = typing.TypeVar("M", bound=BaseModel)


def parse_toml_model(text: str, source: str, model: type[M], error: type[Exception]) -> M:
    """Parse TOML text and validate it as ``model``, raising ``error`` with readable lines.

    Parameters
    ----------
    text
        The TOML document.
    source
        The file name (or label) for messages.
    model
        The pydantic model of the whole document.
    error
        The exception class to raise (a :class:`lab.errors.ConfigError` subclass).
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{source}: {describe_toml_error(exc)}") from None
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise error(describe_validation_error(exc, source, model)) from None


class Problems(list[tuple[Loc, str]]):
    """(key path relative to the model being validated, message) pairs from cross-field checks."""

    def add(self, loc: Loc, message: str) -> None:
        """Record one problem at ``loc`` (e.g. ``("cameras", 0, "exposure_us")``)."""
        self.append((loc, message))


def raise_problems(problems: Problems) -> None:
    """Raise one pydantic error carrying every collected problem with its own key path."""
    if problems:
        summary = "; ".join(f"{format_key_path(loc)}: {msg}" for loc, msg in problems)
        raise PydanticCustomError("lab_problems", "{summary}",
                                  {"summary": summary, "problems": list(problems)})


def describe_toml_error(exc: tomllib.TOMLDecodeError) -> str:
    """``invalid TOML at line L, column C: <reason>`` from tomllib's error."""
    msg = str(exc)
    m = re.search(r"\s*\(at line (\d+), column (\d+)\)\s*$", msg)
    if m:
        return f"invalid TOML at line {m.group(1)}, column {m.group(2)}: {msg[: m.start()]}"
    m = re.search(r"\s*\(at end of document\)\s*$", msg)
    if m:
        return f"invalid TOML at the end of the file: {msg[: m.start()]}"
    return f"invalid TOML: {msg}"


def describe_validation_error(exc: ValidationError, source: str, root: type[BaseModel]) -> str:
    """Every problem of a failed validation, one ``<source>: <key path>: ...`` line each.

    Parameters
    ----------
    exc
        The error raised while validating ``root``.
    source
        The file name (or label) each line starts with.
    root
        The model class validated; its fields tell the allowed keys and choices.

    Returns
    -------
    str
        The lines joined by newlines, in file order.
    """
    merged: dict[Loc, dict[str, Any]] = {}
    fixed_lines: list[tuple[Loc, str]] = []
    for err in exc.errors(include_url=False):
        loc = tuple(p for p in err["loc"] if not _is_union_tag(p))
        if err["type"] == "lab_problems":
            for rel, msg in err["ctx"]["problems"]:
                fixed_lines.append((loc + tuple(rel), msg))
            continue
        if err["type"] == "missing" and loc and isinstance(loc[-1], int):
            loc = loc[:-1]  # a fixed-length array was too short: report it once, on the array
        described = _describe_one(err, loc, root)
        if described is None:
            continue
        expectation, value, hint = described
        entry = merged.setdefault(loc, {"expected": [], "value": _NO_VALUE, "hint": ""})
        if expectation not in entry["expected"]:
            entry["expected"].append(expectation)
        if value is not _NO_VALUE:
            entry["value"] = value
        entry["hint"] = entry["hint"] or hint
    lines: list[str] = []
    for loc, entry in merged.items():
        parts = entry["expected"]
        text = parts[0] + "".join(" or " + p.removeprefix("expected ") for p in parts[1:])
        if entry["value"] is not _NO_VALUE:
            text += f", got {show_value(entry['value'])}"
        text += entry["hint"]
        lines.append(f"{source}: {format_key_path(loc) or '(top level)'}: {text}")
    for loc, msg in fixed_lines:
        line = f"{source}: {format_key_path(loc) or '(top level)'}: {msg}"
        if line not in lines:
            lines.append(line)
    return "\n".join(lines) if lines else f"{source}: {exc}"


_NO_VALUE = object()

_SIMPLE_EXPECTATIONS = {
    "int_type": "an integer", "int_parsing": "an integer", "int_from_float": "an integer",
    "float_type": "a number", "float_parsing": "a number", "finite_number": "a finite number",
    "string_type": "a string", "bool_type": "true or false", "bool_parsing": "true or false",
    "string_too_short": "a non-empty string", "string_pattern_mismatch": "a name of letters, digits, "
    "'_', '.' and '-'",
    "model_type": "a table", "model_attributes_type": "a table", "dict_type": "a table",
}
_BOUNDS = {"greater_than": ("gt", "greater than"), "greater_than_equal": ("ge", "at least"),
           "less_than": ("lt", "less than"), "less_than_equal": ("le", "at most")}


def _describe_one(err: Any, loc: Loc, root: type[BaseModel]) -> tuple[str, Any, str] | None:
    """(expectation, value found or _NO_VALUE, hint) for one pydantic error; None to skip it."""
    described = _describe_kind(err, loc, root)
    if described is None:
        return None
    expectation, value = described
    hint = ""
    if err["type"] == "literal_error":
        hint = suggest(value, _literal_options(loc, root))
    return expectation, value, hint


def _describe_kind(err: Any, loc: Loc, root: type[BaseModel]) -> tuple[str, Any] | None:
    kind: str = err["type"]
    ctx: dict[str, Any] = err.get("ctx") or {}
    value = err.get("input", _NO_VALUE)
    if kind == "extra_forbidden":
        allowed = _allowed_keys(loc[:-1], root)
        key = str(loc[-1])
        text = "unknown key"
        if allowed:
            text += "; allowed keys here: " + ", ".join(allowed) + suggest(key, allowed)
        return text, _NO_VALUE
    if kind == "missing":
        if isinstance(value, list):  # a fixed-length array was too short
            return f"expected {_expected_for(loc, root) or 'more items'}", value
        return _missing(loc, root), _NO_VALUE
    if kind == "too_short":
        if isinstance(value, (list, tuple)) and len(value) >= ctx.get("min_length", 0):
            return None  # items failed validation; those errors are reported on their own
        return f"expected at least {ctx.get('min_length')} item(s)", value
    if kind == "too_long":
        return (f"expected {_expected_for(loc, root) or 'at most %s item(s)' % ctx.get('max_length')}",
                value)
    if kind == "literal_error":
        options = _literal_options(loc, root)
        if options:
            return "expected one of " + ", ".join(map(repr, options)), value
        return f"expected {ctx.get('expected')}", value
    if kind in _SIMPLE_EXPECTATIONS:
        return f"expected {_SIMPLE_EXPECTATIONS[kind]}", value
    if kind in ("tuple_type", "list_type"):
        return f"expected {_expected_for(loc, root) or 'an array'}", value
    if kind in _BOUNDS:
        key, words = _BOUNDS[kind]
        return f"expected a value {words} {format_number(ctx.get(key))}", value
    if kind == "value_error":
        message = str(ctx.get("error", err["msg"]))
        # a whole table as the value says nothing; a message that says what it got is complete
        shown = _NO_VALUE if isinstance(value, dict) or "got " in message else value
        return message, shown
    return str(err["msg"]), value


def _is_union_tag(part: Any) -> bool:
    """Pydantic inserts a union member's name into error locations; users never wrote those."""
    if not isinstance(part, str):
        return False
    return ((part[:1].isupper() and part.isidentifier()) or "[" in part
            or part in ("float", "int", "str", "bool", "none"))


def _missing(loc: Loc, root: type[BaseModel]) -> str:
    tp = _annotation_at(loc, root)
    if _is_model(tp):
        return f"required table [{format_key_path(loc)}] is missing"
    if (_expected_for(loc, root) or "").startswith("an array of tables"):
        return f"required array of tables [[{format_key_path(loc)}]] is missing"
    return "required key is missing"


def format_key_path(loc: Loc) -> str:
    """Render a location as a TOML key path: ``("cameras", 1, "width")`` -> ``cameras[1].width``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _is_model(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, BaseModel)


def _annotation_at(loc: Loc, root: type[BaseModel]) -> Any:
    """The type (Annotated, Optional stripped) at a key path, walking the models; None if lost."""
    current: Any = root
    for part in loc:
        origin, args = typing.get_origin(current), typing.get_args(current)
        if isinstance(part, str) and _is_model(current):
            field = current.model_fields.get(part)
            current = field.annotation if field is not None else None
        elif isinstance(part, str) and origin is dict and args:
            current = args[1]
        elif isinstance(part, int) and origin is tuple and args:
            fixed = not (len(args) == 2 and args[1] is Ellipsis)
            current = (args[part] if part < len(args) else None) if fixed else args[0]
        elif isinstance(part, int) and origin is list and args:
            current = args[0]
        else:
            return None
        current = _unwrap(current)
    return current


def _unwrap(tp: Any) -> Any:
    """Strip Annotated[...] and Optional[...] (X | None) down to X."""
    while True:
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if origin is Annotated:
            tp = args[0]
        elif origin in (typing.Union, types.UnionType) and len(args) == 2 and type(None) in args:
            tp = args[0] if args[1] is type(None) else args[1]
        else:
            return tp


def _allowed_keys(loc: Loc, root: type[BaseModel]) -> list[str]:
    model = _annotation_at(loc, root)
    return list(model.model_fields) if _is_model(model) else []


def _literal_options(loc: Loc, root: type[BaseModel]) -> list[Any]:
    tp = _annotation_at(loc, root)
    if typing.get_origin(tp) is Literal:
        return list(typing.get_args(tp))
    if typing.get_origin(tp) in (typing.Union, types.UnionType):  # e.g. float | Literal[...]
        for arg in typing.get_args(tp):
            arg = _unwrap(arg)
            if typing.get_origin(arg) is Literal:
                return list(typing.get_args(arg))
    return []


def _expected_for(loc: Loc, root: type[BaseModel]) -> str | None:
    """Describe the array expected at ``loc``: fixed-length numbers, or an array of tables."""
    tp = _annotation_at(loc, root)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is list and args:
        if _is_model(_unwrap(args[0])):
            return f"an array of tables (one [[{format_key_path(loc)}]] per entry)"
        return "an array"
    if origin is not tuple:
        return None
    if len(args) == 2 and args[1] is Ellipsis:
        if _is_model(_unwrap(args[0])):
            return f"an array of tables (one [[{format_key_path(loc)}]] per entry)"
        return "an array"
    numeric = all(_unwrap(a) in (int, float) for a in args)
    return f"an array of exactly {len(args)} {'numbers' if numeric else 'values'}"


def suggest(value: Any, options: Any) -> str:
    """`` (did you mean 'x'?)`` for the closest option to ``value``, or an empty string."""
    if not isinstance(value, str):
        return ""
    options = [o for o in options if isinstance(o, str)]
    lowered = {o.lower(): o for o in options}
    match = difflib.get_close_matches(value.lower(), list(lowered), n=1, cutoff=0.6)
    return f" (did you mean {lowered[match[0]]!r}?)" if match else ""


def format_number(value: Any) -> str:
    """A number without a spurious '.0' (100.0 -> '100', 0.5 -> '0.5')."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return str(value)


def show_value(value: Any) -> str:
    """A short, TOML-flavoured rendering of a found value for an error message."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return repr(value) if len(value) <= 60 else repr(value[:57] + "...")
    if isinstance(value, (int, float)):
        return format_number(value)
    if isinstance(value, dict):
        return "a table" + (" with keys " + ", ".join(map(str, value)) if value else " (empty)")
    is_array = isinstance(value, (list, tuple))
    text = "[" + ", ".join(map(show_value, value)) + "]" if is_array else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
