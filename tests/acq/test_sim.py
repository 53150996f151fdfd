"""The simulated trigger master and cameras: ids, clocks, drops, and the camera protocol."""

from __future__ import annotations

import numpy as np
import pytest

from acq.camera import Camera, CameraSettings, frame_ids, next_frame_id
from acq.sim import SimCamera, SimClock, SimTrigger


def test_frame_ids_wrap_and_skip_zero() -> None:
    assert next_frame_id(1) == 2
    assert next_frame_id(65535) == 1
    np.testing.assert_array_equal(frame_ids(65534, 4), [65534, 65535, 1, 2])
    ids = frame_ids(1, 200_000)
    assert ids.min() == 1 and ids.max() == 65535 and not np.any(ids == 0)
    steps = np.diff(ids)
    assert set(steps.tolist()) == {1, -65534}


def test_trigger_times_follow_an_integer_microsecond_timer() -> None:
    trigger = SimTrigger(rate_hz=100.0, start_ns=5_000)
    times = trigger.trigger_times(4)
    np.testing.assert_array_equal(times, [5_000, 10_005_000, 20_005_000, 30_005_000])
    odd = SimTrigger(rate_hz=300.0).trigger_times(3)  # 3333.33 us rounds to 3333 us
    np.testing.assert_array_equal(np.diff(odd), [3_333_000, 3_333_000])


def test_clock_drift_and_jitter_are_what_was_asked() -> None:
    master = SimTrigger(rate_hz=200.0).trigger_times(200 * 600)  # 10 minutes
    exact = SimClock(offset_ns=123, drift_ppm=40.0).read(master)
    assert exact[0] == 123
    span = master[-1] - master[0]
    assert (exact[-1] - exact[0]) - span == pytest.approx(span * 40e-6, abs=1)
    noisy = SimClock(drift_ppm=40.0, jitter_ns=2000.0).read(master, np.random.default_rng(0))
    residual = noisy - exact + 123
    assert residual.std() == pytest.approx(2000.0, rel=0.02)
    pairs = SimTrigger(rate_hz=200.0).clock_map(master, SimClock(offset_ns=10**10, drift_ppm=-5.0))
    assert pairs.shape == (601, 2)  # one pair per second, and one at the last trigger
    short = SimTrigger(rate_hz=200.0).clock_map(master[:50], SimClock())
    assert short.shape == (2, 2)  # a 0.25 s recording still has two pairs to fit a clock mapping
    slope = np.polyfit(pairs[:, 0] - pairs[0, 0], pairs[:, 1] - pairs[0, 1], 1)[0]
    assert (slope - 1) * 1e6 == pytest.approx(-5.0, abs=1e-3)


def test_dropped_frames_leave_gaps_in_ids_and_trigger_indices() -> None:
    camera = SimCamera("cam0", drop_probability=0.02, seed=3)
    record = camera.acquire(SimTrigger(100.0).trigger_times(20_000))
    kept = len(record)
    assert 20_000 * 0.975 < kept < 20_000 * 0.985
    gaps = np.diff(record.trigger_index) - 1
    assert gaps.sum() == 20_000 - kept
    # the hardware counter advanced for the lost frames too, so the id gaps say the same
    id_steps = (np.diff(record.frame_id) % 65535)
    np.testing.assert_array_equal(id_steps - 1, gaps)


def test_protocol_lifecycle_and_streaming_matches_batch() -> None:
    camera = SimCamera("cam1", clock=SimClock(drift_ppm=10.0, jitter_ns=500.0), seed=7)
    assert isinstance(camera, Camera)
    with pytest.raises(RuntimeError, match="before open"):
        camera.start()
    camera.open()
    camera.configure(CameraSettings(1280, 1024, "Mono8", 2000.0, 0.0, "Line0"))
    assert camera.grab(0.0) is None
    camera.start()
    triggers = SimTrigger(100.0).trigger_times(10_000)
    for block in np.split(triggers, [25, 50, 4100, 9000]):  # blocks of any size, across draw blocks
        camera.feed_triggers(block)
    frames = [camera.grab(0.0) for _ in range(10_000)]
    assert camera.grab(0.0) is None
    batch = SimCamera("cam1", clock=SimClock(drift_ppm=10.0, jitter_ns=500.0), seed=7).acquire(triggers)
    np.testing.assert_array_equal([f.frame_id for f in frames], batch.frame_id)
    np.testing.assert_array_equal([f.camera_timestamp_ns for f in frames], batch.timestamp_ns)
    host = [f.host_monotonic_ns for f in frames]
    assert host == sorted(host)
    camera.stop()
    camera.feed_triggers(triggers)  # a stopped camera ignores triggers
    assert camera.grab(0.0) is None
    camera.close()
