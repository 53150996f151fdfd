"""``lab info``: the versions of the stack and which optional peers are present."""

from __future__ import annotations

from rich.markup import escape
from rich.table import Table

from lab.cli import console as consoles
from lab.environment import collect_environment


def info() -> None:
    """Print the versions of kinelab's stack and which optional peers were found."""
    report = collect_environment()
    out = consoles.stdout()
    table = Table(title=f"kinelab {report.kinelab}", show_header=True, header_style="bold")
    table.add_column("component")
    table.add_column("version / state")
    table.add_column("note")
    for item in report.items:
        state = item.version if item.found else "missing"
        style = None if item.found else ("yellow" if item.optional else "bold red")
        table.add_row(escape(item.name), escape(state), escape(item.note), style=style)
    out.print(table)
