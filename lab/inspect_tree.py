"""A tree description of a session's contents, for ``lab inspect`` and for logs.

:func:`session_tree` walks an open :class:`~lab.session.Session` and returns plain
:class:`TreeNode` objects (no rich, no printing): the root attributes, every group
and dataset with shape, dtype, dims and units, their attributes (run attributes
included), and the provenance records. The CLI renders the tree with rich;
:func:`render_text` gives an indented plain-text form.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np

from lab.provenance import LOG_PATH, parse_utc
from lab.session import Session

#: Node kinds, used by renderers to pick a style.
NODE_KINDS: tuple[str, ...] = ("session", "section", "group", "dataset", "attr", "record", "note")


@dataclasses.dataclass
class TreeNode:
    """One line of the description and the lines below it.

    Attributes
    ----------
    label : str
        The text of the line.
    kind : str
        One of :data:`NODE_KINDS`.
    children : list of TreeNode
        Nested lines.
    """

    label: str
    kind: str = "group"
    children: list[TreeNode] = dataclasses.field(default_factory=list)

    def add(self, label: str, kind: str) -> TreeNode:
        """Append a child and return it."""
        child = TreeNode(label, kind)
        self.children.append(child)
        return child


def session_tree(session: Session, *, max_value_chars: int | None = 80) -> TreeNode:
    """Describe everything in a session.

    Parameters
    ----------
    session
        An open session (read-only is enough).
    max_value_chars
        Attribute values and parameters longer than this are shortened with ``…``;
        None shows them in full.

    Returns
    -------
    TreeNode
        The root node (kind ``"session"``): an ``attributes`` section, one node per
        top-level group, and a ``provenance`` section.
    """
    attrs = session.read_attrs("/")
    root = TreeNode(f"{session.path.name}  ({attrs.get('schema', '?')} "
                    f"{attrs.get('schema_version', '?')})", "session")
    section = root.add("attributes", "section")
    for key, value in attrs.items():
        section.add(f"{key} = {format_value(value, max_value_chars)}", "attr")
    for name in session.children("/", include_hidden=True):
        if "/" + name == LOG_PATH.rsplit("/", 1)[0]:
            continue  # shown as the provenance section below
        _add_member(root, session, "/" + name, max_value_chars)
    records = session.provenance()
    prov = root.add(f"provenance ({len(records)} record{'' if len(records) == 1 else 's'})",
                    "section")
    for i, record in enumerate(records, start=1):
        _add_record(prov, i, record, max_value_chars)
    return root


def _add_member(parent: TreeNode, session: Session, path: str, limit: int | None) -> None:
    name = path.rsplit("/", 1)[-1]
    if name.startswith("."):
        parent.add(f"{name}  (incomplete run left by an interrupted step; removed when the "
                   "session is next opened for writing)", "note")
        return
    info = session.describe(path)
    if info.is_group:
        node = parent.add(f"{name}/", "group")
    else:
        dims = ", ".join(info.dims)
        shape = str(tuple(info.shape or ()))
        node = parent.add(f"{name}  {shape}  {info.dtype}  dims ({dims})  units "
                          f"{info.units if info.units is not None else '?'}", "dataset")
    for key, value in info.attrs.items():
        node.add(f"@{key} = {format_value(value, limit)}", "attr")
    if info.is_group:
        for child in session.children(path, include_hidden=True):
            _add_member(node, session, f"{path}/{child}", limit)


def _add_record(parent: TreeNode, index: int, record: dict[str, Any], limit: int | None) -> None:
    start, end = record.get("started_utc", "?"), record.get("ended_utc", "?")
    try:
        duration = f"{(parse_utc(end) - parse_utc(start)).total_seconds():.3g} s"
    except (TypeError, ValueError):
        duration = "?"
    node = parent.add(f"{index}. {record.get('command', '?')}  [{record.get('status', '?')}]  "
                      f"{start} → {end} ({duration})  kinelab {record.get('lab_version', '?')}",
                      "record")
    params = record.get("parameters") or {}
    if isinstance(params, dict) and params:
        group = node.add("parameters", "section")
        for key, value in params.items():
            group.add(f"{key} = {format_value(value, limit)}", "attr")
    outputs = record.get("outputs") or []
    if outputs:
        group = node.add("outputs", "section")
        for out in outputs:
            group.add(str(out), "attr")


def format_value(value: Any, max_chars: int | None = 80) -> str:
    """One-line text of an attribute or parameter value, shortened to ``max_chars``."""
    if isinstance(value, np.ndarray):
        text = np.array2string(value, threshold=12, max_line_width=10_000, separator=", ")
    elif isinstance(value, (dict, list)):
        text = json.dumps(value, ensure_ascii=False)
    else:
        text = str(value)
    text = " ".join(text.split()) if "\n" in text else text
    if max_chars is not None and len(text) > max_chars:
        text = text[: max(1, max_chars - 1)] + "…"
    return text


def render_text(node: TreeNode, indent: str = "  ") -> str:
    """The tree as indented plain text, one node per line."""
    lines: list[str] = []

    def walk(current: TreeNode, depth: int) -> None:
        lines.append(indent * depth + current.label)
        for child in current.children:
            walk(child, depth + 1)

    walk(node, 0)
    return "\n".join(lines)
