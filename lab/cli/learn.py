"""``lab learn-skeleton``: bone lengths and marker offsets of the individual animal."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from lab.cli import console as consoles
from recon.floor import FLOOR_HEIGHT_MM, FLOOR_PX_PER_MM


def learn_skeleton(
    session: Annotated[Path, typer.Argument(help="The session file.", show_default=False)],
    labels: Annotated[str | None, typer.Option("--labels", help="Labels run (default: the latest).")] = None,
    calibration: Annotated[str | None, typer.Option("--calibration",
                                                       help="Calibration run (default: the latest).")] = None,
    name: Annotated[str, typer.Option("--name", help="Name of the skeleton run to write.")] = "learned",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing skeleton run.")] = False,
    skeleton: Annotated[str | None, typer.Option("--skeleton",
                                                    help="Skeleton definition overriding the rig's.")] = None,
    max_iterations: Annotated[int, typer.Option("--max-iterations", min=1,
                                                help="Cap of the final L-BFGS-B stage.")] = 5000,
    loss: Annotated[str, typer.Option("--loss", help="Objective of the final polish: 'soft_l1' (squared error "
                                                     "below --loss-scale-px, linear beyond: robust to a few "
                                                     "mislabelled points) or 'mse' (the paper's and the "
                                                     "reference implementation's mean squared error).")
                    ] = "soft_l1",
    loss_scale_px: Annotated[float, typer.Option("--loss-scale-px", min=0.01,
                                                 help="Scale of --loss soft_l1, px.")] = 10.0,
    floor_px_per_mm: Annotated[float, typer.Option("--floor-px-per-mm", min=0.0,
                                                   help="Keep the skeleton's floor markers (the feet) of the "
                                                        "labelled poses above the floor, arena z = "
                                                        "--floor-height-mm: each mm below it costs as much as "
                                                        "this many px of label error. 0: no floor.")
                               ] = FLOOR_PX_PER_MM,
    floor_height_mm: Annotated[float, typer.Option("--floor-height-mm",
                                                   help="Height of the floor in the arena frame, mm.")
                               ] = FLOOR_HEIGHT_MM,
    ensemble: Annotated[int, typer.Option("--ensemble", min=0,
                                          help="Also learn K skeletons on bootstrap resamples of the labelled "
                                               "frames (K more fits); lab reconstruct then includes the "
                                               "skeleton's uncertainty in the SDs. 0: none.")] = 0,
    ensemble_seed: Annotated[int, typer.Option("--ensemble-seed", min=0,
                                               help="Seed of the bootstrap resampling.")] = 0,
) -> None:
    """Learn the animal's bone lengths and marker offsets (and a pose per labelled frame) from a
    session's manual labels, inside the allometric, marker and joint-limit boxes."""
    from lab.workflows.learning import learn_session_skeleton
    from recon.learn import LOSSES, LearningOptions

    if loss not in LOSSES:
        raise typer.BadParameter(f"expected one of {', '.join(LOSSES)}, got {loss!r}", param_hint="--loss")
    for value, flag in ((floor_px_per_mm, "--floor-px-per-mm"), (floor_height_mm, "--floor-height-mm")):
        if not math.isfinite(value):
            raise typer.BadParameter(f"expected a finite number, got {value}", param_hint=flag)

    err = consoles.stderr()
    with Progress(TextColumn("{task.description}"), BarColumn(bar_width=None), TextColumn("{task.fields[rms]}"),
                  TimeElapsedColumn(), console=err, transient=True) as bar:
        task = bar.add_task("learning the skeleton", total=None, rms="")
        member = {"label": ""}

        def progress(stage: str, iteration: int, objective: float) -> None:
            quantity = "sqrt(soft-L1)" if loss == "soft_l1" and stage.startswith("polish") else "RMS"
            bar.update(task, description=f"{member['label']}{stage}: iteration {iteration}",
                       rms=f"{quantity} {math.sqrt(objective):.3f} px")

        def member_progress(k: int, members: int) -> None:
            member["label"] = f"bootstrap skeleton {k} of {members}, "

        started = time.perf_counter()
        run, learned, definition = learn_session_skeleton(
            session, labels_run=labels, calibration_run=calibration, name=name, overwrite=overwrite,
            skeleton_override=skeleton,
            options=LearningOptions(max_iterations=max_iterations, loss=loss, loss_scale_px=loss_scale_px,
                                    floor_px_per_mm=floor_px_per_mm if floor_px_per_mm > 0 else None,
                                    floor_height_mm=floor_height_mm),
            progress=progress, ensemble_members=ensemble, ensemble_seed=ensemble_seed,
            member_progress=member_progress)
    _report(run, learned, definition)
    if ensemble:
        _report_ensemble(session, run, definition, learned, time.perf_counter() - started)


def _report_ensemble(session: Path, run: str, skeleton, learned, wall_s: float) -> None:
    from lab.session import Session
    from recon.session_io import read_skeleton_ensemble

    with Session.open(session) as s:
        ensemble = read_skeleton_ensemble(s, run.rsplit("/", 1)[1])
    out = consoles.stdout()
    spread = ensemble.group_lengths.std(axis=0, ddof=1) if ensemble.members > 1 else \
        abs(ensemble.group_lengths[0] - learned.group_lengths)
    widest = sorted(zip(spread, skeleton.length_groups), reverse=True)[:3]
    out.print(f"  bootstrap ensemble: {ensemble.members} more skeletons (seed {ensemble.seed}), all fits "
              f"{wall_s:.1f} s; RMSE {ensemble.rmse_px.min():.2f}-{ensemble.rmse_px.max():.2f} px; widest length "
              "spread (SD between members): " + ", ".join(f"{g} {v:.2f} mm" for v, g in widest),
              markup=False, highlight=False, soft_wrap=True)


def _objective(learned) -> str:
    text = f"soft-L1 polish, scale {learned.loss_scale_px:g} px" if learned.loss == "soft_l1" \
        else "mean squared error"
    if learned.floor_px_per_mm > 0:
        text += f", feet above z = {learned.floor_height_mm:g} mm ({learned.floor_px_per_mm:g} px per mm below)"
    return text


def _report(run: str, learned, skeleton) -> None:
    out = consoles.stdout()
    o = learned.overall
    out.print(f"{run}: skeleton '{skeleton.name}' learned from {len(learned.frames)} frames, {o.count} labels "
              f"in {learned.wall_time_s:.1f} s ({learned.iterations} iterations, {_objective(learned)}; "
              f"{learned.message})",
              markup=False, highlight=False)
    out.print(f"  reprojection error: mean {o.mean:.2f} px, median {o.median:.2f} px, RMSE {o.rmse:.2f} px, "
              f"p95 {o.p95:.2f} px", markup=False, highlight=False)
    table = Table(title="bone lengths (mm)", title_justify="left", header_style="bold")
    for column in ("group", "length", "low", "high", "bound"):
        table.add_column(column, justify="right" if column != "group" else "left")
    binding = learned.length_binding()
    for g, group in enumerate(skeleton.length_groups):
        lo, hi = learned.length_bounds[g]
        flag = {1: "upper", -1: "lower", 0: ""}[int(binding[g])]
        table.add_row(group, f"{learned.group_lengths[g]:.2f}", f"{lo:.2f}", "inf" if math.isinf(hi) else f"{hi:.2f}",
                      flag)
    out.print(table)
    cams = Table(title="per camera (px)", title_justify="left", header_style="bold")
    for column in ("camera", "labels", "mean", "median", "RMSE", "p95"):
        cams.add_column(column, justify="right" if column != "camera" else "left")
    for name, s in zip(learned.camera_names, learned.per_camera()):
        cams.add_row(name, str(s.count), f"{s.mean:.2f}", f"{s.median:.2f}", f"{s.rmse:.2f}", f"{s.p95:.2f}")
    out.print(cams)


def fit_poses(
    session: Annotated[Path, typer.Argument(help="The session file.", show_default=False)],
    detections: Annotated[str | None, typer.Option("--detections", help="Detections run (default: latest).")] = None,
    skeleton: Annotated[str | None, typer.Option("--skeleton", help="Skeleton run (default: latest).")] = None,
    calibration: Annotated[str | None, typer.Option("--calibration",
                                                       help="Calibration run (default: latest).")] = None,
    name: Annotated[str, typer.Option("--name", help="Reconstruction run to write.")] = "joint-angle",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing run.")] = False,
    threshold: Annotated[float, typer.Option("--confidence", min=0.0, max=1.0,
                                             help="Use detections more confident than this.")] = 0.9,
) -> None:
    """Fit every frame of a detections run alone (the paper's joint angle model) with the learned
    skeleton, each frame starting from the previous one; writes a reconstruction run."""
    from lab.workflows.learning import fit_session_poses
    from recon.posefit import PoseFitOptions

    err = consoles.stderr()
    with Progress(TextColumn("{task.description}"), BarColumn(bar_width=None), TimeElapsedColumn(), console=err,
                  transient=True) as bar:
        task = bar.add_task("fitting frames", total=None)
        run, track = fit_session_poses(session, detections_run=detections, skeleton_run=skeleton,
                                       calibration_run=calibration, name=name, overwrite=overwrite,
                                       options=PoseFitOptions(confidence_threshold=threshold),
                                       progress=lambda done, total: bar.update(task, completed=done, total=total))
    import numpy as np

    out = consoles.stdout()
    out.print(f"{run}: {int(track.fitted.sum())} of {len(track.frames)} frames fitted alone in "
              f"{track.wall_time_s:.1f} s; RMS reprojection error median {np.nanmedian(track.rms_px):.2f} px, "
              f"p95 {np.nanpercentile(track.rms_px, 95):.2f} px", markup=False, highlight=False)
