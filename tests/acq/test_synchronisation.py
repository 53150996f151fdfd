"""Clock fits, frames matched to triggers across drift and id wraps, and reconciliation."""

from __future__ import annotations

import numpy as np
import pytest

from acq.camera import FRAME_ID_MODULUS
from acq.sim import SimCamera, SimClock, SimTrigger
from acq.synchronisation import fit_clock, match_frames_to_triggers, reconcile, unwrap_frame_ids
from lab.errors import InputDataError

RATE_HZ = 200.0
N_HOUR = int(RATE_HZ * 3600)  # 720,000 triggers


@pytest.fixture(scope="module")
def hour() -> tuple[np.ndarray, dict[str, object]]:
    triggers = SimTrigger(RATE_HZ, start_ns=1_000_000).trigger_times(N_HOUR)
    cams = {
        "fast": SimCamera("fast", SimClock(offset_ns=7 * 10**15, drift_ppm=30.0, jitter_ns=2000.0),
                          first_frame_id=65000, seed=1),
        "slow": SimCamera("slow", SimClock(offset_ns=-123_456_789, drift_ppm=-30.0, jitter_ns=2000.0),
                          first_frame_id=1, seed=2),
    }
    return triggers, {name: cam.acquire(triggers) for name, cam in cams.items()}


def test_fit_clock_recovers_drift_and_rejects_outliers(hour) -> None:
    triggers, records = hour
    rec = records["fast"]
    cam = rec.timestamp_ns.copy()
    cam[[10, 5000, 300_000]] += np.array([3_000_000, -40_000_000, 900_000])
    fit = fit_clock(cam, triggers[rec.trigger_index])
    assert fit.drift_ppm == pytest.approx(30.0, abs=0.5)
    assert fit.n_outliers >= 3
    assert fit.residual_rms_ns == pytest.approx(2000.0, rel=0.1)
    assert fit.offset_ns == pytest.approx(7e15, rel=1e-12)
    with pytest.raises(InputDataError, match="two pairs"):
        fit_clock(np.array([1, 2]), np.array([5, 5]))
    with pytest.raises(InputDataError, match="length"):
        fit_clock(np.array([1, 2, 3]), np.array([5, 6]))


def test_one_hour_frames_match_exactly_across_id_wraps(hour) -> None:
    triggers, records = hour
    for name, rec in records.items():
        m = match_frames_to_triggers(rec.frame_id, rec.timestamp_ns, triggers)
        np.testing.assert_array_equal(m.trigger_index, rec.trigger_index)
        assert m.n_dropped == m.n_duplicated == m.n_unmatched == 0
        expected = {"fast": 30.0, "slow": -30.0}[name]
        assert m.clock is not None and m.clock.drift_ppm == pytest.approx(expected, abs=0.5)
    # the fast camera starts at id 65000: it wraps within 536 frames and ~11 times over the hour
    assert np.count_nonzero(np.diff(records["fast"].frame_id) < 0) == 11


def test_drops_duplicates_disorder_and_a_stray_frame_are_reported_exactly(hour) -> None:
    triggers, records = hour
    rec = records["slow"]
    ids, stamps, truth = rec.frame_id, rec.timestamp_ns, rec.trigger_index
    dropped = np.array([0, 65534, 65535, 400_000, N_HOUR - 1])  # first, across a wrap, last
    keep = np.setdiff1d(np.arange(N_HOUR), dropped)
    ids, stamps, truth = ids[keep], stamps[keep], truth[keep]
    # two frames delivered twice (a resend), late
    dup_at = [1000, 500_000]
    ids = np.concatenate([ids, ids[dup_at]])
    stamps = np.concatenate([stamps, stamps[dup_at]])
    truth = np.concatenate([truth, [-1, -1]])
    # a stray frame half-way between two triggers, with the next id (the counter advanced)
    stray_t = stamps[200_000] + 2_500_000
    ids = np.concatenate([ids, [ids[200_000] % FRAME_ID_MODULUS + 1]])
    stamps = np.concatenate([stamps, [stray_t]])
    truth = np.concatenate([truth, [-1]])
    # out of order: swap neighbours in a few places
    arrival = np.arange(ids.size)
    for i in (10, 70_000, 654_321):
        arrival[[i, i + 1]] = arrival[[i + 1, i]]
    ids, stamps, truth = ids[arrival], stamps[arrival], truth[arrival]

    m = match_frames_to_triggers(ids, stamps, triggers, first_frame_id=1)  # trigger 0 was lost
    np.testing.assert_array_equal(m.trigger_index, truth)
    np.testing.assert_array_equal(m.dropped_triggers, np.sort(dropped))
    assert (m.n_dropped, m.n_duplicated, m.n_unmatched) == (5, 2, 1)
    assert m.n_frames == N_HOUR - 5 + 2 + 1
    assert m.clock.drift_ppm == pytest.approx(-30.0, abs=0.5)

    clean = match_frames_to_triggers(records["fast"].frame_id, records["fast"].timestamp_ns, triggers)
    table = reconcile(N_HOUR, {"slow": m, "fast": clean},
                      {"slow": m.n_frames, "fast": clean.n_frames},
                      imu_packets_expected=5 * N_HOUR, imu_packets_received=5 * N_HOUR - 3,
                      fsync_marks_expected=N_HOUR, fsync_marks_detected=N_HOUR)
    by_cam = {c.camera: c for c in table.cameras}
    s = by_cam["slow"]
    assert (s.expected, s.received, s.stored, s.dropped, s.duplicated, s.unmatched) == \
        (N_HOUR, N_HOUR - 2, N_HOUR - 2, 5, 2, 1)
    assert not s.ok and by_cam["fast"].ok
    assert table.imu_packets_lost == 3 and table.fsync_marks_missing == 0 and not table.ok
    rows = table.rows()
    assert rows[0][0] == "source" and len({len(r) for r in rows}) == 1
    assert rows[1][0] == "fast" and rows[1][-1].startswith("+30.") and rows[2][-1].startswith("-30.")
    assert ("imu", str(5 * N_HOUR), str(5 * N_HOUR - 3), "-", "3", "-", "-", "-", "-") in rows


def test_frames_lost_at_the_start_need_an_anchor() -> None:
    triggers = SimTrigger(RATE_HZ).trigger_times(2000)
    rec = SimCamera("c", SimClock(offset_ns=55, drift_ppm=45.0, jitter_ns=1000.0), seed=4).acquire(triggers)
    naive = match_frames_to_triggers(rec.frame_id[3:], rec.timestamp_ns[3:], triggers)
    np.testing.assert_array_equal(naive.trigger_index, rec.trigger_index[3:] - 3)  # ambiguous
    by_id = match_frames_to_triggers(rec.frame_id[3:], rec.timestamp_ns[3:], triggers,
                                     first_frame_id=1)
    np.testing.assert_array_equal(by_id.trigger_index, rec.trigger_index[3:])
    fixed = match_frames_to_triggers(rec.frame_id[3:], rec.timestamp_ns[3:], triggers,
                                     first_trigger_index=3)
    np.testing.assert_array_equal(fixed.trigger_index, rec.trigger_index[3:])


def test_reconciliation_ok_and_bad_inputs() -> None:
    triggers = SimTrigger(RATE_HZ).trigger_times(1000)
    rec = SimCamera("c", SimClock(drift_ppm=-10.0, jitter_ns=500.0)).acquire(triggers)
    m = match_frames_to_triggers(rec.frame_id, rec.timestamp_ns, triggers)
    table = reconcile(1000, {"c": m}, {"c": 1000}, 5000, 5000,
                      fsync_marks_expected=1000, fsync_marks_detected=1000)
    assert table.ok and table.triggers_lost == 0
    assert table.cameras[0].not_stored == 0 and table.rows()[1][4:8] == ("0", "0", "0", "0")
    writer_drops = reconcile(1000, {"c": m}, {"c": 958}, 5000, 5000)  # 42 frames received, not written
    line = writer_drops.cameras[0]
    assert not writer_drops.ok and (line.dropped, line.not_stored) == (0, 42)
    header, row = writer_drops.rows()[:2]
    assert dict(zip(header, row)) == {"source": "c", "expected": "1000", "received": "1000", "stored": "958",
                                      "lost": "0", "duplicated": "0", "unmatched": "0", "not_stored": "42",
                                      "drift_ppm": row[-1]}
    assert not reconcile(1001, {"c": m}, {"c": 1000}).ok  # a TRIGGER packet lost
    with pytest.raises(InputDataError, match="cameras differ"):
        reconcile(1000, {"c": m}, {"d": 1000})
    with pytest.raises(InputDataError, match="non-negative"):
        reconcile(-1, {"c": m}, {"c": 1000})
    with pytest.raises(InputDataError, match="1..65535"):
        match_frames_to_triggers(np.array([0]), np.array([0]), triggers)
    with pytest.raises(InputDataError, match="increasing"):
        match_frames_to_triggers(rec.frame_id, rec.timestamp_ns, triggers[::-1])
    np.testing.assert_array_equal(unwrap_frame_ids(np.array([65534, 65535, 1, 3, 2])),
                                  [65534, 65535, 65536, 65538, 65537])
