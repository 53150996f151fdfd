"""The live part of a recording: grab threads, the Teensy link, the writer and the status line.

:func:`record` runs one triggered recording:

1. open, configure and start every camera (a camera missing at start fails here, before
   anything is recorded);
2. handshake with the trigger master (HELLO: a port that is not a kinelab Teensy, or a
   firmware of another protocol version, fails here);
3. start the SWMR :class:`~acq.frame_writer.FrameWriter` (raw frames, plus the TRIGGER and
   IMU packets as they arrive, flushed at least once a second);
4. start one :class:`CameraGrabber` thread per camera and then the triggers;
5. read the serial link in this thread, report a :class:`CaptureStatus` twice a second,
   until the requested frames are all due, the stop event is set (Ctrl-C) or a device fails;
6. STOP the Teensy (its STATUS totals are the reference for the reconciliation), stop the
   grabbers and close the writer.

It returns a :class:`RawCapture`: what arrived, frame by frame and packet by packet, and
what went wrong. Matching and reconciliation are done afterwards from that record
(:mod:`acq.capture_store`), so they see exactly what the file holds.
"""

from __future__ import annotations

import logging
import shutil
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from acq import teensy_protocol as tp
from acq.camera import Camera, CameraSettings
from acq.frame_writer import FrameWriter, StreamSpec
from acq.sim_live import SimTriggerLine
from lab.axes import BYTE, SAMPLE, TRIGGER
from lab.errors import DataLossError, LabError

log = logging.getLogger(__name__)

#: Streams the recorder appends while recording (raw Teensy packets, written as they come).
TRIGGER_STREAM = "/acquisition/teensy/trigger"
IMU_STREAM = "/acquisition/teensy/imu"
STREAMS: dict[str, StreamSpec] = {
    f"{TRIGGER_STREAM}/frame_index": StreamSpec(np.int64, (), (TRIGGER,), "1"),
    f"{TRIGGER_STREAM}/edge_us": StreamSpec(np.int64, (), (TRIGGER,), "us", {"clock": "teensy"}),
    f"{TRIGGER_STREAM}/host_ns": StreamSpec(np.int64, (), (TRIGGER,), "ns",
                                            {"clock": "host_monotonic"}),
    f"{IMU_STREAM}/t_us": StreamSpec(np.int64, (), (SAMPLE,), "us", {"clock": "teensy"}),
    f"{IMU_STREAM}/imu_id": StreamSpec(np.int64, (), (SAMPLE,), "1"),
    f"{IMU_STREAM}/raw": StreamSpec(np.uint8, (14,), (SAMPLE, BYTE), "1",
                                    {"content": "MPU-9250 registers 0x3B..0x48, big-endian int16"}),
}

@dataclass
class TriggerMaster:
    """The trigger master as the recorder uses it.

    Attributes
    ----------
    link
        A :class:`acq.teensy_link.TeensyLink` (on a real port, the firmware simulator's pty
        or :class:`acq.sim_live.SimTeensyPort`).
    line
        The simulated trigger wire to arm for simulated cameras, if any.
    description
        For the record ("teensy on /dev/ttyACM0", "firmware simulator", ...).
    """

    link: Any
    line: SimTriggerLine | None = None
    description: str = ""


class CameraGrabber(threading.Thread):
    """One camera's grab thread: grab, note the metadata, hand the frame to the writer.

    The metadata of every delivered frame is kept (for matching, even when the writer had
    to drop the frame); a grab error ends the thread and is kept in :attr:`error`.
    """

    def __init__(self, camera: Camera, writer: FrameWriter, stop: threading.Event,
                 timeout_s: float = 0.1) -> None:
        super().__init__(name=f"grab-{camera.name}", daemon=True)
        self.camera = camera
        self.writer = writer
        self.stop_event = stop
        self.timeout_s = timeout_s
        self.frame_id: list[int] = []
        self.camera_ns: list[int] = []
        self.host_ns: list[int] = []
        self.error: BaseException | None = None

    @property
    def received(self) -> int:
        return len(self.frame_id)

    def run(self) -> None:
        try:
            while not self.stop_event.is_set():
                frame = self.camera.grab(self.timeout_s)
                if frame is None:
                    continue
                self.frame_id.append(frame.frame_id)
                self.camera_ns.append(frame.camera_timestamp_ns)
                self.host_ns.append(frame.host_monotonic_ns)
                if frame.image is not None:
                    self.writer.append(self.camera.name, frame.image, frame.frame_id,
                                       frame.camera_timestamp_ns, frame.host_monotonic_ns,
                                       copy=False)  # each grab returns a new array
        except BaseException as exc:  # noqa: BLE001 - reported by the recorder
            log.error("camera %s: %s", self.camera.name, exc)
            self.error = exc


@dataclass
class CaptureStatus:
    """One update of the live status line.

    Attributes
    ----------
    elapsed_s, duration_s
        Time since START and the requested length, s.
    triggers
        TRIGGER packets received so far.
    fps
        Camera name -> frames received per second since START.
    received, dropped
        Camera name -> frames received, and frames the writer's queue had to drop.
    queue_fill
        Fraction of the writer's queue in use (all cameras), 0..1.
    camera_queue_fill
        Camera name -> fraction of that camera's share of the queue in use, 0..1 (a camera
        at 1 loses frames while the others may still have room).
    disk_mb_s
        Pixel data written per second since the last update, MB/s (before compression).
    imu_samples
        IMU packets received so far.
    """

    elapsed_s: float
    duration_s: float
    triggers: int
    fps: dict[str, float]
    received: dict[str, int]
    dropped: dict[str, int]
    queue_fill: float
    disk_mb_s: float
    imu_samples: int
    camera_queue_fill: dict[str, float] = field(default_factory=dict)


@dataclass
class RawCapture:
    """What one recording delivered, before matching.

    Attributes
    ----------
    cameras
        Camera name -> dict of (K,) int64 arrays ``frame_id``, ``camera_ns``, ``host_ns``
        in arrival order (every delivered frame, stored or not).
    stored
        Frames written to the session per camera.
    writer_dropped
        Frames the writer's queue could not take, per camera.
    triggers
        TRIGGER packets received: (frame_index, edge_us, host_ns) rows, int64 (n, 3).
    imu
        IMU packets received: ``t_us`` (n,), ``imu_id`` (n,), ``raw`` (n, 14) uint8.
    status
        The Teensy's final STATUS, or None when it could not be read.
    teensy
        The link's reconciliation (missing indices, decode errors, lost packets), or None.
    errors
        What failed during the run, one message each (empty: clean run).
    interrupted
        Stopped early by the stop event (Ctrl-C).
    n_frames
        Frames requested.
    wall_s
        How long the recording ran, s (from START to the writer's close).
    """

    cameras: dict[str, dict[str, np.ndarray]]
    stored: dict[str, int]
    writer_dropped: dict[str, int]
    triggers: np.ndarray
    imu: dict[str, np.ndarray]
    status: tp.Status | None
    teensy: Any
    errors: list[str] = field(default_factory=list)
    interrupted: bool = False
    n_frames: int = 0
    wall_s: float = 0.0


def _stop_cameras(cameras: Mapping[str, Camera]) -> None:
    for camera in cameras.values():
        for step in (camera.stop, camera.close):
            try:
                step()
            except Exception as exc:  # noqa: BLE001 - closing must go on for the others
                log.warning("camera %s: %s failed: %s", camera.name, step.__name__, exc)


def record(session_path: str | Path, cameras: Mapping[str, Camera],
           settings: Mapping[str, CameraSettings], master: TriggerMaster, *,
           rate_hz: float, pulse_width_us: int, duration_s: float,
           queue_frames: int = 256, flush_interval_s: float = 1.0,
           compression: str | None = None, camera_attrs: Mapping[str, Mapping[str, Any]] | None = None,
           stop: threading.Event | None = None,
           on_status: Callable[[CaptureStatus], None] | None = None,
           status_interval_s: float = 0.5,
           on_flush: Callable[[dict[str, int]], None] | None = None) -> RawCapture:
    """Record ``duration_s`` of triggered frames into an existing session file.

    Parameters
    ----------
    session_path
        A session made by :meth:`lab.session.Session.create` (closed), without
        ``/acquisition/cameras`` or ``/acquisition/teensy`` yet.
    cameras, settings
        Camera name -> an unopened camera, and what to configure on it.
    master
        The trigger master (link, and the simulated trigger line if any).
    rate_hz, pulse_width_us
        Trigger rate (Hz) and pulse width (us).
    duration_s
        Length of the recording; ``round(duration_s * rate_hz)`` triggers.
    queue_frames
        Writer queue capacity per camera, frames.
    flush_interval_s
        Longest time between flushes of the file, s.
    compression
        Frame compression (``None``, ``"lzf"`` or ``"blosc"``: :mod:`lab.hdf5_filters`).
    camera_attrs
        Attributes for each camera's group (model, serial, ...).
    stop
        Set it (from a signal handler) to end the recording early; everything received
        until then is kept and reconciled.
    on_status
        Called with a :class:`CaptureStatus` every ``status_interval_s``.
    on_flush
        Passed to the writer: called (in its thread) after each flush with the frames in the
        file per camera (benchmarks measure the latency to durable storage with it).

    Returns
    -------
    RawCapture

    Raises
    ------
    HardwareError
        A camera could not be opened or configured, or the trigger master did not answer
        HELLO; nothing is recorded then.
    """
    stop = stop or threading.Event()
    n_frames = max(1, round(duration_s * rate_hz))
    opened: dict[str, Camera] = {}
    try:
        for name, camera in cameras.items():
            camera.open()
            opened[name] = camera
            camera.configure(settings[name])
        master.link.hello()
        for camera in cameras.values():
            camera.start()
    except BaseException:
        _stop_cameras(opened)
        raise

    shapes = {name: (s.height, s.width) for name, s in settings.items()}
    try:
        # small write blocks: a flush then has little left to write and ends in time
        writer = FrameWriter(session_path, shapes, flush_interval_s=flush_interval_s, threaded=True,
                             buffer_frames=8,
                             queue_frames=queue_frames * len(cameras), camera_queue_frames=queue_frames,
                             allow_drops=True, camera_attrs=camera_attrs, compression=compression,
                             streams=STREAMS, on_flush=on_flush)
    except BaseException:
        _stop_cameras(cameras)
        raise
    grabbers = {name: CameraGrabber(cam, writer, threading.Event()) for name, cam in cameras.items()}
    for g in grabbers.values():
        g.start()
    errors: list[str] = []
    triggers: list[tuple[int, int, int]] = []
    imu_t: list[int] = []
    imu_id: list[int] = []
    imu_raw: list[bytes] = []
    status: tp.Status | None = None
    teensy = None
    link = master.link
    started = time.monotonic()
    period_ns = round(1e9 / rate_hz)
    last_status = started
    last_written = 0
    frame_bytes = {name: s.height * s.width for name, s in settings.items()}
    folder = Path(session_path).resolve().parent
    # stop while the frames still queued and one more flush fit on the disk
    reserve_bytes = 2 * flush_interval_s * sum(frame_bytes.values()) * rate_hz + 4e6 + \
        queue_frames * max(frame_bytes.values()) * len(frame_bytes)

    def consume(packets: list[tp.Packet]) -> None:
        """Keep TRIGGER and IMU packets, and queue them for the file."""
        host_now = time.monotonic_ns()
        new_trig = [(p.frame_index, p.edge_us, host_now) for p in packets if isinstance(p, tp.Trigger)]
        new_imu = [p for p in packets if isinstance(p, tp.Imu)]
        if new_trig and master.line is not None:
            # the simulated wire follows the master: its schedule starts at the first TRIGGER
            # packet, and it carries only the pulses whose packets arrived (or, at the end, that
            # the STATUS counts), so the cameras never expose a trigger the master has not sent
            if not master.line.armed:
                master.line.arm(host_now - new_trig[0][0] * period_ns, period_ns, n_frames)
            master.line.release(max(t[0] for t in new_trig) + 1)
        if new_trig:
            triggers.extend(new_trig)
            rows = np.asarray(new_trig, dtype=np.int64)
            writer.append_rows(f"{TRIGGER_STREAM}/frame_index", rows[:, 0])
            writer.append_rows(f"{TRIGGER_STREAM}/edge_us", rows[:, 1])
            writer.append_rows(f"{TRIGGER_STREAM}/host_ns", rows[:, 2])
        if new_imu:
            raw_bytes = b"".join(p.raw for p in new_imu)
            imu_t.extend(p.t_us for p in new_imu)
            imu_id.extend(p.imu_id for p in new_imu)
            imu_raw.append(raw_bytes)
            writer.append_rows(f"{IMU_STREAM}/t_us", np.array([p.t_us for p in new_imu]))
            writer.append_rows(f"{IMU_STREAM}/imu_id", np.array([p.imu_id for p in new_imu]))
            writer.append_rows(f"{IMU_STREAM}/raw", np.frombuffer(raw_bytes, dtype=np.uint8).reshape(-1, 14))

    try:
        link.start(rate_hz, pulse_width_us, n_frames)
        done_at: float | None = None
        last_disk_check = 0.0
        while True:
            consume(link.read_packets(0.05))
            now = time.monotonic()
            failed = [g for g in grabbers.values() if g.error is not None]
            if failed:
                for g in failed:
                    what = "writer" if isinstance(g.error, DataLossError) else f"camera {g.camera.name}"
                    errors.append(f"{what}: {getattr(g.error, 'message', g.error)}")
                break
            if stop.is_set():
                break
            if now - last_disk_check >= 0.25:  # statvfs four times a second, not per packet
                last_disk_check = now
                free = shutil.disk_usage(folder).free
                if free < reserve_bytes:
                    errors.append(f"disk of '{folder}' is nearly full ({free / 1e6:.0f} MB free, "
                                  f"{reserve_bytes / 1e6:.0f} MB kept in reserve): recording stopped")
                    break
            if done_at is None and not link.run_active():  # every trigger is due
                done_at = now
            # let the cameras deliver the last frames: two periods plus scheduling slack
            if done_at is not None and now - done_at > 2.0 / rate_hz + 0.2:
                break
            if on_status is not None and now - last_status >= status_interval_s:
                written = writer.written
                total = sum(written[n] * frame_bytes[n] for n in written)
                on_status(CaptureStatus(
                    elapsed_s=now - started, duration_s=duration_s, triggers=len(triggers),
                    fps={n: g.received / max(now - started, 1e-9) for n, g in grabbers.items()},
                    received={n: g.received for n, g in grabbers.items()},
                    dropped={n: writer.dropped[n] for n in grabbers},
                    queue_fill=writer.queue_fill, disk_mb_s=(total - last_written) / (now - last_status) / 1e6,
                    imu_samples=len(imu_t), camera_queue_fill=writer.camera_queue_fill))
                last_status, last_written = now, total
    except LabError as exc:
        errors.append(exc.message)
    finally:
        interrupted = stop.is_set()
        try:
            status = link.stop()
            if master.line is not None:
                master.line.release(status.triggers_sent)  # also those whose packets were lost
                master.line.stop(after=status.triggers_sent)
            consume(link.read_packets(0.0))
            teensy = link.reconcile(status)
        except LabError as exc:
            errors.append(f"trigger master: {exc.message}")
        except Exception as exc:  # noqa: BLE001 - the port vanished: keep what was recorded
            errors.append(f"trigger master: {exc}")
        if master.line is not None and status is None:
            master.line.stop()  # the master failed: no pulses after those already due
        # frames of the last triggers may still be on their way (transfer, pulses released by
        # the STATUS): wait until every camera has one per trigger sent, or a deadline
        expected = status.triggers_sent if status is not None else len(triggers)
        deadline = time.monotonic() + max(0.3, 5.0 / rate_hz)
        while time.monotonic() < deadline and any(
                g.received < expected and g.error is None and g.is_alive() for g in grabbers.values()):
            time.sleep(0.005)
        for g in grabbers.values():
            g.stop_event.set()
        for g in grabbers.values():
            g.join(timeout=5.0)
            if g.is_alive():
                errors.append(f"camera {g.camera.name}: its grab thread did not stop within 5 s")
        _stop_cameras(cameras)
        try:
            writer.close()
        except LabError as exc:  # e.g. the disk filled up: keep what was recorded and say so
            errors.append(f"writer: {exc.message}")
    wall = time.monotonic() - started
    cams = {name: {"frame_id": np.asarray(g.frame_id, dtype=np.int64),
                   "camera_ns": np.asarray(g.camera_ns, dtype=np.int64),
                   "host_ns": np.asarray(g.host_ns, dtype=np.int64)} for name, g in grabbers.items()}
    raw = RawCapture(
        cameras=cams, stored=dict(writer.written), writer_dropped=dict(writer.dropped),
        triggers=np.asarray(triggers, dtype=np.int64).reshape(-1, 3),
        imu={"t_us": np.asarray(imu_t, dtype=np.int64), "imu_id": np.asarray(imu_id, dtype=np.int64),
             "raw": (np.frombuffer(b"".join(imu_raw), dtype=np.uint8).reshape(-1, 14)
                     if imu_raw else np.zeros((0, 14), np.uint8))},
        status=status, teensy=teensy, errors=errors, interrupted=interrupted, n_frames=n_frames,
        wall_s=wall)
    log.info("recorded %.1f s: frames stored %s, %d triggers, %d IMU samples%s", wall, raw.stored,
             len(raw.triggers), len(imu_t), f"; errors: {errors}" if errors else "")
    return raw

