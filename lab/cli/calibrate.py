"""``lab calibrate``: print the board, calibrate the rig from ChArUco recordings, import and
export calibrations in the formats other tools use."""

from __future__ import annotations

import math
import statistics
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from lab.cli import console as consoles

app = typer.Typer(help="ChArUco calibration of the rig's cameras: board, run, import, export.",
                  no_args_is_help=True, rich_markup_mode=None)


class Format(str, Enum):
    """Calibration file formats."""

    anipose = "anipose"
    opencv = "opencv"
    acm = "acm"


def _pairs(values: list[str] | None, option: str) -> dict[str, Path]:
    pairs = {}
    for value in values or []:
        camera, sep, path = value.partition("=")
        if not sep or not camera or not path:
            raise typer.BadParameter(f"expected CAMERA=PATH, got {value!r}", param_hint=option)
        if camera in pairs:
            raise typer.BadParameter(f"camera {camera!r} given twice", param_hint=option)
        pairs[camera] = Path(path)
    return pairs


@app.command("board")
def board(
    rig: Annotated[Path, typer.Option("--rig", help="Rig file whose [calibration_board] to draw.",
                                      show_default=False)],
    out: Annotated[Path, typer.Option("--out", help="Output .png or .pdf.", show_default=False)],
    dpi: Annotated[float, typer.Option("--dpi", min=72.0, help="PNG resolution (dots per inch).")] = 600.0,
    margin_mm: Annotated[float, typer.Option("--margin-mm", min=0.0, help="White margin, mm.")] = 10.0,
) -> None:
    """Draw the rig's ChArUco board at true scale (print it at 100 %, no "fit to page")."""
    from lab.errors import InputDataError
    from lab.rig import load_rig
    from recon.calibration.board import CharucoBoard

    charuco = CharucoBoard.from_definition(load_rig(rig).calibration_board)
    suffix = out.suffix.lower()
    if suffix == ".png":
        charuco.save_png(out, dpi=dpi, margin_mm=margin_mm)
    elif suffix == ".pdf":
        charuco.save_pdf(out, margin_mm=margin_mm)
    else:
        raise InputDataError(f"--out '{out}': expected a .png or .pdf file name")
    width, height = charuco.size_mm
    consoles.stdout().print(f"{out}: {charuco.describe()}; the pattern measures {width:g} x {height:g} mm when "
                            "printed at 100 %", markup=False, highlight=False, soft_wrap=True)


@app.command("run")
def run(
    session: Annotated[Path, typer.Argument(help="The session file (its rig names cameras and board).",
                                            show_default=False)],
    video: Annotated[list[str] | None, typer.Option("--video", metavar="CAMERA=FILE", show_default=False,
                                                       help="A camera's calibration video (repeat per camera).")
                     ] = None,
    images: Annotated[list[str] | None, typer.Option("--images", metavar="CAMERA=FOLDER", show_default=False,
                                                        help="A camera's calibration images, sorted by name.")
                      ] = None,
    recording: Annotated[Path | None, typer.Option("--recording", show_default=False,
                                                      help="A session recorded with `lab capture --board`: "
                                                           "its stored frames are every camera's recording.")
                         ] = None,
    detections: Annotated[str | None, typer.Option("--detections", show_default=False,
                                                      help="Reuse a stored board-detection run instead.")] = None,
    step: Annotated[int, typer.Option("--step", min=1, help="Use every K-th frame.")] = 1,
    floor_view: Annotated[list[int] | None, typer.Option("--floor-view", min=0, show_default=False,
                                                            help="View (after --step) with the board flat on the "
                                                                 "floor: its centre becomes the arena origin, z up; "
                                                                 "repeat for more floor views (better floor plane)."
                                                            )] = None,
    report_dir: Annotated[Path | None, typer.Option("--report-dir", show_default=False,
                                                       help="Folder for the coverage and residual images "
                                                            "(default: <session>-calibration/).")] = None,
    processes: Annotated[int | None, typer.Option("--processes", min=1, show_default=False,
                                                     help="Detection processes (default: all CPUs).")] = None,
    free_tangential: Annotated[bool, typer.Option("--free-tangential",
                                                  help="Also fit the tangential distortion p1, p2.")] = False,
    free_k3: Annotated[bool, typer.Option("--free-k3", help="Also fit the radial term k3.")] = False,
    max_rms_px: Annotated[float, typer.Option("--max-rms-px", min=0.01,
                                              help="Refuse a solve whose inlier RMS ends above this.")] = 2.0,
    name: Annotated[str, typer.Option("--name", help="Name of the runs written.")] = "board",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace runs of that name.")] = False,
) -> None:
    """Calibrate the rig: detect the ChArUco board in every camera's recording, check what the
    detections allow (pre-flight), solve intrinsics and extrinsics by bundle adjustment, put
    the cameras in the arena frame and store /calibration/NAME."""
    from lab.workflows.calibration import calibrate_session
    from recon.calibration.bundle import BundleOptions
    from recon.calibration.solve import CalibrationOptions

    options = CalibrationOptions(bundle=BundleOptions(free_tangential=free_tangential, free_k3=free_k3),
                                 max_rms_px=max_rms_px)
    sources = _pairs(video, "--video")
    for camera, path in _pairs(images, "--images").items():
        if camera in sources:
            raise typer.BadParameter(f"camera {camera!r} has both --video and --images", param_hint="--images")
        sources[camera] = path
    if recording is not None and (sources or detections is not None):
        raise typer.BadParameter("give --recording alone (not with --video, --images or --detections)",
                                 param_hint="--recording")
    if sources and detections is not None:
        raise typer.BadParameter("give recordings or --detections, not both", param_hint="--detections")
    err = consoles.stderr()
    with Progress(TextColumn("{task.description}"), BarColumn(bar_width=None), TimeElapsedColumn(), console=err,
                  transient=True) as bar:
        task = bar.add_task("calibrating", total=None)

        def progress(camera: str, done: int, total: int) -> None:
            bar.update(task, description=f"detecting the board: {camera}", completed=done, total=total)

        summary = calibrate_session(session, sources=sources or None, detection_run=detections, step=step,
                                    recording=recording,
                                    floor_view=floor_view or None, name=name, overwrite=overwrite, report_dir=report_dir,
                                    processes=processes, options=options, progress=progress,
                                    on_preflight=_print_preflight)
    _print_result(summary)


def _print_preflight(report) -> None:
    out = consoles.stdout()
    out.print("pre-flight: usable board views per camera (median corners each, image area covered)",
              markup=False, highlight=False)
    for c, camera in enumerate(report.camera_names):
        corners = report.corners_per_detection(c)
        median = f"{statistics.median(corners.tolist()):.0f}" if len(corners) else "-"
        out.print(f"  {camera}: {int(report.detections_per_camera[c])} views, {median} corners, "
                  f"{report.coverage_fraction[c]:.0%} of the image", markup=False, highlight=False)
    header = " ".join(f"{n:>8}" for n in report.camera_names)
    out.print(f"  views shared  {header}", markup=False, highlight=False)
    for c, camera in enumerate(report.camera_names):
        row = " ".join(f"{int(v):>8}" for v in report.shared_views[c])
        out.print(f"  {camera:>12}  {row}", markup=False, highlight=False)
    if len(report.groups) > 1:
        out.print(f"  camera groups without shared views: {list(map(list, report.groups))}", markup=False,
                  highlight=False)


def _print_result(summary) -> None:
    out = consoles.stdout()
    r = summary.result
    frame = "the arena frame (mm, z up)" if r.frame == "arena" else f"camera {r.reference_camera}'s frame"
    out.print(f"{summary.run}: {len(r.cameras)} cameras calibrated in {r.total_wall_s:.1f} s (bundle "
              f"adjustment {r.bundle_wall_s:.1f} s, {r.rounds} rounds), cameras in {frame}; reprojection "
              f"error median {r.median_px:.3f} px, RMS {r.rms_px:.3f} px", markup=False, highlight=False,
              soft_wrap=True)
    for c, camera in enumerate(r.cameras):
        x, y, z = camera.centre_mm
        out.print(f"  {camera.name}: f {camera.fx:.1f} / {camera.fy:.1f} px, centre ({x:.1f}, {y:.1f}, {z:.1f}) mm, "
                  f"k1 {camera.distortion[0]:+.4f} k2 {camera.distortion[1]:+.4f}; median "
                  f"{r.per_camera.median_px[c]:.3f} px over {int(r.used_corners[c])} corners "
                  f"({int(r.rejected_corners[c])} rejected)", markup=False, highlight=False, soft_wrap=True)
    if summary.images:
        out.print(f"  report images: {summary.images[0].parent}/", markup=False, highlight=False, soft_wrap=True)
    if not math.isfinite(r.rms_px):
        raise typer.Exit(1)


@app.command("export")
def export(
    session: Annotated[Path, typer.Argument(help="The session file.", show_default=False)],
    file_format: Annotated[Format, typer.Option("--format", help="anipose (calibration.toml), opencv "
                                                "(.yaml/.xml/.json), acm (a folder: multicalibration.npy + "
                                                "origin_coord.npy).")],
    out: Annotated[Path, typer.Option("--out", help="Output file (a folder for acm).", show_default=False)],
    calibration: Annotated[str | None, typer.Option("--calibration", show_default=False,
                                                       help="Calibration run (default: latest).")] = None,
    square_mm: Annotated[float | None, typer.Option("--square-mm", show_default=False,
                                                       help="acm: board square size, mm (default: the rig's).")
                         ] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing file.")] = False,
) -> None:
    """Write a stored calibration as Anipose calibration.toml, OpenCV YAML/XML/JSON or ACM files."""
    from lab.workflows.calibration_files import export_calibration

    written = export_calibration(session, file_format.value, out, calibration_run=calibration,
                                 square_mm=square_mm, overwrite=overwrite)
    consoles.stdout().print(f"wrote {', '.join(map(str, written))}", markup=False, highlight=False, soft_wrap=True)


@app.command("import")
def import_(
    session: Annotated[Path, typer.Argument(help="The session file.", show_default=False)],
    file: Annotated[Path, typer.Argument(help="The calibration file.", show_default=False)],
    file_format: Annotated[Format, typer.Option("--format", help="anipose or opencv (acm: `lab import acm`).")],
    name: Annotated[str | None, typer.Option("--name", show_default=False,
                                                help="Calibration run name (default: the format).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a run of that name.")] = False,
) -> None:
    """Store an Anipose or OpenCV calibration file as /calibration/NAME (cameras matched to the rig by name)."""
    from lab.workflows.calibration_files import import_calibration

    run_path, cameras = import_calibration(session, file_format.value, file, name=name, overwrite=overwrite)
    consoles.stdout().print(f"{run_path}: {len(cameras)} cameras ({', '.join(cameras.names)}) from {file}",
                            markup=False, highlight=False, soft_wrap=True)
