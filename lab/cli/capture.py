"""``lab capture``: a triggered multi-camera recording with IMUs, reconciled at the end."""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from typing import Annotated

import typer

from lab.cli import console as consoles


def _status_text(status: object) -> str:
    from acq.recorder import CaptureStatus

    assert isinstance(status, CaptureStatus)
    fps = " ".join(f"{name} {value:5.1f}" for name, value in status.fps.items())
    dropped = sum(status.dropped.values())
    queue = f"queue {100 * status.queue_fill:3.0f} %"
    if status.camera_queue_fill:
        fullest = max(status.camera_queue_fill, key=status.camera_queue_fill.__getitem__)
        queue += f" (fullest {fullest} {100 * status.camera_queue_fill[fullest]:3.0f} %)"
    return (f"{status.elapsed_s:5.1f}/{status.duration_s:g} s  triggers {status.triggers}  fps {fps}  "
            f"{queue}  writer drops {dropped}  disk {status.disk_mb_s:6.1f} MB/s  imu {status.imu_samples}")


def print_reconciliation(console: object, analysis: object) -> None:
    """The end-of-run table: per camera and for triggers, IMU packets and FSYNC marks."""
    from rich.console import Console
    from rich.table import Table

    from acq.capture_store import CaptureAnalysis

    assert isinstance(console, Console) and isinstance(analysis, CaptureAnalysis)
    rows = analysis.reconciliation.rows()
    table = Table(title="reconciliation", title_justify="left", header_style="bold")
    for column in rows[0]:
        table.add_column(column, justify="left" if column == "source" else "right")
    for row in rows[1:]:
        lost = any(value not in ("0", "-") for value in row[4:8])  # lost, duplicated, unmatched, not stored
        table.add_row(*row, style="red" if lost else None)
    console.print(table)


def capture(
    rig: Annotated[Path, typer.Option("--rig", help="The rig file (TOML).", show_default=False)],
    duration: Annotated[float, typer.Option("--duration", "-d", min=0.0, help="Seconds to record.",
                                            show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="The new session file (.h5).", show_default=False)],
    board: Annotated[bool, typer.Option("--board", help="A calibration recording: simulated cameras see "
                                                        "the ChArUco board instead of the animal.")] = False,
    port: Annotated[str | None, typer.Option("--port", help="Serial port of the Teensy (overrides the "
                                                               "rig's [sync] port).")] = None,
    allow_losses: Annotated[bool, typer.Option("--allow-losses", help="Exit 0 even if frames or packets "
                                                                      "were lost.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing session file.")] = False,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the simulated scene.")] = 0,
    firmware_sim: Annotated[bool, typer.Option("--firmware-sim/--python-sim",
                                               help="Simulated sync device: the firmware simulator "
                                                    "(when built) or the Python twin.")] = True,
    disk_check: Annotated[bool, typer.Option("--disk-check/--no-disk-check",
                                             help="Measure the disk's write rate first.")] = True,
) -> int:
    """Record triggered frames from every camera of the rig, with the Teensy's triggers and IMUs.

    A live status line shows fps per camera, writer queue fill (and the fullest camera's), drops
    and disk rate. Ctrl-C stops cleanly. At the end a reconciliation table (per camera
    expected / received / stored / lost / duplicated / unmatched / not stored frames, triggers,
    IMU packets, FSYNC marks) is printed and stored in the session; a recording with losses or device
    errors exits non-zero unless --allow-losses.
    """
    from rich.live import Live
    from rich.text import Text

    from lab.errors import INTERRUPTED_EXIT_CODE, DataLossError, HardwareError
    from lab.rig import load_rig
    from lab.workflows.capture import CaptureOptions, capture_session

    rig_file = load_rig(rig)
    options = CaptureOptions(duration_s=duration, scene="board" if board else "animal", port=port,
                             allow_losses=allow_losses, overwrite=overwrite, seed=seed,
                             use_firmware_sim=firmware_sim, check_disk=disk_check)
    err, console = consoles.stderr(), consoles.stdout()
    stop = threading.Event()
    previous = signal.getsignal(signal.SIGINT)

    def on_interrupt(signum: int, frame: object) -> None:
        if stop.is_set():  # a second Ctrl-C: the user does not want to wait for a clean stop
            signal.signal(signal.SIGINT, previous)
            raise KeyboardInterrupt
        stop.set()

    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        signal.signal(signal.SIGINT, on_interrupt)
    try:
        with Live(Text("starting ..."), console=err, transient=True, refresh_per_second=4) as live:
            summary = capture_session(rig_file, out, options, stop=stop,
                                      on_status=lambda s: live.update(Text(_status_text(s))))
    finally:
        if in_main:
            signal.signal(signal.SIGINT, previous)
    analysis = summary.analysis
    raw = summary.raw
    stored = sum(raw.stored.values())
    console.print(f"{out}: {raw.wall_s:.1f} s recorded from {len(raw.cameras)} cameras via "
                  f"{summary.master}; {len(analysis.trigger_us)} triggers, {stored} frames stored, "
                  f"{len(raw.imu['t_us'])} IMU samples", markup=False, highlight=False, soft_wrap=True)
    if summary.disk is not None:
        console.print(f"disk: {summary.disk.mb_per_s:.0f} MB/s sustained (fsync'd), "
                      f"{summary.disk.free_gb:.1f} GB free before recording", markup=False, highlight=False)
    print_reconciliation(console, analysis)
    for message in analysis.errors:
        err.print(f"error: {message}", style="bold red", markup=False, highlight=False, soft_wrap=True)
    if analysis.interrupted:
        err.print("interrupted: the recording was stopped early; everything received is stored",
                  style="yellow", markup=False, highlight=False)
    if analysis.errors:
        raise HardwareError(f"recording '{out}' ended with device errors ({'; '.join(analysis.errors)}); "
                            "the session holds everything received before them")
    if not analysis.reconciliation.ok and not allow_losses:
        raise DataLossError(f"recording '{out}' lost data (see the reconciliation table); the session "
                            "keeps what arrived; pass --allow-losses to accept such recordings")
    return INTERRUPTED_EXIT_CODE if analysis.interrupted else 0
