"""``lab rig``: rig file commands (``lab rig check FILE``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from lab.cli import console as consoles
from lab.rig import Rig, load_rig

app = typer.Typer(help="Rig files: validate and summarise.", no_args_is_help=True,
                  rich_markup_mode=None)


@app.callback()
def _rig() -> None:
    """Rig files (TOML): cameras, sync device, IMUs, storage, calibration board, animal."""


@app.command("check")
def check(
    file: Annotated[Path, typer.Argument(help="The rig file (TOML) to validate.",
                                         show_default=False)],
    devices: Annotated[bool, typer.Option("--devices/--no-devices",
                                          help="Also look for the rig's devices, by id (no broadcast).")
                       ] = True,
    port: Annotated[str | None, typer.Option("--port", help="Teensy serial port (overrides [sync] port).")
                    ] = None,
) -> None:
    """Validate a rig file, print what it describes and list which of its devices are found.

    Every problem of the file is listed on error. Devices are looked up by their ids only
    (cameras by address or serial, the Teensy by its USB ids or --port); a missing device
    is listed and makes the exit code non-zero.
    """
    from recon.latent import PoseSpace
    from recon.skeleton import load_rig_skeleton

    rig = load_rig(file)
    where = rig.skeleton_path()  # raises RigFileError when the skeleton cannot be found
    skeleton = load_rig_skeleton(rig)
    skeleton.length_bounds(rig.animal.species, rig.animal.weight_g)  # the species must be covered
    _print_report(rig, where)
    consoles.stdout().print(
        f"skeleton '{skeleton.name}': {skeleton.n_joints} joints, {skeleton.n_bones} bones, "
        f"{skeleton.n_markers} markers, {PoseSpace.create(skeleton).n_state} pose components; "
        f"{rig.animal.species} bone length boxes from the allometry", markup=False, highlight=False)
    if devices:
        _print_devices(rig, port)


def _print_devices(rig: Rig, port: str | None) -> None:
    from rich.markup import escape

    from acq.rig_devices import probe_devices
    from lab.errors import HardwareError

    rows = probe_devices(rig, port=port)
    table = Table(title="devices", title_justify="left", header_style="bold")
    for column in ("device", "kind", "id", "found", "detail"):
        table.add_column(column)
    for row in rows:
        found = {True: "yes", False: "NO", None: "-"}[row["found"]]
        table.add_row(*(escape(str(row[k])) for k in ("device", "kind", "id")), found, escape(row["detail"]),
                      style="red" if row["found"] is False else None)
    consoles.stdout().print(table)
    missing = [row["device"] for row in rows if row["found"] is False]
    if missing:
        raise HardwareError(f"{rig.source}: device(s) not found: {', '.join(missing)} (see the table)")


def _print_report(rig: Rig, skeleton: tuple[str, str] | Path) -> None:
    out = consoles.stdout()

    def line(text: str) -> None:
        out.print(text, markup=False, highlight=False)

    line(f"rig {rig.name!r} ({rig.source}): valid")
    if rig.rig.description:
        line(f"  {rig.rig.description}")

    cams = Table(title=f"cameras ({len(rig.cameras)})", title_justify="left", header_style="bold")
    for column in ("name", "backend", "id", "model", "size px", "format", "exposure us",
                   "gain dB", "trigger"):
        cams.add_column(column)
    for c in rig.cameras:
        cams.add_row(c.name, c.backend, c.id or "-", c.model or "-", f"{c.width}x{c.height}",
                     c.pixel_format, _n(c.exposure_us), _n(c.gain_db), c.trigger_line)
    out.print(cams)

    s = rig.sync
    line(f"sync: {s.device}{' ' + s.board if s.board else ''}, port {s.port}, "
         f"{_n(s.frame_rate_hz)} Hz (period {_n(rig.frame_period_us)} us), "
         f"pulse {_n(s.pulse_width_us)} us")
    if rig.imus:
        line(f"imus ({len(rig.imus)}):")
        for imu in rig.imus:
            pin = f", cs pin {imu.spi_cs_pin}" if imu.spi_cs_pin is not None else ""
            line(f"  {imu.name}: {imu.placement}, {_n(imu.rate_hz)} Hz, "
                 f"+-{imu.gyro_range_dps} dps, +-{imu.accel_range_g} g{pin}")
    else:
        line("imus: none")
    st = rig.storage
    line(f"storage: {st.directory}, video {st.video}, queue {st.queue_frames} frames, "
         f"min free {_n(st.min_free_gb)} GB, flush every {_n(st.flush_interval_s)} s")
    b = rig.calibration_board
    line(f"calibration board: {b.type} {b.squares_x}x{b.squares_y} squares of "
         f"{_n(b.square_mm)} mm, "
         f"markers {_n(b.marker_mm)} mm, {b.dictionary}"
         f"{', legacy pattern' if b.legacy_pattern else ''}")
    a = rig.animal
    where = f"built-in {skeleton[1]!r}" if isinstance(skeleton, tuple) else str(skeleton)
    line(f"animal: {a.species}, {_n(a.weight_g)} g, skeleton {where}")
    if rig.arena is not None:
        line(f"arena: {_n(rig.arena.length_mm)} x {_n(rig.arena.width_mm)} mm, "
             f"walls {_n(rig.arena.wall_height_mm)} mm")
    line(f"data rate: {rig.data_rate_bytes_per_s() / 1e6:.1f} MB/s "
         f"({len(rig.cameras)} cameras at {_n(s.frame_rate_hz)} Hz)")


def _n(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:g}"
