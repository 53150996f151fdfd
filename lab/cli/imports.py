"""``lab import``: bring data a lab already has (ACM, DeepLabCut) into a session."""

from __future__ import annotations

import typer

app = typer.Typer(help="Import calibrations, labels and detections from ACM and DeepLabCut.",
                  no_args_is_help=True, rich_markup_mode=None)
