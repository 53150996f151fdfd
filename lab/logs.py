"""Logging setup, called by the CLI only: library modules just use ``logging.getLogger(__name__)``."""

from __future__ import annotations

import logging

from rich.console import Console
from rich.logging import RichHandler

_PACKAGES = ("lab", "acq", "detect", "recon", "analysis")


def configure_logging(verbosity: int = 0, *, console: Console | None = None) -> None:
    """Send kinelab's log records to stderr through rich.

    Parameters
    ----------
    verbosity
        -1 quiet (errors only), 0 warnings and info from kinelab, 1 debug from
        kinelab, 2 debug from everything.
    console
        The rich console (stderr) to write to; a new one when omitted.
    """
    console = console or Console(stderr=True)
    level = {-1: logging.ERROR, 0: logging.INFO, 1: logging.DEBUG}.get(verbosity, logging.DEBUG)
    handler = RichHandler(console=console, show_path=verbosity >= 1, show_time=verbosity >= 1,
                          rich_tracebacks=False, markup=False)
    handler.setFormatter(logging.Formatter("%(message)s"))
    root = logging.getLogger()
    for old in list(root.handlers):
        if getattr(old, "_kinelab", False):
            root.removeHandler(old)
    handler._kinelab = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbosity >= 2 else logging.WARNING)
    for name in _PACKAGES:
        logging.getLogger(name).setLevel(level)
