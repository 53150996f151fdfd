"""``lab reconstruct``: 3D joints, angles and their uncertainty for every frame of a detections run."""

from __future__ import annotations

import math
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from lab.cli import console as consoles
from recon.floor import FLOOR_HEIGHT_MM, FLOOR_SD_MM


class Variant(str, Enum):
    """The variants of :mod:`recon.reconstruct` (kept equal to its ``VARIANTS`` by a test)."""

    acm = "acm"
    temporal = "temporal"
    joint_angle = "joint-angle"
    naive = "naive"
    surface = "surface"


class FinalPass(str, Enum):
    """The temporal variants' last smoothing pass (kept equal to ``recon.reconstruct.FINAL_PASSES`` by a test)."""

    linearised = "linearised"
    unscented = "unscented"


class StopRule(str, Enum):
    """EM's stopping rules (:class:`recon.em.EMOptions`)."""

    parameters = "parameters"
    likelihood = "likelihood"


def reconstruct(
    session: Annotated[Path, typer.Argument(help="The session file.", show_default=False)],
    detections: Annotated[str | None, typer.Option("--detections", help="Detections run (default: latest).")] = None,
    skeleton: Annotated[str | None, typer.Option("--skeleton", help="Skeleton run (default: latest).")] = None,
    calibration: Annotated[str | None, typer.Option("--calibration",
                                                       help="Calibration run (default: latest).")] = None,
    variant: Annotated[Variant, typer.Option("--variant", help="acm: limits + temporal model; temporal: no "
                                             "limits; joint-angle: per-frame fit; naive: per-frame fit without "
                                             "limits; surface: triangulated markers.")] = Variant.acm,
    start: Annotated[int | None, typer.Option("--start", min=0,
                                                 help="First frame (default: the run's first).")] = None,
    stop: Annotated[int | None, typer.Option("--stop", min=0,
                                                help="Stop before this frame (default: after the run's last).")] = None,
    step: Annotated[int, typer.Option("--step", min=1, help="Use every K-th frame (the time step).")] = 1,
    threshold: Annotated[float, typer.Option("--confidence", min=0.0, max=1.0,
                                             help="Use detections more confident than this.")] = 0.9,
    stop_rule: Annotated[StopRule, typer.Option("--stop-rule", help="EM stops when the parameters (the "
                                                "reference's rule) or the log-likelihood change little.")
                         ] = StopRule.parameters,
    max_iterations: Annotated[int, typer.Option("--max-iterations", min=1, help="EM iteration cap.")] = 100,
    final_pass: Annotated[FinalPass, typer.Option("--final-pass", help="acm, temporal: the last smoothing pass "
                                                  "with EM's noise. linearised: linearise the measurement about "
                                                  "the unscented pass's posterior (removes the unscented update's "
                                                  "bias at coarse time steps); unscented: report the unscented "
                                                  "pass itself.")] = FinalPass.linearised,
    segment_frames: Annotated[int, typer.Option("--segment-frames", min=2,
                                                help="Frames per segment (bounds memory; EM per segment).")] = 5000,
    chain_frames: Annotated[int, typer.Option("--chain-frames", min=0,
                                              help="Smooth each segment as chains of this many frames side by "
                                                   "side, sharing the noise (faster; 0: one chain).")] = 0,
    workers: Annotated[int, typer.Option("--workers", min=1,
                                         help="Reconstruct segments (and ensemble skeletons) side by side in "
                                              "this many processes: faster on a long recording and a machine "
                                              "with cores to spare; memory grows with each worker. The results "
                                              "are the same up to round-off.")] = 1,
    floor_sd_mm: Annotated[float, typer.Option("--floor-sd-mm", min=0.0,
                                               help="acm, temporal: keep the skeleton's floor markers (the feet) "
                                                    "above the floor, arena z = --floor-height-mm; a foot this "
                                                    "many mm below it costs as much as a marker one learned SD "
                                                    "off its detection. 0: no floor.")] = FLOOR_SD_MM,
    floor_height_mm: Annotated[float, typer.Option("--floor-height-mm",
                                                   help="Height of the floor in the arena frame, mm.")
                               ] = FLOOR_HEIGHT_MM,
    name: Annotated[str | None, typer.Option("--name", help="Reconstruction run to write (default: the "
                                                "variant's name).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing run.")] = False,
    skeleton_ensemble: Annotated[bool, typer.Option("--skeleton-ensemble/--no-skeleton-ensemble",
                                                    help="With a skeleton run learned with --ensemble, also "
                                                         "reconstruct with each bootstrap skeleton and pool them, "
                                                         "so the SDs include the skeleton's uncertainty (acm, "
                                                         "temporal).")] = True,
) -> None:
    """Reconstruct the 3D skeleton of every frame of a detections run with the learned skeleton
    (the ACM: joint angle limits and an unscented RTS smoother whose noise EM learns, or one of
    the paper's ablations); writes joints, angles, markers, reprojections and covariances to
    /reconstruction/NAME. A segment that fails is stored as NaN and the command exits with 8."""
    from lab.workflows.reconstruction import PartialReconstructionError, reconstruct_session
    from recon.em import EMOptions
    from recon.reconstruct import ReconstructionOptions

    for value, flag in ((floor_sd_mm, "--floor-sd-mm"), (floor_height_mm, "--floor-height-mm")):
        if not math.isfinite(value):
            raise typer.BadParameter(f"expected a finite number of mm, got {value}", param_hint=flag)

    options = ReconstructionOptions(variant=variant.value, confidence_threshold=threshold,
                                    em=EMOptions(stop=stop_rule.value, max_iterations=max_iterations),
                                    segment_frames=segment_frames, chain_frames=chain_frames,
                                    final_pass=final_pass.value, workers=workers,
                                    floor_sd_mm=floor_sd_mm if floor_sd_mm > 0 else None,
                                    floor_height_mm=floor_height_mm)
    err = consoles.stderr()
    with Progress(TextColumn("{task.description}"), BarColumn(bar_width=None), TimeElapsedColumn(), console=err,
                  transient=True) as bar:
        task = bar.add_task("reconstructing", total=None)
        where = {"segment": (0, 1)}

        def progress(stage: str, done: int, total: int) -> None:
            if stage == "segment":
                where["segment"] = (done, total)
                bar.update(task, description=f"segment {min(done + 1, total)} of {total}", completed=done,
                           total=total)
            elif stage.endswith("EM"):
                s, n = where["segment"]
                bar.update(task, description=f"segment {s + 1} of {n}: {stage} iteration {done} (cap {total})")
            else:
                s, n = where["segment"]
                bar.update(task, description=f"segment {s + 1} of {n}: {stage}")

        try:
            outcome = reconstruct_session(session, detections_run=detections, skeleton_run=skeleton,
                                          calibration_run=calibration, name=name, overwrite=overwrite, start=start,
                                          stop=stop, step=step, options=options, progress=progress,
                                          skeleton_ensemble=skeleton_ensemble)
        except PartialReconstructionError as exc:
            failure: PartialReconstructionError | None = exc
            outcome = exc.outcome
        else:
            failure = None
    _report(outcome)
    if failure is not None:
        raise failure


def _report(outcome) -> None:
    out = consoles.stdout()
    frames = outcome.frames
    segments = outcome.segments
    iterations = ", ".join(str(s.iterations) for s in segments)
    converged = sum(s.converged for s in segments)
    em = (f"; EM iterations {iterations} ({converged} of {len(segments)} segments converged)"
          if outcome.variant in ("acm", "temporal") else "")
    out.print(f"{outcome.run}: {len(frames)} frames ({frames[0]} to {frames[-1]}, step {outcome.step}) "
              f"reconstructed with the {outcome.variant} variant in {outcome.wall_time_s:.1f} s, "
              f"{len(segments)} segment(s){em}", markup=False, highlight=False, soft_wrap=True)
    med, p95 = outcome.reprojection_px
    text = "n/a" if math.isnan(med) else f"median {med:.2f} px, p95 {p95:.2f} px"
    out.print(f"  reprojection error vs the {outcome.detections_used} confident detections used "
              f"({len(outcome.cameras)} cameras): {text}", markup=False, highlight=False, soft_wrap=True)
    if outcome.skeleton_members > 1:
        out.print(f"  pooled over {outcome.skeleton_members} skeletons (the run's and its bootstrap ensemble): "
                  "the SDs include the skeleton's uncertainty", markup=False, highlight=False, soft_wrap=True)
        for s in segments:
            if not s.error and s.skeletons < outcome.skeleton_members:
                out.print(f"  frames {s.start_frame}-{s.stop_frame - 1}: only {s.skeletons} of "
                          f"{outcome.skeleton_members} skeletons pooled (the others failed; see the log)",
                          markup=False, highlight=False, soft_wrap=True)
    if outcome.missing_markers:
        out.print(f"  markers without detections (model only): {', '.join(outcome.missing_markers)}",
                  markup=False, highlight=False, soft_wrap=True)
    for s in outcome.failed:
        out.print(f"  FAILED frames {s.start_frame}-{s.stop_frame - 1}: {s.error}", markup=False, highlight=False, soft_wrap=True)
