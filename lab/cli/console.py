"""The CLI's consoles: results on stdout, logs and progress on stderr.

Created on first use (not at import) so that tests capturing ``sys.stdout`` see the output.
"""

from __future__ import annotations

import sys

from rich.console import Console


def stdout() -> Console:
    """A console writing to the current ``sys.stdout`` (results, tables, summaries)."""
    return Console(file=sys.stdout, soft_wrap=False, width=_width())


def stderr() -> Console:
    """A console writing to the current ``sys.stderr`` (logs, warnings, progress, errors)."""
    return Console(file=sys.stderr, soft_wrap=False, width=_width())


def _width() -> int | None:
    # rich falls back to 80 columns when not a terminal; give tables room in logs and pipes.
    return None if sys.stdout.isatty() else 120
