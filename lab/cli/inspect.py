"""``lab inspect``: show what a session file holds."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.text import Text
from rich.tree import Tree

from lab.cli import console as consoles
from lab.inspect_tree import TreeNode, session_tree
from lab.session import Session

_STYLES = {"session": "bold", "section": "bold cyan", "group": "bold blue", "dataset": "green",
           "attr": "dim", "record": "magenta", "note": "yellow"}


def inspect(
    session: Annotated[Path, typer.Argument(help="The session file (.h5).", show_default=False)],
    full: Annotated[bool, typer.Option("--full", help="Show long attribute values and "
                                       "parameters in full instead of shortened.")] = False,
) -> None:
    """Show a session file: root attributes, every group and dataset (shape, dtype,
    dims, units), run attributes and the provenance log."""
    with Session.open(session, "r") as opened:
        tree = session_tree(opened, max_value_chars=None if full else 80)
    consoles.stdout().print(_to_rich(tree))


def _to_rich(node: TreeNode, parent: Tree | None = None) -> Tree:
    label = Text(node.label, style=_STYLES.get(node.kind, ""))
    branch = Tree(label) if parent is None else parent.add(label)
    for child in node.children:
        _to_rich(child, branch)
    return branch
