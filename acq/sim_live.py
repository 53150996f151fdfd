"""Real-time simulated twins for ``lab capture``: a trigger line, cameras and a Teensy.

:class:`SimTriggerLine`
    The wire from the trigger master to the cameras. The recorder arms it when it starts
    the trigger master; simulated cameras expose one frame per trigger on it.
:class:`LiveSimCamera`
    A camera implementing :class:`acq.camera.Camera` that renders a scene
    (:mod:`acq.sim_scene`) on every trigger, in real time, with 16-bit wrapping frame ids,
    timestamps on its own drifting clock, a limited number of buffers (frames not fetched
    in time are lost, leaving an id gap, as on a real camera), and faults on request
    (drop every n-th frame, vanish after n frames).
:class:`SimTeensyPort`
    The Teensy twin at the byte level: a serial-port look-alike (``read``, ``write``,
    ``in_waiting``, ``flush``, ``close``) that speaks protocol v1 exactly as the firmware
    simulator (``firmware/sim/device.c``) does, with one IMU stream per configured IMU.
    :class:`acq.teensy_link.TeensyLink` runs on it unchanged.
"""

from __future__ import annotations

import bisect
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from acq import teensy_protocol as tp
from acq.camera import CameraSettings, Frame, frame_ids
from acq.sim import SimClock
from acq.sim_scene import Scene
from lab.errors import HardwareError

log = logging.getLogger(__name__)

#: The twin's first rising edge comes this long after START, as on the firmware simulator.
START_LEAD_US = 2000
#: Firmware version the Python twin reports in HELLO_REPLY.
TWIN_FIRMWARE_VERSION = 1


class SimTriggerLine:
    """Trigger pulses shared by the simulated cameras, on the host's monotonic clock.

    Trigger k rises at ``start_ns + k * period_ns`` for ``k < n_frames`` (``n_frames``
    0: until :meth:`stop`). Thread-safe.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._start_ns: int | None = None
        self._period_ns = 0
        self._n_frames = 0
        self._stopped_at: int | None = None
        self._released = 0  # triggers the master is known to have sent
        self._release_counts: list[int] = []  # increasing counts, and when each was released
        self._release_ns: list[int] = []

    def release(self, count: int) -> None:
        """The master has sent ``count`` triggers: the cameras may expose up to that many.

        A trigger that the master has not sent (it stalled, or was stopped) never reaches
        the simulated cameras, as on the real wire.
        """
        with self._lock:
            if count > self._released:
                self._released = int(count)
                self._release_counts.append(self._released)
                self._release_ns.append(time.monotonic_ns())

    def arm(self, start_ns: int, period_ns: int, n_frames: int) -> None:
        """Start pulsing: first edge at ``start_ns`` (``time.monotonic_ns`` clock)."""
        if period_ns <= 0 or n_frames < 0:
            raise ValueError("period_ns must be positive and n_frames >= 0")
        with self._lock:
            self._start_ns, self._period_ns, self._n_frames = int(start_ns), int(period_ns), int(n_frames)
            self._stopped_at = None

    def stop(self, after: int | None = None) -> None:
        """No more pulses: after the first ``after`` ones, or (None) after those already due."""
        with self._lock:
            if self._start_ns is None:
                return
            if after is None:
                after = max(0, int((time.monotonic_ns() - self._start_ns) // self._period_ns + 1))
            self._stopped_at = int(after) if self._stopped_at is None else min(self._stopped_at, int(after))

    def edge_ns(self, index: int) -> int | None:
        """Host time of trigger ``index``, or None if it will never come (or not armed)."""
        with self._lock:
            if self._start_ns is None:
                return None
            last = self._n_frames if self._n_frames else None
            if self._stopped_at is not None:
                last = self._stopped_at if last is None else min(last, self._stopped_at)
            if last is not None and index >= last:
                return None
            if index >= self._released:
                return None  # not sent (yet)
            return self._start_ns + index * self._period_ns

    def available_ns(self, index: int) -> int | None:
        """When the frame of trigger ``index`` can be handed to the host: its edge, or later
        if the twin learnt of the pulse later (its TRIGGER packet was lost: the STATUS says so).
        The exposure itself stays at :meth:`edge_ns`."""
        edge = self.edge_ns(index)
        if edge is None:
            return None
        with self._lock:
            released_at = self._release_ns[bisect.bisect_right(self._release_counts, index)]
        return max(edge, released_at)

    @property
    def armed(self) -> bool:
        with self._lock:
            return self._start_ns is not None

    @property
    def period_ns(self) -> int:
        with self._lock:
            return self._period_ns


@dataclass
class CameraFaults:
    """Faults a simulated camera shows on request.

    Attributes
    ----------
    drop_every
        Lose every n-th frame (0: never): the id counter still advances.
    vanish_after
        Stop answering after this many frames and fail every later grab, as an unplugged
        camera does (0: never).
    """

    drop_every: int = 0
    vanish_after: int = 0


class LiveSimCamera:
    """A simulated triggered camera that renders its scene in real time.

    Parameters
    ----------
    name
        Camera name.
    scene
        What it sees (its ``shape`` must equal the configured height, width).
    line
        The trigger line it listens to.
    clock
        The camera's clock against the host's monotonic clock (drift, jitter).
    first_frame_id
        Hardware id of the first frame (1..65535); ids wrap 65535 -> 1.
    n_buffers
        Frames the camera holds for the host; older ones are overwritten when the host
        does not fetch in time (an id gap).
    faults
        Injected faults.
    seed
        Seed of the timestamp jitter.
    """

    def __init__(self, name: str, scene: Scene, line: SimTriggerLine, *, clock: SimClock | None = None,
                 first_frame_id: int = 1, n_buffers: int = 32, faults: CameraFaults | None = None,
                 seed: int = 0) -> None:
        self.name = name
        self.scene = scene
        self.line = line
        self.clock = clock or SimClock()
        self.first_frame_id = int(first_frame_id)
        self.n_buffers = int(n_buffers)
        self.faults = faults or CameraFaults()
        self.settings: CameraSettings | None = None
        self._rng = np.random.default_rng(seed)
        self._next = 0
        self._open = False
        self._running = False
        self.delivered = 0
        self.lost_in_camera = 0

    def open(self) -> None:
        self._open = True

    def configure(self, settings: CameraSettings) -> None:
        if not self._open:
            raise HardwareError(f"camera {self.name}: configure() before open()")
        if (settings.height, settings.width) != tuple(self.scene.shape):
            raise HardwareError(f"camera {self.name}: size {settings.width}x{settings.height} does not "
                                f"match the simulated sensor {self.scene.shape[1]}x{self.scene.shape[0]}")
        if settings.pixel_format != "Mono8":
            raise HardwareError(f"camera {self.name}: pixel format {settings.pixel_format!r} is not "
                                "supported by the simulated camera (Mono8)")
        self.settings = settings

    def start(self) -> None:
        if not self._open:
            raise HardwareError(f"camera {self.name}: start() before open()")
        self._running = True

    def stop(self) -> None:
        self._running = False

    def close(self) -> None:
        self._running = False
        self._open = False

    def info(self) -> dict[str, str]:
        """What a real backend reads from the device, for the session record."""
        return {"vendor": "kinelab", "model": "simulated camera", "serial": f"sim-{self.name}",
                "timestamp_source": "camera"}

    def grab(self, timeout_s: float) -> Frame | None:
        """Wait up to ``timeout_s`` for the next triggered frame."""
        if not self._running:
            raise HardwareError(f"camera {self.name}: grab() while not started")
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        while True:
            if self.faults.vanish_after and self.delivered >= self.faults.vanish_after:
                time.sleep(min(timeout_s, 0.05))
                raise HardwareError(f"camera {self.name}: device vanished (no response after "
                                    f"{self.delivered} frames)")
            edge = self.line.edge_ns(self._next)
            ready = self.line.available_ns(self._next) if edge is not None else None
            now = time.monotonic_ns()
            if edge is None or ready is None or ready > deadline:
                time.sleep(max(0.0, (deadline - now) / 1e9))
                return None
            if ready > now:
                time.sleep((ready - now) / 1e9)
                now = time.monotonic_ns()
            k = self._next
            period = max(self.line.period_ns, 1)
            behind = (now - ready) // period
            if behind >= self.n_buffers:  # overwritten in the camera before the host fetched it
                skip = int(behind - self.n_buffers + 1)
                self._next += skip
                self.lost_in_camera += skip
                continue
            self._next += 1
            if self.faults.drop_every and (k + 1) % self.faults.drop_every == 0:
                self.lost_in_camera += 1
                continue
            stamp = int(self.clock.read(np.array([edge]))[0])
            if self.clock.jitter_ns > 0:
                stamp += round(self._rng.normal(0.0, self.clock.jitter_ns))
            image = self.scene.render(k)
            self.delivered += 1
            return Frame(int(frame_ids(self.first_frame_id + k, 1)[0]), stamp, time.monotonic_ns(), image)


class SimTeensyPort:
    """A serial-port look-alike that behaves as the kinelab Teensy (protocol v1).

    Parameters
    ----------
    imu_rates_hz
        One IMU stream per entry (imu_id = position), samples per second; FSYNC marks the
        first sample at or after each rising edge.
    port
        Name used in messages.
    """

    def __init__(self, imu_rates_hz: tuple[float, ...] = (), port: str = "sim-teensy") -> None:
        self.port = port
        self.imu_rates_hz = tuple(float(r) for r in imu_rates_hz)
        self._out = bytearray()
        self._decoder = tp.PacketDecoder()
        self._seq = tp.SeqCounter()
        self._t0_ns = time.monotonic_ns()
        self._state = tp.State.IDLE
        self._closed = False
        self._reset_run(0, 0, 0, 0)

    # ------------------------------------------------------------------ device state
    def _reset_run(self, start_us: int, rate_millihz: int, pulse_us: int, n_frames: int) -> None:
        self._start_us, self._rate_millihz, self._n_frames = start_us, rate_millihz, n_frames
        self._pulse_us = pulse_us
        self._triggers_sent = 0
        self._imu_next = [0] * len(self.imu_rates_hz)
        self._fsync_pending = [False] * len(self.imu_rates_hz)
        self._imu_samples = 0
        self._fsync_marks = 0
        self._stop_us: int | None = None

    def _now_us(self) -> int:
        return (time.monotonic_ns() - self._t0_ns) // 1000

    def _edge_us(self, k: int) -> int:
        return self._start_us + (k * 1_000_000_000) // self._rate_millihz

    def _end_us(self) -> int | None:
        ends = []
        if self._n_frames:
            ends.append(self._edge_us(self._n_frames))
        if self._stop_us is not None:
            ends.append(self._stop_us)
        return min(ends) if ends else None

    def _imu_time_us(self, i: int, n: int) -> int:
        return self._start_us + round(n * 1e6 / self.imu_rates_hz[i])

    def _send(self, packet_cls: type[tp.Packet], t_us: int, **fields: object) -> None:
        self._out += tp.encode(packet_cls(self._seq.take(), t_us, **fields))  # type: ignore[arg-type]

    def _tick(self, now_us: int) -> None:
        """Emit every TRIGGER and IMU packet due by ``now_us``, in time order."""
        if self._state != tp.State.RUNNING:
            return
        end = self._end_us()
        limit = now_us if end is None else min(now_us, end - 1)
        events: list[tuple[int, int, int]] = []  # (time, kind 0 trigger / 1 imu, index)
        k = self._triggers_sent
        while (t := self._edge_us(k)) <= limit:
            events.append((t, 0, k))
            k += 1
        for i in range(len(self.imu_rates_hz)):
            n = self._imu_next[i]
            while (t := self._imu_time_us(i, n)) <= limit:
                events.append((t, 1, i))
                n += 1
        for t, kind, index in sorted(events):
            if kind == 0:
                self._triggers_sent += 1
                self._fsync_pending = [True] * len(self.imu_rates_hz)
                self._send(tp.Trigger, t, frame_index=index, edge_us=t)
            else:
                self._emit_imu(index, t)
        if end is not None and now_us >= end:
            self._state = tp.State.DONE

    def _emit_imu(self, i: int, t_us: int) -> None:
        n = self._imu_next[i]
        fsync = 1 if self._fsync_pending[i] else 0
        self._fsync_pending[i] = False
        phase = (n % 400) - 200  # a triangle wave, like the firmware simulator's
        tri = 200 - abs(phase)
        values = (tri * 8, -tri * 8, 2048, 0x0100 | fsync, tri * 3, 0, -tri * 2)
        raw = b"".join(int(v).to_bytes(2, "big", signed=True) for v in values)
        self._send(tp.Imu, t_us, imu_id=i, fsync=fsync, raw=raw)
        self._imu_next[i] = n + 1
        self._imu_samples += 1
        self._fsync_marks += fsync

    def _status(self, now_us: int) -> None:
        self._send(tp.Status, now_us, state=int(self._state), frames_requested=self._n_frames,
                   triggers_sent=self._triggers_sent, imu_samples=self._imu_samples,
                   fsync_marks=self._fsync_marks, tx_dropped=0)

    def _error(self, code: tp.ErrorCode, detail: int, now_us: int) -> None:
        self._send(tp.Error, now_us, code=int(code), detail=detail)

    def _handle(self, packet: tp.Packet, now_us: int) -> None:
        if isinstance(packet, tp.Hello):
            self._send(tp.HelloReply, now_us, protocol_version=tp.PROTOCOL_VERSION,
                       firmware_version=TWIN_FIRMWARE_VERSION, board=0)
        elif isinstance(packet, tp.Ping):
            self._send(tp.Pong, now_us, token=packet.token)
        elif isinstance(packet, tp.Start):
            if self._state == tp.State.RUNNING:
                self._error(tp.ErrorCode.BUSY, tp.Start.CODE, now_us)
                return
            period_us = 1_000_000_000 // max(packet.rate_millihz, 1)
            if packet.rate_millihz <= 0 or not 0 < packet.pulse_width_us < period_us:
                self._error(tp.ErrorCode.BAD_ARG, tp.Start.CODE, now_us)
                return
            self._reset_run(now_us + START_LEAD_US, packet.rate_millihz, packet.pulse_width_us,
                            packet.n_frames)
            self._state = tp.State.RUNNING
        elif isinstance(packet, tp.Stop):
            if self._state == tp.State.IDLE:
                self._error(tp.ErrorCode.NOT_RUNNING, tp.Stop.CODE, now_us)
                return
            self._tick(now_us)
            if self._state == tp.State.RUNNING:
                self._stop_us = now_us + 1
            self._state = tp.State.DONE
            self._status(now_us)
        elif isinstance(packet, tp.GetStatus):
            self._tick(now_us)
            self._status(now_us)
        else:
            self._error(tp.ErrorCode.UNKNOWN_TYPE, packet.CODE, now_us)

    # ------------------------------------------------------------------ serial API
    def _check_open(self) -> None:
        if self._closed:
            raise OSError(f"{self.port}: port is closed")

    def write(self, data: bytes) -> int:
        self._check_open()
        now = self._now_us()
        for item in self._decoder.feed(bytes(data)):
            if isinstance(item, tp.Packet):
                self._handle(item, now)
            else:
                self._error(item.code, 0, now)
        return len(data)

    def flush(self) -> None:
        self._check_open()

    @property
    def in_waiting(self) -> int:
        self._check_open()
        self._tick(self._now_us())
        return len(self._out)

    def read(self, size: int = 1) -> bytes:
        self._check_open()
        self._tick(self._now_us())
        if not self._out:
            time.sleep(0.002)  # a real port blocks up to its timeout
            self._tick(self._now_us())
        chunk = bytes(self._out[:size])
        del self._out[:size]
        return chunk

    def close(self) -> None:
        self._closed = True
