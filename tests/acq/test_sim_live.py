"""The real-time simulated twins: the Teensy at the byte level, the trigger line and cameras."""

from __future__ import annotations

import time

import numpy as np
import pytest

from acq import teensy_protocol as tp
from acq.sim import SimClock
from acq.sim_live import CameraFaults, LiveSimCamera, SimTeensyPort, SimTriggerLine
from acq.sim_scene import FlatScene, read_index, stamp_index
from acq.teensy_link import TeensyLink
from lab.errors import HardwareError


def test_twin_counts_agree_with_what_the_link_delivers() -> None:
    """Every TRIGGER and IMU packet the twin reports in STATUS reaches the caller of read_packets,
    also those that arrive while STOP waits for its STATUS (a list-swap bug lost one)."""
    link = TeensyLink(SimTeensyPort((1000.0, 500.0)), "twin")
    assert link.hello().protocol_version == tp.PROTOCOL_VERSION
    link.start(200.0, 500, 0)
    seen: list[tp.Packet] = []
    deadline = time.monotonic() + 0.6
    while time.monotonic() < deadline:
        seen += link.read_packets(0.05)
    status = link.stop()
    seen += link.read_packets(0.0)
    triggers = [p for p in seen if isinstance(p, tp.Trigger)]
    imu = [p for p in seen if isinstance(p, tp.Imu)]
    assert status.triggers_sent == len(triggers) > 100
    assert status.imu_samples == len(imu)
    assert [t.frame_index for t in triggers] == list(range(len(triggers)))
    assert set(np.diff([t.edge_us for t in triggers])) == {5000}  # exact 200 Hz schedule
    fsync = [p for p in imu if p.fsync]
    assert status.fsync_marks == len(fsync)
    # FSYNC marks the first sample of each IMU at or after each edge
    for imu_id, period in ((0, 1000), (1, 2000)):
        marked = [p.t_us for p in fsync if p.imu_id == imu_id]
        edges = [t.edge_us for t in triggers][:len(marked)]
        assert all(0 <= m - e < period for m, e in zip(marked, edges))
    assert link.reconcile(status).ok


def test_twin_errors_like_the_firmware() -> None:
    link = TeensyLink(SimTeensyPort(), "twin")
    with pytest.raises(HardwareError, match="NOT_RUNNING"):
        link.stop()


def test_stamped_index_round_trip() -> None:
    image = np.zeros((16, 300), np.uint8)
    for value in (0, 1, 12345, 2**32 - 1):
        stamp_index(image, value)
        assert read_index(image) == value


def _camera(line: SimTriggerLine, **kwargs: object) -> LiveSimCamera:
    cam = LiveSimCamera("c", FlatScene((16, 300)), line, **kwargs)  # type: ignore[arg-type]
    cam.open()
    cam.start()
    return cam


def test_camera_frames_follow_the_line_with_wrapping_ids_and_drifting_clock() -> None:
    line = SimTriggerLine()
    cam = _camera(line, clock=SimClock(offset_ns=7, drift_ppm=100.0), first_frame_id=65530)
    start = time.monotonic_ns() + 5_000_000
    line.arm(start, 2_000_000, 12)
    line.release(10**9)
    frames = [cam.grab(0.5) for _ in range(12)]
    assert cam.grab(0.05) is None  # only 12 triggers
    assert [f.frame_id for f in frames] == [65530, 65531, 65532, 65533, 65534, 65535, 1, 2, 3, 4, 5, 6]
    assert [read_index(f.image) for f in frames] == list(range(12))
    stamps = np.array([f.camera_timestamp_ns for f in frames])
    np.testing.assert_array_equal(np.diff(stamps), 2_000_200)  # 2 ms on a clock 100 ppm fast
    assert all(f.host_monotonic_ns >= start + k * 2_000_000 for k, f in enumerate(frames))


def test_camera_faults_and_buffer_overrun() -> None:
    line = SimTriggerLine()
    cam = _camera(line, faults=CameraFaults(drop_every=3), n_buffers=1000)
    line.arm(time.monotonic_ns(), 1_000_000, 9)
    line.release(10**9)
    got = [read_index(f.image) for f in iter(lambda: cam.grab(0.05), None)]
    assert got == [0, 1, 3, 4, 6, 7]
    line = SimTriggerLine()
    cam = _camera(line, n_buffers=4)
    line.arm(time.monotonic_ns(), 1_000_000, 0)
    line.release(10**9)
    time.sleep(0.05)  # the host does not fetch: the camera's 4 buffers overflow
    first = cam.grab(0.1)
    assert first is not None and read_index(first.image) > 40 and cam.lost_in_camera > 40
    line = SimTriggerLine()
    cam = _camera(line, faults=CameraFaults(vanish_after=2))
    line.arm(time.monotonic_ns(), 1_000_000, 0)
    line.release(10**9)
    assert cam.grab(0.1) is not None and cam.grab(0.1) is not None
    with pytest.raises(HardwareError, match="vanished"):
        cam.grab(0.1)


def test_cameras_expose_only_triggers_the_master_sent() -> None:
    """The wire carries only pulses the master really sent: a stalled master stalls the cameras."""
    line = SimTriggerLine()
    cam = _camera(line, n_buffers=1000)
    line.arm(time.monotonic_ns(), 1_000_000, 0)
    line.release(3)
    got = [read_index(f.image) for f in iter(lambda: cam.grab(0.05), None)]
    assert got == [0, 1, 2]
    line.release(5)
    assert [read_index(f.image) for f in iter(lambda: cam.grab(0.05), None)] == [3, 4]
