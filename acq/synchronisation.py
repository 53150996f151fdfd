"""Camera frames to trigger pulses: clock fits, frame matching and end-of-run reconciliation.

The Teensy records every trigger's rising edge on its master clock; each camera stamps its
frames on its own clock, which drifts tens of ppm against the master (1 h at 200 Hz and
40 ppm: 144 ms, 29 frame periods) and jitters. Frames are matched to triggers by a running
linear fit of camera time against trigger time, anchored at the start of the run; hardware
frame ids (16-bit, wrapping 65535 -> 1) are unwrapped with the timestamps' help and expose
duplicated deliveries. At the end of a run :func:`reconcile` tabulates what was sent,
received, stored, lost and duplicated.

Pure array algorithms: no files, no hardware. Times are int64 ns (convert TRIGGER
``edge_us`` with ``* 1000``).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from acq.camera import FRAME_ID_MODULUS
from lab.errors import InputDataError, NumericalError

log = logging.getLogger(__name__)

#: MAD to standard deviation of a normal distribution.
_MAD_TO_SIGMA = 1.4826


# --------------------------------------------------------------------------- clock fit
@dataclass(frozen=True)
class ClockFit:
    """``camera_ns ≈ ref_camera_ns + (trigger_ns - ref_trigger_ns) * (1 + drift_ppm * 1e-6) + intercept_ns``.

    Attributes
    ----------
    ref_trigger_ns, ref_camera_ns
        Reference readings (the first pair; kept as integers so offsets of any size keep
        ns precision).
    intercept_ns
        Fitted camera time at ``ref_trigger_ns`` minus ``ref_camera_ns``, ns.
    drift_ppm
        Camera clock rate error against the trigger clock, ppm (positive: camera fast).
    residual_rms_ns
        RMS residual of the inliers, ns.
    n_inliers, n_outliers
        Pairs kept and rejected.
    """

    ref_trigger_ns: int
    ref_camera_ns: int
    intercept_ns: float
    drift_ppm: float
    residual_rms_ns: float
    n_inliers: int
    n_outliers: int

    @classmethod
    def create(cls, ref_trigger_ns: int, ref_camera_ns: int, intercept_ns: float, drift_ppm: float,
               residual_rms_ns: float, n_inliers: int, n_outliers: int) -> ClockFit:
        """Validated constructor (finite numbers, non-negative counts)."""
        values = (intercept_ns, drift_ppm, residual_rms_ns)
        if not all(np.isfinite(v) for v in values):
            raise NumericalError(f"clock fit is not finite: {values}")
        if n_inliers < 0 or n_outliers < 0:
            raise InputDataError("clock fit counts must be non-negative")
        return cls(int(ref_trigger_ns), int(ref_camera_ns), float(intercept_ns), float(drift_ppm),
                   float(residual_rms_ns), int(n_inliers), int(n_outliers))

    @property
    def offset_ns(self) -> float:
        """Camera reading when the trigger clock reads 0, ns (float: large offsets round)."""
        return float(self.ref_camera_ns + self.intercept_ns
                     - self.ref_trigger_ns * (1.0 + self.drift_ppm * 1e-6))

    def predict(self, trigger_ns: object) -> np.ndarray:
        """(n,) float64 camera time minus ``ref_camera_ns`` at trigger times ``trigger_ns`` (ns)."""
        dt = (np.asarray(trigger_ns, dtype=np.int64) - self.ref_trigger_ns).astype(np.float64)
        return self.intercept_ns + dt * (1.0 + self.drift_ppm * 1e-6)


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares intercept and slope of ``y - x`` against ``x`` (x, y float64, centred)."""
    xm = x.mean()
    dx = x - xm
    denom = float(dx @ dx)
    r = y - x
    slope = float(dx @ (r - r.mean())) / denom if denom > 0 else 0.0
    return float(r.mean() - slope * xm), slope


def fit_clock(camera_ns: object, trigger_ns: object, *, threshold_sigma: float = 5.0,
              min_threshold_ns: float = 1000.0, max_iterations: int = 20) -> ClockFit:
    """Robust linear fit of camera time against trigger time.

    A robust start (median of slopes between pairs half the record apart, median
    intercept) is refined by least squares on the pairs whose residual is within
    ``threshold_sigma`` robust standard deviations (MAD), iterated until the inlier set
    stops changing.

    Parameters
    ----------
    camera_ns
        (n,) int64 camera timestamps, ns.
    trigger_ns
        (n,) int64 matching trigger times (master clock), ns; at least two distinct.
    threshold_sigma
        Outlier threshold in robust standard deviations.
    min_threshold_ns
        Floor of the outlier threshold, ns (keeps noiseless data from rejecting rounding).
    max_iterations
        Most reweighting iterations.

    Returns
    -------
    ClockFit

    Raises
    ------
    InputDataError
        Mismatched or too short inputs.
    """
    cam = np.asarray(camera_ns)
    trig = np.asarray(trigger_ns)
    for name, arr in (("camera_ns", cam), ("trigger_ns", trig)):
        if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
            raise InputDataError(f"{name} must be a 1-D integer array (ns), got {arr.dtype} {arr.shape}")
    if cam.shape != trig.shape:
        raise InputDataError(f"camera_ns and trigger_ns differ in length: {cam.size} vs {trig.size}")
    if cam.size < 2 or np.unique(trig).size < 2:
        raise InputDataError("a clock fit needs at least two pairs at distinct trigger times")
    cam = cam.astype(np.int64)
    trig = trig.astype(np.int64)
    ref_t, ref_c = int(trig[0]), int(cam[0])
    x = (trig - ref_t).astype(np.float64)
    y = (cam - ref_c).astype(np.float64)
    n = x.size
    half = max(n // 2, 1)
    dx = x[half:] - x[:n - half]
    good = dx != 0
    slope = float(np.median((y[half:] - x[half:] - (y[:n - half] - x[:n - half]))[good] / dx[good])) \
        if np.any(good) else 0.0
    intercept = float(np.median(y - x - slope * x))
    inliers = np.ones(n, dtype=bool)
    for _ in range(max_iterations):
        resid = y - x - (intercept + slope * x)
        scale = _MAD_TO_SIGMA * float(np.median(np.abs(resid - np.median(resid))))
        new = np.abs(resid) <= max(threshold_sigma * scale, min_threshold_ns)
        if new.sum() < 2:
            raise NumericalError("clock fit: fewer than two pairs agree with any line")
        intercept, slope = _line(x[new], y[new])
        if np.array_equal(new, inliers):
            break
        inliers = new
    resid = y - x - (intercept + slope * x)
    rms = float(np.sqrt(np.mean(resid[inliers] ** 2)))
    n_in = int(inliers.sum())
    if n - n_in:
        log.debug("clock fit: %d of %d pairs rejected as outliers", n - n_in, n)
    return ClockFit.create(ref_t, ref_c, intercept, slope * 1e6, rms, n_in, n - n_in)


# --------------------------------------------------------------------------- frame ids
def unwrap_frame_ids(frame_ids: object, camera_ns: object | None = None,
                     period_ns: float | None = None) -> np.ndarray:
    """Unwrap 16-bit hardware frame ids (1..65535, skipping 0) into a monotonic count.

    Each step is taken modulo 65535 into -32767..32767 (so late frames step back), or,
    given timestamps and the trigger period, as the value congruent to the id step that is
    closest to the elapsed periods (so gaps longer than 32767 frames unwrap correctly).

    Parameters
    ----------
    frame_ids
        (K,) int ids in 1..65535, in the order to unwrap (time order for timestamp help).
    camera_ns
        (K,) int64 camera timestamps, ns, or ``None``.
    period_ns
        Trigger period, ns (needed with ``camera_ns``).

    Returns
    -------
    numpy.ndarray
        (K,) int64 unwrapped ids; the first equals ``frame_ids[0]``.
    """
    ids = np.asarray(frame_ids)
    if ids.ndim != 1 or not (np.issubdtype(ids.dtype, np.integer) or ids.size == 0):
        raise InputDataError(f"frame_ids must be a 1-D integer array, got {ids.dtype} {ids.shape}")
    ids = ids.astype(np.int64)
    if ids.size and (ids.min() < 1 or ids.max() > FRAME_ID_MODULUS):
        raise InputDataError(f"frame ids must lie in 1..{FRAME_ID_MODULUS}")
    if ids.size == 0:
        return ids
    step = np.diff(ids) % FRAME_ID_MODULUS
    if camera_ns is not None and period_ns is not None:
        cam = np.asarray(camera_ns, dtype=np.int64)
        expected = np.diff(cam).astype(np.float64) / float(period_ns)
        step = step + FRAME_ID_MODULUS * np.round((expected - step) / FRAME_ID_MODULUS).astype(np.int64)
    else:
        step = np.where(step > FRAME_ID_MODULUS // 2, step - FRAME_ID_MODULUS, step)
    return ids[0] + np.concatenate([[0], np.cumsum(step)])


# --------------------------------------------------------------------------- matching
@dataclass(frozen=True, eq=False)
class FrameMatch:
    """The frames of one camera matched to the trigger pulses.

    Attributes
    ----------
    trigger_index
        (K,) int64 trigger of each frame (input order), -1 where unmatched or duplicated.
    duplicate
        (K,) bool frames that repeat an earlier delivered frame (same id, same time).
    unwrapped_id
        (K,) int64 unwrapped hardware frame ids.
    n_triggers
        Triggers the frames were matched against.
    clock
        Robust fit of camera time against trigger time over the matched frames, or
        ``None`` with fewer than two matches.
    """

    trigger_index: np.ndarray
    duplicate: np.ndarray
    unwrapped_id: np.ndarray
    n_triggers: int
    clock: ClockFit | None

    @classmethod
    def create(cls, trigger_index: object, duplicate: object, unwrapped_id: object,
               n_triggers: int, clock: ClockFit | None) -> FrameMatch:
        """Validated constructor: arrays of one length, indices in -1..n_triggers-1, each trigger once."""
        index = np.asarray(trigger_index, dtype=np.int64)
        dup = np.asarray(duplicate, dtype=bool)
        uid = np.asarray(unwrapped_id, dtype=np.int64)
        if index.ndim != 1 or dup.shape != index.shape or uid.shape != index.shape:
            raise InputDataError("trigger_index, duplicate and unwrapped_id must be 1-D of one length")
        if index.size and (index.min() < -1 or index.max() >= n_triggers):
            raise InputDataError(f"trigger indices must lie in -1..{n_triggers - 1}")
        matched = index[index >= 0]
        if np.unique(matched).size != matched.size:
            raise InputDataError("a trigger is matched to more than one frame")
        if np.any(dup & (index >= 0)):
            raise InputDataError("a duplicated frame cannot be matched")
        for a in (index, dup, uid):
            a.setflags(write=False)
        return cls(index, dup, uid, int(n_triggers), clock)

    @property
    def n_frames(self) -> int:
        """Frames delivered, duplicates included."""
        return int(self.trigger_index.size)

    @property
    def n_matched(self) -> int:
        """Frames matched to a trigger."""
        return int(np.count_nonzero(self.trigger_index >= 0))

    @property
    def n_duplicated(self) -> int:
        """Repeated deliveries of a frame."""
        return int(np.count_nonzero(self.duplicate))

    @property
    def n_unmatched(self) -> int:
        """Frames (not duplicates) that no trigger explains."""
        return int(np.count_nonzero((self.trigger_index < 0) & ~self.duplicate))

    @property
    def n_dropped(self) -> int:
        """Triggers without a frame."""
        return self.n_triggers - self.n_matched

    @property
    def dropped_triggers(self) -> np.ndarray:
        """(n_dropped,) int64 indices of the triggers without a frame."""
        hit = np.zeros(self.n_triggers, dtype=bool)
        hit[self.trigger_index[self.trigger_index >= 0]] = True
        return np.flatnonzero(~hit).astype(np.int64)


def _match_pass(cam: np.ndarray, trig: np.ndarray, anchor: int, tol_ns: float,
                first_block: int, block: int, window: int) -> np.ndarray:
    """Trigger index of each frame (time order, deduplicated) for one anchor, -1 if none.

    ``cam`` and ``trig`` are float64 relative to the first frame and trigger.
    """
    k_total = cam.size
    out = np.full(k_total, -1, dtype=np.int64)
    # model: cam ≈ a + b * trig; start with the first frame at the anchor trigger, rate 1
    a, b = cam[0] - trig[anchor], 1.0
    start = 0
    size = first_block
    pairs_c: list[np.ndarray] = []
    pairs_t: list[np.ndarray] = []
    while start < k_total:
        stop = min(start + size, k_total)
        c = cam[start:stop]
        t_est = (c - a) / b
        right = np.clip(np.searchsorted(trig, t_est), 1, trig.size - 1) if trig.size > 1 else \
            np.zeros(c.size, dtype=np.int64)
        left = right - 1 if trig.size > 1 else right
        near = np.where(np.abs(trig[left] - t_est) <= np.abs(trig[right] - t_est), left, right)
        resid = np.abs(c - (a + b * trig[near]))
        ok = resid <= tol_ns
        idx = np.where(ok, near, -1)
        # one frame per trigger: the closest wins (blocks never share a trigger in practice)
        if np.any(ok):
            order = np.lexsort((resid, idx))
            sidx = idx[order]
            first = np.ones(sidx.size, dtype=bool)
            first[1:] = sidx[1:] != sidx[:-1]
            loser = order[~first & (sidx >= 0)]
            idx[loser] = -1
            if start > 0:  # a trigger already taken by the previous block
                prev = out[max(0, start - 4):start]
                clash = np.isin(idx, prev[prev >= 0])
                idx[clash] = -1
        out[start:stop] = idx
        good = idx >= 0
        if np.any(good):
            pairs_c.append(c[good])
            pairs_t.append(trig[idx[good]])
        pc = np.concatenate(pairs_c)[-window:] if pairs_c else np.zeros(0)
        pt = np.concatenate(pairs_t)[-window:] if pairs_t else np.zeros(0)
        pairs_c, pairs_t = [pc], [pt]
        if pc.size >= 2 and pt[-1] > pt[0]:
            tm = pt.mean()
            dt = pt - tm
            slope = float(dt @ (pc - pt - (pc - pt).mean())) / float(dt @ dt)
            b = 1.0 + slope
            a = float((pc - pt).mean() - slope * tm)
        elif pc.size >= 1:
            a = float(np.median(pc - b * pt))
        start = stop
        size = min(size * 2, block)
    return out


def match_frames_to_triggers(frame_ids: object, camera_ns: object, trigger_ns: object, *,
                             first_trigger_index: int | None = None, first_frame_id: int | None = None,
                             tolerance: float = 0.3, window: int = 4000,
                             block: int = 1000) -> FrameMatch:
    """Match one camera's frames to the trigger pulses.

    Frames are put in camera-time order (arrival order may differ), their ids unwrapped
    with the timestamps' help, and repeated deliveries (same unwrapped id, timestamps
    within the tolerance) marked as duplicates. The first frame is anchored at trigger
    ``first_trigger_index``; then blocks of frames are matched to the trigger nearest to
    their timestamp mapped through a linear fit of camera time against trigger time over
    the last ``window`` matches, refitted after each block (drift of hundreds of ppm is
    followed). A frame farther than ``tolerance`` trigger periods from every predicted
    trigger stays unmatched (-1).

    Parameters
    ----------
    frame_ids
        (K,) int hardware frame ids (1..65535, wrapping), in arrival order.
    camera_ns
        (K,) int64 camera timestamps, ns.
    trigger_ns
        (N,) int64 trigger rising-edge times, master clock, ns, increasing.
    first_trigger_index
        Trigger that exposed the earliest frame. With regular triggers the timestamps
        alone cannot tell a frame lost at the start from one lost at the end, so the run
        must be anchored: by this index, or by ``first_frame_id``, or (both ``None``) the
        earliest frame is taken to answer trigger 0 (cameras armed before triggering).
    first_frame_id
        Hardware id the camera gave trigger 0's frame (the counter was reset at the start
        of acquisition); the earliest frame's unwrapped id then gives its trigger.
    tolerance
        Largest accepted distance from the predicted trigger time, in trigger periods (< 0.5).
    window
        Matches used by the running fit.
    block
        Frames matched per fit update (the first blocks are smaller).

    Returns
    -------
    FrameMatch

    Raises
    ------
    InputDataError
        Inputs of wrong shape, ids out of range, triggers not increasing.
    """
    cam_in = np.asarray(camera_ns)
    trig_in = np.asarray(trigger_ns)
    ids_in = np.asarray(frame_ids)
    for name, arr in (("frame_ids", ids_in), ("camera_ns", cam_in), ("trigger_ns", trig_in)):
        if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
            raise InputDataError(f"{name} must be a 1-D integer array, got {arr.dtype} {arr.shape}")
    if ids_in.shape != cam_in.shape:
        raise InputDataError(f"frame_ids and camera_ns differ in length: {ids_in.size} vs {cam_in.size}")
    if not 0 < tolerance < 0.5:
        raise InputDataError(f"tolerance must lie in (0, 0.5) trigger periods, got {tolerance}")
    if window < 2 or block < 1:
        raise InputDataError("window must be at least 2 and block at least 1")
    trig_i = trig_in.astype(np.int64)
    if trig_i.size > 1 and np.any(np.diff(trig_i) <= 0):
        raise InputDataError("trigger_ns must be strictly increasing")
    k_total, n_trig = cam_in.size, trig_i.size
    if first_trigger_index is not None and not 0 <= first_trigger_index < max(n_trig, 1):
        raise InputDataError(f"first_trigger_index must lie in 0..{n_trig - 1}, got {first_trigger_index}")
    if k_total == 0 or n_trig == 0:
        uid = unwrap_frame_ids(ids_in)
        return FrameMatch.create(np.full(k_total, -1), np.zeros(k_total, bool), uid, n_trig, None)

    period = float(np.median(np.diff(trig_i))) if n_trig > 1 else 1e9
    tol_ns = tolerance * period
    cam_i = cam_in.astype(np.int64)
    order = np.argsort(cam_i, kind="stable")
    uid_sorted = unwrap_frame_ids(ids_in[order], cam_i[order], period)
    # duplicates: same unwrapped id and timestamp within tolerance of an earlier delivery
    by_id = np.lexsort((order, uid_sorted))  # group equal ids, earliest arrival first
    same = np.zeros(k_total, dtype=bool)
    same_id = uid_sorted[by_id][1:] == uid_sorted[by_id][:-1]
    close = np.abs(cam_i[order][by_id][1:] - cam_i[order][by_id][:-1]) <= tol_ns
    same[by_id[1:][same_id & close]] = True
    n_same_id_far = int(np.count_nonzero(same_id & ~close))
    if n_same_id_far:
        log.warning("%d frames repeat an id with a different timestamp; kept as separate frames",
                    n_same_id_far)

    keep = ~same
    cam_rel = (cam_i[order][keep] - cam_i[order][keep][0]).astype(np.float64)
    trig_rel = (trig_i - trig_i[0]).astype(np.float64)
    first_block = max(2, min(block, 32))
    if first_trigger_index is not None:
        anchor = first_trigger_index
    elif first_frame_id is not None:
        anchor = int(uid_sorted[keep][0]) - int(first_frame_id)
        if not 0 <= anchor < n_trig:
            raise InputDataError(f"the earliest frame (id {uid_sorted[keep][0]}) is not within the "
                                 f"{n_trig} triggers counted from first_frame_id {first_frame_id}")
    else:
        anchor = 0
    best = _match_pass(cam_rel, trig_rel, anchor, tol_ns, first_block, block, window)
    sorted_index = np.full(k_total, -1, dtype=np.int64)
    sorted_index[np.flatnonzero(keep)] = best
    trigger_index = np.empty(k_total, dtype=np.int64)
    trigger_index[order] = sorted_index
    duplicate = np.empty(k_total, dtype=bool)
    duplicate[order] = same
    unwrapped = np.empty(k_total, dtype=np.int64)
    unwrapped[order] = uid_sorted

    matched = trigger_index >= 0
    clock = fit_clock(cam_i[matched], trig_i[trigger_index[matched]]) if matched.sum() >= 2 else None
    result = FrameMatch.create(trigger_index, duplicate, unwrapped, n_trig, clock)
    log.info("frames: %d delivered, %d matched, %d dropped, %d duplicated, %d unmatched%s",
             result.n_frames, result.n_matched, result.n_dropped, result.n_duplicated,
             result.n_unmatched, f", drift {clock.drift_ppm:+.2f} ppm" if clock else "")
    return result


# --------------------------------------------------------------------------- reconciliation
@dataclass(frozen=True)
class CameraReconciliation:
    """One camera's line of the end-of-run reconciliation (counts of frames).

    Attributes
    ----------
    camera
        Camera name.
    expected
        Triggers sent (one frame each).
    received
        Frames delivered, duplicates included.
    stored
        Frames written to the session.
    dropped
        Triggers without a frame (lost before the host: the camera or its link).
    duplicated
        Repeated deliveries.
    unmatched
        Frames no trigger explains.
    drift_ppm
        Camera clock drift against the trigger clock (NaN without a fit).
    """

    camera: str
    expected: int
    received: int
    stored: int
    dropped: int
    duplicated: int
    unmatched: int
    drift_ppm: float

    @property
    def not_stored(self) -> int:
        """Frames the host received but did not write (e.g. dropped by a full writer queue)."""
        return self.received - self.stored

    @property
    def ok(self) -> bool:
        """Nothing lost, repeated or unexplained, and everything received stored."""
        return (self.dropped == 0 and self.duplicated == 0 and self.unmatched == 0
                and self.not_stored == 0)


@dataclass(frozen=True)
class Reconciliation:
    """End-of-run reconciliation of triggers, frames, IMU packets and FSYNC marks.

    Attributes
    ----------
    triggers_sent
        Triggers the Teensy reports (STATUS ``triggers_sent``).
    triggers_received
        TRIGGER packets the host received.
    cameras
        One line per camera.
    imu_packets_expected, imu_packets_received
        IMU packets the Teensy reports sending, and the host received.
    fsync_marks_expected, fsync_marks_detected
        FSYNC marks expected (one per trigger, or STATUS ``fsync_marks``) and detected
        as edges on the host; ``None`` when no IMU was recorded.
    """

    triggers_sent: int
    triggers_received: int
    cameras: tuple[CameraReconciliation, ...]
    imu_packets_expected: int
    imu_packets_received: int
    fsync_marks_expected: int | None
    fsync_marks_detected: int | None

    @property
    def triggers_lost(self) -> int:
        """TRIGGER packets sent but not received."""
        return self.triggers_sent - self.triggers_received

    @property
    def imu_packets_lost(self) -> int:
        """IMU packets sent but not received."""
        return self.imu_packets_expected - self.imu_packets_received

    @property
    def fsync_marks_missing(self) -> int:
        """FSYNC marks expected but not detected (0 without an IMU)."""
        if self.fsync_marks_expected is None or self.fsync_marks_detected is None:
            return 0
        return self.fsync_marks_expected - self.fsync_marks_detected

    @property
    def ok(self) -> bool:
        """Every trigger, frame, IMU packet and FSYNC mark accounted for."""
        return (self.triggers_lost == 0 and all(c.ok for c in self.cameras)
                and self.imu_packets_lost == 0 and self.fsync_marks_missing == 0)

    def rows(self) -> list[tuple[str, ...]]:
        """The table as strings, header first: one row per camera, then triggers, IMU, FSYNC.

        Columns: source, expected, received, stored, lost, duplicated, unmatched, not_stored,
        drift_ppm ("-" where a column does not apply). For a camera, "lost" counts triggers
        whose frame never reached the host and "not_stored" frames that reached it but were not
        written; for triggers, IMU packets and FSYNC marks "lost" is expected minus received.
        """
        header = ("source", "expected", "received", "stored", "lost", "duplicated", "unmatched",
                  "not_stored", "drift_ppm")
        out: list[tuple[str, ...]] = [header]
        for c in self.cameras:
            drift = "-" if np.isnan(c.drift_ppm) else f"{c.drift_ppm:+.2f}"
            out.append((c.camera, str(c.expected), str(c.received), str(c.stored), str(c.dropped),
                        str(c.duplicated), str(c.unmatched), str(c.not_stored), drift))
        out.append(("triggers", str(self.triggers_sent), str(self.triggers_received), "-",
                    str(self.triggers_lost), "-", "-", "-", "-"))
        out.append(("imu", str(self.imu_packets_expected), str(self.imu_packets_received), "-",
                    str(self.imu_packets_lost), "-", "-", "-", "-"))
        if self.fsync_marks_expected is not None and self.fsync_marks_detected is not None:
            out.append(("fsync", str(self.fsync_marks_expected), str(self.fsync_marks_detected), "-",
                        str(self.fsync_marks_missing), "-", "-", "-", "-"))
        return out


def _count(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise InputDataError(f"{name} must be a non-negative integer, got {value!r}")
    return int(value)


def reconcile(triggers_sent: int, matches: Mapping[str, FrameMatch], frames_stored: Mapping[str, int],
              imu_packets_expected: int = 0, imu_packets_received: int = 0, *,
              fsync_marks_expected: int | None = None,
              fsync_marks_detected: int | None = None) -> Reconciliation:
    """Tabulate an end of run: what was sent, received, stored, lost and duplicated.

    Parameters
    ----------
    triggers_sent
        Triggers the Teensy reports (STATUS ``triggers_sent``); each camera expects a frame
        for each.
    matches
        Camera name -> its :class:`FrameMatch` (against the TRIGGER packets received).
    frames_stored
        Camera name -> frames written to the session (same keys as ``matches``).
    imu_packets_expected, imu_packets_received
        IMU packets the Teensy reports (STATUS ``imu_samples``) and the host received.
    fsync_marks_expected, fsync_marks_detected
        FSYNC marks expected and detected (:func:`acq.imu.fsync_edges`), or ``None``.

    Returns
    -------
    Reconciliation

    Raises
    ------
    InputDataError
        Negative counts, or cameras that differ between ``matches`` and ``frames_stored``,
        or matches made against a different number of triggers.
    """
    sent = _count("triggers_sent", triggers_sent)
    if set(matches) != set(frames_stored):
        raise InputDataError(f"cameras differ between matches {sorted(matches)} and frames_stored "
                             f"{sorted(frames_stored)}")
    received = {m.n_triggers for m in matches.values()}
    if len(received) > 1:
        raise InputDataError(f"cameras were matched against different trigger counts: {sorted(received)}")
    triggers_received = received.pop() if received else sent
    if triggers_received > sent:
        raise InputDataError(f"more triggers received ({triggers_received}) than sent ({sent})")
    lines = []
    for name in sorted(matches):
        m = matches[name]
        lines.append(CameraReconciliation(
            camera=name, expected=sent, received=m.n_frames,
            stored=_count(f"frames_stored[{name!r}]", frames_stored[name]),
            dropped=sent - m.n_matched, duplicated=m.n_duplicated, unmatched=m.n_unmatched,
            drift_ppm=m.clock.drift_ppm if m.clock is not None else float("nan")))
    fe = None if fsync_marks_expected is None else _count("fsync_marks_expected", fsync_marks_expected)
    fd = None if fsync_marks_detected is None else _count("fsync_marks_detected", fsync_marks_detected)
    result = Reconciliation(sent, triggers_received, tuple(lines),
                            _count("imu_packets_expected", imu_packets_expected),
                            _count("imu_packets_received", imu_packets_received), fe, fd)
    (log.info if result.ok else log.warning)("reconciliation %s", "ok" if result.ok else "found losses")
    return result
