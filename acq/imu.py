"""MPU-9250 samples: raw register bytes to physical units, and FSYNC frame marks.

The Teensy forwards each MPU-9250 read of registers 0x3B..0x48 unchanged in an ``IMU``
packet (:class:`acq.teensy_protocol.Imu`): accel x, y, z, temperature, gyro x, y, z as
big-endian int16. With CONFIG ``EXT_SYNC_SET = 1`` the chip latches the camera trigger
(FSYNC) into the LSB of TEMP_OUT_L (byte 7); its 0 -> 1 transitions mark the frames and are
matched here to the TRIGGER packets' edge times (both on the Teensy clock, µs).

Pure array algorithms: no files, no hardware.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lab.errors import InputDataError

log = logging.getLogger(__name__)

#: Standard gravity, m/s^2 per g.
STANDARD_GRAVITY = 9.80665
#: Gyro sensitivity, LSB per °/s, by full-scale range (±dps).
GYRO_LSB_PER_DPS: dict[int, float] = {250: 131.0, 500: 65.5, 1000: 32.8, 2000: 16.4}
#: Accelerometer sensitivity, LSB per g, by full-scale range (±g).
ACCEL_LSB_PER_G: dict[int, float] = {2: 16384.0, 4: 8192.0, 8: 4096.0, 16: 2048.0}
#: Temperature: °C = raw / TEMP_LSB_PER_C + TEMP_OFFSET_C.
TEMP_LSB_PER_C = 333.87
TEMP_OFFSET_C = 21.0
#: Bytes of one sample (registers 0x3B..0x48).
RAW_SAMPLE_BYTES = 14
#: Index of TEMP_OUT_L in the raw sample, whose LSB holds the latched FSYNC input.
FSYNC_BYTE = 7


@dataclass(frozen=True)
class ImuRanges:
    """Full-scale ranges the MPU-9250 was configured with.

    Attributes
    ----------
    gyro_dps
        Gyro full scale, ±°/s: one of 250, 500, 1000, 2000.
    accel_g
        Accelerometer full scale, ±g: one of 2, 4, 8, 16.
    """

    gyro_dps: int
    accel_g: int

    @classmethod
    def create(cls, gyro_dps: int = 2000, accel_g: int = 16) -> ImuRanges:
        """Validated constructor.

        Raises
        ------
        InputDataError
            If a range is not one the chip supports.
        """
        if gyro_dps not in GYRO_LSB_PER_DPS:
            raise InputDataError(
                f"gyro range must be one of {sorted(GYRO_LSB_PER_DPS)} dps, got {gyro_dps!r}")
        if accel_g not in ACCEL_LSB_PER_G:
            raise InputDataError(
                f"accel range must be one of {sorted(ACCEL_LSB_PER_G)} g, got {accel_g!r}")
        return cls(int(gyro_dps), int(accel_g))

    @property
    def gyro_lsb_per_dps(self) -> float:
        """Gyro sensitivity, LSB per °/s."""
        return GYRO_LSB_PER_DPS[self.gyro_dps]

    @property
    def accel_lsb_per_g(self) -> float:
        """Accelerometer sensitivity, LSB per g."""
        return ACCEL_LSB_PER_G[self.accel_g]


@dataclass(frozen=True, eq=False)
class ImuSamples:
    """IMU samples in physical units.

    Attributes
    ----------
    accel_mps2
        (n, 3) float64 acceleration x, y, z, m/s^2.
    gyro_rad_s
        (n, 3) float64 angular rate x, y, z, rad/s.
    temperature_c
        (n,) float64 die temperature, °C.
    fsync
        (n,) bool FSYNC input latched into each sample.
    """

    accel_mps2: np.ndarray
    gyro_rad_s: np.ndarray
    temperature_c: np.ndarray
    fsync: np.ndarray

    @classmethod
    def create(cls, accel_mps2: object, gyro_rad_s: object, temperature_c: object,
               fsync: object) -> ImuSamples:
        """Validated constructor: (n, 3), (n, 3), (n,), (n,) arrays; stored read-only."""
        accel = np.asarray(accel_mps2, dtype=np.float64)
        gyro = np.asarray(gyro_rad_s, dtype=np.float64)
        temp = np.asarray(temperature_c, dtype=np.float64)
        flags = np.asarray(fsync)
        if accel.ndim != 2 or accel.shape[1] != 3:
            raise InputDataError(f"accel_mps2 must have shape (n, 3), got {accel.shape}")
        n = accel.shape[0]
        if gyro.shape != (n, 3):
            raise InputDataError(f"gyro_rad_s must have shape ({n}, 3), got {gyro.shape}")
        if temp.shape != (n,) or flags.shape != (n,):
            raise InputDataError(
                f"temperature_c and fsync must have shape ({n},), got {temp.shape}, {flags.shape}")
        out = [accel.copy(), gyro.copy(), temp.copy(), flags.astype(bool)]
        for a in out:
            a.setflags(write=False)
        return cls(*out)

    def __len__(self) -> int:
        return self.accel_mps2.shape[0]


def raw_from_packets(raws: Sequence[bytes]) -> np.ndarray:
    """Stack the ``raw`` fields of IMU packets into the (n, 14) uint8 array of :func:`convert_raw`.

    Raises
    ------
    InputDataError
        If a packet's raw field is not 14 bytes.
    """
    for i, raw in enumerate(raws):
        if len(raw) != RAW_SAMPLE_BYTES:
            raise InputDataError(f"IMU packet {i}: raw must be {RAW_SAMPLE_BYTES} bytes, got {len(raw)}")
    if not raws:
        return np.zeros((0, RAW_SAMPLE_BYTES), dtype=np.uint8)
    return np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(-1, RAW_SAMPLE_BYTES).copy()


def convert_raw(raw: object, ranges: ImuRanges) -> ImuSamples:
    """Convert raw register bytes to physical units.

    Parameters
    ----------
    raw
        (n, 14) uint8: registers 0x3B..0x48 of each sample (accel x, y, z, temperature,
        gyro x, y, z as big-endian int16).
    ranges
        The configured full-scale ranges.

    Returns
    -------
    ImuSamples
        Accel in m/s^2 (g = 9.80665), gyro in rad/s, temperature in °C
        (raw / 333.87 + 21), and the FSYNC flag (LSB of TEMP_OUT_L). The flag's bit is
        left in the temperature, as the chip does (1/333.87 °C at most).

    Raises
    ------
    InputDataError
        If ``raw`` is not an (n, 14) array of bytes.
    """
    arr = np.asarray(raw)
    if arr.ndim != 2 or arr.shape[1] != RAW_SAMPLE_BYTES:
        raise InputDataError(f"raw IMU samples must have shape (n, {RAW_SAMPLE_BYTES}), got {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise InputDataError(f"raw IMU samples must be bytes (uint8), got dtype {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() > 255):
        raise InputDataError("raw IMU samples must be bytes in 0..255")
    data = np.ascontiguousarray(arr, dtype=np.uint8)
    words = data.view(">i2").astype(np.float64)  # (n, 7) big-endian int16
    accel = words[:, 0:3] * (STANDARD_GRAVITY / ranges.accel_lsb_per_g)
    temperature = words[:, 3] / TEMP_LSB_PER_C + TEMP_OFFSET_C
    gyro = np.deg2rad(words[:, 4:7] / ranges.gyro_lsb_per_dps)
    fsync = (data[:, FSYNC_BYTE] & 1).astype(bool)
    return ImuSamples.create(accel, gyro, temperature, fsync)


def fsync_edges(flags: object, *, previous: bool = False) -> np.ndarray:
    """Indices of the samples where the FSYNC flag goes 0 -> 1.

    Parameters
    ----------
    flags
        (n,) bool (or 0/1) FSYNC flags in sample order.
    previous
        The flag before the first sample (``False``: a set first sample is an edge).

    Returns
    -------
    numpy.ndarray
        (m,) int64 sample indices of rising edges, increasing.
    """
    f = np.asarray(flags)
    if f.ndim != 1:
        raise InputDataError(f"fsync flags must be 1-D, got shape {f.shape}")
    if f.size and not np.all((f == 0) | (f == 1)):
        raise InputDataError("fsync flags must be booleans (0 or 1)")
    f = f.astype(bool)
    before = np.concatenate([[bool(previous)], f[:-1]]) if f.size else f
    return np.flatnonzero(f & ~before).astype(np.int64)


@dataclass(frozen=True, eq=False)
class FsyncMatch:
    """FSYNC edges matched to trigger pulses.

    Attributes
    ----------
    trigger_sample
        (n_triggers,) int64 IMU sample index carrying each trigger's mark, -1 if none.
    unmatched_edges
        (k,) int64 sample indices of edges matched to no trigger.
    """

    trigger_sample: np.ndarray
    unmatched_edges: np.ndarray

    @classmethod
    def create(cls, trigger_sample: object, unmatched_edges: object) -> FsyncMatch:
        """Validated constructor: two 1-D integer arrays, stored read-only."""
        out = []
        for name, a in (("trigger_sample", trigger_sample), ("unmatched_edges", unmatched_edges)):
            arr = np.asarray(a)
            if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
                raise InputDataError(f"{name} must be a 1-D integer array, got {arr.dtype} {arr.shape}")
            arr = arr.astype(np.int64)
            arr.setflags(write=False)
            out.append(arr)
        return cls(*out)

    @property
    def n_missing(self) -> int:
        """Triggers without an FSYNC mark."""
        return int(np.count_nonzero(self.trigger_sample < 0))

    @property
    def n_matched(self) -> int:
        """Triggers with an FSYNC mark."""
        return int(np.count_nonzero(self.trigger_sample >= 0))


def _sorted_1d(name: str, values: object) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise InputDataError(f"{name} must be 1-D, got shape {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.number):
        raise InputDataError(f"{name} must be numeric, got dtype {arr.dtype}")
    arr = arr.astype(np.int64) if np.issubdtype(arr.dtype, np.integer) else arr.astype(np.float64)
    if arr.size and not np.all(np.isfinite(arr)):
        raise InputDataError(f"{name} must be finite")
    if arr.size > 1 and np.any(np.diff(arr) < 0):
        raise InputDataError(f"{name} must be non-decreasing")
    return arr


def match_fsync_to_triggers(sample_times_us: object, edge_indices: object,
                            trigger_times_us: object, max_offset_us: float) -> FsyncMatch:
    """Match FSYNC edges to trigger pulses by time, one to one.

    Each edge is a candidate for its nearest earlier and later trigger; candidate pairs
    within ``max_offset_us`` are taken closest first, so each trigger gets at most one edge
    and each edge at most one trigger. A trigger whose mark was lost gets -1; an edge with
    no trigger (a glitch) is reported in ``unmatched_edges``.

    Parameters
    ----------
    sample_times_us
        (n,) IMU sample times, Teensy clock, µs, non-decreasing.
    edge_indices
        (m,) int sample indices of FSYNC rising edges (:func:`fsync_edges`).
    trigger_times_us
        (n_triggers,) trigger rising-edge times (TRIGGER ``edge_us``), µs, non-decreasing.
    max_offset_us
        Largest accepted |edge sample time - trigger time|, µs (about one IMU sample
        period, and less than half the trigger period).

    Returns
    -------
    FsyncMatch
    """
    samples = _sorted_1d("sample_times_us", sample_times_us)
    triggers = _sorted_1d("trigger_times_us", trigger_times_us)
    edges = np.asarray(edge_indices)
    if edges.ndim != 1 or not (np.issubdtype(edges.dtype, np.integer) or edges.size == 0):
        raise InputDataError(f"edge_indices must be a 1-D integer array, got {edges.dtype} {edges.shape}")
    edges = edges.astype(np.int64)
    if edges.size and (edges.min() < 0 or edges.max() >= samples.size):
        raise InputDataError(f"edge_indices must lie in 0..{samples.size - 1}")
    if not (np.isfinite(max_offset_us) and max_offset_us >= 0):
        raise InputDataError(f"max_offset_us must be a non-negative number, got {max_offset_us!r}")
    trigger_sample = np.full(triggers.size, -1, dtype=np.int64)
    if edges.size == 0 or triggers.size == 0:
        return FsyncMatch.create(trigger_sample, edges)
    edge_t = samples[edges].astype(np.float64)
    trig_t = triggers.astype(np.float64)
    right = np.searchsorted(trig_t, edge_t, side="left")
    cand_edge, cand_trig = [], []
    for k in (right - 1, right):
        ok = (k >= 0) & (k < trig_t.size)
        cand_edge.append(np.flatnonzero(ok))
        cand_trig.append(k[ok])
    e_idx = np.concatenate(cand_edge)
    t_idx = np.concatenate(cand_trig)
    dist = np.abs(edge_t[e_idx] - trig_t[t_idx])
    keep = dist <= max_offset_us
    e_idx, t_idx, dist = e_idx[keep], t_idx[keep], dist[keep]
    edge_used = np.zeros(edges.size, dtype=bool)
    for j in np.argsort(dist, kind="stable"):
        e, t = e_idx[j], t_idx[j]
        if edge_used[e] or trigger_sample[t] >= 0:
            continue
        edge_used[e] = True
        trigger_sample[t] = edges[e]
    unmatched = edges[~edge_used]
    n_missing = int(np.count_nonzero(trigger_sample < 0))
    if n_missing or unmatched.size:
        log.info("FSYNC: %d of %d triggers without a mark, %d edges without a trigger",
                 n_missing, triggers.size, unmatched.size)
    return FsyncMatch.create(trigger_sample, unmatched)
