"""Host side of the Teensy frame-sync link: open, handshake, run, read, reconcile.

:class:`TeensyLink` talks to the board (or to the pseudo-terminal simulator
``firmware/build/host/kl_pty_sim``) through pyserial, using :mod:`acq.teensy_protocol`
for the wire format.  The device speaks only when asked, so every exchange starts with a
host command.  While a run is active, :meth:`TeensyLink.read_packets` watches for stalls:
no packet for more than ``stall_periods`` frame periods raises :class:`HardwareError`.
At the end, :meth:`TeensyLink.reconcile` compares the device's STATUS totals with what
arrived (missing frame indices, frames the decoder dropped, lost sequence numbers).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Self

from acq import teensy_protocol as tp
from lab.errors import HardwareError, InputDataError

logger = logging.getLogger(__name__)

#: USB ids of a Teensy in USB-serial mode (see shared/design/hardware.md).
TEENSY_VID = 0x16C0
TEENSY_SERIAL_PID = 0x0483
#: Largest frame rate the firmware accepts (``KL_SCHED_MAX_RATE_MILLIHZ``).
MAX_RATE_HZ = 10_000.0


def find_teensy_ports() -> list[str]:
    """Serial ports whose USB ids are a Teensy in serial mode (no port is opened).

    Returns
    -------
    list of str
        Device paths (e.g. ``/dev/ttyACM0``), sorted.
    """
    from serial.tools import list_ports  # pyserial; imported here, not at module import

    found = [p.device for p in list_ports.comports()
             if p.vid == TEENSY_VID and p.pid == TEENSY_SERIAL_PID]
    return sorted(found)


#: PJRC product ids: what a Teensy enumerates as in each mode.
TEENSY_MODES = {0x0483: "USB serial (kinelab firmware)", 0x0486: "raw HID",
                0x0478: "bootloader (HalfKay: being flashed, or no firmware)"}


def list_teensy_usb() -> list[str]:
    """Every Teensy on the USB bus in any mode, via pyusb (descriptors only, nothing sent).

    A board in bootloader or HID mode has no serial port, so :func:`find_teensy_ports` misses
    it; this says that it is there and in which mode (``lab rig check`` shows it).

    Returns
    -------
    list of str
        One description per board (bus, address, mode); empty when pyusb has no USB backend.
    """
    try:
        import usb.core  # pyusb
    except ImportError:
        return []
    try:
        devices = list(usb.core.find(find_all=True, idVendor=TEENSY_VID))
    except Exception as exc:  # noqa: BLE001 - usb.core.NoBackendError: no libusb
        logger.info("pyusb cannot list USB devices: %s", exc)
        return []
    return [f"bus {d.bus} address {d.address}: 16C0:{d.idProduct:04X} "
            f"{TEENSY_MODES.get(d.idProduct, 'unknown mode')}" for d in devices]


@dataclass
class Reconciliation:
    """End-of-run comparison of the device's STATUS with what the host received.

    Attributes
    ----------
    frames_requested, triggers_sent, imu_samples_sent, fsync_marks_sent, tx_dropped : int
        Device totals (STATUS).
    triggers_received, imu_samples_received, fsync_marks_received : int
        Host counts.
    missing_indices : list of int
        Frame indices ``0 .. triggers_sent - 1`` with no TRIGGER packet.
    duplicate_indices : list of int
        Frame indices received more than once.
    decode_errors : int
        Frames the decoder dropped (corruption).
    lost_packets : int
        Sequence numbers missing between good packets (any type).
    """

    frames_requested: int
    triggers_sent: int
    triggers_received: int
    missing_indices: list[int]
    duplicate_indices: list[int]
    decode_errors: int
    lost_packets: int
    imu_samples_sent: int
    imu_samples_received: int
    fsync_marks_sent: int
    fsync_marks_received: int
    tx_dropped: int

    @property
    def ok(self) -> bool:
        """True when nothing was lost, duplicated or corrupted."""
        return (not self.missing_indices and not self.duplicate_indices
                and self.decode_errors == 0 and self.lost_packets == 0
                and self.tx_dropped == 0
                and self.imu_samples_sent == self.imu_samples_received
                and self.fsync_marks_sent == self.fsync_marks_received)


@dataclass
class _Run:
    rate_millihz: int
    n_frames: int
    started_at: float
    last_packet_at: float
    triggers: list[tp.Trigger] = field(default_factory=list)
    imu_samples: int = 0
    fsync_marks: int = 0

    @property
    def period_s(self) -> float:
        return 1000.0 / self.rate_millihz


class TeensyLink:
    """One open serial connection to a kinelab Teensy (or its simulator).

    Use :meth:`open` to create one; it is a context manager.

    Parameters
    ----------
    serial_port : serial.Serial-like
        An open port with ``read``, ``write``, ``in_waiting``, ``close`` and ``port``.
    port : str
        Its name, for messages.
    stall_periods : float
        While running, no packet for this many frame periods is a stall.
    min_stall_s : float
        Lower bound of the stall time-out (host scheduling jitter).
    """

    def __init__(self, serial_port: Any, port: str, *, stall_periods: float = 10.0,
                 min_stall_s: float = 0.25) -> None:
        self._serial = serial_port
        self.port = port
        self.stall_periods = stall_periods
        self.min_stall_s = min_stall_s
        self.decoder = tp.PacketDecoder()
        self._seq = tp.SeqCounter()
        self._pending: list[tp.Packet] = []
        self._run: _Run | None = None
        self.hello_reply: tp.HelloReply | None = None

    # ------------------------------------------------------------------ lifecycle
    @classmethod
    def open(cls, port: str, *, timeout: float = 0.05, write_timeout: float = 1.0,
             **kwargs: float) -> TeensyLink:
        """Open ``port`` with pyserial (raw 8N1; the baud rate is ignored over USB).

        Parameters
        ----------
        port : str
            Device path.
        timeout : float
            pyserial read time-out per call, s.
        write_timeout : float
            pyserial write time-out, s.
        **kwargs
            Passed to the constructor (``stall_periods``, ``min_stall_s``).

        Raises
        ------
        HardwareError
            The port cannot be opened.
        """
        import serial  # pyserial

        try:
            ser = serial.Serial(port, baudrate=115200, timeout=timeout,
                                write_timeout=write_timeout)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise HardwareError(f"cannot open Teensy port {port}: {exc}") from exc
        ser.reset_input_buffer()
        return cls(ser, port, **kwargs)

    def close(self) -> None:
        """Close the port (idempotent)."""
        self._serial.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def triggers(self) -> list[tp.Trigger]:
        """TRIGGER packets received during the current (or last) run, in arrival order."""
        return list(self._run.triggers) if self._run is not None else []

    # ------------------------------------------------------------------ I/O
    def send(self, packet_cls: type[tp.Packet], **fields_: int) -> None:
        """Send one host -> device packet (sequence number and time filled in)."""
        packet = packet_cls(self._seq.take(), time.monotonic_ns() // 1000, **fields_)
        try:
            self._serial.write(tp.encode(packet))
            self._serial.flush()
        except Exception as exc:  # serial.SerialTimeoutException / OSError
            raise HardwareError(f"{self.port}: write failed: {exc}") from exc

    def _bytes_waiting(self) -> int:
        try:
            return int(self._serial.in_waiting)
        except Exception as exc:  # serial.SerialException / OSError: the board is gone
            raise HardwareError(f"{self.port}: read failed: {exc}") from exc

    def _read_bytes(self) -> bytes:
        waiting = self._bytes_waiting()
        try:
            data: bytes = self._serial.read(max(1, waiting))
        except Exception as exc:  # serial.SerialException / OSError
            raise HardwareError(f"{self.port}: read failed: {exc}") from exc
        return data

    def _poll(self) -> list[tp.Packet]:
        """One read call's worth of decoded packets (decode errors are counted only)."""
        data = self._read_bytes()
        if not data:
            return []
        out = [item for item in self.decoder.feed(data) if isinstance(item, tp.Packet)]
        if out and self._run is not None:
            self._run.last_packet_at = time.monotonic()
        return out

    def _track(self, packet: tp.Packet) -> None:
        run = self._run
        if run is None:
            return
        if isinstance(packet, tp.Trigger):
            run.triggers.append(packet)
        elif isinstance(packet, tp.Imu):
            run.imu_samples += 1
            run.fsync_marks += 1 if packet.fsync else 0

    def _check_error(self, packet: tp.Packet) -> None:
        if isinstance(packet, tp.Error):
            try:
                name = tp.ErrorCode(packet.code).name
            except ValueError:
                name = f"code {packet.code}"
            raise HardwareError(f"{self.port}: device reported ERROR {name} "
                                f"(detail 0x{packet.detail:x})")

    def _running(self, now: float) -> bool:
        run = self._run
        if run is None:
            return False
        if run.n_frames and run.triggers and run.triggers[-1].frame_index >= run.n_frames - 1:
            return False
        if run.n_frames:
            end = run.started_at + (run.n_frames + 2) * run.period_s + self.min_stall_s
            return now < end
        return True

    def run_active(self) -> bool:
        """Whether the current run still has triggers to come (False once all are due,
        or without a run)."""
        return self._running(time.monotonic())

    def _check_stall(self, now: float) -> None:
        run = self._run
        if run is None or not self._running(now):
            return
        limit = max(self.stall_periods * run.period_s, self.min_stall_s)
        quiet = now - run.last_packet_at
        if quiet > limit:
            got = len(run.triggers)
            self._run = None
            raise HardwareError(
                f"{self.port}: Teensy stalled: no packet for {quiet:.3f} s "
                f"(> {limit:.3f} s = max({self.stall_periods:g} frame periods, "
                f"{self.min_stall_s:g} s)) while running; {got} TRIGGER packets received")

    def read_packets(self, timeout: float) -> list[tp.Packet]:
        """Read and decode for up to ``timeout`` seconds; return the packets that arrived.

        Returns as soon as at least one packet has arrived and the input is drained.
        TRIGGER / IMU packets of the current run are recorded for :meth:`reconcile`.

        Raises
        ------
        HardwareError
            The device sent ERROR, the port failed, or a run stalled.
        """
        deadline = time.monotonic() + timeout
        out: list[tp.Packet] = self._pending
        self._pending = []
        while True:
            for packet in self._poll():
                self._track(packet)
                out.append(packet)
            now = time.monotonic()
            for packet in out:
                if isinstance(packet, tp.Error):  # keep the rest of the batch for the caller
                    self._pending = [p for p in out if p is not packet] + self._pending
                    self._check_error(packet)
            self._check_stall(now)
            if out and not self._bytes_waiting():
                return out
            if now >= deadline:
                return out

    def _request(self, packet_cls: type[tp.Packet], reply_cls: type[tp.Packet],
                 timeout: float, **fields_: int) -> tp.Packet | None:
        """Send a command and wait for the first reply of ``reply_cls``; other packets
        are kept for the next :meth:`read_packets`."""
        self.send(packet_cls, **fields_)
        deadline = time.monotonic() + timeout
        kept: list[tp.Packet] = []
        reply: tp.Packet | None = None
        try:
            while reply is None and time.monotonic() < deadline:
                for packet in self._poll():  # keep what arrives after the reply, too
                    self._track(packet)
                    if reply is None and isinstance(packet, reply_cls):
                        reply = packet
                        continue
                    self._check_error(packet)
                    kept.append(packet)
            return reply
        finally:
            self._pending.extend(kept)

    # ------------------------------------------------------------------ commands
    def hello(self, timeout: float = 1.0) -> tp.HelloReply:
        """HELLO handshake; check the protocol version.

        Raises
        ------
        HardwareError
            No HELLO_REPLY within ``timeout`` ("not a kinelab Teensy"), or a protocol
            version other than :data:`acq.teensy_protocol.PROTOCOL_VERSION`.
        """
        reply = self._request(tp.Hello, tp.HelloReply, timeout)
        if reply is None:
            raise HardwareError(
                f"{self.port}: no HELLO_REPLY within {timeout:g} s "
                f"({self.decoder.packets} packets, {self.decoder.errors} bad frames): "
                "not a kinelab Teensy")
        assert isinstance(reply, tp.HelloReply)
        if reply.protocol_version != tp.PROTOCOL_VERSION:
            raise HardwareError(
                f"{self.port}: Teensy speaks protocol version {reply.protocol_version}, "
                f"this kinelab speaks version {tp.PROTOCOL_VERSION}; "
                "flash matching firmware or update kinelab")
        self.hello_reply = reply
        logger.info("%s: kinelab Teensy, protocol %d, firmware %d, board %d", self.port,
                    reply.protocol_version, reply.firmware_version, reply.board)
        return reply

    def ping(self, token: int = 0, timeout: float = 1.0) -> tp.Pong:
        """PING -> PONG round trip.

        Raises
        ------
        HardwareError
            No PONG within ``timeout``.
        """
        reply = self._request(tp.Ping, tp.Pong, timeout, token=token)
        if not isinstance(reply, tp.Pong):
            raise HardwareError(f"{self.port}: no PONG within {timeout:g} s")
        return reply

    def start(self, rate_hz: float, pulse_width_us: int, n_frames: int) -> None:
        """START triggering (no reply on success; an ERROR surfaces in reads).

        Parameters
        ----------
        rate_hz : float
            Frame rate, Hz (sent in mHz).
        pulse_width_us : int
            Pulse width, µs, shorter than the period.
        n_frames : int
            Frames to trigger; 0 = until :meth:`stop`.

        Raises
        ------
        InputDataError
            An argument out of range.
        """
        rate_millihz = round(rate_hz * 1000)
        if not 0 < rate_millihz <= MAX_RATE_HZ * 1000:
            raise InputDataError(f"Teensy frame rate {rate_hz} Hz is outside (0, "
                                 f"{MAX_RATE_HZ:g}] Hz")
        period_us = 1_000_000_000 // rate_millihz
        if not 0 < pulse_width_us < period_us:
            raise InputDataError(f"trigger pulse width {pulse_width_us} µs must be > 0 and "
                                 f"< the period {period_us} µs")
        if not 0 <= n_frames < 2**32:
            raise InputDataError(f"n_frames {n_frames} must be in [0, 2**32)")
        now = time.monotonic()
        self._run = _Run(rate_millihz, n_frames, now, now)
        self.send(tp.Start, rate_millihz=rate_millihz, pulse_width_us=pulse_width_us,
                  n_frames=n_frames)

    def wait_for_run(self, timeout: float | None = None) -> list[tp.Trigger]:
        """Read until the run's frames have all been due (or ``timeout``), then return the
        TRIGGER packets received so far.

        Raises
        ------
        HardwareError
            A stall, an ERROR, or ``timeout`` passed with the run still active.
        """
        run = self._run
        if run is None:
            raise HardwareError(f"{self.port}: no run started")
        deadline = None if timeout is None else time.monotonic() + timeout
        while self._running(time.monotonic()):
            if deadline is not None and time.monotonic() > deadline:
                raise HardwareError(f"{self.port}: run not finished within {timeout:g} s")
            more = self.read_packets(0.05)  # before touching _pending: it swaps the list
            self._pending.extend(more)
        more = self.read_packets(0.0)  # before touching _pending: it swaps the list
        self._pending.extend(more)
        return list(run.triggers)

    def _status(self, cmd: type[tp.Packet], timeout: float, retries: int) -> tp.Status:
        reply = self._request(cmd, tp.Status, timeout)
        for _ in range(retries):
            if reply is not None:
                break
            logger.warning("%s: no STATUS within %g s; asking again", self.port, timeout)
            reply = self._request(tp.GetStatus, tp.Status, timeout)
        if not isinstance(reply, tp.Status):
            raise HardwareError(f"{self.port}: no STATUS reply within {timeout:g} s "
                                f"({retries + 1} tries)")
        return reply

    def stop(self, timeout: float = 1.0, retries: int = 2) -> tp.Status:
        """STOP the run; return the device's STATUS (GET_STATUS is retried if it is lost).

        Raises
        ------
        HardwareError
            No STATUS, or the device reported ERROR (e.g. NOT_RUNNING).
        """
        status = self._status(tp.Stop, timeout, retries)
        more = self.read_packets(0.0)  # sent before STATUS; read first: it swaps _pending
        self._pending.extend(more)
        return status

    def get_status(self, timeout: float = 1.0, retries: int = 2) -> tp.Status:
        """GET_STATUS -> STATUS."""
        return self._status(tp.GetStatus, timeout, retries)

    # ------------------------------------------------------------------ reconciliation
    def reconcile(self, status: tp.Status) -> Reconciliation:
        """Compare STATUS totals with the packets received during the current run."""
        run = self._run
        triggers = run.triggers if run is not None else []
        return reconcile(status, triggers, self.decoder,
                         imu_received=run.imu_samples if run else 0,
                         fsync_received=run.fsync_marks if run else 0)


def reconcile(status: tp.Status, triggers: list[tp.Trigger], decoder: tp.PacketDecoder,
              *, imu_received: int = 0, fsync_received: int = 0) -> Reconciliation:
    """Reconcile device totals with received TRIGGER packets and decoder counts.

    Parameters
    ----------
    status : Status
        The device's STATUS at the end of the run.
    triggers : list of Trigger
        TRIGGER packets received, in arrival order.
    decoder : PacketDecoder
        The decoder that read the stream (its ``errors`` and ``lost`` counts).
    imu_received, fsync_received : int
        IMU samples and FSYNC-marked samples received.

    Returns
    -------
    Reconciliation
    """
    seen: set[int] = set()
    dup: list[int] = []
    for trig in triggers:
        if trig.frame_index in seen:
            dup.append(trig.frame_index)
        seen.add(trig.frame_index)
    missing = [k for k in range(status.triggers_sent) if k not in seen]
    rec = Reconciliation(
        frames_requested=status.frames_requested, triggers_sent=status.triggers_sent,
        triggers_received=len(triggers), missing_indices=missing, duplicate_indices=dup,
        decode_errors=decoder.errors, lost_packets=decoder.lost,
        imu_samples_sent=status.imu_samples, imu_samples_received=imu_received,
        fsync_marks_sent=status.fsync_marks, fsync_marks_received=fsync_received,
        tx_dropped=status.tx_dropped)
    if not rec.ok:
        logger.warning("Teensy reconciliation: %d/%d triggers received, %d missing, "
                       "%d bad frames, %d packets lost", rec.triggers_received,
                       rec.triggers_sent, len(missing), rec.decode_errors, rec.lost_packets)
    return rec
