"""The pseudo-terminal Teensy simulator (firmware/sim) driven through acq/teensy_link.py."""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from acq import teensy_link as tl
from acq import teensy_protocol as tp
from lab.errors import HardwareError, InputDataError

serial = pytest.importorskip("serial", reason="pyserial is needed for the Teensy link")

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"
SIM = FIRMWARE / "build" / "host" / "kl_pty_sim"

pytestmark = [
    pytest.mark.skipif(shutil.which("make") is None
                       or (shutil.which("cc") is None and shutil.which("gcc") is None),
                       reason="make and a C compiler (cc/gcc) are needed to build firmware/"),
    pytest.mark.skipif(not hasattr(os, "openpty") or not Path("/dev/ptmx").exists(),
                       reason="pseudo-terminals (/dev/ptmx, os.openpty) are not available"),
]


@pytest.fixture(scope="module")
def sim_binary() -> Path:
    """Build ``make -C firmware sim`` once for the module."""
    proc = subprocess.run(["make", "-C", str(FIRMWARE), "sim"], capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert SIM.is_file()
    return SIM


class Simulator:
    """One simulator subprocess; only its own pid is ever signalled."""

    def __init__(self, binary: Path, *args: str) -> None:
        self.proc = subprocess.Popen([str(binary), *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        self.port = self.proc.stdout.readline().strip()
        assert self.port.startswith("/dev/"), self.port

    def terminate(self) -> int:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=5)
        assert self.proc.stdout is not None and self.proc.stderr is not None
        self.proc.stdout.close()
        self.proc.stderr.close()
        return self.proc.returncode


@pytest.fixture
def start_sim(sim_binary: Path) -> Iterator[object]:
    sims: list[Simulator] = []

    def _start(*args: str) -> Simulator:
        sim = Simulator(sim_binary, *args)
        sims.append(sim)
        return sim

    yield _start
    for sim in sims:
        sim.terminate()


def run_and_stop(link: tl.TeensyLink, rate_hz: float, n: int) -> tuple[tp.Status,
                                                                        tl.Reconciliation]:
    link.start(rate_hz, 100, n)
    link.wait_for_run(timeout=n / rate_hz + 5)
    status = link.stop()
    return status, link.reconcile(status)


def test_hello_ping_and_sigterm(start_sim) -> None:  # type: ignore[no-untyped-def]
    sim = start_sim()
    with tl.TeensyLink.open(sim.port) as link:
        reply = link.hello()
        assert reply.protocol_version == tp.PROTOCOL_VERSION
        assert reply.board == 0
        assert link.ping(0xDEADBEEF).token == 0xDEADBEEF
        idle = link.get_status()
        assert idle.state == tp.State.IDLE and idle.triggers_sent == 0
        with pytest.raises(HardwareError, match="NOT_RUNNING"):
            link.stop()
        with pytest.raises(InputDataError):
            link.start(500, 5000, 10)  # pulse >= period
    assert sim.terminate() == 0


def test_2000_triggers_at_500hz_exact(start_sim) -> None:  # type: ignore[no-untyped-def]
    sim = start_sim()
    # the subject is exactness, not the stall guard (tested below): a CI machine that pauses
    # both processes for 0.5 s (seen once, 1577 of 2000 triggers in) must not end the run
    with tl.TeensyLink.open(sim.port, min_stall_s=2.0) as link:
        link.hello()
        status, rec = run_and_stop(link, 500, 2000)
    assert status.state == tp.State.DONE
    assert status.frames_requested == status.triggers_sent == 2000
    trig = link.triggers
    assert [t.frame_index for t in trig] == list(range(2000))
    gaps = {b.edge_us - a.edge_us for a, b in itertools.pairwise(trig)}
    assert gaps == {2000}
    assert rec.ok, rec
    assert rec.triggers_received == 2000 and rec.missing_indices == []
    assert rec.imu_samples_sent == rec.imu_samples_received == 4000  # --imu-multiple 2
    assert rec.fsync_marks_sent == rec.fsync_marks_received == 2000
    assert link.decoder.errors == 0 and link.decoder.lost == 0


def test_drop_every_97_detected_exactly(start_sim) -> None:  # type: ignore[no-untyped-def]
    sim = start_sim("--drop-every", "97", "--imu-multiple", "0")
    with tl.TeensyLink.open(sim.port) as link:
        link.hello()
        status, rec = run_and_stop(link, 1000, 1000)
    assert status.triggers_sent == 1000  # dropped ones still count as sent
    expected = [k for k in range(1000) if (k + 1) % 97 == 0]
    assert rec.missing_indices == expected
    assert rec.triggers_received == 1000 - len(expected)
    assert rec.decode_errors == 0 and rec.lost_packets == len(expected)
    assert not rec.ok


def test_corrupt_every_50_counted_exactly(start_sim) -> None:  # type: ignore[no-untyped-def]
    sim = start_sim("--corrupt-every", "50")
    with tl.TeensyLink.open(sim.port) as link:
        link.hello()
        status, rec = run_and_stop(link, 1000, 500)
    # The device numbers every frame it sends: STATUS is frame number status.seq + 1.
    transmitted = status.seq + 1
    corrupted = transmitted // 50
    assert corrupted > 0
    assert rec.decode_errors == link.decoder.errors == corrupted
    assert link.decoder.lost == corrupted
    assert rec.triggers_received + rec.imu_samples_received + 2 == transmitted - corrupted


def test_stall_raises_hardware_error(start_sim) -> None:  # type: ignore[no-untyped-def]
    sim = start_sim("--stall-after", "100")
    with tl.TeensyLink.open(sim.port) as link:
        link.hello()
        link.start(500, 100, 2000)
        t0 = time.monotonic()
        with pytest.raises(HardwareError, match="stalled"):
            link.wait_for_run(timeout=10)
        elapsed = time.monotonic() - t0
    assert elapsed < 0.2 + 1.5, elapsed  # 100 frames, then the 0.25 s stall limit


def test_port_that_does_not_answer() -> None:
    master, slave = os.openpty()
    try:
        port = os.ttyname(slave)
        with tl.TeensyLink.open(port) as link:
            t0 = time.monotonic()
            with pytest.raises(HardwareError, match="not a kinelab Teensy") as info:
                link.hello(timeout=0.3)
            assert port in str(info.value)
            assert time.monotonic() - t0 < 2.0
    finally:
        os.close(master)
        os.close(slave)


def test_find_teensy_ports_filters_usb_ids(monkeypatch: pytest.MonkeyPatch) -> None:
    from serial.tools import list_ports

    class Info:
        def __init__(self, device: str, vid: int | None, pid: int | None) -> None:
            self.device, self.vid, self.pid = device, vid, pid

    fake = [Info("/dev/ttyACM1", 0x16C0, 0x0483), Info("/dev/ttyACM0", 0x16C0, 0x0478),
            Info("/dev/ttyUSB0", 0x0403, 0x6001), Info("/dev/ttyS0", None, None)]
    monkeypatch.setattr(list_ports, "comports", lambda: fake)
    assert tl.find_teensy_ports() == ["/dev/ttyACM1"]


class _FakeSerial:
    """Answers every write with a canned byte string (no pty needed)."""

    def __init__(self, reply: bytes) -> None:
        self._reply = reply
        self._buf = b""
        self.port = "/dev/fake0"

    @property
    def in_waiting(self) -> int:
        return len(self._buf)

    def write(self, data: bytes) -> int:
        self._buf += self._reply
        return len(data)

    def flush(self) -> None:
        pass

    def read(self, n: int) -> bytes:
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def close(self) -> None:
        pass


def test_hello_version_mismatch_names_port_and_versions() -> None:
    reply = tp.encode(tp.HelloReply(0, 0, protocol_version=tp.PROTOCOL_VERSION + 1,
                                    firmware_version=3, board=41))
    link = tl.TeensyLink(_FakeSerial(reply), "/dev/fake0")
    with pytest.raises(HardwareError) as info:
        link.hello(timeout=0.5)
    msg = str(info.value)
    assert "/dev/fake0" in msg
    assert f"version {tp.PROTOCOL_VERSION + 1}" in msg and f"version {tp.PROTOCOL_VERSION}" in msg


class _VanishingSerial(_FakeSerial):
    """Delivers one packet, then fails as a pty whose other end is gone (EIO on ioctl)."""

    def __init__(self, reply: bytes) -> None:
        super().__init__(reply)
        self._buf = reply

    @property
    def in_waiting(self) -> int:
        if not self._buf:
            raise OSError(5, "Input/output error")
        return len(self._buf)


def test_a_board_that_vanishes_after_a_packet_is_a_hardware_error() -> None:
    """The input-queue query after a packet fails: a HardwareError naming the port, never a bare OSError."""
    packet = tp.encode(tp.HelloReply(0, 0, protocol_version=tp.PROTOCOL_VERSION, firmware_version=3, board=41))
    link = tl.TeensyLink(_VanishingSerial(packet), "/dev/fake0")
    with pytest.raises(HardwareError, match="/dev/fake0: read failed"):
        link.read_packets(0.5)
