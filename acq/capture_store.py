"""After a recording: match frames and FSYNC marks to triggers, reconcile, store the result.

Input is the :class:`acq.recorder.RawCapture` of a run and the file it was written to.
:func:`analyse_capture` matches every delivered frame of each camera to a trigger
(:func:`acq.synchronisation.match_frames_to_triggers`), converts the IMU samples
(:func:`acq.imu.convert_raw`), matches their FSYNC edges to triggers and tabulates the
reconciliation; :func:`store_capture` writes what the session contract lists:

``/sync``
    ``trigger_ns`` (trigger,) edge times on the Teensy clock (a TRIGGER packet that was
    lost is filled in from the exact schedule, and flagged in ``trigger_received``),
    ``clock_map`` (sample, clock_pair) pairs (teensy_ns, host_ns), once a second.
``/acquisition/cameras/<cam>/trigger_index``
    (frame,) trigger of each stored frame, -1 where unmatched.
``/acquisition/imu/<imu>``
    ``timestamp_ns``, ``gyro`` (rad/s), ``accel`` (m/s^2), ``temperature`` (degC),
    ``fsync``, and ``trigger_sample`` (trigger,): the sample that carries each trigger's
    FSYNC mark (-1 when missing); attrs placement, ranges, rate.
``/acquisition/reconciliation``
    the table (attrs ``columns``, ``rows_json``), ``ok``, ``errors``, ``interrupted``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from acq.imu import ImuRanges, ImuSamples, convert_raw, fsync_edges, match_fsync_to_triggers
from acq.recorder import RawCapture
from acq.synchronisation import FrameMatch, Reconciliation, match_frames_to_triggers, reconcile
from lab.axes import CLOCK_PAIR, FRAME, SAMPLE, TRIGGER, XYZ
from lab.rig import Imu
from lab.session import Session

log = logging.getLogger(__name__)

RECONCILIATION = "/acquisition/reconciliation"


@dataclass(frozen=True)
class ImuRecord:
    """One IMU's samples of a run, converted, with its FSYNC matching.

    Attributes
    ----------
    name
        The rig's IMU name.
    timestamp_us
        (n,) int64 sample times, Teensy clock, us.
    samples
        The samples in physical units (:class:`acq.imu.ImuSamples`).
    trigger_sample
        (triggers,) int64 index of the sample carrying each trigger's FSYNC mark, -1 if none.
    edges
        FSYNC rising edges detected.
    """

    name: str
    timestamp_us: np.ndarray
    samples: ImuSamples
    trigger_sample: np.ndarray
    edges: int


@dataclass(frozen=True)
class CaptureAnalysis:
    """The matched and reconciled run.

    Attributes
    ----------
    trigger_us
        (N,) int64 rising-edge times of every trigger sent, Teensy clock, us.
    trigger_received
        (N,) bool: its TRIGGER packet arrived.
    matches
        Camera name -> :class:`FrameMatch` of the delivered frames.
    imus
        One :class:`ImuRecord` per rig IMU that sent samples.
    reconciliation
        The end-of-run table.
    errors, interrupted
        From the recording.
    """

    trigger_us: np.ndarray
    trigger_received: np.ndarray
    matches: dict[str, FrameMatch]
    imus: tuple[ImuRecord, ...]
    reconciliation: Reconciliation
    errors: tuple[str, ...]
    interrupted: bool

    @property
    def ok(self) -> bool:
        """No loss anywhere and no error."""
        return self.reconciliation.ok and not self.errors


def _trigger_schedule(raw: RawCapture, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Edge times of every trigger sent, filling lost TRIGGER packets from the schedule."""
    sent = raw.status.triggers_sent if raw.status is not None else 0
    index, edge = raw.triggers[:, 0], raw.triggers[:, 1]
    if len(index):
        sent = max(sent, int(index.max()) + 1)
    received = np.zeros(sent, dtype=bool)
    edge_us = np.zeros(sent, dtype=np.int64)
    ok = (index >= 0) & (index < sent)
    received[index[ok]] = True
    edge_us[index[ok]] = edge[ok]
    if sent and not received.all():
        if received.sum() >= 2:  # exact integer schedule: a line through the received edges
            k = np.flatnonzero(received)
            slope, intercept = np.polyfit(k.astype(float), edge_us[k].astype(float), 1)
        else:
            slope = 1e6 / rate_hz
            intercept = float(edge_us[received][0] - slope * np.flatnonzero(received)[0]) \
                if received.any() else 0.0
        missing = np.flatnonzero(~received)
        edge_us[missing] = np.round(intercept + slope * missing).astype(np.int64)
    return edge_us, received


def _imu_records(raw: RawCapture, imus: Sequence[Imu], trigger_us: np.ndarray,
                 rate_hz: float) -> tuple[ImuRecord, ...]:
    out = []
    for i, imu in enumerate(imus):
        mine = raw.imu["imu_id"] == i
        if not mine.any():
            continue
        order = np.argsort(raw.imu["t_us"][mine], kind="stable")
        t_us = raw.imu["t_us"][mine][order]
        samples = convert_raw(raw.imu["raw"][mine][order], ImuRanges.create(imu.gyro_range_dps,
                                                                            imu.accel_range_g))
        edges = fsync_edges(samples.fsync)
        max_offset = min(1.5e6 / imu.rate_hz, 0.45e6 / rate_hz)
        match = match_fsync_to_triggers(t_us, edges, trigger_us, max_offset)
        out.append(ImuRecord(imu.name, t_us, samples, match.trigger_sample, len(edges)))
    return tuple(out)


def analyse_capture(raw: RawCapture, *, rate_hz: float, imus: Sequence[Imu] = ()) -> CaptureAnalysis:
    """Match and reconcile one recording (see the module docstring).

    Parameters
    ----------
    raw
        What :func:`acq.recorder.record` returned.
    rate_hz
        Trigger rate, Hz.
    imus
        The rig's IMUs; IMU packet ``imu_id`` i belongs to ``imus[i]``.

    Returns
    -------
    CaptureAnalysis
    """
    trigger_us, received = _trigger_schedule(raw, rate_hz)
    trigger_ns = trigger_us * 1000
    matches = {name: match_frames_to_triggers(c["frame_id"], c["camera_ns"], trigger_ns)
               for name, c in raw.cameras.items()}
    records = _imu_records(raw, imus, trigger_us, rate_hz)
    status = raw.status
    imu_sent = status.imu_samples if status is not None else len(raw.imu["t_us"])
    fsync_expected = status.fsync_marks if status is not None and records else None
    fsync_detected = sum(r.edges for r in records) if records else None
    rec = reconcile(len(trigger_us), matches, {n: raw.stored.get(n, 0) for n in matches},
                    imu_sent, len(raw.imu["t_us"]), fsync_marks_expected=fsync_expected,
                    fsync_marks_detected=fsync_detected)
    rec = dataclasses.replace(rec, triggers_received=int(received.sum()))
    teensy = raw.teensy
    errors = list(raw.errors)
    if teensy is not None and teensy.decode_errors:
        errors.append(f"trigger master: {teensy.decode_errors} corrupted packet(s) on the serial link")
    return CaptureAnalysis(trigger_us, received, matches, records, rec, tuple(errors), raw.interrupted)


def _clock_map(raw: RawCapture) -> np.ndarray:
    """(S, 2) int64 (teensy_ns, host_ns) pairs, about one per second, from TRIGGER arrivals."""
    if not len(raw.triggers):
        return np.zeros((0, 2), dtype=np.int64)
    edge_ns, host_ns = raw.triggers[:, 1] * 1000, raw.triggers[:, 2]
    seconds = (edge_ns - edge_ns[0]) // 1_000_000_000
    first = np.unique(seconds, return_index=True)[1]
    pick = np.unique(np.append(first, len(edge_ns) - 1))
    return np.stack([edge_ns[pick], host_ns[pick]], axis=1)


def store_capture(path: str | Path, raw: RawCapture, analysis: CaptureAnalysis, *,
                  imus: Sequence[Imu] = (), sync_attrs: dict[str, object] | None = None) -> None:
    """Write the matched run into the session (see the module docstring).

    The frames and packets themselves were written during the recording; this adds the
    derived tables. Existing raw data are never touched.
    """
    by_name = {imu.name: imu for imu in imus}
    with Session.open(path, "r+") as session:
        session.write_array("/sync/trigger_ns", analysis.trigger_us * 1000, dims=(TRIGGER,), units="ns",
                            attrs={"clock": "teensy"})
        session.write_array("/sync/trigger_received", analysis.trigger_received, dims=(TRIGGER,), units="1")
        session.write_array("/sync/clock_map", _clock_map(raw), dims=(SAMPLE, CLOCK_PAIR), units="ns",
                            attrs={"columns": ["teensy_ns", "host_ns"]})
        session.write_attrs("/sync", dict(sync_attrs or {}))
        for name, match in analysis.matches.items():
            base = f"/acquisition/cameras/{name}"
            if not session.has(f"{base}/frame_id"):
                continue
            stored_id = session.read_array(f"{base}/frame_id").data
            stored_ts = session.read_array(f"{base}/timestamp_ns").data
            delivered = raw.cameras[name]
            lookup = {(int(i), int(t)): int(k) for i, t, k in
                      zip(delivered["frame_id"], delivered["camera_ns"], match.trigger_index)}
            index = np.array([lookup.get((int(i), int(t)), -1) for i, t in zip(stored_id, stored_ts)],
                             dtype=np.int64)
            session.write_array(f"{base}/trigger_index", index, dims=(FRAME,), units="1")
            line = next(c for c in analysis.reconciliation.cameras if c.camera == name)
            session.write_attrs(base, {"dropped_frames": line.dropped, "duplicated_frames": line.duplicated,
                                       "unmatched_frames": line.unmatched,
                                       "drift_ppm": line.drift_ppm})
        for record in analysis.imus:
            imu = by_name[record.name]
            base = f"/acquisition/imu/{record.name}"
            s = record.samples
            session.write_array(f"{base}/timestamp_ns", record.timestamp_us * 1000, dims=(SAMPLE,), units="ns",
                                attrs={"clock": "teensy"})
            session.write_array(f"{base}/gyro", s.gyro_rad_s, dims=(SAMPLE, XYZ), units="rad/s")
            session.write_array(f"{base}/accel", s.accel_mps2, dims=(SAMPLE, XYZ), units="m/s^2")
            session.write_array(f"{base}/temperature", s.temperature_c, dims=(SAMPLE,), units="degC")
            session.write_array(f"{base}/fsync", s.fsync, dims=(SAMPLE,), units="1")
            session.write_array(f"{base}/trigger_sample", record.trigger_sample, dims=(TRIGGER,), units="1")
            session.write_attrs(base, {"placement": imu.placement, "gyro_range_dps": imu.gyro_range_dps,
                                       "accel_range_g": imu.accel_range_g, "rate_hz": imu.rate_hz})
        rec = analysis.reconciliation
        rows = rec.rows()
        session.write_attrs(RECONCILIATION, {
            "columns": list(rows[0]), "rows_json": json.dumps([list(r) for r in rows[1:]]),
            "ok": bool(analysis.ok), "errors": json.dumps(list(analysis.errors)),
            "interrupted": bool(analysis.interrupted), "wall_s": float(raw.wall_s),
            "frames_requested": int(raw.n_frames)})
    log.info("stored the reconciliation of %s (%s)", path, "ok" if analysis.ok else "losses or errors")


def read_reconciliation(path: str | Path) -> dict[str, object]:
    """The stored reconciliation of a session: ``columns``, ``rows``, ``ok``, ``errors``."""
    with Session.open(path) as session:
        attrs = session.read_attrs(RECONCILIATION)
    return {"columns": list(attrs["columns"]), "rows": json.loads(attrs["rows_json"]),
            "ok": bool(attrs["ok"]), "errors": json.loads(attrs["errors"]),
            "interrupted": bool(attrs["interrupted"])}
