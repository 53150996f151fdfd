"""The simulated twins of the trigger master (Teensy) and the cameras.

They reproduce what the real devices deliver, with the imperfections the recorder must
handle: a camera clock that drifts against the Teensy's master clock and jitters, 16-bit
frame ids that wrap, optionally dropped frames, and a host clock that drifts too.
Deterministic given the seed.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from acq.camera import CameraSettings, Frame, FrameRecord, frame_ids

NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class SimClock:
    """A clock that runs ``drift_ppm`` fast against the master and jitters.

    Attributes
    ----------
    offset_ns
        Reading of this clock when the master reads 0.
    drift_ppm
        Rate error, parts per million (positive runs fast).
    jitter_ns
        Standard deviation of each reading's noise.
    """

    offset_ns: int = 0
    drift_ppm: float = 0.0
    jitter_ns: float = 0.0

    def read(self, master_ns: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """This clock's readings (int64 ns) at master times ``master_ns`` (int64 ns)."""
        master_ns = np.asarray(master_ns, dtype=np.int64)
        reading = self.offset_ns + master_ns + np.round(master_ns * (self.drift_ppm * 1e-6)).astype(np.int64)
        if self.jitter_ns > 0 and rng is not None:
            reading = reading + np.round(rng.normal(0.0, self.jitter_ns, size=master_ns.shape)).astype(np.int64)
        return reading


@dataclass(frozen=True)
class SimTrigger:
    """The Teensy twin: triggers at a fixed rate on its own (master) clock.

    Attributes
    ----------
    rate_hz
        Trigger rate.
    pulse_width_us
        Pulse width (recorded for completeness; the twin has no electrical output).
    start_ns
        Master time of the first trigger.
    """

    rate_hz: float
    pulse_width_us: float = 1000.0
    start_ns: int = 0

    def trigger_times(self, n_triggers: int) -> np.ndarray:
        """(N,) int64 master-clock times of the first ``n_triggers`` rising edges, ns.

        The Teensy schedules triggers with an integer-microsecond interval timer, so the
        period is rounded to whole microseconds, as on the board.
        """
        period_us = round(1e6 / self.rate_hz)
        return self.start_ns + np.arange(n_triggers, dtype=np.int64) * period_us * 1000

    def clock_map(self, trigger_ns: np.ndarray, host: SimClock, every_s: float = 1.0) -> np.ndarray:
        """(S, 2) int64 pairs (teensy_ns, host_ns) sampled once per ``every_s``, as PINGs would."""
        if len(trigger_ns) == 0:
            return np.zeros((0, 2), dtype=np.int64)
        span = int(trigger_ns[-1] - trigger_ns[0])
        teensy = trigger_ns[0] + np.arange(0, span + 1, int(every_s * NS_PER_S), dtype=np.int64)
        if teensy[-1] != trigger_ns[-1]:  # always close with the last trigger: >= 2 pairs to fit
            teensy = np.append(teensy, trigger_ns[-1])
        return np.stack([teensy, host.read(teensy)], axis=1)


@dataclass
class SimCamera:
    """A simulated triggered camera implementing :class:`acq.camera.Camera`.

    It answers each trigger with a frame whose id continues the 16-bit counter and whose
    timestamp is the trigger time read on the camera's own clock; ``drop_probability``
    makes it lose frames (the counter still advances, so the gap is detectable, as on a
    real camera whose buffer was not retrieved).
    """

    name: str
    clock: SimClock = field(default_factory=SimClock)
    first_frame_id: int = 1
    drop_probability: float = 0.0
    seed: int = 0
    settings: CameraSettings | None = None
    _pending: deque[tuple[int, int]] = field(default_factory=deque, repr=False)
    _fed: int = field(default=0, repr=False)
    _open: bool = field(default=False, repr=False)
    _running: bool = field(default=False, repr=False)

    # --- protocol ---------------------------------------------------------------------
    def open(self) -> None:
        self._open = True

    def configure(self, settings: CameraSettings) -> None:
        if not self._open:
            raise RuntimeError(f"camera {self.name}: configure() before open()")
        self.settings = settings

    def start(self) -> None:
        if not self._open:
            raise RuntimeError(f"camera {self.name}: start() before open()")
        self._running = True

    def feed_triggers(self, trigger_ns: np.ndarray) -> None:
        """Deliver trigger pulses (master-clock times, ns): the twin's trigger input line."""
        if not self._running:
            return  # a stopped camera ignores its trigger line
        record = self.acquire(np.asarray(trigger_ns, dtype=np.int64), start_index=self._fed)
        self._fed += len(trigger_ns)
        self._pending.extend(zip(record.frame_id.tolist(), record.timestamp_ns.tolist()))

    def grab(self, timeout_s: float = 0.0) -> Frame | None:
        if not self._pending:
            return None
        frame_id, stamp = self._pending.popleft()
        return Frame(frame_id, stamp, time.monotonic_ns())

    def stop(self) -> None:
        self._running = False

    def close(self) -> None:
        self._running = False
        self._open = False

    # --- batch simulation -------------------------------------------------------------
    def acquire(self, trigger_ns: np.ndarray, start_index: int = 0) -> FrameRecord:
        """Frames for a block of triggers at once (what a whole recording would deliver).

        Parameters
        ----------
        trigger_ns
            (N,) int64 master-clock trigger times.
        start_index
            Index of the first of these triggers in the recording. The random draws of a
            trigger depend only on its index, so a recording fed in blocks of any size gives
            exactly the frames of one batch.

        Returns
        -------
        FrameRecord
            K <= N frames (fewer when frames drop); ``trigger_index`` says which trigger
            exposed each delivered frame.
        """
        trigger_ns = np.asarray(trigger_ns, dtype=np.int64)
        n = len(trigger_ns)
        index = start_index + np.arange(n, dtype=np.int64)
        jitter, drop = self._draws(start_index, n)
        ids = frame_ids(self.first_frame_id + start_index, n)
        stamps = self.clock.read(trigger_ns)
        if self.clock.jitter_ns > 0:
            stamps = stamps + np.round(jitter * self.clock.jitter_ns).astype(np.int64)
        kept = drop >= self.drop_probability
        return FrameRecord.create(ids[kept], stamps[kept], index[kept])

    def _draws(self, start: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Standard-normal jitter and uniform drop draws for triggers start .. start + n - 1."""
        if n == 0:
            return np.zeros(0), np.ones(0)
        first, last = start // _DRAW_BLOCK, (start + n - 1) // _DRAW_BLOCK
        normal, uniform = [], []
        for block in range(first, last + 1):
            rng = np.random.default_rng([self.seed, block])
            normal.append(rng.standard_normal(_DRAW_BLOCK))
            uniform.append(rng.random(_DRAW_BLOCK))
        offset = start - first * _DRAW_BLOCK
        return (np.concatenate(normal)[offset:offset + n], np.concatenate(uniform)[offset:offset + n])


#: Triggers per block of random draws of a simulated camera (draws depend on the index only).
_DRAW_BLOCK = 4096
