"""MPU-9250 raw bytes to physical units, FSYNC edges, and their matching to triggers."""

from __future__ import annotations

import numpy as np
import pytest

from acq.imu import (
    STANDARD_GRAVITY,
    ImuRanges,
    convert_raw,
    fsync_edges,
    match_fsync_to_triggers,
    raw_from_packets,
)
from acq.teensy_protocol import Imu
from lab.errors import InputDataError


def _raw(*words: int) -> bytes:
    return b"".join(int(w).to_bytes(2, "big", signed=True) for w in words)


def test_known_values_at_each_range() -> None:
    # accel x = 0x4000 = 16384 -> 1 g at ±2 g; y = -8192 -> -0.5 g; z = 0
    # temp raw 3339 -> 3339 / 333.87 + 21 = 31.0009 °C (odd: FSYNC set)
    # gyro x = 131 -> 1 °/s at ±250; y = -262 -> -2 °/s; z = 13100 -> 100 °/s
    raw = np.frombuffer(_raw(0x4000, -8192, 0, 3339, 131, -262, 13100), dtype=np.uint8)[None, :]
    s = convert_raw(raw, ImuRanges.create(gyro_dps=250, accel_g=2))
    np.testing.assert_allclose(s.accel_mps2[0], [STANDARD_GRAVITY, -0.5 * STANDARD_GRAVITY, 0.0])
    np.testing.assert_allclose(s.gyro_rad_s[0], np.deg2rad([1.0, -2.0, 100.0]))
    assert s.temperature_c[0] == pytest.approx(31.000898, abs=1e-6)
    assert bool(s.fsync[0]) is True
    # the same bytes at ±16 g / ±2000 dps: 16384 / 2048 = 8 g, 131 / 16.4 °/s
    s16 = convert_raw(raw, ImuRanges.create(gyro_dps=2000, accel_g=16))
    assert s16.accel_mps2[0, 0] == pytest.approx(8 * STANDARD_GRAVITY)
    assert s16.gyro_rad_s[0, 0] == pytest.approx(np.deg2rad(131 / 16.4))
    # temp raw 0 -> 21 °C, -3339 -> 11 °C (approximately), flag clear on even TEMP_OUT_L
    raw2 = np.frombuffer(_raw(0, 0, -16384, 0, 0, 0, 0) + _raw(0, 0, 0, -3340, 0, 0, 0),
                         dtype=np.uint8).reshape(2, 14)
    s2 = convert_raw(raw2, ImuRanges.create(500, 4))
    assert s2.accel_mps2[0, 2] == pytest.approx(-2 * STANDARD_GRAVITY)
    np.testing.assert_allclose(s2.temperature_c, [21.0, -3340 / 333.87 + 21])
    np.testing.assert_array_equal(s2.fsync, [False, False])
    assert s2.accel_mps2.shape == (2, 3) and len(s2) == 2
    with pytest.raises(ValueError):
        s2.accel_mps2[0, 0] = 1.0  # read-only


def test_packets_stack_and_fsync_byte_is_temp_out_l() -> None:
    packets = [Imu(imu_id=0, fsync=f, raw=_raw(0, 0, 0, t, 0, 0, 0)) for f, t in
               [(0, 100), (1, 101), (1, 0x0101), (0, 0x0100)]]
    raw = raw_from_packets([p.raw for p in packets])
    assert raw.shape == (4, 14) and raw.dtype == np.uint8
    s = convert_raw(raw, ImuRanges.create())
    np.testing.assert_array_equal(s.fsync, [False, True, True, False])
    assert raw_from_packets([]).shape == (0, 14)
    with pytest.raises(InputDataError, match="14 bytes"):
        raw_from_packets([bytes(13)])


def test_bad_ranges_and_shapes_are_input_errors() -> None:
    with pytest.raises(InputDataError, match="gyro range"):
        ImuRanges.create(gyro_dps=300)
    with pytest.raises(InputDataError, match="accel range"):
        ImuRanges.create(accel_g=3)
    with pytest.raises(InputDataError, match="shape"):
        convert_raw(np.zeros((3, 12), np.uint8), ImuRanges.create())
    with pytest.raises(InputDataError, match="bytes"):
        convert_raw(np.full((1, 14), 256), ImuRanges.create())
    assert len(convert_raw(np.zeros((0, 14), np.uint8), ImuRanges.create())) == 0


def test_fsync_edges_are_rising_transitions() -> None:
    flags = np.array([1, 1, 0, 0, 1, 0, 1, 1, 1, 0], dtype=bool)
    np.testing.assert_array_equal(fsync_edges(flags), [0, 4, 6])
    np.testing.assert_array_equal(fsync_edges(flags, previous=True), [4, 6])
    assert fsync_edges(np.zeros(0, bool)).size == 0
    with pytest.raises(InputDataError):
        fsync_edges(np.array([0, 2]))


def test_matching_with_missing_marks_and_a_glitch() -> None:
    # IMU at 1 kHz, triggers at 200 Hz; FSYNC latched in the first sample after each edge
    samples_us = np.arange(0, 1_000_000, 1000, dtype=np.int64) + 137
    triggers_us = np.arange(200, dtype=np.int64) * 5000 + 400
    flags = np.zeros(samples_us.size, bool)
    latched = np.searchsorted(samples_us, triggers_us)
    flags[latched] = True
    missing = [3, 50, 199]
    flags[latched[missing]] = False
    flags[latched[10] + 2] = True  # a glitch between triggers
    edges = fsync_edges(flags)
    m = match_fsync_to_triggers(samples_us, edges, triggers_us, max_offset_us=1000)
    expected = latched.copy()
    expected[missing] = -1
    np.testing.assert_array_equal(m.trigger_sample, expected)
    np.testing.assert_array_equal(m.unmatched_edges, [latched[10] + 2])
    assert m.n_missing == 3 and m.n_matched == 197
    with pytest.raises(InputDataError, match="non-decreasing"):
        match_fsync_to_triggers(samples_us[::-1], edges, triggers_us, 1000)
    with pytest.raises(InputDataError, match="edge_indices"):
        match_fsync_to_triggers(samples_us, np.array([10**6]), triggers_us, 1000)
