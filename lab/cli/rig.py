"""Placeholder while the foundation is assembled; replaced before this issue is resolved."""
import typer

app = typer.Typer(help="Rig files.")
