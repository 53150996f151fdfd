"""FrameWriter (SWMR frame recording, crash safety) and the disk check."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from acq.disk_check import check_disk, measure_write_rate
from acq.frame_writer import FrameWriter, StreamSpec, complete_frames, recover_recording
from lab.errors import DataLossError, DependencyError, HardwareError, InputDataError, SessionError
from lab.hdf5_filters import register_filters
from lab.session import Session

ROOT = Path(__file__).resolve().parents[2]
SHAPE = (64, 80)


def pattern(n: int, cam: int = 0, shape: tuple[int, int] = SHAPE) -> np.ndarray:
    """Frame ``n`` of camera ``cam``: n in the first 4 bytes, (n + cam) % 251 elsewhere."""
    img = np.full(shape, (n + cam) % 251, dtype=np.uint8)
    img[0, :4] = np.frombuffer(int(n).to_bytes(4, "little"), dtype=np.uint8)
    return img


def check_frames(group: h5py.Group, n: int, cam: int) -> None:
    frames = group["frames"][:n]
    decoded = frames[:, 0, :4].astype(np.int64) @ (256 ** np.arange(4))
    np.testing.assert_array_equal(decoded, np.arange(n))
    expected_fill = (np.arange(n) + cam) % 251
    np.testing.assert_array_equal(frames[:, 1:, :].reshape(n, -1).min(axis=1), expected_fill)
    np.testing.assert_array_equal(frames[:, 1:, :].reshape(n, -1).max(axis=1), expected_fill)
    np.testing.assert_array_equal(group["frame_id"][:n], np.arange(n) % 65535 + 1)
    np.testing.assert_array_equal(group["timestamp_ns"][:n], np.arange(n) * 1000 + cam)
    np.testing.assert_array_equal(group["host_ns"][:n], np.arange(n) * 10 + 5)


@pytest.fixture
def session_path(tmp_path: Path) -> Path:
    path = tmp_path / "s.h5"
    Session.create(path, rig_toml='name = "test"\n').close()
    return path


CHILD = textwrap.dedent("""
    import json, os, sys, time
    import numpy as np
    sys.path.insert(0, {root!r})
    from acq.frame_writer import FrameWriter
    from tests_pattern import pattern
    marker = {marker!r}
    def on_flush(written):
        tmp = marker + ".tmp"
        with open(tmp, "w") as fh:
            json.dump({{"written": written, "flushes": writer.flush_count}}, fh)
        os.replace(tmp, marker)
    writer = FrameWriter({path!r}, {{"cam0": (64, 80), "cam1": (64, 80)}},
                         flush_interval_s=0.15, buffer_frames=8, threaded={threaded},
                         on_flush=on_flush, compression={compression!r})
    n = 0
    while True:
        for cam in (0, 1):
            writer.append(f"cam{{cam}}", pattern(n, cam), n % 65535 + 1, n * 1000 + cam,
                          n * 10 + 5)
        n += 1
        time.sleep(0.002)
""")


def start_child(tmp_path: Path, path: Path, threaded: bool = False,
                compression: str | None = None) -> tuple[subprocess.Popen[bytes], Path]:
    marker = tmp_path / "flushed.json"
    (tmp_path / "tests_pattern.py").write_text(
        "import numpy as np\n" + textwrap.dedent(
            """
            def pattern(n, cam=0, shape=(64, 80)):
                img = np.full(shape, (n + cam) % 251, dtype=np.uint8)
                img[0, :4] = np.frombuffer(int(n).to_bytes(4, "little"), dtype=np.uint8)
                return img
            """))
    code = CHILD.format(root=str(ROOT), marker=str(marker), path=str(path), threaded=threaded,
                        compression=compression)
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}{os.pathsep}{ROOT}")
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stderr=subprocess.PIPE)
    return proc, marker


def wait_for_flushes(proc: subprocess.Popen[bytes], marker: Path, flushes: int,
                     timeout: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"recorder exited early: {proc.stderr.read().decode()}")
        if marker.exists():
            state = json.loads(marker.read_text())
            if state["flushes"] >= flushes:
                return state
        time.sleep(0.02)
    raise AssertionError("recorder did not flush in time")


# ---------------------------------------------------------------------- (a) round trip


@pytest.mark.parametrize(("threaded", "compression"),
                         [(False, None), (True, None), (True, "lzf"), (False, "blosc"), (True, "blosc")])
def test_300_frames_of_two_cameras_read_back_exactly(session_path: Path, threaded: bool,
                                                     compression: str | None) -> None:
    with FrameWriter(session_path, {"cam0": SHAPE, "cam1": SHAPE}, buffer_frames=16,
                     threaded=threaded, queue_frames=1000, compression=compression,
                     camera_attrs={"cam0": {"serial": "A1"}}) as writer:
        for n in range(300):
            for cam in (0, 1):
                writer.append(f"cam{cam}", pattern(n, cam), n % 65535 + 1, n * 1000 + cam,
                              n * 10 + 5)
    assert writer.written == {"cam0": 300, "cam1": 300}
    assert writer.dropped == {"cam0": 0, "cam1": 0}
    with h5py.File(session_path, "r") as file:
        for cam in (0, 1):
            group = file[f"/acquisition/cameras/cam{cam}"]
            assert group["frames"].shape == (300, *SHAPE)
            # the filter actually stored: none, HDF5's LZF (32000) or Blosc (32001)
            filters = set(group["frames"]._filters)
            assert filters & {"lzf", "32000", "32001"} == \
                {None: set(), "lzf": {"lzf"}, "blosc": {"32001"}}[compression]
            # ... and the chunks on disk are compressed (or exactly raw)
            stored = group["frames"].id.get_chunk_info(0).size
            assert stored == SHAPE[0] * SHAPE[1] if compression is None else stored < SHAPE[0] * SHAPE[1] // 4
            assert complete_frames(group) == 300
            check_frames(group, 300, cam)
            assert group.attrs["frame_count"] == 300
    with Session.open(session_path) as s:  # the session tools read it
        info = s.describe("/acquisition/cameras/cam0/frames")
        assert info.dims == ("frame", "row", "col") and info.units == "1"
        assert info.dtype == "uint8"
        assert s.describe("/acquisition/cameras/cam0/timestamp_ns").units == "ns"
        assert s.read_attrs("/acquisition/cameras/cam0")["serial"] == "A1"
        assert s.rig_toml == 'name = "test"\n'


def test_blosc_frames_read_back_in_a_fresh_process_through_session_open(session_path: Path) -> None:
    """A reader that never imports hdf5plugin itself still decodes Blosc frames: reading through
    the session registers the filter."""
    with FrameWriter(session_path, {"cam0": SHAPE}, compression="blosc") as writer:
        for n in range(20):
            writer.append("cam0", pattern(n), n + 1, n, n)
    code = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {str(ROOT)!r})
        from lab.session import Session
        with Session.open({str(session_path)!r}) as s:
            frames = s.read_array("/acquisition/cameras/cam0/frames").data
        assert "hdf5plugin" in sys.modules
        print(int(frames[:, 0, 0].sum()), int(frames[:, 1:, :].sum()))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    expected = np.stack([pattern(n) for n in range(20)])
    assert out.stdout.split() == [str(int(expected[:, 0, 0].sum())), str(int(expected[:, 1:, :].sum()))]


def test_blosc_without_hdf5plugin_is_a_clear_dependency_error(session_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "hdf5plugin", None)      # import hdf5plugin now fails
    register_filters.cache_clear()
    try:
        with pytest.raises(DependencyError, match="hdf5plugin"):
            FrameWriter(session_path, {"cam0": SHAPE}, compression="blosc")
    finally:
        register_filters.cache_clear()
    with pytest.raises(InputDataError, match="frame compression"):
        FrameWriter(session_path, {"cam0": SHAPE}, compression="gzip")
    with h5py.File(session_path, "r") as file:
        assert "/acquisition" not in file   # nothing was created


def test_reading_blosc_frames_without_the_filter_names_the_file_and_dataset(
        session_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import lab.hdf5_filters as filters

    with FrameWriter(session_path, {"cam0": SHAPE}, compression="blosc") as writer:
        writer.append("cam0", pattern(0), 1, 0, 0)
    available = h5py.h5z.filter_avail
    monkeypatch.setattr(h5py.h5z, "filter_avail", lambda code: code != 32001 and available(code))
    monkeypatch.setattr(filters, "register_filters", lambda: False)
    with Session.open(session_path) as s:
        assert s.read_array("/acquisition/cameras/cam0/frame_id").data.tolist() == [1]  # unfiltered: fine
        with pytest.raises(DependencyError, match=r"s\.h5.*/acquisition/cameras/cam0/frames.*32001.*hdf5plugin"):
            s.read_array("/acquisition/cameras/cam0/frames")


# ---------------------------------------------------------------------- (b) live reader


def test_swmr_reader_sees_the_recording_grow(tmp_path: Path, session_path: Path) -> None:
    proc, marker = start_child(tmp_path, session_path)
    try:
        wait_for_flushes(proc, marker, 1)
        seen = []
        with h5py.File(session_path, "r", libver="latest", swmr=True) as file:
            group = file["/acquisition/cameras/cam0"]
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and len(set(seen)) < 3:
                seen.append(complete_frames(group))
                time.sleep(0.1)
            n = seen[-1]
            check_frames(group, n, 0)
    finally:
        proc.kill()
        proc.wait()
    assert len(set(seen)) >= 3 and seen == sorted(seen) and seen[-1] > seen[0] > 0


# ---------------------------------------------------------------------- (c) crash


@pytest.mark.parametrize(("threaded", "compression"), [(False, None), (True, None), (True, "blosc")])
def test_sigkill_keeps_every_flushed_frame(tmp_path: Path, session_path: Path,
                                           threaded: bool, compression: str | None) -> None:
    register_filters()   # this process reads the file with plain h5py below
    proc, marker = start_child(tmp_path, session_path, threaded=threaded, compression=compression)
    try:
        wait_for_flushes(proc, marker, 3)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    flushed = json.loads(marker.read_text())["written"]
    assert min(flushed.values()) > 0
    # a killed SWMR writer leaves the file readable in SWMR mode
    with h5py.File(session_path, "r", libver="latest", swmr=True) as file:
        for cam in (0, 1):
            group = file[f"/acquisition/cameras/cam{cam}"]
            n = complete_frames(group)
            assert n >= flushed[f"cam{cam}"]
            check_frames(group, n, cam)
    # ... but with HDF5's "open for write" flag; recovery makes an ordinary file again
    with pytest.raises(SessionError):
        Session.open(session_path)
    kept = recover_recording(session_path)
    assert all(kept[f"cam{c}"] >= flushed[f"cam{c}"] for c in (0, 1))
    with Session.open(session_path) as s:
        assert s.rig_toml == 'name = "test"\n'
        assert s.read_attrs("/acquisition/cameras/cam1")["recovered"] is True
    with h5py.File(session_path, "r") as file:
        for cam in (0, 1):
            group = file[f"/acquisition/cameras/cam{cam}"]
            assert ("32001" in group["frames"]._filters) == (compression == "blosc")  # kept by recovery
            assert {group[d].shape[0] for d in ("frames", "frame_id", "host_ns")} \
                == {kept[f"cam{cam}"]}
            check_frames(group, kept[f"cam{cam}"], cam)


# ---------------------------------------------------------------------- (d) bad inputs


def test_bad_inputs_raise_clear_errors(session_path: Path) -> None:
    writer = FrameWriter(session_path, {"cam0": SHAPE})
    with pytest.raises(HardwareError, match=r"uint16 array of shape \(64, 80\).*uint8 of shape"):
        writer.append("cam0", np.zeros(SHAPE, np.uint16), 1, 0, 0)
    with pytest.raises(HardwareError, match=r"shape \(80, 64\)"):
        writer.append("cam0", np.zeros((80, 64), np.uint8), 1, 0, 0)
    with pytest.raises(HardwareError, match="list"):
        writer.append("cam0", [[0]], 1, 0, 0)  # type: ignore[arg-type]
    with pytest.raises(InputDataError, match=r"unknown camera 'cam9'.*\['cam0'\]"):
        writer.append("cam9", pattern(0), 1, 0, 0)
    writer.append("cam0", pattern(0), 1, 0, 0)
    writer.close()
    writer.close()  # twice is harmless
    with pytest.raises(SessionError, match="closed"):
        writer.append("cam0", pattern(1), 2, 0, 0)
    with pytest.raises(SessionError, match="already exists"):
        FrameWriter(session_path, {"cam0": SHAPE})
    with pytest.raises(InputDataError, match="height, width"):
        FrameWriter(session_path, {"cam1": (64,)})  # type: ignore[dict-item]
    with pytest.raises(SessionError, match="does not exist"):
        FrameWriter(session_path.with_name("missing.h5"), {"cam0": SHAPE})
    with h5py.File(session_path, "r") as file:
        assert file["/acquisition/cameras/cam0/frames"].shape == (1, *SHAPE)


def test_full_queue_counts_drops_and_close_reports_them(session_path: Path) -> None:
    writer = FrameWriter(session_path, {"cam0": SHAPE}, threaded=True, queue_frames=1,
                         buffer_frames=1)
    for n in range(2000):
        writer.append("cam0", pattern(n), n + 1, n, n)
    with pytest.raises(DataLossError, match="dropped frames"):
        writer.close()
    assert writer.dropped["cam0"] > 0
    assert writer.written["cam0"] + writer.dropped["cam0"] == 2000
    with h5py.File(session_path, "r") as file:
        group = file["/acquisition/cameras/cam0"]
        assert group.attrs["writer_dropped_frames"] == writer.dropped["cam0"]
        assert complete_frames(group) == writer.written["cam0"]


def test_per_camera_queue_bound_protects_the_other_cameras(session_path: Path) -> None:
    """A camera that floods the queue loses its own frames, never another camera's."""
    writer = FrameWriter(session_path, {"cam0": SHAPE, "cam1": SHAPE}, threaded=True, queue_frames=100,
                         camera_queue_frames=5, buffer_frames=1)
    with writer._lock:  # hold the writer thread so that nothing leaves the queue meanwhile
        for n in range(50):
            writer.append("cam0", pattern(n), n + 1, n, n)
        for n in range(2):
            writer.append("cam1", pattern(n), n + 1, n, n)
        assert writer.camera_queue_fill == {"cam0": 1.0, "cam1": 0.4}  # 5 of 5, 2 of 5
        # the writer thread may already have taken one item off the queue (it waits on the lock)
        assert writer.queue_fill in (pytest.approx(0.06), pytest.approx(0.07))
        for n in range(2, 5):
            writer.append("cam1", pattern(n), n + 1, n, n)
    with pytest.raises(DataLossError):
        writer.close()
    assert writer.dropped == {"cam0": 45, "cam1": 0}
    assert writer.written == {"cam0": 5, "cam1": 5}


def test_streams_are_written_with_the_frames(session_path: Path) -> None:
    streams = {"/acquisition/teensy/trigger/edge_us": StreamSpec(np.int64, (), ("trigger",), "us"),
               "/acquisition/teensy/imu/raw": StreamSpec(np.uint8, (14,), ("sample", "byte"), "1")}
    with FrameWriter(session_path, {"cam0": SHAPE}, streams=streams) as writer:
        writer.append_rows("/acquisition/teensy/trigger/edge_us", np.arange(3) * 10_000)
        writer.append_rows("/acquisition/teensy/trigger/edge_us", [30_000])
        writer.append_rows("/acquisition/teensy/imu/raw", np.ones((2, 14)))
        with pytest.raises(InputDataError, match="shape"):
            writer.append_rows("/acquisition/teensy/imu/raw", np.ones((2, 13)))
        with pytest.raises(InputDataError, match="unknown stream"):
            writer.append_rows("/acquisition/nope", [1])
    with Session.open(session_path) as s:
        edges = s.read_array("/acquisition/teensy/trigger/edge_us")
        np.testing.assert_array_equal(edges.data, [0, 10_000, 20_000, 30_000])
        assert edges.units == "us" and edges.dims == ("trigger",)
        assert s.read_array("/acquisition/teensy/imu/raw").data.shape == (2, 14)


# ---------------------------------------------------------------------- (e) disk check


def test_disk_check(tmp_path: Path) -> None:
    rate = measure_write_rate(tmp_path, megabytes=8)
    assert rate > 0
    assert list(tmp_path.iterdir()) == []  # test file removed
    result = check_disk(tmp_path, required_mb_per_s=0.001, free_needed_gb=0.0, megabytes=8)
    assert result.mb_per_s > 0 and result.free_gb > 0
    with pytest.raises(HardwareError, match=r"writes [\d.]+ MB/s .* needs 1000000000.0 MB/s; "
                                            r"[\d.]+ GB free"):
        check_disk(tmp_path, required_mb_per_s=1e9, free_needed_gb=0.0, megabytes=8)
    with pytest.raises(HardwareError, match=r"has [\d.]+ GB free but the recording needs "
                                            r"1000000.0 GB"):
        check_disk(tmp_path, required_mb_per_s=0.0, free_needed_gb=1e6)
    with pytest.raises(HardwareError, match="does not exist"):
        measure_write_rate(tmp_path / "nope")
