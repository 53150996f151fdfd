"""``lab demo``: the whole pipeline on the built-in simulated rig, no hardware needed."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lab.cli import console as consoles
from lab.cli.summaries import print_consistency, print_simulation


def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the demo's session file.")] = Path(
        "demo-output"),
    rig: Annotated[Path, typer.Option("--rig", help="A simulated rig file.")] = Path("rigs/sim-4cam.toml"),
    frames: Annotated[int, typer.Option("--frames", "-n", min=1,
                                        help="Number of frames (2000 = 20 s at 100 Hz).")] = 2000,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Random seed.")] = 0,
    reconstruct_frames: Annotated[int, typer.Option("--reconstruct-frames", min=0,
                                                    help="Reconstruct this many first frames (0: skip).")] = 300,
    capture: Annotated[bool, typer.Option("--capture/--no-capture",
                                          help="Record the frames from the simulated cameras first (real "
                                               "time: 100 Hz x FRAMES); --no-capture simulates the "
                                               "acquisition metadata only.")] = True,
    calibration_views: Annotated[int, typer.Option("--calibration-views", min=0,
                                                   help="Board views of the simulated calibration recording "
                                                        "(0: skip calibration, use the true cameras).")] = 48,
) -> None:
    """Run kinelab end to end on the simulated rig and summarise what it produced.

    Today: record OUT/session.h5 from the simulated rig in real time (simulated cameras filming
    the simulated animal, the Teensy firmware simulator when it is built, simulated IMUs), with
    the reconciliation; add the simulation's detections, labels and ground truth for the same
    frames, check its parts against each other, calibrate the cameras from a simulated
    ChArUco recording (board images rendered through the simulated cameras) compared with the
    true cameras, learn the animal's skeleton from the labelled frames with that calibration,
    compared with the true one, and reconstruct the first frames with the ACM and the learned
    skeleton, compared with the true joints. Later stages (capture, detection) join as they are
    built.
    """
    from lab.errors import SessionError
    from lab.rig import load_rig
    from lab.session import Session
    from lab.workflows.simulation import (
        SimulationSettings,
        check_simulated_session,
        simulate_session,
    )

    if out.exists() and not out.is_dir():
        raise SessionError(f"--out {out}: expected a folder for the demo's session, got an existing file")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SessionError(f"--out {out}: cannot create the folder: {exc.strerror or exc}") from None
    session_path = out / "session.h5"
    console = consoles.stdout()
    rig_file = load_rig(rig)
    console.print(f"kinelab demo on rig '{rig_file.name}' ({rig})", markup=False, highlight=False)
    if capture:
        _capture(console, rig_file, session_path, frames, seed)
    summary = simulate_session(rig_file, session_path, SimulationSettings(frames=frames, seed=seed),
                               overwrite=True, captured=capture)
    print_simulation(console, summary)
    print_consistency(console, check_simulated_session(session_path))
    calibration = _calibrate(console, rig_file, session_path, out, calibration_views, seed) \
        if calibration_views else "truth"
    from lab.workflows.learning import learn_session_skeleton

    run, learned, skeleton = learn_session_skeleton(session_path, labels_run="sim", calibration_run=calibration)
    with Session.open(session_path) as session:
        truth = session.read_array("/ground_truth/sim/group_lengths").data
    error = abs(learned.group_lengths - truth)
    body = [g for g, name in enumerate(skeleton.length_groups) if not name.startswith("tail")]
    o = learned.overall
    console.print(f"  skeleton   {run}: learned in {learned.wall_time_s:.1f} s from {len(learned.frames)} frames; "
                  f"reprojection RMSE {o.rmse:.2f} px; bone lengths vs truth: mean error {error.mean():.2f} mm "
                  f"({error[body].mean():.2f} mm without the tail)", markup=False, highlight=False)
    if reconstruct_frames:
        _reconstruct(console, session_path, run.rsplit("/", 1)[1], min(frames, reconstruct_frames), calibration)
    with Session.open(session_path) as session:
        steps = [record["command"] for record in session.provenance()]
    console.print(f"  provenance {', '.join(steps)}; inspect it with: lab inspect {session_path}",
                  markup=False, highlight=False)


def _capture(console, rig, session_path: Path, frames: int, seed: int) -> None:
    """Record the simulated rig for ``frames`` triggers; losses end the demo with the usual error."""
    from lab.cli.capture import print_reconciliation
    from lab.errors import HardwareError
    from lab.workflows.capture import CaptureOptions, capture_session

    summary = capture_session(rig, session_path, CaptureOptions(duration_s=frames / rig.sync.frame_rate_hz,
                                                                 overwrite=True, seed=seed))
    raw, analysis = summary.raw, summary.analysis
    size_mb = session_path.stat().st_size / 1e6
    console.print(f"  capture    {len(analysis.trigger_us)} triggers from {summary.master}, "
                  f"{sum(raw.stored.values())} frames of {len(raw.cameras)} cameras and {len(raw.imu['t_us'])} "
                  f"IMU samples recorded in {raw.wall_s:.1f} s into {session_path} ({size_mb:.0f} MB, "
                  f"{rig.storage.video})", markup=False, highlight=False, soft_wrap=True)
    print_reconciliation(console, analysis)
    if analysis.errors:
        raise HardwareError(f"the demo recording failed: {'; '.join(analysis.errors)}")
    if not analysis.ok:  # the later stages use the metadata, not the pixels: go on, but say so
        consoles.stderr().print("warning: the demo recording lost frames (see the reconciliation table); "
                                "this machine was too busy to record four simulated cameras in real time",
                                style="yellow", markup=False, highlight=False, soft_wrap=True)


def _calibrate(console, rig, session_path: Path, out: Path, views: int, seed: int) -> str:
    """Calibrate the cameras from a simulated board recording; returns the calibration run's name."""
    import numpy as np

    from lab.workflows.board_recording import FLOOR_VIEWS, simulate_board_recording
    from lab.workflows.calibration import calibrate_session
    from lab.workflows.simulation import cameras_from_rig

    folders = simulate_board_recording(rig, out / "calibration-recording", views=max(views, len(FLOOR_VIEWS) + 2),
                                       seed=seed)
    summary = calibrate_session(session_path, sources=folders, floor_view=FLOOR_VIEWS, name="board", overwrite=True,
                                report_dir=out / "calibration-report")
    result = summary.result
    truth = cameras_from_rig(rig)
    focal = max(abs(c.fx / t.fx - 1) for c, t in zip(result.cameras, truth, strict=True))
    centre = max(float(np.linalg.norm(c.centre_mm - t.centre_mm)) for c, t in zip(result.cameras, truth, strict=True))
    console.print(f"  calibrate  {summary.run}: {len(result.cameras)} cameras from {views} simulated board views in "
                  f"{result.total_wall_s:.1f} s; reprojection median {result.median_px:.3f} px; vs the true cameras: "
                  f"focal length within {100 * focal:.2f} %, centres within {centre:.1f} mm; the later stages use "
                  "this calibration", markup=False, highlight=False, soft_wrap=True)
    return summary.run.rsplit("/", 1)[1]


def _reconstruct(console, session_path: Path, skeleton_run: str, frames: int, calibration: str) -> None:
    """The ACM on the first frames with the learned skeleton, against the true joints."""
    import numpy as np

    from lab.workflows.reconstruction import read_truth_errors, reconstruct_session

    if frames < 2:
        console.print("  reconstruct skipped: it needs at least two frames", markup=False, highlight=False)
        return
    outcome = reconstruct_session(session_path, detections_run="sim", skeleton_run=skeleton_run,
                                  calibration_run=calibration, name="acm", overwrite=True, stop=frames)
    error = read_truth_errors(session_path, outcome.run)
    med_px, p95_px = outcome.reprojection_px
    console.print(f"  reconstruct {outcome.run}: first {len(outcome.frames)} frames with the ACM and the learned "
                  f"skeleton in {outcome.wall_time_s:.1f} s ({outcome.iterations} EM iterations); joint position "
                  f"error vs truth: median {np.median(error):.2f} mm, p95 {np.percentile(error, 95):.2f} mm; "
                  f"reprojection median {med_px:.2f} px, p95 {p95_px:.2f} px", markup=False, highlight=False,
                  soft_wrap=True)
