"""Host codec for the Teensy frame-sync / IMU link (the single Python protocol table).

Wire format (see ``firmware/README.md``; C twin: ``firmware/core/protocol_defs.h``)::

    COBS( type u8 | seq u16 | t_us u64 | payload | crc16 u16 ) 0x00

All integers are little-endian; ``crc16`` is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF)
over ``type .. payload``, i.e. ``binascii.crc_hqx(data, 0xFFFF)``.  Each direction numbers
its packets 0, 1, ... wrapping at 65536; :class:`PacketDecoder` uses the numbers to count
lost packets.
"""

from __future__ import annotations

import binascii
import enum
import logging
import struct
from dataclasses import dataclass, field, fields
from typing import ClassVar, Union

logger = logging.getLogger(__name__)

PROTOCOL_VERSION = 1
HEADER = struct.Struct("<BHQ")  # type, seq, t_us
CRC = struct.Struct("<H")
HEADER_LEN = HEADER.size
CRC_LEN = CRC.size
SEQ_MODULO = 1 << 16


class ErrorCode(enum.IntEnum):
    """Status / error codes (C: ``kl_status.h``); also the ``code`` of :class:`Error`."""

    OK = 0
    SHORT = 1
    CRC = 2
    UNKNOWN_TYPE = 3
    BAD_LENGTH = 4
    COBS = 5
    OVERFLOW = 6
    BAD_ARG = 7
    BUSY = 8
    NOT_RUNNING = 9


class Direction(enum.Enum):
    """Which side sends a packet type."""

    H2D = "H2D"
    D2H = "D2H"


class State(enum.IntEnum):
    """``Status.state`` values."""

    IDLE = 0
    RUNNING = 1
    DONE = 2


class ProtocolError(ValueError):
    """A frame or packet that cannot be decoded; ``code`` says why."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code = code


# --------------------------------------------------------------------------- COBS
def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data`` (result contains no 0x00; the delimiter is not added).

    Parameters
    ----------
    data : bytes
        Any bytes.

    Returns
    -------
    bytes
        Encoded bytes, at most ``len(data) + len(data) // 254 + 1`` long.
    """
    out = bytearray([0])
    code_idx = 0
    code = 1
    for b in data:
        if code == 0xFF:
            out[code_idx] = code
            code_idx = len(out)
            out.append(0)
            code = 1
        if b == 0:
            out[code_idx] = code
            code_idx = len(out)
            out.append(0)
            code = 1
        else:
            out.append(b)
            code += 1
    out[code_idx] = code
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Decode one COBS frame (without its 0x00 delimiter).

    Parameters
    ----------
    data : bytes
        Encoded bytes.

    Returns
    -------
    bytes
        The original bytes.

    Raises
    ------
    ProtocolError
        ``COBS`` for empty input, a 0x00 inside, or a code running past the end.
    """
    if not data:
        raise ProtocolError(ErrorCode.COBS, "empty frame")
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        i += 1
        if code == 0:
            raise ProtocolError(ErrorCode.COBS, f"zero code byte at {i - 1}")
        end = i + code - 1
        if end > n:
            raise ProtocolError(ErrorCode.COBS, "code byte runs past the end")
        block = data[i:end]
        if 0 in block:
            raise ProtocolError(ErrorCode.COBS, "zero byte inside a frame")
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (``"123456789"`` -> 0x29B1)."""
    return binascii.crc_hqx(data, 0xFFFF)


# --------------------------------------------------------------------------- packets
@dataclass(frozen=True)
class Packet:
    """Common header; subclasses add payload fields in wire order.

    Attributes
    ----------
    seq : int
        Sequence number (u16) of the sending side.
    t_us : int
        Sender time in µs (u64; device: extended ``micros()``).
    """

    CODE: ClassVar[int]
    DIRECTION: ClassVar[Direction]
    PAYLOAD: ClassVar[struct.Struct]

    seq: int = 0
    t_us: int = 0

    def payload_values(self) -> tuple[object, ...]:
        """Payload field values in wire order."""
        return tuple(getattr(self, f.name) for f in fields(self)[2:])

    @classmethod
    def payload_names(cls) -> tuple[str, ...]:
        """Payload field names in wire order."""
        return tuple(f.name for f in fields(cls)[2:])  # type: ignore[arg-type]


@dataclass(frozen=True)
class Hello(Packet):
    """Host -> device: identify yourself (answered by :class:`HelloReply`)."""

    CODE: ClassVar[int] = 0x01
    DIRECTION: ClassVar[Direction] = Direction.H2D
    PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<")


@dataclass(frozen=True)
class Start(Packet):
    """Host -> device: start triggering.

    Attributes
    ----------
    rate_millihz : int
        Frame rate in mHz (200000 = 200 Hz).
    pulse_width_us : int
        Trigger pulse width, µs (less than the period).
    n_frames : int
        Frames to trigger; 0 = until :class:`Stop`.
    """

    CODE: ClassVar[int] = 0x02
    DIRECTION: ClassVar[Direction] = Direction.H2D
    PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<III")
    rate_millihz: int = 0
    pulse_width_us: int = 0
    n_frames: int = 0


@dataclass(frozen=True)
class Stop(Packet):
    """Host -> device: stop triggering (answered by :class:`Status`)."""

    CODE: ClassVar[int] = 0x03
    DIRECTION: ClassVar[Direction] = Direction.H2D
    PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<")


@dataclass(frozen=True)
class Ping(Packet):
    """Host -> device: clock probe; ``token`` comes back in :class:`Pong`."""

    CODE: ClassVar[int] = 0x04
    DIRECTION: ClassVar[Direction] = Direction.H2D
    PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<I")
    token: int = 0


@dataclass(frozen=True)
class GetStatus(Packet):
    """Host -> device: request a :class:`Status`."""

    CODE: ClassVar[int] = 0x05
    DIRECTION: ClassVar[Direction] = Direction.H2D
    PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<")


@dataclass(frozen=True)
class HelloReply(Packet):
    """Device -> host: protocol and firmware versions, board (0 host sim, 36, 40, 41)."""

    CODE: ClassVar[int] = 0x81
    DIRECTION: ClassVar[Direction] = Direction.D2H
    PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<HHB")
    protocol_version: int = PROTOCOL_VERSION
    firmware_version: int = 0
    board: int = 0


@dataclass(frozen=True)
class Pong(Packet):
    """Device -> host: echo of :class:`Ping`; header ``t_us`` is the device time."""

    CODE: ClassVar[int] = 0x84
    DIRECTION: ClassVar[Direction] = Direction.D2H
    PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<I")
    token: int = 0


@dataclass(frozen=True)
class Trigger(Packet):
    """Device -> host: one trigger pulse (``edge_us``: rising edge, device µs)."""

    CODE: ClassVar[int] = 0x85
    DIRECTION: ClassVar[Direction] = Direction.D2H
    PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<IQ")
    frame_index: int = 0
    edge_us: int = 0


@dataclass(frozen=True)
class Imu(Packet):
    """Device -> host: one MPU-9250 sample (``raw``: registers 0x3B..0x48 as read)."""

    CODE: ClassVar[int] = 0x86
    DIRECTION: ClassVar[Direction] = Direction.D2H
    PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<BB14s")
    imu_id: int = 0
    fsync: int = 0
    raw: bytes = field(default=bytes(14))


@dataclass(frozen=True)
class Status(Packet):
    """Device -> host: totals for end-of-run reconciliation."""

    CODE: ClassVar[int] = 0x87
    DIRECTION: ClassVar[Direction] = Direction.D2H
    PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<BIIIII")
    state: int = 0
    frames_requested: int = 0
    triggers_sent: int = 0
    imu_samples: int = 0
    fsync_marks: int = 0
    tx_dropped: int = 0


@dataclass(frozen=True)
class Error(Packet):
    """Device -> host: a request failed (``code``: :class:`ErrorCode`)."""

    CODE: ClassVar[int] = 0x8F
    DIRECTION: ClassVar[Direction] = Direction.D2H
    PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<HI")
    code: int = 0
    detail: int = 0


PACKET_CLASSES: tuple[type[Packet], ...] = (
    Hello, Start, Stop, Ping, GetStatus, HelloReply, Pong, Trigger, Imu, Status, Error,
)
#: Wire name (as in C / README) -> class.
PACKET_NAMES: dict[str, type[Packet]] = {
    "HELLO": Hello, "START": Start, "STOP": Stop, "PING": Ping, "GET_STATUS": GetStatus,
    "HELLO_REPLY": HelloReply, "PONG": Pong, "TRIGGER": Trigger, "IMU": Imu,
    "STATUS": Status, "ERROR": Error,
}
BY_CODE: dict[int, type[Packet]] = {cls.CODE: cls for cls in PACKET_CLASSES}
MAX_PAYLOAD = max(cls.PAYLOAD.size for cls in PACKET_CLASSES)
MAX_RAW_LEN = HEADER_LEN + MAX_PAYLOAD + CRC_LEN
MAX_FRAME_LEN = MAX_RAW_LEN + MAX_RAW_LEN // 254 + 1 + 1


def wire_name(cls: type[Packet]) -> str:
    """The C / README name of a packet class (``Trigger`` -> ``"TRIGGER"``)."""
    for name, c in PACKET_NAMES.items():
        if c is cls:
            return name
    raise KeyError(cls)


def pack(packet: Packet) -> bytes:
    """Serialise ``packet`` to raw bytes (header | payload | crc), not COBS-framed.

    Raises
    ------
    ProtocolError
        ``BAD_ARG`` when a field is out of range for its wire type.
    """
    try:
        body = HEADER.pack(packet.CODE, packet.seq, packet.t_us)
        body += packet.PAYLOAD.pack(*packet.payload_values())
    except struct.error as exc:
        raise ProtocolError(ErrorCode.BAD_ARG, f"{type(packet).__name__}: {exc}") from exc
    if isinstance(packet, Imu) and len(packet.raw) != 14:
        raise ProtocolError(ErrorCode.BAD_ARG, "Imu.raw must be 14 bytes")
    return body + CRC.pack(crc16(body))


def unpack(raw: bytes) -> Packet:
    """Validate and parse raw (un-COBSed) bytes.

    Raises
    ------
    ProtocolError
        ``SHORT``, ``CRC``, ``UNKNOWN_TYPE`` or ``BAD_LENGTH``, checked in that order (as C).
    """
    if len(raw) < HEADER_LEN + CRC_LEN:
        raise ProtocolError(ErrorCode.SHORT, f"{len(raw)} bytes")
    (want,) = CRC.unpack_from(raw, len(raw) - CRC_LEN)
    got = crc16(raw[:-CRC_LEN])
    if got != want:
        raise ProtocolError(ErrorCode.CRC, f"crc 0x{got:04x} != 0x{want:04x}")
    cls = BY_CODE.get(raw[0])
    if cls is None:
        raise ProtocolError(ErrorCode.UNKNOWN_TYPE, f"type 0x{raw[0]:02x}")
    if len(raw) != HEADER_LEN + cls.PAYLOAD.size + CRC_LEN:
        raise ProtocolError(ErrorCode.BAD_LENGTH,
                            f"{wire_name(cls)}: {len(raw)} bytes, want "
                            f"{HEADER_LEN + cls.PAYLOAD.size + CRC_LEN}")
    _, seq, t_us = HEADER.unpack_from(raw, 0)
    values = cls.PAYLOAD.unpack_from(raw, HEADER_LEN)
    return cls(seq, t_us, *values)


def encode(packet: Packet) -> bytes:
    """Wire bytes of ``packet``: COBS frame plus the 0x00 delimiter."""
    return cobs_encode(pack(packet)) + b"\x00"


def decode_frame(frame: bytes) -> Packet:
    """Decode one frame (a trailing 0x00 delimiter is allowed).

    Raises
    ------
    ProtocolError
        COBS or packet validation failure.
    """
    if frame.endswith(b"\x00"):
        frame = frame[:-1]
    if len(frame) > MAX_FRAME_LEN:
        raise ProtocolError(ErrorCode.OVERFLOW, f"frame of {len(frame)} bytes")
    return unpack(cobs_decode(frame))


# --------------------------------------------------------------------------- streaming
@dataclass(frozen=True)
class DecodeError:
    """One frame the decoder dropped.

    Attributes
    ----------
    code : ErrorCode
        Why.
    message : str
        Details.
    frame : bytes
        The offending bytes (without delimiter; truncated to ``MAX_FRAME_LEN``).
    """

    code: ErrorCode
    message: str
    frame: bytes


DecodedItem = Union[Packet, DecodeError]


class PacketDecoder:
    """Streaming decoder: feed arbitrary byte chunks, get packets and errors back.

    A corrupted frame yields one :class:`DecodeError`; decoding resumes after the next 0x00.
    Sequence numbers of consecutive good packets are compared: a forward jump of ``k > 1``
    adds ``k - 1`` to :attr:`lost` (packets lost to corruption count there as well as in
    :attr:`errors`); a duplicate or backwards jump (distance >= 32768) counts in
    :attr:`seq_resets` and restarts the expectation.

    Attributes
    ----------
    packets : int
        Good packets decoded.
    errors : int
        Frames dropped (any :class:`ErrorCode`).
    lost : int
        Sequence numbers missing between good packets.
    seq_gaps : int
        Number of gap events (each jump > 1).
    seq_resets : int
        Duplicate / backwards sequence numbers.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._overflow = False
        self._expected: int | None = None
        self.packets = 0
        self.errors = 0
        self.lost = 0
        self.seq_gaps = 0
        self.seq_resets = 0

    def feed(self, data: bytes) -> list[DecodedItem]:
        """Consume bytes; return the packets and errors completed by them, in order."""
        out: list[DecodedItem] = []
        for chunk_end in _split_keep(data):
            part, complete = chunk_end
            if len(self._buf) + len(part) > MAX_FRAME_LEN:
                self._overflow = True
                room = max(0, MAX_FRAME_LEN - len(self._buf))
                self._buf += part[:room]
            else:
                self._buf += part
            if complete:
                item = self._finish()
                if item is not None:
                    out.append(item)
        return out

    def _finish(self) -> DecodedItem | None:
        frame = bytes(self._buf)
        overflow = self._overflow
        self._buf.clear()
        self._overflow = False
        if overflow:
            return self._error(ProtocolError(ErrorCode.OVERFLOW, "frame too long"), frame)
        if not frame:
            return None
        try:
            packet = decode_frame(frame)
        except ProtocolError as exc:
            return self._error(exc, frame)
        self._track_seq(packet.seq)
        self.packets += 1
        return packet

    def _error(self, exc: ProtocolError, frame: bytes) -> DecodeError:
        self.errors += 1
        logger.debug("dropped frame: %s", exc)
        return DecodeError(exc.code, str(exc), frame)

    def _track_seq(self, seq: int) -> None:
        if self._expected is not None and seq != self._expected:
            jump = (seq - self._expected) % SEQ_MODULO
            if jump < SEQ_MODULO // 2:
                self.lost += jump
                self.seq_gaps += 1
                logger.warning("sequence gap: expected %d, got %d (%d lost)",
                               self._expected, seq, jump)
            else:
                self.seq_resets += 1
                logger.warning("sequence went back: expected %d, got %d", self._expected, seq)
        self._expected = (seq + 1) % SEQ_MODULO


def _split_keep(data: bytes) -> list[tuple[bytes, bool]]:
    """Split on 0x00 into (part, ends_with_delimiter) pairs."""
    parts = bytes(data).split(b"\x00")
    return [(p, True) for p in parts[:-1]] + ([(parts[-1], False)] if parts[-1] else [])


class SeqCounter:
    """Sequence numbers for packets this side sends (0, 1, ..., wrapping at 65536)."""

    def __init__(self, start: int = 0) -> None:
        self._next = start % SEQ_MODULO

    def take(self) -> int:
        """Return the next sequence number."""
        value = self._next
        self._next = (value + 1) % SEQ_MODULO
        return value
