"""Build a rig's devices from its rig file: cameras by backend, the trigger master, probing.

Cameras: ``backend = "sim"`` gives a :class:`acq.sim_live.LiveSimCamera` rendering a
scene (the simulated animal, a ChArUco board, or a flat grey image); ``"aravis"`` and
``"pylon"`` give the real backends (optional extras, imported only when used).

Trigger master: ``[sync] device = "teensy"`` opens the board's serial port (``port =
"auto"`` finds it by its USB ids, 0x16C0:0x0483); ``device = "sim"`` runs the firmware
simulator (``firmware/build/host/kl_pty_sim``, built by ``make -C firmware sim``) behind a
pseudo-terminal when it is built, and the in-package Python twin
(:class:`acq.sim_live.SimTeensyPort`) otherwise. Either way the host talks protocol v1
through :class:`acq.teensy_link.TeensyLink`.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from acq.camera import Camera, CameraSettings
from acq.recorder import TriggerMaster
from acq.sim import SimClock
from acq.sim_live import CameraFaults, LiveSimCamera, SimTeensyPort, SimTriggerLine
from acq.sim_scene import FlatScene, Scene
from acq.teensy_link import TeensyLink, find_teensy_ports, list_teensy_usb
from lab.errors import ConfigError, HardwareError
from lab.rig import Rig

log = logging.getLogger(__name__)

SceneKind = Literal["animal", "board", "flat"]
#: The firmware simulator binary (``make -C firmware sim``).
FIRMWARE_SIM = Path(__file__).resolve().parents[1] / "firmware" / "build" / "host" / "kl_pty_sim"


def camera_settings(rig: Rig) -> dict[str, CameraSettings]:
    """What to configure on each camera of the rig."""
    return {c.name: CameraSettings(c.width, c.height, c.pixel_format, c.exposure_us, c.gain_db,
                                   c.trigger_line) for c in rig.cameras}


def sim_scenes(rig: Rig, kind: SceneKind, *, frames: int, seed: int = 0,
               board_views: int = 14, board_hold_frames: int = 50) -> dict[str, Scene]:
    """The scene of every simulated camera of ``rig``.

    Parameters
    ----------
    kind
        "animal": the simulated rodent (``frames`` frames of motion, then it repeats);
        "board": ``board_views`` ChArUco views held ``board_hold_frames`` triggers each;
        "flat": uniform grey.
    frames
        Frames of motion to precompute for "animal".
    seed
        Seed of the motion / board poses (the same seed gives the same animal as
        ``lab simulate``).
    """
    from recon.camera import CameraSet, look_at

    cameras = CameraSet.create([
        look_at(c.name, c.sim.position_mm, c.sim.look_at_mm, focal_px=c.sim.focal_length_px,
                image_size=(c.width, c.height), principal_point_px=c.sim_principal_point_px(),
                distortion=c.sim.distortion) for c in rig.cameras if c.sim is not None])
    if kind == "board" and len(cameras) < len(rig.cameras):
        log.warning("a rig with real cameras: its simulated cameras show a flat image, not the board")
        kind = "flat"
    if kind == "flat":
        return {c.name: FlatScene((c.image_size[1], c.image_size[0])) for c in cameras}
    if kind == "animal":
        from acq.sim_scene import animal_scenes
        from lab.workflows.simulation import check_simulatable
        from recon.motion import simulate_motion
        from recon.skeleton import load_rig_skeleton

        skeleton = load_rig_skeleton(rig)
        check_simulatable(skeleton, rig)
        arena = (rig.arena.length_mm, rig.arena.width_mm) if rig.arena else (1050.0, 800.0)
        motion = simulate_motion(skeleton, n_frames=max(1, frames), rate_hz=rig.sync.frame_rate_hz,
                                 species=rig.animal.species, weight_g=rig.animal.weight_g, seed=seed,
                                 arena_mm=arena)
        return dict(animal_scenes(cameras, motion.joints, motion.markers, skeleton.bone_parent_joint))
    from acq.sim_scene import BoardScene
    from lab.workflows.board_recording import FLOOR_VIEWS, render_board_views

    images = render_board_views(rig, views=max(board_views, len(FLOOR_VIEWS) + 1), seed=seed)
    return {name: BoardScene(views, board_hold_frames) for name, views in images.items()}


def build_cameras(rig: Rig, *, line: SimTriggerLine | None = None,
                  scenes: dict[str, Scene] | None = None,
                  faults: dict[str, CameraFaults] | None = None, seed: int = 0) -> dict[str, Camera]:
    """One unopened camera per rig camera.

    Parameters
    ----------
    line
        The simulated trigger line (required when the rig has simulated cameras).
    scenes
        Scene per simulated camera (default: flat grey).
    faults
        Injected faults per simulated camera.

    Raises
    ------
    DependencyError
        A backend's extra is not installed.
    """
    out: dict[str, Camera] = {}
    for i, cam in enumerate(rig.cameras):
        if cam.backend == "sim":
            if line is None:
                raise ConfigError("simulated cameras need the simulated trigger line")
            assert cam.sim is not None  # the rig model requires [cameras.sim] for backend sim
            scene = (scenes or {}).get(cam.name) or FlatScene((cam.height, cam.width))
            clock = SimClock(offset_ns=5_000_000_000 + 1_000_003 * i, drift_ppm=cam.sim.clock_drift_ppm,
                             jitter_ns=cam.sim.timestamp_jitter_ns)
            fault = (faults or {}).get(cam.name) or CameraFaults(cam.sim.fault_drop_every,
                                                                 cam.sim.fault_vanish_after)
            out[cam.name] = LiveSimCamera(cam.name, scene, line, clock=clock,
                                          first_frame_id=1 + 977 * i, faults=fault, seed=seed + i)
        elif cam.backend == "aravis":
            from acq.aravis_camera import AravisCamera

            out[cam.name] = AravisCamera(cam.name, cam.id or "")
        else:
            from acq.pylon_camera import PylonCamera, transport_for

            out[cam.name] = PylonCamera(cam.name, cam.id or "", device_class=transport_for(cam.id or ""))
    return out


@dataclass
class OpenedMaster:
    """A trigger master and how to release it (closes the port, ends a simulator we started)."""

    master: TriggerMaster
    close_steps: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        for step in reversed(self.close_steps):
            try:
                step()
            except Exception as exc:  # noqa: BLE001 - release everything we can
                log.warning("closing the trigger master: %s", exc)
        self.close_steps.clear()


def _start_firmware_sim(args: list[str]) -> tuple[subprocess.Popen[str], str]:
    try:
        # its own session: a terminal's Ctrl-C goes to the whole foreground process group, and
        # the simulator must outlive it until lab has sent STOP and read the STATUS
        proc = subprocess.Popen([str(FIRMWARE_SIM), *args], stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, text=True, start_new_session=True,
                                preexec_fn=_parent_death_signal())  # noqa: PLW1509 - only a bound prctl call
    except OSError as exc:
        raise HardwareError(f"cannot start the firmware simulator {FIRMWARE_SIM}: {exc}; rebuild it with "
                            "`make -C firmware sim` or record with --python-sim") from exc
    assert proc.stdout is not None
    port = proc.stdout.readline().strip()
    if not port.startswith("/dev/"):
        _end_process(proc)
        raise HardwareError(f"the firmware simulator {FIRMWARE_SIM} did not report a pty (got {port!r})")
    return proc, port


def _parent_death_signal() -> Callable[[], None] | None:
    """A pre-exec hook that has the child SIGTERMed when lab dies, even by SIGKILL (Linux).

    libc and ``prctl`` are looked up here, in the parent: between fork and exec the child
    only calls the bound function (no import, no allocation that could meet a lock held by
    another thread at the fork).
    """
    if sys.platform != "linux":
        return None
    import ctypes

    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    pr_set_pdeathsig, sigterm = 1, int(signal.SIGTERM)
    return lambda: prctl(pr_set_pdeathsig, sigterm)


def _end_process(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
    if proc.stdout is not None:
        proc.stdout.close()


def resolve_teensy_port(rig: Rig, port: str | None) -> str:
    """The serial port of the rig's Teensy: ``port`` if given, else the rig's, else found by USB ids.

    Raises
    ------
    HardwareError
        No Teensy (or several) found with ``port = "auto"``.
    """
    chosen = port or rig.sync.port
    if chosen != "auto":
        return chosen
    found = find_teensy_ports()
    if not found:
        raise HardwareError("no Teensy found: no serial port has USB ids 16C0:0483; connect it, "
                            "or name its port with --port (or [sync] port in the rig file)")
    if len(found) > 1:
        raise HardwareError(f"several Teensy ports found ({', '.join(found)}); choose one with --port")
    return found[0]


def open_trigger_master(rig: Rig, *, port: str | None = None, line: SimTriggerLine | None = None,
                        use_firmware_sim: bool = True) -> OpenedMaster:
    """Open the rig's trigger master (see the module docstring).

    Parameters
    ----------
    port
        Overrides ``[sync] port`` (for a simulated sync device: the pty of an already
        running firmware simulator).
    line
        The simulated trigger line for simulated cameras.
    use_firmware_sim
        For ``device = "sim"``: run the firmware simulator when it is built.
    """
    rate = rig.sync.frame_rate_hz
    if rig.sync.device == "teensy":
        where = resolve_teensy_port(rig, port)
        link = TeensyLink.open(where)
        return OpenedMaster(TriggerMaster(link, line, f"teensy on {where}"), [link.close])
    imu_rates = tuple(imu.rate_hz for imu in rig.imus)
    if port is not None and port != "auto":
        link = TeensyLink.open(port)
        return OpenedMaster(TriggerMaster(link, line, f"simulated teensy on {port}"), [link.close])
    if use_firmware_sim and FIRMWARE_SIM.is_file():
        multiple = round(imu_rates[0] / rate) if imu_rates else 0
        proc, pty = _start_firmware_sim(["--imu-multiple", str(multiple)])
        opened = OpenedMaster(TriggerMaster(None, line, f"firmware simulator (pid {proc.pid}) on {pty}"),
                              [lambda: _end_process(proc)])
        try:
            link = TeensyLink.open(pty)
        except BaseException:
            opened.close()
            raise
        opened.master.link = link
        opened.close_steps.append(link.close)
        if len(imu_rates) > 1:
            log.info("the firmware simulator serves one IMU; %s get no samples",
                     ", ".join(i.name for i in rig.imus[1:]))
        return opened
    link = TeensyLink(SimTeensyPort(imu_rates), "sim-teensy")
    return OpenedMaster(TriggerMaster(link, line, "Python twin of the Teensy"), [link.close])


def probe_devices(rig: Rig, *, port: str | None = None) -> list[dict[str, Any]]:
    """Look for every device of the rig, by id (no broadcast discovery).

    Returns
    -------
    list of dict
        One row per device: ``device``, ``kind``, ``id``, ``found`` (bool), ``detail``.
    """
    rows: list[dict[str, Any]] = []
    for cam in rig.cameras:
        row: dict[str, Any] = {"device": cam.name, "kind": f"camera ({cam.backend})", "id": cam.id or "-"}
        try:
            if cam.backend == "sim":
                row.update(found=True, detail="simulated camera (built in)")
            elif cam.backend == "aravis":
                from acq.aravis_camera import probe_aravis

                info = probe_aravis(cam.id or "")
                row.update(found=True, detail=", ".join(f"{k} {v}" for k, v in info.items()))
            else:
                from acq.pylon_camera import probe_pylon, transport_for

                info = probe_pylon(cam.id or "", device_class=transport_for(cam.id or ""))
                row.update(found=True, detail=", ".join(f"{k} {v}" for k, v in info.items()))
        except Exception as exc:  # noqa: BLE001 - a probe failure is a row, not a crash
            row.update(found=False, detail=getattr(exc, "message", str(exc)))
        rows.append(row)
    row = {"device": "sync", "kind": f"trigger master ({rig.sync.device})", "id": port or rig.sync.port}
    try:
        if rig.sync.device == "sim" and not port:
            row.update(found=True, detail="firmware simulator" if FIRMWARE_SIM.is_file()
                       else "Python twin (build the firmware simulator with make -C firmware sim)")
        else:
            where = resolve_teensy_port(rig, port) if rig.sync.device == "teensy" else str(port)
            with TeensyLink.open(where) as link:
                reply = link.hello()
            row.update(id=where, found=True, detail=f"protocol {reply.protocol_version}, firmware "
                       f"{reply.firmware_version}, board {reply.board}")
    except Exception as exc:  # noqa: BLE001
        detail = getattr(exc, "message", str(exc))
        usb = list_teensy_usb() if rig.sync.device == "teensy" else []
        if usb:
            detail += "; on the USB bus: " + "; ".join(usb)
        row.update(found=False, detail=detail)
    rows.append(row)
    for imu in rig.imus:
        rows.append({"device": imu.name, "kind": "imu (MPU-9250)", "id": f"cs pin {imu.spi_cs_pin}",
                     "found": None, "detail": "read through the trigger master; seen when recording"})
    return rows

