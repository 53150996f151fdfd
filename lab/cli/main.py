"""Entry point of the ``lab`` console script: the typer app, logging setup and error mapping."""

from __future__ import annotations

import logging
import sys
from typing import Annotated

import typer

from lab import __version__
from lab.cli import console as consoles
from lab.errors import (
    INTERNAL_ERROR_EXIT_CODE,
    INTERRUPTED_EXIT_CODE,
    LabError,
)
from lab.logs import configure_logging

log = logging.getLogger(__name__)

app = typer.Typer(
    name="lab",
    help="kinelab: skeletal kinematics of freely moving rodents, from capture to verified 3D joints.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def _version_callback(value: bool) -> None:
    if value:
        consoles.stdout().print(f"kinelab {__version__}", highlight=False)
        raise typer.Exit()


@app.callback()
def _root(
    verbose: Annotated[int, typer.Option("--verbose", "-v", count=True,
                                         help="More log output (-v debug, -vv debug from all libraries).")] = 0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Only errors on stderr.")] = False,
    version: Annotated[bool | None, typer.Option("--version", callback=_version_callback,
                                                    is_eager=True, help="Print the version and exit.")] = None,
) -> None:
    """kinelab: skeletal kinematics of freely moving rodents."""
    configure_logging(-1 if quiet else verbose, console=consoles.stderr())


def _register_commands() -> None:
    from lab.cli import (
        calibrate,
        capture,
        demo,
        imports,
        info,
        inspect,
        learn,
        reconstruct,
        rig,
        simulate,
    )
    from lab.cli import transcode as transcode_cli

    app.command("info", help=info.info.__doc__)(info.info)
    app.add_typer(rig.app, name="rig")
    app.add_typer(imports.app, name="import")
    app.add_typer(calibrate.app, name="calibrate")
    app.command("capture", help=capture.capture.__doc__)(capture.capture)
    app.command("inspect", help=inspect.inspect.__doc__)(inspect.inspect)
    app.command("simulate", help=simulate.simulate.__doc__)(simulate.simulate)
    app.command("learn-skeleton", help=learn.learn_skeleton.__doc__)(learn.learn_skeleton)
    app.command("fit-poses", help=learn.fit_poses.__doc__)(learn.fit_poses)
    app.command("reconstruct", help=reconstruct.reconstruct.__doc__)(reconstruct.reconstruct)
    app.command("demo", help=demo.demo.__doc__)(demo.demo)
    app.command("transcode", help=transcode_cli.transcode.__doc__)(transcode_cli.transcode)


_register_commands()


def main(argv: list[str] | None = None) -> None:
    """Run the ``lab`` command line and exit with the documented exit code.

    Parameters
    ----------
    argv
        Arguments without the program name; ``sys.argv[1:]`` when omitted.
    """
    code = run(argv)
    sys.exit(code)


def run(argv: list[str] | None = None) -> int:
    """Run the command line and return its exit code instead of exiting (used by tests)."""
    err = consoles.stderr()
    try:
        result = app(args=argv, prog_name="lab", standalone_mode=False)
        return int(result) if isinstance(result, int) else 0
    except typer.Exit as exc:
        return exc.exit_code
    except typer.Abort:
        err.print("aborted", style="yellow")
        return INTERRUPTED_EXIT_CODE
    except typer.TyperException as exc:  # usage errors: unknown option, missing argument
        show = getattr(exc, "show", None)
        if show is not None:
            show(file=sys.stderr)
        else:
            err.print(f"error: {exc.message}", markup=False, highlight=False)
        return exc.exit_code
    except LabError as exc:
        err.print(f"error: {exc.message}", style="bold red", highlight=False, markup=False,
                  soft_wrap=True)
        return exc.exit_code
    except KeyboardInterrupt:
        err.print("interrupted", style="yellow")
        return INTERRUPTED_EXIT_CODE
    except Exception:  # a bug: show everything so it can be reported
        log.debug("internal error", exc_info=True)
        err.print("internal error (a bug in kinelab; please report it with this traceback):",
                  style="bold red")
        import traceback

        traceback.print_exc(file=sys.stderr)
        return INTERNAL_ERROR_EXIT_CODE


if __name__ == "__main__":  # pragma: no cover
    main()
