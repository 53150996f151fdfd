"""`lab capture` end to end on simulated devices: cameras rendering the simulated animal in real
time, the Teensy as the firmware simulator behind a pty (or the in-package Python twin), IMUs.

Checked against what is known exactly: every stored frame carries its trigger index stamped in
its pixels (so the stored ``trigger_index`` can be verified frame by frame), trigger edges are
an exact integer schedule, the simulated clocks drift by the rig's ppm, faults are injected in
known numbers. Also the failures users meet: a camera missing at start, a camera vanishing, a
port that is not a Teensy, an unplugged Teensy, a full disk, Ctrl-C, SIGKILL.
"""

from __future__ import annotations

import contextlib
import json
import os
import pty
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest

from acq.capture_store import read_reconciliation
from acq.frame_writer import recover_recording
from acq.rig_devices import FIRMWARE_SIM
from acq.sim_live import CameraFaults
from acq.sim_scene import read_index
from lab.cli.main import run
from lab.errors import INTERRUPTED_EXIT_CODE, DataLossError, DependencyError, HardwareError
from lab.rig import parse_rig
from lab.session import Session
from lab.workflows.capture import CaptureOptions, capture_session

ROOT = Path(__file__).resolve().parents[2]
FIRMWARE = ROOT / "firmware"
LAB = [sys.executable, "-c", "from lab.cli.main import main; main()"]


def rig_text(*, rate_hz: float = 100.0, video: str = "lzf", cam1: str = "", sync: str = 'device = "sim"',
             size: tuple[int, int] = (320, 256)) -> str:
    """A two-camera simulated rig with small images; ``cam1`` adds keys to cam1's [cameras.sim]."""
    width, height = size
    cams = []
    for i, (x, extra) in enumerate(((800, ""), (-800, cam1))):
        cams.append(f"""
[[cameras]]
name = "cam{i}"
backend = "sim"
width = {width}
height = {height}
pixel_format = "Mono8"
exposure_us = 2000
trigger_line = "Line0"
[cameras.sim]
position_mm = [{x}, 560, 1250]
look_at_mm = [{x // 8}, 70, 0]
focal_length_px = {width * 1.02:.1f}
clock_drift_ppm = {20 if i == 0 else -15}
timestamp_jitter_ns = 2000
{extra}
""")
    return f"""
[rig]
name = "test-capture"
{''.join(cams)}
[sync]
{sync}
frame_rate_hz = {rate_hz}
pulse_width_us = 1000
[[imus]]
name = "imu_tibia_L"
placement = "tibia_L"
gyro_range_dps = 2000
accel_range_g = 16
rate_hz = {rate_hz * 10}
[storage]
video = "{video}"
queue_frames = 64
min_free_gb = 0
[calibration_board]
type = "charuco"
squares_x = 5
squares_y = 7
square_mm = 40
marker_mm = 30
dictionary = "DICT_4X4_50"
[animal]
species = "rat"
weight_g = 300
skeleton = "acm-rodent"
"""


def write_rig(tmp_path: Path, **kwargs: object) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(rig_text(**kwargs))  # type: ignore[arg-type]
    return path


@pytest.fixture(scope="module")
def firmware_sim() -> Path:
    if shutil.which("make") is None or (shutil.which("cc") is None and shutil.which("gcc") is None):
        pytest.skip("make and a C compiler are needed to build the firmware simulator")
    proc = subprocess.run(["make", "-C", str(FIRMWARE), "sim"], capture_output=True, text=True, timeout=120,
                          check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return FIRMWARE_SIM


@contextlib.contextmanager
def running_simulator(binary: Path, *args: str) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """The firmware simulator with ``args`` (faults), yielding its pty and process; ended by
    its own pid."""
    sim = subprocess.Popen([str(binary), *args], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert sim.stdout is not None
        yield sim.stdout.readline().strip(), sim
    finally:
        if sim.poll() is None:
            os.kill(sim.pid, signal.SIGTERM)
        sim.wait(timeout=5)
        if sim.stdout is not None:
            sim.stdout.close()


def wait_for_frames(path: Path, n: int, timeout_s: float = 60.0) -> int:
    """Watch a recording (SWMR) until camera cam0 has stored at least ``n`` frames."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with h5py.File(path, "r", libver="latest", swmr=True) as f:
                ds = f["/acquisition/cameras/cam0/frame_id"]
                ds.refresh()
                if ds.shape[0] >= n:
                    return int(ds.shape[0])
        except (OSError, KeyError):
            pass  # not created yet, or not yet in SWMR mode
        time.sleep(0.2)
    raise AssertionError(f"{path}: fewer than {n} frames after {timeout_s} s")


def stored_frames(path: Path, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """(trigger index stamped in each stored image, stored trigger_index)."""
    with h5py.File(path, "r") as f:
        group = f[f"/acquisition/cameras/{camera}"]
        stamped = np.array([read_index(image) for image in group["frames"][:]])
        return stamped, group["trigger_index"][:]


@pytest.mark.parametrize("video", ["lzf", "blosc"])
def test_clean_capture_with_firmware_simulator(tmp_path: Path, firmware_sim: Path, video: str) -> None:
    rig = parse_rig(rig_text(video=video), source="rig.toml")
    out = tmp_path / "s.h5"
    summary = capture_session(rig, out, CaptureOptions(duration_s=2.0, check_disk=False))
    assert "firmware simulator" in summary.master
    rec = summary.analysis.reconciliation
    assert summary.ok, rec.rows()
    assert rec.triggers_sent == rec.triggers_received == 200
    for line in rec.cameras:
        assert (line.expected, line.received, line.stored, line.dropped) == (200, 200, 200, 0)
    drift = {c.camera: c.drift_ppm for c in rec.cameras}
    # the simulated camera clocks drift against the host clock the simulator runs on
    assert drift["cam0"] == pytest.approx(20.0, abs=1.0) and drift["cam1"] == pytest.approx(-15.0, abs=1.0)
    for camera in ("cam0", "cam1"):
        stamped, index = stored_frames(out, camera)
        np.testing.assert_array_equal(index, np.arange(200))
        np.testing.assert_array_equal(stamped, index)  # frame k is the image of trigger k
    with Session.open(out) as s:
        trig = s.read_array("/sync/trigger_ns").data
        assert np.all(np.diff(trig) == 10_000_000)  # exact 100 Hz schedule on the Teensy clock
        gyro = s.read_array("/acquisition/imu/imu_tibia_L/gyro")
        assert gyro.units == "rad/s" and gyro.data.shape == (2000, 3)
        sample = s.read_array("/acquisition/imu/imu_tibia_L/trigger_sample").data
        stamps = s.read_array("/acquisition/imu/imu_tibia_L/timestamp_ns").data
        assert np.all(sample >= 0)
        # each trigger's FSYNC mark is on the first IMU sample at or after its edge
        assert np.all((stamps[sample] - trig >= 0) & (stamps[sample] - trig < 1_000_000))
        assert s.read_attrs("/acquisition/imu/imu_tibia_L")["placement"] == "tibia_L"
        assert [r["command"] for r in s.provenance()] == ["capture"]
        frames = s.describe("/acquisition/cameras/cam0/frames")
        assert frames.shape == (200, 256, 320)
    with h5py.File(out, "r") as file:   # the filter the rig asked for is the one stored
        assert ({"lzf": "lzf", "blosc": "32001"}[video]) in file["/acquisition/cameras/cam0/frames"]._filters
    assert read_reconciliation(out)["ok"] is True


def test_python_twin_and_injected_frame_loss(tmp_path: Path) -> None:
    rig = parse_rig(rig_text(cam1="fault_drop_every = 7"), source="rig.toml")
    out = tmp_path / "s.h5"
    summary = capture_session(rig, out, CaptureOptions(duration_s=1.5, check_disk=False,
                                                       use_firmware_sim=False))
    assert summary.master == "Python twin of the Teensy"
    lines = {c.camera: c for c in summary.analysis.reconciliation.cameras}
    assert lines["cam0"].dropped == 0 and lines["cam0"].received == 150
    assert lines["cam1"].dropped == 150 // 7 and lines["cam1"].received == 150 - 150 // 7
    assert not summary.ok
    stamped, index = stored_frames(out, "cam1")
    np.testing.assert_array_equal(stamped, index)
    assert not np.any((index + 1) % 7 == 0)  # exactly the dropped triggers are missing
    table = read_reconciliation(out)
    row = next(r for r in table["rows"] if r[0] == "cam1")
    assert row[4] == str(150 // 7) and table["ok"] is False


def test_cli_losses_exit_code_and_allow_losses(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rig = write_rig(tmp_path, cam1="fault_drop_every = 10")
    code = run(["-q", "capture", "--rig", str(rig), "--duration", "1", "--out", str(tmp_path / "a.h5"),
                "--python-sim", "--no-disk-check"])
    assert code == DataLossError.exit_code
    out = capsys.readouterr()
    assert "reconciliation" in out.out and "lost data" in out.err
    code = run(["-q", "capture", "--rig", str(rig), "--duration", "1", "--out", str(tmp_path / "b.h5"),
                "--python-sim", "--no-disk-check", "--allow-losses"])
    assert code == 0
    # the existing session is never replaced without --overwrite
    before = (tmp_path / "b.h5").stat().st_mtime_ns
    code = run(["-q", "capture", "--rig", str(rig), "--duration", "1", "--out", str(tmp_path / "b.h5"),
                "--python-sim", "--no-disk-check"])
    assert code != 0 and (tmp_path / "b.h5").stat().st_mtime_ns == before
    assert "already exists" in capsys.readouterr().err


def test_camera_vanishing_mid_run(tmp_path: Path) -> None:
    rig = parse_rig(rig_text(), source="rig.toml")
    out = tmp_path / "s.h5"
    summary = capture_session(rig, out, CaptureOptions(duration_s=3.0, check_disk=False, use_firmware_sim=False,
                                                       faults={"cam1": CameraFaults(vanish_after=80)}))
    assert any("cam1" in e and "vanished" in e for e in summary.analysis.errors)
    assert not summary.ok
    with Session.open(out) as s:  # readable by the ordinary tools
        ids = s.read_array("/acquisition/cameras/cam1/frame_id").data
        assert len(ids) == 80
        assert s.provenance()[-1]["status"] == "failed"
    _, index = stored_frames(out, "cam1")
    np.testing.assert_array_equal(index, np.arange(80))


def test_port_that_is_not_a_teensy(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    master, slave = pty.openpty()  # a serial device that never answers
    try:
        rig = write_rig(tmp_path)
        out = tmp_path / "s.h5"
        code = run(["-q", "capture", "--rig", str(rig), "--duration", "1", "--out", str(out),
                    "--port", os.ttyname(slave), "--no-disk-check"])
    finally:
        os.close(master)
        os.close(slave)
    assert code == HardwareError.exit_code
    assert "not a kinelab Teensy" in capsys.readouterr().err
    with Session.open(out) as s:  # the session is readable and says what happened
        assert s.rig_toml is not None
        assert s.provenance()[-1]["status"] == "failed"
        assert not s.has("/acquisition/cameras")
    # an existing session is replaced only once a new recording has begun
    before = out.read_bytes()
    master, slave = pty.openpty()
    try:
        code = run(["-q", "capture", "--rig", str(rig), "--duration", "1", "--out", str(out),
                    "--port", os.ttyname(slave), "--no-disk-check", "--overwrite"])
    finally:
        os.close(master)
        os.close(slave)
    assert code == HardwareError.exit_code
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["rig.toml", "s.h5"]


def test_blosc_without_hdf5plugin_fails_before_any_device_starts(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from lab.hdf5_filters import register_filters

    rig = write_rig(tmp_path, video="blosc")
    out = tmp_path / "s.h5"
    monkeypatch.setitem(sys.modules, "hdf5plugin", None)      # import hdf5plugin now fails
    register_filters.cache_clear()
    try:
        code = run(["-q", "capture", "--rig", str(rig), "--duration", "1", "--out", str(out), "--python-sim",
                    "--no-disk-check"])
    finally:
        register_filters.cache_clear()
    err = capsys.readouterr().err
    assert code == DependencyError.exit_code and "hdf5plugin" in err and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob(".s.h5*"))   # nothing recorded, nothing half-written


def test_camera_missing_at_start(tmp_path: Path) -> None:
    """A real Aravis camera that is not there (127.0.0.2, loopback only, inside a private
    network namespace): clear message, exit 6, a readable session."""
    if os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs root, unshare and ip for a loopback-only network namespace")
    probe = subprocess.run([sys.executable, "-c", "import gi; gi.require_version('Aravis', '0.8')"],
                           capture_output=True, check=False)
    if probe.returncode != 0:
        pytest.skip("Aravis (kinelab[aravis] and gir1.2-aravis-0.8) is not installed")
    text = rig_text().replace('name = "cam1"\nbackend = "sim"', 'name = "cam1"\nbackend = "aravis"\nid = "127.0.0.2"')
    text = text.replace('trigger_line = "Line0"\n[cameras.sim]\nposition_mm = [-800', 'trigger_line = "FreeRun"\n[cameras.sim]\nposition_mm = [-800')
    text = text.replace("[cameras.sim]\nposition_mm = [-800", "[unused]\nposition_mm = [-800", 1)
    text = text.replace("[unused]\n", "# no sim table for the aravis camera\n#", 1)
    cut = text.index("# no sim table")
    end = text.index("[sync]")
    text = text[:cut] + "\n" + text[end:]
    rig = tmp_path / "rig.toml"
    rig.write_text(text)
    out = tmp_path / "s.h5"
    cmd = " ".join([*(f"'{a}'" for a in LAB), "-q", "capture", "--rig", str(rig), "--duration", "1",
                    "--out", str(out), "--python-sim", "--no-disk-check"])
    proc = subprocess.run(["unshare", "-n", "sh", "-c", f"ip link set lo up && {cmd}"], capture_output=True,
                          text=True, timeout=60, check=False, cwd=ROOT)
    assert proc.returncode == HardwareError.exit_code, proc.stderr
    assert "127.0.0.2" in proc.stderr and "Traceback" not in proc.stderr
    with Session.open(out) as s:
        assert s.provenance()[-1]["status"] == "failed"


def test_unplugged_teensy_keeps_a_readable_session(tmp_path: Path, firmware_sim: Path) -> None:
    rig = write_rig(tmp_path)
    out = tmp_path / "s.h5"
    with running_simulator(firmware_sim) as (port, sim):
        proc = subprocess.Popen([*LAB, "-q", "capture", "--rig", str(rig), "--duration", "5", "--out", str(out),
                                 "--port", port, "--no-disk-check"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=ROOT)
        wait_for_frames(out, 100)
        os.kill(sim.pid, signal.SIGKILL)  # the board disappears
        sim.wait(timeout=5)
        _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == HardwareError.exit_code, stderr
    assert "trigger master" in stderr and "Traceback" not in stderr
    with Session.open(out) as s:
        n = len(s.read_array("/acquisition/cameras/cam0/frame_id").data)
        assert 100 <= n < 500
        assert s.has("/acquisition/reconciliation")


def test_lost_and_corrupted_teensy_packets_are_counted_exactly(tmp_path: Path, firmware_sim: Path) -> None:
    """The firmware simulator drops every 50th TRIGGER packet and corrupts every 97th frame on
    the wire: the reconciliation counts both exactly, the frames are still matched to their
    triggers (the missing edges come from the exact schedule), and the exit code says so."""
    out = tmp_path / "s.h5"
    with running_simulator(firmware_sim, "--drop-every", "50", "--corrupt-every", "97", "--imu-multiple",
                           "10") as (port, _):
        summary = capture_session(parse_rig(rig_text(), source="rig.toml"), out,
                                  CaptureOptions(duration_s=2.0, check_disk=False, port=port))
    rec = summary.analysis.reconciliation
    teensy = summary.raw.teensy
    corrupted = teensy.decode_errors
    assert corrupted > 0 and any("corrupted" in e for e in summary.analysis.errors)
    # every packet sent is either received, dropped by the device (every 50th trigger) or corrupted
    sent = rec.triggers_sent + rec.imu_packets_expected
    assert rec.triggers_sent == 200
    missing = sent - (rec.triggers_received + rec.imu_packets_received + 200 // 50)
    assert missing in (corrupted, corrupted - 1)  # - 1: the corrupted frame was a STATUS reply
    assert rec.triggers_lost >= 200 // 50
    for line in rec.cameras:
        assert line.dropped == 0 and line.unmatched == 0  # frames matched through the schedule
    with Session.open(out) as s:
        received = s.read_array("/sync/trigger_received").data
        assert (~received).sum() == rec.triggers_lost
        assert not received[49] and not received[99]  # the device's 50th, 100th, ... TRIGGER


def test_stalled_teensy_is_a_clear_error(tmp_path: Path, firmware_sim: Path) -> None:
    out = tmp_path / "s.h5"
    with running_simulator(firmware_sim, "--stall-after", "100") as (port, _):
        summary = capture_session(parse_rig(rig_text(), source="rig.toml"), out,
                                  CaptureOptions(duration_s=3.0, check_disk=False, port=port))
    assert any("stalled" in e for e in summary.analysis.errors), summary.analysis.errors
    assert summary.analysis.reconciliation.triggers_received == 100
    with Session.open(out) as s:
        assert s.provenance()[-1]["status"] == "failed"
        assert len(s.read_array("/acquisition/teensy/trigger/edge_us").data) == 100


@pytest.mark.parametrize("sync", ["--python-sim", "--firmware-sim"])
def test_ctrl_c_stops_cleanly_and_reconciles(tmp_path: Path, sync: str, request: pytest.FixtureRequest) -> None:
    """Ctrl-C in a terminal signals the whole foreground process group: the firmware simulator
    must survive it (it runs in its own session) so that STOP still gets its STATUS."""
    if sync == "--firmware-sim":
        request.getfixturevalue("firmware_sim")
    rig = write_rig(tmp_path)
    out = tmp_path / "s.h5"
    proc = subprocess.Popen([*LAB, "-q", "capture", "--rig", str(rig), "--duration", "30", "--out", str(out),
                             sync, "--no-disk-check"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)
    wait_for_frames(out, 100)
    os.killpg(proc.pid, signal.SIGINT)  # what the terminal does: lab is its group's leader
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == INTERRUPTED_EXIT_CODE, stdout + stderr
    assert "interrupted" in stderr and "reconciliation" in stdout
    table = read_reconciliation(out)
    assert table["interrupted"] is True and table["ok"] is True, table
    with Session.open(out) as s:
        sent = len(s.read_array("/sync/trigger_ns").data)
        assert 100 <= sent < 3000
        for camera in ("cam0", "cam1"):
            assert len(s.read_array(f"/acquisition/cameras/{camera}/frame_id").data) == sent
        assert s.provenance()[-1]["status"] == "interrupted"


def test_sigkill_mid_recording_leaves_flushed_frames(tmp_path: Path) -> None:
    rig = write_rig(tmp_path)
    out = tmp_path / "s.h5"
    proc = subprocess.Popen([*LAB, "-q", "capture", "--rig", str(rig), "--duration", "30", "--out", str(out),
                             "--python-sim", "--no-disk-check"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, cwd=ROOT)
    seen = wait_for_frames(out, 150)  # while it records, the file can be watched (SWMR)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    kept = recover_recording(out)
    assert kept["cam0"] >= seen > 0
    with Session.open(out) as s:
        stamped = [read_index(i) for i in s.read_array("/acquisition/cameras/cam0/frames").data]
        np.testing.assert_array_equal(stamped, np.arange(len(stamped)))  # every kept frame is whole
        edges = s.read_array("/acquisition/teensy/trigger/edge_us").data
        assert len(edges) >= kept["cam0"] - 150  # triggers flushed with the frames (within a second)


def test_full_disk_refused_before_and_stopped_during_recording(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    if os.geteuid() != 0 or sys.platform != "linux":
        pytest.skip("mounting a small tmpfs needs root on Linux")
    small = tmp_path / "small"
    small.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=96m", "tmpfs", str(small)], check=False).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        rig = write_rig(tmp_path, video="raw")  # 2 x 320 x 256 at 100 Hz: 16 MB/s
        out = small / "s.h5"
        code = run(["-q", "capture", "--rig", str(rig), "--duration", "10", "--out", str(out), "--python-sim"])
        err = capsys.readouterr().err
        assert code == HardwareError.exit_code
        assert "GB free" in err and "needs" in err and not out.exists()
        # without the pre-flight the recording stops itself before the disk is full
        code = run(["-q", "capture", "--rig", str(rig), "--duration", "10", "--out", str(out), "--python-sim",
                    "--no-disk-check"])
        err = capsys.readouterr().err
        assert code == HardwareError.exit_code, err
        assert "nearly full" in err and "Traceback" not in err
        with Session.open(out) as s:  # readable, reconciled, and every stored frame whole
            n = len(s.read_array("/acquisition/cameras/cam0/frame_id").data)
            assert 20 < n < 1000
            assert s.has("/acquisition/reconciliation")
        stamped, index = stored_frames(out, "cam0")
        np.testing.assert_array_equal(stamped, index)
    finally:
        subprocess.run(["umount", str(small)], check=False)


def test_rig_check_lists_simulated_devices(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rig = write_rig(tmp_path)
    assert run(["rig", "check", str(rig)]) == 0
    out = capsys.readouterr().out
    assert "devices" in out and "simulated camera" in out
    bad = write_rig(tmp_path, sync='device = "teensy"\nport = "/dev/kinelab-no-such-port"')
    assert run(["rig", "check", str(bad)]) == HardwareError.exit_code
    captured = capsys.readouterr()
    assert "no-such-port" in captured.out and "not found: sync" in captured.err


def test_reconciliation_table_is_json_in_the_session(tmp_path: Path) -> None:
    rig = parse_rig(rig_text(), source="rig.toml")
    out = tmp_path / "s.h5"
    capture_session(rig, out, CaptureOptions(duration_s=0.5, check_disk=False, use_firmware_sim=False))
    with Session.open(out) as s:
        attrs = s.read_attrs("/acquisition/reconciliation")
    rows = json.loads(attrs["rows_json"])
    assert list(attrs["columns"])[:3] == ["source", "expected", "received"]
    assert [r[0] for r in rows] == ["cam0", "cam1", "triggers", "imu", "fsync"]


def test_list_teensy_usb_names_the_mode(monkeypatch: pytest.MonkeyPatch) -> None:
    """A board in bootloader mode has no serial port; the USB listing still finds it (pyusb)."""
    usb_core = pytest.importorskip("usb.core", reason="pyusb is needed")
    from types import SimpleNamespace

    from acq import teensy_link

    boards = [SimpleNamespace(bus=1, address=7, idProduct=0x0478), SimpleNamespace(bus=2, address=3, idProduct=0x0483)]
    calls = []

    def find(**kwargs: object) -> list[SimpleNamespace]:
        calls.append(kwargs)
        return boards

    monkeypatch.setattr(usb_core, "find", find)
    listed = teensy_link.list_teensy_usb()
    assert calls == [{"find_all": True, "idVendor": 0x16C0}]
    assert listed[0].startswith("bus 1 address 7: 16C0:0478 bootloader")
    assert "USB serial" in listed[1]


def test_board_recording_calibrates_the_rig(tmp_path: Path) -> None:
    """`lab capture --board` then `lab calibrate run --recording`: the cameras come out where
    the simulated ones are."""
    from lab.workflows.board_recording import FLOOR_VIEWS
    from lab.workflows.simulation import cameras_from_rig
    from recon.session_io import read_calibration

    rate_hz = 100.0
    text = rig_text(size=(640, 512), video="blosc", rate_hz=rate_hz)
    text = text.replace("square_mm = 40", "square_mm = 80").replace("marker_mm = 30", "marker_mm = 60")
    rig_path = tmp_path / "rig.toml"
    rig_path.write_text(text)
    views, hold = 14, 50  # acq.rig_devices.sim_scenes defaults for --board: 14 views held 50 triggers
    calib = tmp_path / "calib.h5"
    # the subject here is the calibration, not the writer's headroom. The board frames carry
    # sensor noise (2 DN): Blosc compresses them 1.1x and writes ~400 such 1280x1024 frames/s on the
    # 2-core machine (`bench_capture.py writers --scene board`; ~500/s of these 640x512 ones in an
    # exploratory loop beside nothing else). At 200 Hz (400 frames/s) a CI run stored only 518 and
    # 536 of 700; at 100 Hz 700 of 700 in five runs here, two of them beside a busy loop. A few
    # frames lost in a stall still must not fail it; other tests hold the losses.
    capture = subprocess.run([*LAB, "-q", "capture", "--rig", str(rig_path), "--board", "--duration",
                              str(views * hold / rate_hz), "--out", str(calib), "--python-sim", "--no-disk-check",
                              "--seed", "3", "--allow-losses"], capture_output=True, text=True, cwd=ROOT,
                             timeout=120)
    assert capture.returncode == 0, capture.stdout + capture.stderr
    with Session.open(calib) as s:
        assert s.read_attrs("/acquisition")["purpose"] == "calibration"
        stored = [s.read_array(f"/acquisition/cameras/{c}/trigger_index").data.size for c in ("cam0", "cam1")]
    assert min(stored) >= 0.9 * views * hold, capture.stdout
    session = tmp_path / "s.h5"
    Session.create(session, rig_toml=text).close()
    floor = [part for v in FLOOR_VIEWS for part in ("--floor-view", str(v))]
    assert run(["-q", "calibrate", "run", str(session), "--recording", str(calib), "--step", str(hold),
                "--processes", "1", *floor]) == 0
    with Session.open(session) as s:
        solved = read_calibration(s, "board")
    truth = cameras_from_rig(parse_rig(text, source="rig.toml"))
    for cam, true in zip(solved, truth, strict=True):
        assert cam.fx == pytest.approx(true.fx, rel=0.01)
        assert np.linalg.norm(cam.centre_mm - true.centre_mm) < 10.0


def test_firmware_simulator_ends_with_lab(firmware_sim: Path) -> None:
    """A SIGKILLed `lab` leaves no simulator running (Linux parent-death signal)."""
    if sys.platform != "linux":
        pytest.skip("PR_SET_PDEATHSIG is Linux-only")
    code = ("from lab.rig import load_rig; from acq.rig_devices import open_trigger_master; "
            f"m = open_trigger_master(load_rig({str(ROOT / 'rigs' / 'sim-4cam.toml')!r})); "
            "print(m.master.description, flush=True); import time; time.sleep(60)")
    lab = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert lab.stdout is not None
    line = lab.stdout.readline()
    pid = int(line.split("pid ")[1].split(")")[0])
    os.kill(lab.pid, signal.SIGKILL)
    lab.wait(timeout=10)
    lab.stdout.close()
    deadline = time.monotonic() + 5
    state = ""
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0]
        except (FileNotFoundError, ProcessLookupError):
            state = "gone"
        if state in ("gone", "Z", "X"):
            break
        time.sleep(0.05)
    assert state in ("gone", "Z", "X"), state  # exited (a zombie until init reaps it)


def test_status_line_names_the_camera_whose_queue_is_fullest() -> None:
    """The queue's total fill hides one camera falling behind; the line names the fullest."""
    from acq.recorder import CaptureStatus
    from lab.cli.capture import _status_text

    status = CaptureStatus(elapsed_s=3.0, duration_s=10.0, triggers=300, fps={"cam1": 100.0, "cam2": 61.0},
                           received={"cam1": 300, "cam2": 183}, dropped={"cam1": 0, "cam2": 4},
                           queue_fill=0.21, disk_mb_s=8.0, imu_samples=1200,
                           camera_queue_fill={"cam1": 0.02, "cam2": 0.4})
    text = _status_text(status)
    assert "queue  21 % (fullest cam2  40 %)" in text
    assert "writer drops 4" in text
