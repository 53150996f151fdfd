"""Portable firmware core: C unit tests, and Python <-> C agreement through packet_tool."""

from __future__ import annotations

import json
import random
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from acq import teensy_protocol as tp

ROOT = Path(__file__).resolve().parents[2]
FIRMWARE = ROOT / "firmware"
TOOL = FIRMWARE / "build" / "host" / "packet_tool"
TEST_BIN = FIRMWARE / "build" / "host" / "test_core"

pytestmark = pytest.mark.skipif(
    shutil.which("make") is None or (shutil.which("cc") is None and shutil.which("gcc") is None),
    reason="make and a C compiler (cc/gcc) are needed to build firmware/",
)


@pytest.fixture(scope="module")
def built() -> subprocess.CompletedProcess[str]:
    """Build and run ``make -C firmware test`` once for the module."""
    proc = subprocess.run(["make", "-C", str(FIRMWARE), "test"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def run_tool(*args: str, stdin: str | None = None) -> str:
    proc = subprocess.run([str(TOOL), *args], input=stdin, capture_output=True, text=True,
                          timeout=30)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def c_decode(frames: list[bytes]) -> list[dict[str, object]]:
    out = run_tool("decode", stdin="".join(f.hex() + "\n" for f in frames))
    return [json.loads(line) for line in out.splitlines()]


def c_encode(packet: tp.Packet) -> bytes:
    args = [tp.wire_name(type(packet)), str(packet.seq), str(packet.t_us)]
    for name, value in zip(packet.payload_names(), packet.payload_values()):
        args.append(f"{name}={value.hex() if isinstance(value, bytes) else value}")
    return bytes.fromhex(run_tool("encode", *args).strip())


def sample_packets(rng: random.Random) -> list[tp.Packet]:
    """One packet per type with random, full-range field values."""
    out: list[tp.Packet] = []
    for cls in tp.PACKET_CLASSES:
        kwargs: dict[str, object] = {}
        fmt = cls.PAYLOAD.format.lstrip("<")
        codes = re.findall(r"\d*[A-Za-z]", fmt)
        for name, code in zip(cls.payload_names(), codes):
            if code.endswith("s"):
                kwargs[name] = bytes(rng.randrange(256) for _ in range(int(code[:-1])))
            else:
                bits = 8 * {"B": 1, "H": 2, "I": 4, "Q": 8}[code]
                kwargs[name] = rng.choice([0, (1 << bits) - 1, rng.randrange(1 << bits)])
        out.append(cls(seq=rng.randrange(1 << 16), t_us=rng.randrange(1 << 64), **kwargs))
    return out


def as_fields(packet: tp.Packet) -> dict[str, object]:
    d: dict[str, object] = {"type": tp.wire_name(type(packet)), "type_code": packet.CODE,
                            "seq": packet.seq, "t_us": packet.t_us}
    for name, value in zip(packet.payload_names(), packet.payload_values()):
        d[name] = value.hex() if isinstance(value, bytes) else value
    return d


def test_c_unit_tests(built: subprocess.CompletedProcess[str]) -> None:
    proc = subprocess.run([str(TEST_BIN)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    m = re.search(r"^test_core: (\d+) checks, (\d+) failed$", proc.stdout, re.M)
    assert m is not None, proc.stdout
    assert int(m.group(1)) > 300 and m.group(2) == "0"
    assert "test_core: " in built.stdout


def test_tables_agree_c_python_readme(built: subprocess.CompletedProcess[str]) -> None:
    desc = json.loads(run_tool("describe"))
    assert desc["protocol_version"] == tp.PROTOCOL_VERSION
    assert desc["header_len"] == tp.HEADER_LEN and desc["crc_len"] == tp.CRC_LEN
    assert desc["max_payload"] == tp.MAX_PAYLOAD and desc["max_frame_len"] == tp.MAX_FRAME_LEN
    c_table = {(p["name"], p["code"], p["direction"], p["payload_len"]) for p in desc["packets"]}
    py_table = {(tp.wire_name(c), c.CODE, c.DIRECTION.value, c.PAYLOAD.size)
                for c in tp.PACKET_CLASSES}
    assert c_table == py_table
    assert desc["errors"] == {e.name: e.value for e in tp.ErrorCode}

    readme = (FIRMWARE / "README.md").read_text()
    block = readme.split("<!-- packet-table")[1].split("<!-- /packet-table")[0]
    rows = re.findall(r"^\| ([A-Z_]+) \| 0x([0-9A-F]{2}) \| (H2D|D2H) \| (\d+) \|", block, re.M)
    assert {(n, int(c, 16), d, int(ln)) for n, c, d, ln in rows} == py_table
    block = readme.split("<!-- error-table")[1].split("<!-- /error-table")[0]
    rows = re.findall(r"^\| ([A-Z_]+) \| (\d+) \|", block, re.M)
    assert {n: int(c) for n, c in rows} == desc["errors"]
    assert f"## Protocol (version {tp.PROTOCOL_VERSION})" in readme


def test_python_encode_c_decode_every_type(built: subprocess.CompletedProcess[str]) -> None:
    rng = random.Random(1)
    packets = [p for _ in range(5) for p in sample_packets(rng)]
    decoded = c_decode([tp.encode(p) for p in packets])
    assert len(decoded) == len(packets)
    for packet, got in zip(packets, decoded):
        assert got.pop("ok") is True
        assert got == as_fields(packet)


def test_c_encode_python_decode_every_type(built: subprocess.CompletedProcess[str]) -> None:
    rng = random.Random(2)
    for packet in sample_packets(rng):
        wire = c_encode(packet)
        assert wire == tp.encode(packet)  # byte-identical
        assert tp.decode_frame(wire) == packet


def test_known_answers() -> None:
    assert tp.crc16(b"123456789") == 0x29B1
    assert tp.cobs_encode(b"\x11\x22\x00\x33") == bytes.fromhex("0311220233")
    assert tp.cobs_encode(bytes(range(1, 255))) == b"\xff" + bytes(range(1, 255))
    assert tp.cobs_encode(bytes(range(1, 256))) == b"\xff" + bytes(range(1, 255)) + b"\x02\xff"
    for n in (0, 1, 253, 254, 255, 600):
        data = bytes(random.Random(n).choice([0, 1, 7, 255]) for _ in range(n))
        assert tp.cobs_decode(tp.cobs_encode(data)) == data


def test_validation_errors_match_c(built: subprocess.CompletedProcess[str]) -> None:
    good = tp.pack(tp.Ping(seq=1, t_us=2, token=3))
    flipped = bytearray(good)
    flipped[4] ^= 0x10
    unknown = bytearray(good)
    unknown[0] = 0x42
    unknown[-2:] = tp.CRC.pack(tp.crc16(bytes(unknown[:-2])))
    long_ = bytearray(good[:-2] + b"\x00")
    long_ += tp.CRC.pack(tp.crc16(bytes(long_)))
    cases = {
        "SHORT": good[:12], "CRC": bytes(flipped), "UNKNOWN_TYPE": bytes(unknown),
        "BAD_LENGTH": bytes(long_),
    }
    frames = [tp.cobs_encode(raw) + b"\x00" for raw in cases.values()] + [b"\x05\x11\x00"]
    c_results = c_decode(frames)
    for (name, raw), c in zip(cases.items(), c_results):
        with pytest.raises(tp.ProtocolError) as err:
            tp.unpack(raw)
        assert err.value.code.name == name == c["error"]
    assert c_results[-1]["error"] == "COBS"
    with pytest.raises(tp.ProtocolError, match="COBS"):
        tp.decode_frame(b"\x05\x11\x00")


def test_stream_counts_corruption_and_loss_exactly() -> None:
    rng = random.Random(3)
    n = 3000
    packets = [tp.Trigger(seq=i % 65536, t_us=i * 2000, frame_index=i, edge_us=i * 2000)
               if i % 3 else tp.Imu(seq=i % 65536, t_us=i, imu_id=0, fsync=i % 2,
                                    raw=bytes(rng.randrange(256) for _ in range(14)))
               for i in range(n)]
    dropped = set(rng.sample(range(1, n - 1), 40))
    corrupt = set(rng.sample(sorted(set(range(1, n - 1)) - dropped), 25))
    stream = bytearray(b"\x00\x00")  # leading delimiters are harmless
    for i, p in enumerate(packets):
        if i in dropped:
            continue
        frame = bytearray(tp.encode(p))
        if i in corrupt:
            pos = rng.randrange(len(frame) - 1)
            frame[pos] = (frame[pos] + 1 + rng.randrange(254)) % 256 or 1  # never 0x00
        stream += frame
    dec = tp.PacketDecoder()
    items: list[tp.DecodedItem] = []
    for start in range(0, len(stream), 37):  # chunk boundaries inside frames
        items += dec.feed(bytes(stream[start:start + 37]))
    good = [x for x in items if isinstance(x, tp.Packet)]
    errs = [x for x in items if isinstance(x, tp.DecodeError)]
    assert dec.errors == len(errs) == len(corrupt)
    assert dec.packets == len(good) == n - len(dropped) - len(corrupt)
    assert good == [p for i, p in enumerate(packets) if i not in dropped | corrupt]
    assert dec.lost == len(dropped) + len(corrupt)
    assert dec.seq_resets == 0


def test_stream_resync_after_garbage_and_seq_wrap() -> None:
    dec = tp.PacketDecoder()
    seqs = [65534, 65535, 0, 1]
    wire = b"".join(tp.encode(tp.Ping(seq=s, token=s)) for s in seqs)
    items = dec.feed(b"\xff" * 100 + b"\x00" + wire[:5])  # overlong garbage, then partial
    items += dec.feed(wire[5:] + tp.encode(tp.Ping(seq=3)))
    assert isinstance(items[0], tp.DecodeError) and items[0].code is tp.ErrorCode.OVERFLOW
    assert [p.seq for p in items[1:]] == seqs + [3]  # type: ignore[union-attr]
    assert dec.lost == 1 and dec.seq_gaps == 1 and dec.errors == 1
    dec.feed(tp.encode(tp.Ping(seq=3)))
    assert dec.seq_resets == 1


def test_encode_rejects_out_of_range() -> None:
    with pytest.raises(tp.ProtocolError, match="BAD_ARG"):
        tp.encode(tp.Ping(token=1 << 32))
    with pytest.raises(tp.ProtocolError, match="BAD_ARG"):
        tp.encode(tp.Imu(raw=b"\x00" * 3))
