"""Teensy sketch (firmware/teensy/kinelab_sync) without PJRC's core: builds and runs.

The sketch is compiled as C++ with the portable core against a minimal Arduino/Teensy stand-in
(firmware/tests/arduino_stub) and driven by a host harness: USB serial bytes in, a fake µs
clock that fires the IntervalTimer callbacks at their due times, a fake MPU-9250 on SPI with
FSYNC latched from trigger pin 2.  The device's output is decoded with acq/teensy_protocol.py.
The MCU builds (Cortex-M7 for Teensy 4.x, Cortex-M4F for 3.6) are compile checks.
"""

from __future__ import annotations

import itertools
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from acq import teensy_protocol as tp

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"
HARNESS = FIRMWARE / "build" / "host" / "sketch_harness"
SIM_HARNESS = FIRMWARE / "build" / "host" / "sim_harness"  # sim/device.c, same commands
WRAP = 1 << 32

needs_host = pytest.mark.skipif(
    shutil.which("make") is None or shutil.which("g++") is None
    or (shutil.which("cc") is None and shutil.which("gcc") is None),
    reason="make, g++ and a C compiler are needed to build the sketch for the host",
)


@pytest.fixture(scope="module")
def harness() -> Path:
    proc = subprocess.run(["make", "-C", str(FIRMWARE), "sketch-host"], check=False,
                          capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return HARNESS


@dataclass
class Run:
    batches: list[list[tp.Packet]] = field(default_factory=list)  # one per "flush"
    errors: int = 0
    lost: int = 0
    pins: dict[int, dict[str, int]] = field(default_factory=dict)
    mpu: dict[str, int] = field(default_factory=dict)

    def all(self, cls: type[tp.Packet] | None = None) -> list[tp.Packet]:
        out = [p for b in self.batches for p in b]
        return out if cls is None else [p for p in out if isinstance(p, cls)]


def rx(packet: tp.Packet) -> str:
    return "rx " + tp.encode(packet).hex()


def run(harness: Path, cmds: list[str], *args: str) -> Run:
    proc = subprocess.run([str(harness), *args], check=False, input="\n".join(cmds) + "\n", capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    dec = tp.PacketDecoder()
    res = Run()
    for line in proc.stdout.splitlines():
        if line.startswith("tx"):
            items = dec.feed(bytes.fromhex(line[2:].strip()))
            res.batches.append([x for x in items if isinstance(x, tp.Packet)])
        elif line.startswith("pin "):
            f = line.split()
            res.pins[int(f[1])] = {f[i]: int(f[i + 1]) for i in range(2, len(f), 2)}
        elif line.startswith("mpu "):
            f = line.split()
            res.mpu = {f[i]: int(f[i + 1], 0) for i in range(1, len(f), 2)}
    res.errors, res.lost = dec.errors, dec.lost
    return res


def boot(clock: int = 1_000_000) -> list[str]:
    return [f"clock {clock}", "setup", "run 1000", "flush"]


@needs_host
def test_silent_until_asked_and_hello(harness: Path) -> None:
    r = run(harness, boot() + [rx(tp.Hello(seq=0)), "run 20", "flush", "pins"])
    assert r.batches[0] == []  # speaks only when asked
    (reply,) = r.batches[1]
    assert isinstance(reply, tp.HelloReply)
    assert reply.protocol_version == tp.PROTOCOL_VERSION and reply.firmware_version == 1
    assert reply.board == 0  # host build (a Teensy build reports 36 / 40 / 41)
    assert reply.seq == 0
    # the core's MPU-9250 driver ran over the SPI shim: EXT_SYNC_SET = 1, clock auto, SPI only
    assert r.mpu["config"] & 0x38 == 0x08 and r.mpu["pwr1"] == 0x01
    assert r.mpu["user_ctrl"] & 0x10 and r.mpu["bad_speed"] == 0
    assert r.pins[2]["mode"] == 1 and r.pins[2]["level"] == 0 and r.pins[2]["rises"] == 0


@needs_host
def test_triggers_exact_spacing_status_totals_across_micros_wrap(harness: Path) -> None:
    n, period, pulse = 20, 5000, 1000
    cmds = boot(clock=WRAP - 150_000) + [
        rx(tp.Hello(seq=0)), "run 10",
        rx(tp.Start(seq=1, rate_millihz=200_000, pulse_width_us=pulse, n_frames=n)),
        f"run {(n + 2) * period}", "flush",
        rx(tp.GetStatus(seq=2)), "run 5", "flush", "pins",
    ]
    r = run(harness, cmds)
    assert r.errors == 0 and r.lost == 0  # contiguous seq, no bad frames
    trig = r.all(tp.Trigger)
    assert [t.frame_index for t in trig] == list(range(n))
    edges = [t.edge_us for t in trig]
    assert all(b - a == period for a, b in itertools.pairwise(edges))  # exact spacing
    assert edges[0] < WRAP < edges[-1]  # the 32-bit micros() wrapped mid-run: extended
    assert all(t.t_us == t.edge_us for t in trig)  # header t_us = edge time, as the simulator
    imu = r.all(tp.Imu)
    (status,) = r.batches[-1]
    assert isinstance(status, tp.Status)
    assert status.state == tp.State.DONE
    assert (status.frames_requested, status.triggers_sent) == (n, n)
    assert status.imu_samples == len(imu) == r.mpu["reads"]
    assert status.fsync_marks == sum(p.fsync for p in imu) == n == r.mpu["fsync_reported"]
    assert status.tx_dropped == 0
    assert len(imu) >= (n - 1) * period // 1000  # 1 kHz polling while running
    for p in imu:  # fsync byte = TEMP_OUT_L bit 0 of the raw registers
        assert p.imu_id == 0 and p.fsync == p.raw[7] & 1
    # each FSYNC mark is the first sample after a rising edge
    marks = [p.t_us for p in imu if p.fsync]
    assert all(e <= m < e + 1000 + 1 for e, m in zip(edges, marks))
    for pin in (2, 3):
        assert r.pins[pin]["rises"] == n and r.pins[pin]["level"] == 0
        assert r.pins[pin]["width_min"] == r.pins[pin]["width_max"] == pulse


@needs_host
def test_fractional_period_has_no_drift(harness: Path) -> None:
    n = 30  # 300 Hz: 3333.33 µs
    r = run(harness, boot() + [
        rx(tp.Start(seq=0, rate_millihz=300_000, pulse_width_us=500, n_frames=n)),
        "run 110000", "flush"])
    edges = [t.edge_us for t in r.all(tp.Trigger)]
    assert len(edges) == n
    assert {b - a for a, b in itertools.pairwise(edges)} <= {3333, 3334}
    # edges are measured micros() (whole µs) of a float-period timer: within 1 µs of nominal
    assert all(abs((e - edges[0]) - k * 1e6 / 300) <= 1.0 for k, e in enumerate(edges))


@needs_host
def test_errors_busy_stop_ping_like_simulator(harness: Path) -> None:
    bad_crc = bytearray(tp.pack(tp.Ping(seq=9, token=1)))
    bad_crc[5] ^= 0x01
    r = run(harness, boot() + [
        rx(tp.Stop(seq=0)), "run 5", "flush",                                       # 1
        rx(tp.Start(seq=1, rate_millihz=0, pulse_width_us=10, n_frames=1)),
        rx(tp.Start(seq=2, rate_millihz=10_000_001, pulse_width_us=10, n_frames=1)),
        rx(tp.Start(seq=3, rate_millihz=1_000_000, pulse_width_us=1000, n_frames=1)),
        "run 5", "flush",                                                          # 2
        # 400 Hz: the 1 kHz IMU polling sees every FSYNC pulse as its own 0 -> 1 edge
        rx(tp.Start(seq=4, rate_millihz=400_000, pulse_width_us=1500, n_frames=0)),
        "run 25500", "flush",                                                      # 3
        rx(tp.Start(seq=5, rate_millihz=1_000_000, pulse_width_us=100, n_frames=0)),
        rx(tp.Ping(seq=6, token=0xDEADBEEF)),
        "rx " + (tp.cobs_encode(bytes(bad_crc)) + b"\x00").hex(),
        rx(tp.HelloReply(seq=7)),
        "run 5", "flush",                                                          # 4
        "run 800", rx(tp.Stop(seq=8)), "run 5", "flush",  # 5: STOP while pulse 10 is high
        "run 5000", "flush", "pins",                                               # 6
        rx(tp.Stop(seq=9)), "run 5", "flush",                                      # 7
    ])
    b = r.batches
    assert len(b[0]) == 0
    (e,) = b[1]
    assert isinstance(e, tp.Error) and e.code == tp.ErrorCode.NOT_RUNNING and e.detail == 0x03
    assert [(x.code, x.detail) for x in b[2]] == [(tp.ErrorCode.BAD_ARG, 0x02)] * 3  # type: ignore[attr-defined]
    assert len([x for x in b[3] if isinstance(x, tp.Trigger)]) == 10
    busy, pong, crc, unknown = [x for x in b[4] if not isinstance(x, (tp.Trigger, tp.Imu))]
    assert isinstance(busy, tp.Error) and (busy.code, busy.detail) == (tp.ErrorCode.BUSY, 0x02)
    assert isinstance(pong, tp.Pong) and pong.token == 0xDEADBEEF
    assert isinstance(crc, tp.Error) and (crc.code, crc.detail) == (tp.ErrorCode.CRC, 0)
    assert isinstance(unknown, tp.Error) and unknown.code == tp.ErrorCode.UNKNOWN_TYPE
    assert unknown.detail == 0x81
    status = b[5][-1]
    assert isinstance(status, tp.Status) and status.state == tp.State.DONE
    trig = r.all(tp.Trigger)
    assert status.frames_requested == 0 and status.triggers_sent == len(trig) == 10
    assert [t.frame_index for t in trig] == list(range(len(trig)))
    assert status.imu_samples == len(r.all(tp.Imu)) and status.fsync_marks == len(trig)
    assert b[6] == []  # stopped: nothing more
    assert r.pins[2]["rises"] == len(trig) and r.pins[2]["level"] == 0
    assert r.pins[2]["width_min"] == r.pins[2]["width_max"] == 1500  # the last pulse fell on time
    (again,) = b[7]  # STOP when done: STATUS again (not an error), as device.c
    assert isinstance(again, tp.Status) and again.triggers_sent == len(trig)
    assert r.errors == 0 and r.lost == 0


@needs_host
def test_tx_dropped_when_usb_has_no_room(harness: Path) -> None:
    n = 10
    r = run(harness, boot() + [
        rx(tp.Start(seq=0, rate_millihz=500_000, pulse_width_us=100, n_frames=n)),
        "run 4500", "room 0", "run 10000", "room 4096", "run 10000", "flush",
        rx(tp.GetStatus(seq=1)), "run 5", "flush", "pins"])
    (status,) = r.batches[-1]
    assert isinstance(status, tp.Status) and status.triggers_sent == n
    assert r.pins[2]["rises"] == n  # the cameras were triggered regardless
    got = r.all(tp.Trigger)
    assert 0 < len(got) < n and status.tx_dropped > 0
    # every dropped packet took a sequence number: the host counts exactly the loss
    assert r.lost == status.tx_dropped
    assert status.imu_samples - len(r.all(tp.Imu)) + n - len(got) == status.tx_dropped


def replies(r: Run) -> list[tuple[object, ...]]:
    """Request replies without seq / t_us (and without the IMU totals, which differ)."""
    out: list[tuple[object, ...]] = []
    for p in r.all():
        if isinstance(p, (tp.Trigger, tp.Imu)):
            continue
        vals = dict(zip(p.payload_names(), p.payload_values()))
        if isinstance(p, tp.Status):
            vals.pop("imu_samples")
            vals.pop("fsync_marks")
        out.append((type(p).__name__, *vals.items()))
    return out


@needs_host
def test_same_replies_as_the_simulator(harness: Path) -> None:
    bad_crc = bytearray(tp.pack(tp.Ping(seq=9, token=1)))
    bad_crc[3] ^= 0x40
    n = 6
    script = boot() + [
        rx(tp.Hello(seq=0)), rx(tp.Ping(seq=1, token=77)), rx(tp.Stop(seq=2)),
        rx(tp.GetStatus(seq=3)),
        rx(tp.Start(seq=4, rate_millihz=0, pulse_width_us=1, n_frames=1)),
        rx(tp.Start(seq=5, rate_millihz=1000, pulse_width_us=1_000_000, n_frames=1)),
        rx(tp.Start(seq=6, rate_millihz=200_000, pulse_width_us=1000, n_frames=n)),
        "run 100",
        rx(tp.Start(seq=7, rate_millihz=200_000, pulse_width_us=1000, n_frames=n)),
        "rx " + (tp.cobs_encode(bytes(bad_crc)) + b"\x00").hex(),
        "rx " + (tp.cobs_encode(tp.pack(tp.Ping(seq=8))[:10]) + b"\x00").hex(),  # SHORT
        "rx " + ("ff" * 60) + "00",  # OVERFLOW
        rx(tp.Status(seq=9)), "run 2000", rx(tp.GetStatus(seq=10)),
        f"run {(n + 2) * 5000}", "flush",
        rx(tp.GetStatus(seq=11)), rx(tp.Stop(seq=12)), rx(tp.Stop(seq=13)),
        rx(tp.Start(seq=14, rate_millihz=200_000, pulse_width_us=1000, n_frames=2)),
        "run 100", rx(tp.Stop(seq=15)), "run 10", "flush",
    ]
    sketch, sim = run(harness, script), run(SIM_HARNESS, script, "0")
    assert replies(sketch) == replies(sim)
    E = tp.ErrorCode
    assert [x[:2] for x in replies(sim)] == [
        ("HelloReply", ("protocol_version", tp.PROTOCOL_VERSION)), ("Pong", ("token", 77)),
        ("Error", ("code", E.NOT_RUNNING)), ("Status", ("state", tp.State.IDLE)),
        ("Error", ("code", E.BAD_ARG)), ("Error", ("code", E.BAD_ARG)),
        ("Error", ("code", E.BUSY)), ("Error", ("code", E.CRC)), ("Error", ("code", E.SHORT)),
        ("Error", ("code", E.OVERFLOW)), ("Error", ("code", E.UNKNOWN_TYPE)),
        ("Status", ("state", tp.State.RUNNING)),
    ] + [("Status", ("state", tp.State.DONE))] * 4
    for r in (sketch, sim):
        assert [t.frame_index for t in r.all(tp.Trigger)] == list(range(n))
        edges = [t.edge_us for t in r.all(tp.Trigger)]
        assert {b - a for a, b in itertools.pairwise(edges)} == {5000}
        assert r.errors == 0 and r.lost == 0


@pytest.mark.skipif(shutil.which("arm-none-eabi-g++") is None
                    or shutil.which("arm-none-eabi-gcc") is None,
                    reason="arm-none-eabi-g++/gcc not installed (Debian: gcc-arm-none-eabi, "
                           "libstdc++-arm-none-eabi-newlib)")
@pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")
def test_sketch_compiles_for_teensy_mcus() -> None:
    proc = subprocess.run(["make", "-B", "-C", str(FIRMWARE), "sketch-arm"], check=False,
                          capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "SKETCH ARM OK" in proc.stdout
    for board in ("t41", "t40", "t36"):
        assert (FIRMWARE / "build" / "arm" / f"kinelab_sync_{board}.o").is_file()
    assert re.search(r"-mcpu=cortex-m7 -mthumb -mfloat-abi=hard -mfpu=fpv5-d16", proc.stdout)


@needs_host
def test_sketch_dist_folder_is_self_contained() -> None:
    proc = subprocess.run(["make", "-C", str(FIRMWARE), "sketch-dist"], check=False,
                          capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "SKETCH DIST OK" in proc.stdout
    dist = FIRMWARE / "build" / "sketch" / "kinelab_sync"
    names = {p.name for p in dist.iterdir()}
    core = {p.name for p in (FIRMWARE / "core").iterdir() if p.suffix in (".c", ".h")}
    assert names == core | {"kinelab_sync.ino"}
