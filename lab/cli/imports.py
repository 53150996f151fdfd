"""``lab import``: bring data a lab already has (ACM, DeepLabCut) into a session."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console

from lab.cli import console as consoles

if TYPE_CHECKING:  # the workflow imports torch; keep `lab --help` fast
    from lab.workflows.importing import ImportSummary

app = typer.Typer(help="Import calibrations, labels and detections from ACM and DeepLabCut.",
                  no_args_is_help=True, rich_markup_mode=None)

_SESSION_HELP = ("The session file (.h5); created with --rig's text when it does not exist, "
                 "else its stored rig gives the cameras.")
_RIG_HELP = "A rig file: required to create the session; its cameras name the camera axis."
_SKELETON_HELP = ("Skeleton whose marker names the 2D data map onto (a built-in name such as "
                  "acm-rodent, or a .toml file); default: the rig's animal.skeleton.")

SessionArg = Annotated[Path, typer.Argument(help=_SESSION_HELP, show_default=False)]
RigOpt = Annotated[Path | None, typer.Option("--rig", help=_RIG_HELP, show_default=False)]
SkeletonOpt = Annotated[str | None, typer.Option("--skeleton", help=_SKELETON_HELP,
                                                    show_default=False)]
OverwriteOpt = Annotated[bool, typer.Option("--overwrite",
                                            help="Replace runs of the same names.")]


@app.command("acm")
def acm(
    session: SessionArg,
    rig: RigOpt = None,
    skeleton: SkeletonOpt = None,
    calibration_dir: Annotated[Path | None, typer.Option(
        "--calibration-dir", help="Folder with multicalibration.npy and origin_coord.npy.",
        show_default=False)] = None,
    multicalibration: Annotated[Path | None, typer.Option(
        "--multicalibration", help="ACM multicalibration.npy (with --origin).",
        show_default=False)] = None,
    origin: Annotated[Path | None, typer.Option(
        "--origin", help="ACM origin_coord.npy (with --multicalibration).",
        show_default=False)] = None,
    square_mm: Annotated[float | None, typer.Option(
        "--square-mm", show_default=False,
        help="Calibration board square size, mm (ACM paper: 65); default: the rig's "
             "calibration_board.square_mm.")] = None,
    labels: Annotated[Path | None, typer.Option(
        "--labels", help="ACM manual labels, labels_manual.npz.", show_default=False)] = None,
    detections: Annotated[list[Path] | None, typer.Option(
        "--detections", metavar="FILE", show_default=False,
        help="ACM DeepLabCut export labels_dlc_*.npy (repeatable).")] = None,
    name: Annotated[str | None, typer.Option(
        "--name", help="Detection run name (one --detections only); default: the file stem.",
        show_default=False)] = None,
    calibration_name: Annotated[str, typer.Option(
        "--calibration-name", help="Calibration run name.")] = "acm",
    labels_name: Annotated[str, typer.Option("--labels-name", help="Labels run name.")] = (
        "acm-manual"),
    overwrite: OverwriteOpt = False,
) -> None:
    """Import ACM files: the calibration (run /calibration/acm), manual labels
    (/labels/acm-manual) and DeepLabCut exports (/detection/<file stem>)."""
    from lab.workflows.importing import import_acm, resolve_context

    if calibration_dir is not None and (multicalibration is not None or origin is not None):
        raise typer.BadParameter("give --calibration-dir or --multicalibration/--origin, "
                                 "not both", param_hint="--calibration-dir")
    if calibration_dir is not None:
        multicalibration = calibration_dir / "multicalibration.npy"
        origin = calibration_dir / "origin_coord.npy"
    if (multicalibration is None) != (origin is None):
        raise typer.BadParameter("an ACM calibration needs both --multicalibration and --origin",
                                 param_hint="--multicalibration/--origin")
    detections = list(detections or [])
    if name is not None and len(detections) != 1:
        raise typer.BadParameter(f"--name names one detection run; got {len(detections)} "
                                 "--detections files", param_hint="--name")
    if multicalibration is None and labels is None and not detections:
        raise typer.BadParameter("nothing to import: give --calibration-dir (or "
                                 "--multicalibration and --origin), --labels or --detections")
    context = resolve_context(session, rig_path=rig, skeleton=skeleton)
    summary = import_acm(context, multicalibration=multicalibration, origin_coord=origin,
                         square_mm=square_mm, labels=labels, detections=detections,
                         calibration_name=calibration_name, labels_name=labels_name,
                         detection_name=name, overwrite=overwrite)
    print_import(consoles.stdout(), summary)


@app.command("dlc")
def dlc(
    session: SessionArg,
    rig: RigOpt = None,
    skeleton: SkeletonOpt = None,
    labels: Annotated[list[str] | None, typer.Option(
        "--labels", metavar="CAM=FILE", show_default=False,
        help="A camera's CollectedData_<scorer>.csv or .h5 (repeat per camera).")] = None,
    detections: Annotated[list[str] | None, typer.Option(
        "--detections", metavar="CAM=FILE", show_default=False,
        help="A camera's <video>DLC_<scorer>.csv or .h5 (repeat per camera).")] = None,
    name: Annotated[str, typer.Option("--name", help="Run name of the labels and detections.")
                    ] = "dlc",
    overwrite: OverwriteOpt = False,
) -> None:
    """Import DeepLabCut labelled frames (/labels/dlc) and video analyses (/detection/dlc),
    one file per camera; body parts map to the skeleton's markers by name or alias."""
    from lab.workflows.importing import import_dlc, resolve_context

    label_files = _camera_files(labels or [], "--labels")
    detection_files = _camera_files(detections or [], "--detections")
    if not label_files and not detection_files:
        raise typer.BadParameter("nothing to import: give --labels CAM=FILE or "
                                 "--detections CAM=FILE")
    context = resolve_context(session, rig_path=rig, skeleton=skeleton)
    summary = import_dlc(context, labels=label_files, detections=detection_files, name=name,
                         overwrite=overwrite)
    print_import(consoles.stdout(), summary)


def _camera_files(values: list[str], option: str) -> dict[str, Path]:
    files: dict[str, Path] = {}
    for value in values:
        camera, sep, file = value.partition("=")
        if not sep or not camera.strip() or not file.strip():
            raise typer.BadParameter(f"expected CAM=FILE (e.g. cam1=CollectedData_me.csv), got "
                                     f"{value!r}", param_hint=option)
        if camera.strip() in files:
            raise typer.BadParameter(f"camera {camera.strip()!r} is given twice", param_hint=option)
        files[camera.strip()] = Path(file.strip())
    return files


def _line(out: Console, text: str) -> None:
    out.print(text, markup=False, highlight=False, soft_wrap=True)


def _names(names: tuple[str, ...], limit: int = 12) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "")


def print_import(out: Console, summary: ImportSummary) -> None:
    """A few lines per imported run: frames, cameras, markers mapped, unknown and missing."""
    verb = "created" if summary.created else "updated"
    _line(out, f"{verb} session: {summary.session_path} (rig {summary.rig_name}, skeleton "
               f"{summary.skeleton_name})")
    for run in summary.runs:
        cameras = f"{len(run.cameras)} cameras ({', '.join(run.cameras)})"
        if run.kind == "calibration":
            _line(out, f"  {run.run}  {cameras}; {run.details}")
            continue
        what = (f"{run.points} labelled points" if run.kind == "labels" else
                f"{run.points} points, {run.confident} with confidence > 0.9")
        _line(out, f"  {run.run}  {run.frames} frames, {cameras}, {what}; "
                   f"{run.markers_mapped} marker names mapped")
        if run.details:
            _line(out, f"      {run.details}")
        if run.unknown_names:
            _line(out, f"      unknown names (ignored): {_names(run.unknown_names)}")
        if run.missing_markers:
            _line(out, f"      markers not in the file (NaN): {_names(run.missing_markers)}")
        if run.missing_cameras:
            _line(out, f"      cameras without a file (NaN): {', '.join(run.missing_cameras)}")
