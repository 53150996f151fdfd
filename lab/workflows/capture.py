"""``lab capture`` as a library call: pre-flight, record, match, reconcile, store.

:func:`capture_session` creates the session file (with the rig), checks the disk,
builds the rig's devices, records (:func:`acq.recorder.record`), then matches and
reconciles (:mod:`acq.capture_store`) and stores the result with a provenance record.
The session stays readable whatever happens: a device that fails at start leaves a session
holding the rig and a provenance record of the failure; a device that fails during the run
leaves every flushed frame and the reconciliation of what arrived.
"""

from __future__ import annotations

import logging
import os
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from acq.capture_store import CaptureAnalysis, analyse_capture, store_capture
from acq.disk_check import DiskCheck, check_disk
from acq.recorder import CaptureStatus, RawCapture, record
from acq.rig_devices import (
    SceneKind,
    build_cameras,
    camera_settings,
    open_trigger_master,
    sim_scenes,
)
from acq.sim_live import CameraFaults, SimTriggerLine
from lab import __version__
from lab.errors import ConfigError, LabError, SessionError
from lab.hdf5_filters import frame_filter
from lab.provenance import utc_now
from lab.rig import Rig
from lab.session import Session

log = logging.getLogger(__name__)

#: Compression of the stored frames by ``[storage] video``: raw pixels, lossless LZF or Blosc.
_COMPRESSION = {"raw": None, "hdf5": None, "lzf": "lzf", "blosc": "blosc"}


@dataclass(frozen=True)
class CaptureOptions:
    """What ``lab capture`` was asked to do.

    Attributes
    ----------
    duration_s
        Seconds to record.
    scene
        What simulated cameras see: "animal", "board" (calibration recording) or "flat".
    port
        Serial port override for the trigger master.
    allow_losses
        Accept a recording that lost frames or packets (exit code 0).
    overwrite
        Replace an existing session file.
    seed
        Seed of the simulated scene.
    use_firmware_sim
        For a simulated sync device, use the firmware simulator when it is built.
    check_disk
        Measure the disk's sustained write rate first (fsync'd) and refuse a slow disk.
    faults
        Injected faults per simulated camera (tests and demonstrations).
    """

    duration_s: float
    scene: SceneKind = "animal"
    port: str | None = None
    allow_losses: bool = False
    overwrite: bool = False
    seed: int = 0
    use_firmware_sim: bool = True
    check_disk: bool = True
    faults: dict[str, CameraFaults] = field(default_factory=dict)


@dataclass(frozen=True)
class CaptureSummary:
    """What a capture produced."""

    path: Path
    raw: RawCapture
    analysis: CaptureAnalysis
    master: str
    disk: DiskCheck | None

    @property
    def ok(self) -> bool:
        return self.analysis.ok


def _compression(rig: Rig) -> str | None:
    video = rig.storage.video
    if video not in _COMPRESSION:
        raise ConfigError(f"{rig.source}: storage.video = {video!r} is not recorded live yet; use "
                          "'raw', 'lzf' or 'blosc' and convert afterwards with `lab transcode`")
    return _COMPRESSION[video]


def capture_session(rig: Rig, out: str | Path, options: CaptureOptions, *,
                    stop: threading.Event | None = None,
                    on_status: Callable[[CaptureStatus], None] | None = None,
                    on_flush: Callable[[dict[str, int]], None] | None = None) -> CaptureSummary:
    """Record from the rig into a new session file ``out`` (see the module docstring).

    Raises
    ------
    SessionError
        ``out`` exists (without ``overwrite``) or cannot be written.
    HardwareError
        A device is missing or misbehaves at start, or the disk is too slow or full.
    ConfigError
        A rig setting the recorder cannot honour.
    DependencyError
        ``[storage] video = "blosc"`` without the hdf5plugin package (before any device starts).
    """
    out = Path(out)
    if options.duration_s <= 0:
        raise ConfigError(f"--duration must be positive, got {options.duration_s:g} s")
    if out.is_dir():
        raise SessionError(f"--out {out}: is a folder; give a session file name such as session.h5")
    if not out.parent.is_dir():
        raise SessionError(f"--out {out}: directory '{out.parent}' does not exist")
    if out.exists() and not options.overwrite:
        raise SessionError(f"session file '{out}' already exists; recordings never overwrite one "
                           "unless --overwrite is given")
    if rig.toml_text is None:
        raise ConfigError(f"{rig.source}: the rig's text is needed to record it in the session")
    compression = _compression(rig)
    frame_filter(compression)          # a missing hdf5plugin fails here, before any device starts
    _check_recordable(rig)
    rate = rig.sync.frame_rate_hz
    disk = None
    if options.check_disk:
        # LZF / Blosc: the simulated images shrink 62x / 109x (benchmarks/RESULTS.md, capture), so
        # 1/20 keeps a 3x margin; real ones with sensor noise shrink far less: no credit for them
        all_sim = all(c.backend == "sim" for c in rig.cameras)
        ratio = 0.05 if compression is not None and all_sim else 1.0
        need_gb = rig.data_rate_bytes_per_s() * options.duration_s * ratio / 1e9 + rig.storage.min_free_gb
        disk = check_disk(out.parent, rig.data_rate_bytes_per_s() * ratio / 1e6, need_gb)
    _raise_if_stopped(stop)
    started = utc_now()
    # an existing session (--overwrite) is replaced only once the new recording has begun:
    # a device that fails at start leaves it as it was
    work = out.with_name(f".{out.name}.recording-{uuid.uuid4().hex[:8]}") if out.exists() else out
    Session.create(work, rig_toml=rig.toml_text).close()
    parameters = {"rig": rig.source, "duration_s": options.duration_s, "scene": options.scene,
                  "port": options.port, "allow_losses": options.allow_losses, "kinelab": __version__}
    line = SimTriggerLine() if any(c.backend == "sim" for c in rig.cameras) else None
    recorded = False
    try:
        try:
            scenes = sim_scenes(rig, options.scene, frames=round(options.duration_s * rate),
                                seed=options.seed) if line is not None else None
            _raise_if_stopped(stop)
            cameras = build_cameras(rig, line=line, scenes=scenes, faults=options.faults, seed=options.seed)
            opened = open_trigger_master(rig, port=options.port, line=line,
                                         use_firmware_sim=options.use_firmware_sim)
        except LabError:
            _log_failure(work, parameters, started)
            raise
        attrs = {c.name: {"model": c.model or "", "serial": c.id or "", "backend": c.backend,
                          "exposure_us": c.exposure_us, "gain_db": c.gain_db, "trigger_line": c.trigger_line,
                          "video_file": "", "codec": "raw" if compression is None else compression}
                 for c in rig.cameras}
        try:
            raw = record(work, cameras, camera_settings(rig), opened.master, rate_hz=rate,
                         pulse_width_us=max(1, round(rig.sync.pulse_width_us)), duration_s=options.duration_s,
                         queue_frames=rig.storage.queue_frames, flush_interval_s=rig.storage.flush_interval_s,
                         compression=compression, camera_attrs=attrs, stop=stop, on_status=on_status,
                         on_flush=on_flush)
        except LabError:
            _log_failure(work, parameters, started)
            raise
        finally:
            opened.close()
        recorded = True
        analysis = analyse_capture(raw, rate_hz=rate, imus=rig.imus)
        store_capture(work, raw, analysis, imus=rig.imus, sync_attrs={
            "device": rig.sync.device, "master": opened.master.description, "frame_rate_hz": rate,
            "pulse_width_us": rig.sync.pulse_width_us})
        status = "interrupted" if analysis.interrupted else ("ok" if analysis.ok else "failed")
        with Session.open(work, "r+") as session:
            session.write_attrs("/acquisition", {
                "purpose": "calibration" if options.scene == "board" else "recording",
                "frame_rate_hz": rate, "duration_s": options.duration_s, "frames_requested": raw.n_frames})
            session.log_step("capture", parameters, started, utc_now(),
                             outputs=["/acquisition", "/sync"], status=status)
    finally:
        if work != out:
            if recorded:
                os.replace(work, out)
            else:
                work.unlink(missing_ok=True)
                log.info("nothing was recorded: '%s' is left as it was", out)
    return CaptureSummary(out, raw, analysis, opened.master.description, disk)


def _raise_if_stopped(stop: threading.Event | None) -> None:
    if stop is not None and stop.is_set():
        raise KeyboardInterrupt  # Ctrl-C before recording began: nothing to keep


def _check_recordable(rig: Rig) -> None:
    """Refuse, before anything is written, what the recorder cannot honour."""
    wide = [c.name for c in rig.cameras if c.pixel_format != "Mono8"]
    if wide:
        raise ConfigError(f"{rig.source}: cameras[].pixel_format: the recorder stores Mono8 frames only; "
                          f"{', '.join(wide)} use another format (set pixel_format = \"Mono8\")")
    triggered = [c.name for c in rig.cameras if c.backend != "sim" and c.trigger_line.startswith("Line")]
    if rig.sync.device == "sim" and triggered:
        raise ConfigError(f"{rig.source}: sync.device = \"sim\" sends no electrical triggers, but "
                          f"{', '.join(triggered)} wait for hardware triggers on their trigger_line; use "
                          "device = \"teensy\" or trigger_line = \"FreeRun\"")


def _log_failure(out: Path, parameters: dict[str, object], started: object) -> None:
    try:
        with Session.open(out, "r+") as session:
            session.log_step("capture", parameters, started, utc_now(), status="failed")
    except LabError as exc:  # the session itself is unreadable: say so, keep the first error
        log.error("could not record the failure in %s: %s", out, exc.message)
