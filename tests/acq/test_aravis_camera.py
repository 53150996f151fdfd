"""Aravis backend against Aravis' own fake cameras (in-process Fake and the GigE fake on loopback).

Every Aravis call runs in a child process inside a loopback-only network namespace
(``unshare -n`` + ``ip link set lo up``), so nothing these tests do can reach a real network,
even if Aravis broadcast. The child prints one JSON line that the test checks.
"""

from __future__ import annotations

import builtins
import itertools
import json
import os
import shutil
import subprocess
import sys
import textwrap
from functools import lru_cache
from pathlib import Path

import pytest

from acq import aravis_camera
from acq.aravis_camera import interface_for, map_frame_id
from acq.camera import FRAME_ID_MODULUS, Camera, next_frame_id
from lab.errors import DependencyError

REPO = Path(__file__).resolve().parents[2]
GV_FAKE = "arv-fake-gv-camera-0.8"


@lru_cache(maxsize=1)
def _netns_unavailable() -> str | None:
    """Why Aravis tests cannot run here, or None."""
    try:
        aravis_camera.load_aravis()
    except DependencyError as exc:
        return f"Aravis/PyGObject missing: {exc}"
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare/ip not found (needed for a loopback-only network namespace)"
    if os.geteuid() != 0:
        return "not root: cannot create a loopback-only network namespace with unshare -n"
    probe = subprocess.run(["unshare", "-n", "sh", "-c", "ip link set lo up"], check=False, capture_output=True, timeout=10)
    if probe.returncode != 0:
        return f"unshare -n failed: {probe.stderr.decode(errors='replace').strip()}"
    return None


@pytest.fixture
def netns() -> None:
    """Skip, with the reason, where a loopback-only namespace with Aravis is unavailable."""
    if (why := _netns_unavailable()) is not None:
        pytest.skip(why)


needs_netns = pytest.mark.usefixtures("netns")


def run_in_netns(tmp_path: Path, body: str, *, timeout: float = 40.0, strace: bool = False) -> dict:
    """Run ``body`` (python) in a loopback-only namespace; return the JSON it prints last."""
    script = tmp_path / "child.py"
    prelude = textwrap.dedent(
        """
        import json, subprocess, sys, time
        from acq.aravis_camera import AravisCamera, probe_aravis
        from acq.camera import CameraSettings
        from lab.errors import HardwareError

        def start_gv_fake(*args):
            proc = subprocess.Popen(["arv-fake-gv-camera-0.8", "-i", "127.0.0.1", *args],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            time.sleep(0.3)
            return proc
        """
    )
    script.write_text(prelude + textwrap.dedent(body))
    inner = f"exec {sys.executable} {script}"
    if strace:
        inner = f"exec strace -f -qq -e trace=sendto,sendmsg,connect -o {tmp_path / 'strace.txt'} {sys.executable} {script}"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run(
        ["unshare", "-n", "sh", "-c", f"ip link set lo up && {inner}"],
        check=False, capture_output=True, text=True, timeout=timeout, cwd=REPO, env=env,
    )
    assert proc.returncode == 0, f"child failed:\n{proc.stdout}\n{proc.stderr}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


def consecutive(ids: list[int]) -> bool:
    return all(b == next_frame_id(a) for a, b in itertools.pairwise(ids))


# -- pure functions -------------------------------------------------------------------------


def test_frame_id_mapping_wraps_into_1_to_65535() -> None:
    assert map_frame_id(1) == 1
    assert map_frame_id(65535) == 65535
    assert map_frame_id(65536) == 1  # 64-bit ids (USB3, GigE extended) keep counting
    assert map_frame_id(0) == 65535  # USB3 ids start at 0: stays consecutive with 1
    assert next_frame_id(map_frame_id(65535)) == map_frame_id(65536)
    raw = range(0, 3 * FRAME_ID_MODULUS + 5, 997)
    assert all(1 <= map_frame_id(r) <= FRAME_ID_MODULUS for r in raw)
    mapped = [map_frame_id(r) for r in range(65530, 65545)]
    assert 0 not in mapped and consecutive(mapped)


def test_each_id_kind_opens_through_one_interface() -> None:
    assert interface_for("127.0.0.1") == "GigEVision"
    assert interface_for("192.168.10.11") == "GigEVision"
    assert interface_for("Fake_1") == "Fake"
    assert interface_for("Basler-40012345") == "USB3Vision"  # never asks the GigE side by name
    assert isinstance(aravis_camera.AravisCamera("cam0", "Fake_1"), Camera)


def test_dependency_error_when_gi_is_missing(monkeypatch: pytest.MonkeyPatch) -> None:
    real_import = builtins.__import__

    def no_gi(name: str, *args: object, **kwargs: object) -> object:
        if name == "gi" or name.startswith("gi."):
            raise ImportError("No module named 'gi'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(aravis_camera, "_aravis_modules", None)
    monkeypatch.setattr(builtins, "__import__", no_gi)
    with pytest.raises(DependencyError, match=r"kinelab\[aravis\].*gir1\.2-aravis-0\.8"):
        aravis_camera.AravisCamera("cam0", "127.0.0.1").open()
    with pytest.raises(DependencyError, match="pygobject<3.51"):
        aravis_camera.probe_aravis("Fake_1")


def test_import_has_no_gi_side_effect() -> None:
    code = "import sys, acq.aravis_camera; print('gi' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, cwd=REPO,
                         env=dict(os.environ, PYTHONPATH=str(REPO)), timeout=30)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


# -- in-process Fake camera -----------------------------------------------------------------


@needs_netns
def test_fake_camera_triggered_and_free_running(tmp_path: Path) -> None:
    hz = 500.0
    res = run_in_netns(tmp_path, f"""
        cam = AravisCamera("camF", "Fake_1", n_buffers=32)
        cam.open()
        info = cam.device_info
        cam.configure(CameraSettings(96, 64, "Mono8", 10000.0, 0.0, "Line0"))
        cam.arv_camera.get_device().get_fake_camera().set_trigger_frequency({hz})
        cam.start()
        frames = [cam.grab(1.0) for _ in range(200)]
        stats = cam.statistics()
        cam.stop()
        ok_pixels = all(
            int(f.image[y, x]) == (x + y + f.frame_id) % 255 for f in frames for (y, x) in [(0, 0), (63, 95), (10, 3)]
        )
        trig = dict(ids=[f.frame_id for f in frames], ts=[f.camera_timestamp_ns for f in frames],
                    host=[f.host_monotonic_ns for f in frames], shape=list(frames[0].image.shape),
                    dtype=str(frames[0].image.dtype), ok_pixels=ok_pixels, stats=stats)
        cam.configure(CameraSettings(40, 30, "Mono16", 2000.0, 1.0, "FreeRun"))
        cam.start()
        free = [cam.grab(2.0) for _ in range(5)]
        cam.close(); cam.close()
        print(json.dumps(dict(info=info, trig=trig, free_ids=[f.frame_id for f in free],
                              free_shape=list(free[0].image.shape), free_dtype=str(free[0].image.dtype))))
    """)
    info, trig = res["info"], res["trig"]
    assert info["vendor"] == "Aravis" and info["model"] == "Fake" and info["protocol"] == "Fake"
    assert trig["shape"] == [64, 96] and trig["dtype"] == "uint8" and trig["ok_pixels"]
    ids = trig["ids"]
    assert consecutive(ids), ids
    if ids[0] > FRAME_ID_MODULUS - len(ids):  # the fake starts near 65535 to exercise the wrap
        assert 1 in ids and 65535 in ids
    steps = [b - a for a, b in itertools.pairwise(trig["ts"])]
    period = 1e9 / hz
    assert all(s > 0 for s in steps)
    assert sorted(steps)[len(steps) // 2] == pytest.approx(period, rel=0.05)
    assert all(b >= a for a, b in itertools.pairwise(trig["host"]))
    assert trig["stats"]["delivered_frames"] == 200 and trig["stats"]["incomplete_frames"] == 0
    assert trig["stats"]["id_gap_frames"] == 0 and trig["stats"]["n_completed_buffers"] >= 200
    assert trig["stats"]["n_failures"] == 0
    assert res["free_shape"] == [30, 40] and res["free_dtype"] == "uint16"
    assert consecutive(res["free_ids"])


@needs_netns
def test_fake_camera_names_camera_feature_and_value_in_errors(tmp_path: Path) -> None:
    res = run_in_netns(tmp_path, """
        cam = AravisCamera("camBogus", "Fake_1")
        cam.open()
        msgs = {}
        cases = {
            "pixel": CameraSettings(64, 48, "Bogus", 1000.0, 0.0, "Line0"),
            "line": CameraSettings(64, 48, "Mono8", 1000.0, 0.0, "Line3"),
            "width": CameraSettings(5000, 48, "Mono8", 1000.0, 0.0, "Line0"),
            "gain": CameraSettings(64, 48, "Mono8", 1000.0, 1000.0, "Line0"),
            "exposure": CameraSettings(64, 48, "Mono8", 1.0, 0.0, "Line0"),
        }
        for key, settings in cases.items():
            try:
                cam.configure(settings)
                msgs[key] = None
            except HardwareError as exc:
                msgs[key] = str(exc)
        cam.close()
        print(json.dumps(msgs))
    """)
    for key, feature, value in [("pixel", "PixelFormat", "Bogus"), ("line", "TriggerSource", "Line3"),
                                ("width", "Width", "5000"), ("gain", "Gain", "1000"),
                                ("exposure", "ExposureTime", "1.0")]:
        msg = res[key]
        assert msg is not None, key
        assert "camBogus" in msg and feature in msg and value in msg, msg
        assert "Traceback" not in msg


# -- GigE fake on 127.0.0.1 -----------------------------------------------------------------


needs_gv_fake = pytest.mark.skipif(shutil.which(GV_FAKE) is None, reason=f"{GV_FAKE} not installed (aravis-tools)")


@needs_netns
@needs_gv_fake
def test_gige_fake_by_address(tmp_path: Path) -> None:
    res = run_in_netns(tmp_path, """
        fake = start_gv_fake("-s", "GVSERIAL7")
        try:
            probe = probe_aravis("127.0.0.1")
            cam = AravisCamera("camG", "127.0.0.1", n_buffers=16)
            cam.open()
            cam.configure(CameraSettings(80, 60, "Mono16", 1000.0, 0.0, "FreeRun"))
            cam.arv_camera.set_frame_rate(100.0)
            cam.start()
            free = [cam.grab(2.0) for _ in range(30)]
            cam.stop()
            cam.configure(CameraSettings(80, 60, "Mono8", 1000.0, 0.0, "Software"))
            cam.start()
            soft = []
            for _ in range(3):
                cam.software_trigger()
                soft.append(cam.grab(2.0))
            stats = cam.statistics()
            cam.close()
        finally:
            fake.terminate()
            fake.wait(5)
        print(json.dumps(dict(probe=probe, free_ids=[f.frame_id for f in free],
                              free_shape=list(free[0].image.shape), free_dtype=str(free[0].image.dtype),
                              free_ts=[f.camera_timestamp_ns for f in free],
                              soft_ids=[f.frame_id if f else None for f in soft], stats=stats)))
    """)
    probe = res["probe"]
    assert probe["protocol"] == "GigEVision" and probe["serial"] == "GVSERIAL7" and probe["vendor"] == "Aravis"
    assert probe["firmware"] and probe["model"] == "Fake"
    assert res["free_shape"] == [60, 80] and res["free_dtype"] == "uint16"
    assert consecutive(res["free_ids"])
    assert all(b > a for a, b in itertools.pairwise(res["free_ts"]))
    assert None not in res["soft_ids"] and consecutive(res["soft_ids"])
    assert res["stats"]["n_missing_packets"] == 0 and res["stats"]["incomplete_frames"] == 0


@needs_netns
@needs_gv_fake
def test_gige_packet_loss_is_detected_consistently(tmp_path: Path) -> None:
    res = run_in_netns(tmp_path, """
        fake = start_gv_fake("-r", "10")
        try:
            cam = AravisCamera("camLossy", "127.0.0.1", n_buffers=32)
            cam.open()
            cam.configure(CameraSettings(256, 256, "Mono8", 1000.0, 0.0, "FreeRun"))
            cam.arv_camera.set_frame_rate(100.0)
            cam.start()
            seen = []  # (frame id, incomplete buffers counted so far)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.5:
                frame = cam.grab(0.5)
                if frame is not None:
                    seen.append((frame.frame_id, cam.statistics()["incomplete_frames"]))
            stats = cam.statistics()
            cam.stop()
            final = cam.statistics()
            cam.close()
        finally:
            fake.terminate()
            fake.wait(5)
        print(json.dumps(dict(seen=seen, stats=stats, final=final)))
    """)
    seen, stats = res["seen"], res["stats"]
    assert len(seen) > 10
    ids = [s[0] for s in seen]
    spanned = sum((b - a) % FRAME_ID_MODULUS for a, b in itertools.pairwise(ids)) + 1
    incomplete_between = seen[-1][1] - seen[0][1]
    assert stats["incomplete_frames"] > 0 and stats["id_gap_frames"] > 0
    assert stats["out_of_order_frames"] == 0
    # every id between the first and the last delivered frame came as a frame or as an incomplete buffer
    # (a frame lost without any buffer would show in n_missing_frames; none expected on loopback)
    assert len(seen) + incomplete_between <= spanned
    assert spanned <= len(seen) + incomplete_between + res["final"]["n_missing_frames"]
    assert stats["id_gap_frames"] == spanned - len(seen)
    assert stats["n_missing_packets"] > 0
    assert res["final"]["n_failures"] >= stats["incomplete_frames"]
    assert res["final"]["n_completed_buffers"] >= len(seen)


# -- absent devices -------------------------------------------------------------------------


@needs_netns
def test_absent_devices_raise_hardware_error_without_broadcast(tmp_path: Path) -> None:
    use_strace = shutil.which("strace") is not None
    res = run_in_netns(tmp_path, """
        msgs = {}
        for dev in ("127.0.0.2", "Fake_9", "NO-SUCH-SERIAL"):
            try:
                probe_aravis(dev, name="camAbsent")
                msgs[dev] = None
            except HardwareError as exc:
                msgs[dev] = str(exc)
        print(json.dumps(msgs))
    """, strace=use_strace)
    for dev, msg in res.items():
        assert msg is not None, dev
        assert dev in msg and "camAbsent" in msg, msg
    assert "GigEVision" in res["127.0.0.2"] and "Fake" in res["Fake_9"] and "USB3Vision" in res["NO-SUCH-SERIAL"]
    if use_strace:
        trace = (tmp_path / "strace.txt").read_text()
        assert "255.255.255.255" not in trace  # no GVCP discovery broadcast
        assert "htons(53)" not in trace  # no DNS lookup of a device name
        assert 'inet_addr("127.0.0.2")' in trace  # the absent address was asked directly
