"""Tests of the session file store (lab.session) and its provenance log."""

from __future__ import annotations

import datetime as dt
import hashlib
import importlib.util
import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

import lab
import lab.session as session_module
from lab.errors import (
    InputDataError,
    MissingDataError,
    NotASessionError,
    RigFileError,
    RunExistsError,
    SchemaVersionError,
    SessionError,
)
from lab.session import SCHEMA, SCHEMA_VERSION, LabeledArray, Session

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
GOLDEN = FIXTURES / "session-schema-1.0.0.h5"
RIG = 'name = "test-rig"\n[[camera]]\nname = "cam0"\n'
UVDIMS = ("frame", "camera", "marker", "xy")


# ---------------------------------------------------------------------- helpers


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def snapshot(path: Path) -> dict[str, Any]:
    """Everything in an HDF5 file (names, kinds, shapes, dtypes, values, attributes)."""

    def attrs(obj: h5py.HLObject) -> dict[str, str]:
        return {k: repr(obj.attrs[k].tolist() if isinstance(obj.attrs[k], np.ndarray)
                        else obj.attrs[k]) for k in obj.attrs}

    out: dict[str, Any] = {}
    with h5py.File(path, "r") as f:
        out["/"] = ("group", attrs(f))

        def visit(name: str, obj: h5py.HLObject) -> None:
            if isinstance(obj, h5py.Dataset):
                out[name] = ("dataset", obj.shape, str(obj.dtype),
                             repr(np.asarray(obj[()]).tolist()), attrs(obj))
            else:
                out[name] = ("group", attrs(obj))

        f.visititems(visit)
    return out


def make_session(path: Path) -> Path:
    """A session with a stream, a dataset, a labels run and a provenance record."""
    with Session.create(path, rig_toml=RIG) as s:
        stream = s.create_stream("/acquisition/cameras/cam0/timestamp_ns", dtype="int64",
                                 dims=("frame",), units="ns")
        stream.append([10, 20, 30])
        s.write_array("/sync/trigger_ns", np.array([1, 2, 3], dtype=np.int64),
                      dims=("trigger",), units="ns")
        with s.new_run("labels", "first") as run:
            run.write_array("uv", np.ones((2, 1, 3, 2)), dims=UVDIMS, units="px")
        s.log_step("label", {"n": 2}, "2024-01-01T00:00:00Z", "2024-01-01T00:00:01Z")
    return path


@pytest.fixture
def sess_path(tmp_path: Path) -> Path:
    return make_session(tmp_path / "session.h5")


def load_golden_script() -> Any:
    spec = importlib.util.spec_from_file_location("make_golden_session",
                                                  FIXTURES / "make_golden_session.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---------------------------------------------------------------------- create / open


def test_create_then_open_round_trips_root_attrs(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    before = dt.datetime.now(dt.UTC)
    with Session.create(path, rig_toml=RIG) as s:
        assert s.mode == "r+"
        created_id = s.session_id
    with Session.open(path) as s:
        attrs = s.read_attrs("/")
        assert s.mode == "r"
        assert s.rig_toml == RIG
    assert SCHEMA == "lab-session" and SCHEMA_VERSION == "1.0.0"
    assert attrs["schema"] == "lab-session"
    assert attrs["schema_version"] == "1.0.0"
    assert attrs["lab_version"] == lab.__version__
    assert attrs["session_id"] == created_id
    assert len(created_id) == 32 and int(created_id, 16) >= 0
    created = dt.datetime.fromisoformat(attrs["created_utc"])
    assert attrs["created_utc"].endswith("Z")
    assert created.utcoffset() == dt.timedelta(0)
    assert before - dt.timedelta(seconds=1) <= created <= before + dt.timedelta(minutes=1)
    assert attrs["modified_utc"] >= attrs["created_utc"]
    with h5py.File(path, "r") as f:  # the documented layout, read raw
        assert f["rig/rig_toml"].asstr()[()] == RIG
        assert f["rig"].attrs["sha256"] == hashlib.sha256(RIG.encode()).hexdigest()


def test_session_id_unique_per_file(tmp_path: Path) -> None:
    ids = set()
    for i in range(3):
        with Session.create(tmp_path / f"s{i}.h5") as s:
            ids.add(s.session_id)
    assert len(ids) == 3


def test_create_refuses_existing_file_unless_overwrite(tmp_path: Path) -> None:
    path = make_session(tmp_path / "s.h5")
    with Session.open(path) as s:
        old_id = s.session_id
    digest = sha256(path)
    with pytest.raises(SessionError, match="already exists") as info:
        Session.create(path)
    assert str(path) in str(info.value) and "overwrite" in str(info.value)
    assert sha256(path) == digest
    with Session.create(path, overwrite=True) as s:
        assert s.session_id != old_id
        assert not s.has("/sync") and s.runs("labels") == []
    assert sorted(os.listdir(tmp_path)) == ["s.h5"]  # no temporary file left


def test_failed_overwrite_leaves_old_file_and_no_temp(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    path = make_session(tmp_path / "s.h5")
    digest = sha256(path)

    def broken_replace(src: object, dst: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(session_module.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        Session.create(path, overwrite=True)
    assert sha256(path) == digest
    assert sorted(os.listdir(tmp_path)) == ["s.h5"]


def test_create_rejects_a_path_given_as_rig_text(tmp_path: Path) -> None:
    with pytest.raises(RigFileError, match="not TOML"):
        Session.create(tmp_path / "s.h5", rig_toml="rigs/sim rig.toml")
    assert not (tmp_path / "s.h5").exists()


def test_direct_construction_is_refused(tmp_path: Path) -> None:
    with pytest.raises(TypeError, match="Session.create"):
        Session(None, tmp_path / "x.h5", "r")  # type: ignore[arg-type]


def test_modified_utc_changes_on_write_but_not_on_read(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    with Session.create(path) as s:
        created = s.read_attrs("/")["modified_utc"]
    with Session.open(path, "r+") as s:  # opened for writing, nothing written
        pass
    with Session.open(path) as s:
        assert s.read_attrs("/")["modified_utc"] == created
    with Session.open(path, "r+") as s:
        s.write_array("/sync/trigger_ns", [1, 2], dims=("trigger",), units="ns")
    digest = sha256(path)
    with Session.open(path) as s:
        assert s.read_attrs("/")["modified_utc"] > created
    assert sha256(path) == digest  # a read-only open changes nothing


# ---------------------------------------------------------------------- arrays and attributes


def test_write_read_array_round_trip_with_labels(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    data = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    with Session.create(path) as s:
        written = s.write_array("sync/x//y", data, dims=("frame", "camera", "marker"), units="mm",
                                attrs={"note": "hello", "n": 3, "ok": True, "scale": 0.5,
                                       "cams": ["cam0", "cam1"], "video": Path("a/b.mkv"),
                                       "k": np.array([1.0, 2.0])})
        assert written == "/sync/x/y"
    with Session.open(path) as s:
        arr = s.read_array("/sync/x/y")
    assert isinstance(arr, LabeledArray)
    np.testing.assert_array_equal(arr.data, data)
    assert arr.data.dtype == np.float32
    assert arr.dims == ("frame", "camera", "marker")
    assert arr.units == "mm"
    assert arr.path == "/sync/x/y"
    assert arr.attrs["note"] == "hello" and arr.attrs["n"] == 3 and arr.attrs["ok"] is True
    assert arr.attrs["scale"] == 0.5 and arr.attrs["cams"] == ["cam0", "cam1"]
    assert arr.attrs["video"] == "a/b.mkv"
    np.testing.assert_array_equal(arr.attrs["k"], [1.0, 2.0])
    assert "dims" not in arr.attrs and "units" not in arr.attrs
    with h5py.File(path, "r") as f:  # stored as documented
        assert list(f["sync/x/y"].attrs["dims"]) == ["frame", "camera", "marker"]
        assert f["sync/x/y"].attrs["units"] == "mm"


def test_read_rows_reads_a_stretch_of_the_first_axis(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    data = np.arange(60, dtype=np.float32).reshape(10, 3, 2)
    with Session.create(path) as s:
        s.write_array("/sync/x", data, dims=("frame", "camera", "xy"), units="px")
        s.write_array("/sync/names", ["a", "b"], dims=("camera",), units="1")
    with Session.open(path) as s:
        rows = s.read_rows("/sync/x", 3, 7)
        np.testing.assert_array_equal(rows, data[3:7])
        assert rows.dtype == np.float32
        assert s.read_rows("/sync/x", 8, 20).shape == (2, 3, 2)       # clipped like a slice
        with pytest.raises(MissingDataError, match="is a group"):
            s.read_rows("/sync", 0, 1)
        with pytest.raises(InputDataError, match="expected a numeric array"):
            s.read_rows("/sync/names", 0, 1)
        with pytest.raises(MissingDataError):
            s.read_rows("/sync/nothing", 0, 1)


def test_string_arrays_round_trip_as_utf8(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    names = ["snout", "ohr_links_ä", "tail_base"]
    grid = np.array([["a", "bb"], ["ccc", "µ"]])
    with Session.create(path) as s:
        s.write_array("/sync/names", names, dims=("marker",), units="1")
        s.write_array("/sync/grid", grid, dims=("row", "col"), units="1")
        s.write_array("/sync/none", np.array([], dtype=str), dims=("marker",), units="1")
    with Session.open(path) as s:
        got = s.read_array("/sync/names")
        assert got.data.tolist() == names and got.data.dtype.kind == "U"
        assert s.read_array("/sync/grid").data.tolist() == grid.tolist()
        assert s.read_array("/sync/none").data.shape == (0,)
    with h5py.File(path, "r") as f:
        info = h5py.check_string_dtype(f["sync/names"].dtype)
        assert info is not None and info.encoding == "utf-8" and info.length is None


def test_wrong_dims_and_units_are_rejected_before_writing(tmp_path: Path) -> None:
    with Session.create(tmp_path / "s.h5") as s:
        with pytest.raises(ValueError, match=r"'/sync/a'.*name 2 axes but the array has 3"):
            s.write_array("/sync/a", np.zeros((2, 3, 4)), dims=("frame", "camera"), units="px")
        with pytest.raises(ValueError, match="unknown axis names"):
            s.write_array("/sync/a", np.zeros(3), dims=("bogus",), units="px")
        with pytest.raises(ValueError, match="unknown units"):
            s.write_array("/sync/a", np.zeros(3), dims=("frame",), units="furlong")
        with pytest.raises(TypeError, match="only str"):
            s.write_array("/sync/a", np.array([1, "x"], dtype=object), dims=("frame",), units="1")
        assert not s.has("/sync/a")


def test_missing_path_names_file_path_and_nearest_group(sess_path: Path) -> None:
    with Session.open(sess_path) as s:
        with pytest.raises(MissingDataError) as info:
            s.read_array("/sync/clock_map")
        msg = str(info.value)
        assert str(sess_path) in msg and "'/sync/clock_map'" in msg
        assert "'/sync'" in msg and "trigger_ns" in msg
        with pytest.raises(MissingDataError, match=r"nearest existing group '/' holds: "
                                                   r"acquisition, labels, provenance, rig, sync"):
            s.read_array("/detection/x/uv")
        with pytest.raises(MissingDataError, match=r"'/labels/first' in .* is a group.*uv"):
            s.read_array("/labels/first")


def test_write_read_attrs_and_reserved_names(sess_path: Path) -> None:
    with Session.open(sess_path, "r+") as s:
        s.write_attrs("/acquisition/imu/tibia_L", {"placement": "tibia_L", "rate_hz": 1000.0})
        s.write_attrs("/", {"experimenter": "ada"})
        with pytest.raises(ValueError, match="'schema'.*set by kinelab"):
            s.write_attrs("/", {"schema": "hacked"})
        with pytest.raises(ValueError, match="'units'"):
            s.write_attrs("/sync/trigger_ns", {"units": "mm"})
        with pytest.raises(TypeError, match="JSON"):
            s.write_attrs("/sync", {"board": {"squares": 5}})
        with pytest.raises(SessionError, match="new_run"):
            s.write_attrs("/labels/first", {"x": 1})
    with Session.open(sess_path) as s:
        assert s.read_attrs("/acquisition/imu/tibia_L") == {"placement": "tibia_L",
                                                            "rate_hz": 1000.0}
        attrs = s.read_attrs("/")
        assert attrs["experimenter"] == "ada" and attrs["schema"] == "lab-session"
        assert s.read_attrs("/sync/trigger_ns")["units"] == "ns"
        assert "board" not in s.read_attrs("/sync")


def test_acquisition_is_never_rewritten(sess_path: Path) -> None:
    with Session.open(sess_path, "r+") as s:
        for overwrite in (False, True):
            with pytest.raises(SessionError, match="never rewritten") as info:
                s.write_array("/acquisition/cameras/cam0/timestamp_ns", [1], dims=("frame",),
                              units="ns", overwrite=overwrite)
            assert str(sess_path) in str(info.value)
        with pytest.raises(SessionError, match="never rewritten"):
            s.create_stream("/acquisition/cameras/cam0/timestamp_ns", dtype="int64",
                            dims=("frame",), units="ns")
        np.testing.assert_array_equal(
            s.read_array("/acquisition/cameras/cam0/timestamp_ns").data, [10, 20, 30])
        # elsewhere, replacing needs overwrite=True
        with pytest.raises(SessionError, match="already exists; pass overwrite=True"):
            s.write_array("/sync/trigger_ns", [9], dims=("trigger",), units="ns")
        s.write_array("/sync/trigger_ns", [9], dims=("trigger",), units="ns", overwrite=True)
        np.testing.assert_array_equal(s.read_array("/sync/trigger_ns").data, [9])


def test_run_and_provenance_areas_refuse_direct_writes(sess_path: Path) -> None:
    with Session.open(sess_path, "r+") as s:
        with pytest.raises(SessionError, match="new_run"):
            s.write_array("/labels/other/uv", [1.0], dims=("frame",), units="px")
        with pytest.raises(SessionError, match="new_run"):
            s.write_array("/analysis/gait/x/y", [1.0], dims=("frame",), units="1")
        with pytest.raises(SessionError, match="log_step"):
            s.write_array("/provenance/log2", [1.0], dims=("frame",), units="1")
        with pytest.raises(SessionError, match="rig_toml"):
            s.write_attrs("/rig", {"sha256": "0"})
        assert s.runs("labels") == ["first"]


def test_read_only_session_refuses_every_write(sess_path: Path) -> None:
    digest = sha256(sess_path)
    with Session.open(sess_path, "r") as s:
        attempts = [
            lambda: s.write_array("/sync/new", [1], dims=("trigger",), units="ns"),
            lambda: s.write_attrs("/sync", {"a": 1}),
            lambda: s.create_stream("/acquisition/imu/x/gyro", dtype="f8", row_shape=(3,),
                                    dims=("sample", "xyz"), units="rad/s"),
            lambda: s.new_run("labels", "second"),
            lambda: s.log_step("x", {}, "2024-01-01T00:00:00Z", "2024-01-01T00:00:00Z"),
        ]
        for attempt in attempts:
            with pytest.raises(SessionError, match="read-only") as info:
                attempt()
            assert str(sess_path) in str(info.value) and "mode='r+'" in str(info.value)
        with pytest.raises(SessionError, match="read-only"), s.step("x", {}):
            pass
    assert sha256(sess_path) == digest


def test_closed_session_raises_session_error(sess_path: Path) -> None:
    s = Session.open(sess_path)
    s.close()
    s.close()  # harmless
    with pytest.raises(SessionError, match="is closed"):
        s.read_array("/sync/trigger_ns")


def test_describe_and_children(sess_path: Path) -> None:
    with Session.open(sess_path) as s:
        info = s.describe("/labels/first/uv")
        assert (info.shape, info.dtype, info.dims, info.units) == ((2, 1, 3, 2), "float64",
                                                                   UVDIMS, "px")
        assert s.describe("/labels/first").is_group
        assert s.children("/") == ["acquisition", "labels", "provenance", "rig", "sync"]
        assert s.has("/sync/trigger_ns") and not s.has("/sync/nothing")


# ---------------------------------------------------------------------- streams


def test_stream_appends_concatenate_and_survive_reopen(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    with Session.create(path) as s:
        gyro = s.create_stream("/acquisition/imu/tibia_L/gyro", dtype="float64", row_shape=(3,),
                               dims=("sample", "xyz"), units="rad/s", chunk_rows=4,
                               attrs={"placement": "tibia_L"})
        assert len(gyro) == 0
        assert gyro.append(np.ones((2, 3))) == 2
        assert gyro.append([0.5, 0.25, 0.125]) == 3  # one row
        assert gyro.append(np.zeros((0, 3))) == 3
        assert gyro.append(np.full((7, 3), 2.0, dtype=np.float32)) == 10
        ts = s.create_stream("/acquisition/imu/tibia_L/timestamp_ns", dtype="int64",
                             dims=("sample",), units="ns")
        for i in range(5):
            ts.append(i * 1000)
        ts.append(np.array([5000, 6000], dtype=np.int32))
    with h5py.File(path, "r") as f:
        ds = f["acquisition/imu/tibia_L/gyro"]
        assert ds.maxshape == (None, 3) and ds.chunks == (4, 3)
    with Session.open(path) as s:
        got = s.read_array("/acquisition/imu/tibia_L/gyro")
        expected = np.vstack([np.ones((2, 3)), [[0.5, 0.25, 0.125]], np.full((7, 3), 2.0)])
        np.testing.assert_array_equal(got.data, expected)
        assert got.dims == ("sample", "xyz") and got.units == "rad/s"
        assert got.attrs == {"placement": "tibia_L"}
        np.testing.assert_array_equal(s.read_array("/acquisition/imu/tibia_L/timestamp_ns").data,
                                      np.arange(7) * 1000)


def test_stream_rejects_wrong_shape_and_dtype(tmp_path: Path) -> None:
    with Session.create(tmp_path / "s.h5") as s:
        stream = s.create_stream("/acquisition/cameras/cam0/frame_id", dtype="int64",
                                 dims=("frame",), units="1")
        stream.append([1, 2])
        with pytest.raises(ValueError, match=r"rows of shape \(\).*\(2, 2\)") as info:
            stream.append([[1, 2], [3, 4]])
        assert "/acquisition/cameras/cam0/frame_id" in str(info.value)
        with pytest.raises(TypeError, match="holds int64; cannot append float64"):
            stream.append([1.5])
        with pytest.raises(ValueError, match="name 1 axes but the array has 2"):
            s.create_stream("/acquisition/x", dtype="f8", row_shape=(3,), dims=("sample",),
                            units="1")
        assert len(stream) == 2


def test_streams_flush_at_least_once_per_second(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    clock = [100.0]
    monkeypatch.setattr(session_module, "_monotonic", lambda: clock[0])
    flushes: list[float] = []
    original = Session.flush

    def spy(self: Session) -> None:
        flushes.append(clock[0])
        original(self)

    monkeypatch.setattr(Session, "flush", spy)
    with Session.create(tmp_path / "s.h5") as s:
        stream = s.create_stream("/acquisition/cameras/cam0/timestamp_ns", dtype="int64",
                                 dims=("frame",), units="ns")
        flushes.clear()
        for t in (100.2, 100.5, 100.99, 101.1, 101.5, 102.25, 102.3):
            clock[0] = t
            stream.append([int(t * 1e9)])
        assert flushes == [101.1, 102.25]
        clock[0] = 102.4
    assert flushes[-1] == 102.4  # and on close


CRASH_SCRIPT = textwrap.dedent("""
    import os, sys
    import numpy as np
    import lab.session as sm
    path = sys.argv[1]
    s = sm.Session.create(path)
    a = s.create_stream("/acquisition/cameras/cam0/frame_id", dtype="int64",
                        dims=("frame",), units="1")
    a.append([1, 2, 3])
    a.flush()                                  # explicit flush
    ticks = iter(range(0, 1000, 2))            # every call is 2 s later
    sm._monotonic = lambda: float(next(ticks))
    b = s.create_stream("/acquisition/imu/i0/timestamp_ns", dtype="int64",
                        dims=("sample",), units="ns")
    b.append([7, 8])                           # time-based flush
    run = s.new_run("labels", "crashed")
    run.write_array("uv", np.zeros((1, 1, 1, 2)), dims=("frame", "camera", "marker", "xy"),
                    units="px")
    s.flush()
    os._exit(0)                                # crash: no close, no commit
""")


@pytest.fixture(scope="module")
def crashed_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("crash") / "crashed.h5"
    result = subprocess.run([sys.executable, "-c", CRASH_SCRIPT, str(path)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    return path


def test_flushed_rows_survive_a_crash(crashed_session: Path) -> None:
    with Session.open(crashed_session) as s:
        np.testing.assert_array_equal(s.read_array("/acquisition/cameras/cam0/frame_id").data,
                                      [1, 2, 3])
        np.testing.assert_array_equal(s.read_array("/acquisition/imu/i0/timestamp_ns").data,
                                      [7, 8])
        assert s.runs("labels") == []  # the interrupted run is hidden
        assert any(n.startswith(".tmp-crashed-") for n in
                   s.children("/labels", include_hidden=True))


def test_crashed_run_is_removed_on_write_open(crashed_session: Path, tmp_path: Path,
                                             caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "copy.h5"
    path.write_bytes(crashed_session.read_bytes())
    caplog.set_level(logging.WARNING, logger="lab")
    with Session.open(path, "r+") as s:
        assert s.children("/labels", include_hidden=True) == []
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("incomplete run" in m and "/labels/.tmp-crashed-" in m for m in warnings)
    with Session.open(path) as s:
        assert s.runs("labels") == []


# ---------------------------------------------------------------------- runs


def test_run_commits_atomically(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    uv = np.arange(12.0).reshape(1, 2, 3, 2)
    with Session.create(path) as s:
        with s.new_run("labels", "manual") as run:
            out = run.write_array("uv", uv, dims=UVDIMS, units="px")
            run.write_array("marker_names", ["a", "b", "c"], dims=("marker",), units="1")
            run.write_array("cam0/K", np.eye(3), dims=("row", "col"), units="px")
            run.write_attrs("", {"source": "manual"})
            assert out == "/labels/manual/uv"
            assert s.runs("labels") == [] and not s.has("/labels/manual")
            np.testing.assert_array_equal(run.read_array("uv").data, uv)
        assert run.state == "committed"
        assert s.runs("labels") == ["manual"]
        assert s.children("/labels", include_hidden=True) == ["manual"]
        with pytest.raises(SessionError, match="committed"):
            run.write_array("late", [1.0], dims=("frame",), units="px")
    with Session.open(path) as s:
        np.testing.assert_array_equal(s.read_array("/labels/manual/uv").data, uv)
        assert s.read_array("/labels/manual/marker_names").data.tolist() == ["a", "b", "c"]
        np.testing.assert_array_equal(s.read_array("/labels/manual/cam0/K").data, np.eye(3))
        attrs = s.read_attrs("/labels/manual")
        assert attrs["kind"] == "labels" and attrs["lab_version"] == lab.__version__
        assert attrs["source"] == "manual"
        assert dt.datetime.fromisoformat(attrs["created_utc"]).utcoffset() == dt.timedelta(0)


@pytest.mark.parametrize("kind", ["labels", "analysis/gait"])
def test_exception_inside_run_leaves_file_identical(tmp_path: Path, kind: str) -> None:
    path = make_session(tmp_path / "s.h5")
    before = snapshot(path)
    with Session.open(path, "r+") as s:
        with pytest.raises(RuntimeError, match="boom"), s.new_run(kind, "broken") as run:
            run.write_array("uv", np.zeros((1, 1, 1, 2)), dims=UVDIMS, units="px")
            run.write_attrs("", {"x": 1})
            raise RuntimeError("boom")
        assert run.state == "aborted"
        assert "broken" not in s.runs(kind)
    assert snapshot(path) == before


def test_existing_run_raises_at_start_unless_overwrite(sess_path: Path) -> None:
    with Session.open(sess_path, "r+") as s:
        with pytest.raises(RunExistsError) as info:
            s.new_run("labels", "first")
        msg = str(info.value)
        assert str(sess_path) in msg and "'first'" in msg and "overwrite" in msg
        assert s.children("/labels", include_hidden=True) == ["first"]  # no work started


def test_overwrite_replaces_run_at_commit(sess_path: Path) -> None:
    with Session.open(sess_path, "r+") as s:
        old_created = s.read_attrs("/labels/first")["created_utc"]
        with s.new_run("labels", "first", overwrite=True) as run:
            run.write_array("uv", np.full((1, 1, 1, 2), 7.0), dims=UVDIMS, units="px")
            # the old run stays readable until the commit
            assert s.read_array("/labels/first/uv").data.shape == (2, 1, 3, 2)
        assert s.children("/labels", include_hidden=True) == ["first"]
    with Session.open(sess_path) as s:
        np.testing.assert_array_equal(s.read_array("/labels/first/uv").data,
                                      np.full((1, 1, 1, 2), 7.0))
        assert s.read_attrs("/labels/first")["created_utc"] > old_created


def test_exception_during_overwrite_keeps_old_run(sess_path: Path) -> None:
    before = snapshot(sess_path)
    with Session.open(sess_path, "r+") as s:
        with pytest.raises(KeyError), s.new_run("labels", "first", overwrite=True) as run:
            run.write_array("uv", np.zeros((5, 1, 3, 2)), dims=UVDIMS, units="px")
            raise KeyError("mid-way")
        np.testing.assert_array_equal(s.read_array("/labels/first/uv").data,
                                      np.ones((2, 1, 3, 2)))
    assert snapshot(sess_path) == before


def test_run_names_and_kinds_are_validated(sess_path: Path) -> None:
    with Session.open(sess_path, "r+") as s:
        for bad in ("", "a/b", ".hidden", " padded"):
            with pytest.raises(SessionError, match="invalid run name") as info:
                s.new_run("labels", bad)
            assert str(sess_path) in str(info.value)
        for bad_kind in ("label", "analysis", "analysis/", "acquisition", "analysis/a/b"):
            with pytest.raises(ValueError, match="unknown run kind"):
                s.new_run(bad_kind, "x")
        assert s.children("/labels", include_hidden=True) == ["first"]
        with s.new_run("ground_truth", "sim") as run:
            run.write_array("joints", np.zeros((2, 3, 3)), dims=("frame", "joint", "xyz"),
                            units="mm")
        assert s.runs("ground_truth") == ["sim"]


def test_latest_run_is_the_last_committed(sess_path: Path) -> None:
    with Session.open(sess_path, "r+") as s:
        for name in ("zeta", "alpha"):
            with s.new_run("labels", name) as run:
                run.write_array("uv", np.zeros((1, 1, 1, 2)), dims=UVDIMS, units="px")
        assert s.runs("labels") == ["alpha", "first", "zeta"]
        assert s.latest_run("labels") == "alpha"
        assert s.runs("detection") == []
        with pytest.raises(MissingDataError, match=r"no detection run") as info:
            s.latest_run("detection")
        assert str(sess_path) in str(info.value)


def test_stale_groups_hidden_read_only_and_cleaned_on_write_open(
        sess_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with h5py.File(sess_path, "r+") as f:  # what a crash leaves behind
        f.create_group("labels/.tmp-second-0badc0de").create_dataset("uv", data=[1.0])
        f.create_group("analysis/gait/.tmp-g-00000000")
        f.move("labels/first", "labels/.old-first-12345678")  # crash mid-replacement
    with Session.open(sess_path) as s:
        assert s.runs("labels") == [] and s.runs("analysis/gait") == []
    caplog.set_level(logging.WARNING, logger="lab")
    with Session.open(sess_path, "r+") as s:
        assert s.children("/labels", include_hidden=True) == ["first"]
        assert s.children("/analysis/gait", include_hidden=True) == []
        np.testing.assert_array_equal(s.read_array("/labels/first/uv").data, np.ones((2, 1, 3, 2)))
    text = " ".join(r.getMessage() for r in caplog.records)
    assert "/labels/.tmp-second-0badc0de" in text and "/analysis/gait/.tmp-g-00000000" in text
    assert "restored" in text and "/labels/first" in text


def test_close_discards_run_never_committed(sess_path: Path) -> None:
    before = snapshot(sess_path)
    s = Session.open(sess_path, "r+")
    run = s.new_run("labels", "forgotten")
    run.write_array("uv", np.zeros((1, 1, 1, 2)), dims=UVDIMS, units="px")
    s.close()
    assert run.state == "aborted"
    assert snapshot(sess_path) == before


# ---------------------------------------------------------------------- bad inputs


def test_text_file_named_h5_is_not_a_session(tmp_path: Path) -> None:
    path = tmp_path / "notes.h5"
    path.write_text("frame,u,v\n1,2,3\n")
    with pytest.raises(NotASessionError) as info:
        Session.open(path)
    msg = str(info.value)
    assert str(path) in msg and "text file" in msg and "'frame,u,v'" in msg
    assert "not an HDF5 file" in msg


def test_empty_and_binary_files_are_described(tmp_path: Path) -> None:
    empty = tmp_path / "empty.h5"
    empty.write_bytes(b"")
    with pytest.raises(NotASessionError, match=r"empty\.h5.*an empty file"):
        Session.open(empty)
    png = tmp_path / "image.h5"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(NotASessionError, match=r"image\.h5.*a PNG image"):
        Session.open(png)
    with pytest.raises(NotASessionError, match="is a directory"):
        Session.open(tmp_path)


def test_plain_hdf5_file_is_not_a_session(tmp_path: Path) -> None:
    path = tmp_path / "plain.h5"
    with h5py.File(path, "w") as f:
        f["data"] = [1, 2, 3]
    with pytest.raises(NotASessionError) as info:
        Session.open(path, "r+")
    assert str(info.value) == (f"'{path}' is an HDF5 file but not a kinelab session: root "
                               "attribute 'schema' is missing (expected 'lab-session')")
    with h5py.File(path, "r+") as f:
        f.attrs["schema"] = "nwb"
    with pytest.raises(NotASessionError, match=r"'schema' is 'nwb', expected 'lab-session'"):
        Session.open(path)


def _session_with_version(tmp_path: Path, version: str) -> Path:
    path = make_session(tmp_path / f"v{version}.h5")
    with h5py.File(path, "r+") as f:
        f.attrs["schema_version"] = version
    return path


@pytest.mark.parametrize("mode", ["r", "r+"])
def test_unknown_major_version_is_refused_without_touching_the_file(tmp_path: Path,
                                                                    mode: str) -> None:
    path = _session_with_version(tmp_path, "2.0.0")
    with h5py.File(path, "r+") as f:  # a crash leftover that r+ would otherwise clean
        f.create_group("labels/.tmp-x-00000000")
    digest = sha256(path)
    with pytest.raises(SchemaVersionError) as info:
        Session.open(path, mode)
    msg = str(info.value)
    assert str(path) in msg
    assert (f"written by schema 2.0.0; this kinelab ({lab.__version__}) reads schema 1.x; "
            "upgrade kinelab") in msg
    assert sha256(path) == digest


def test_malformed_or_missing_version_is_refused(tmp_path: Path) -> None:
    path = _session_with_version(tmp_path, "one")
    with pytest.raises(SchemaVersionError, match=r"'schema_version' is 'one', expected a "
                                                 r"semantic version"):
        Session.open(path)
    with h5py.File(path, "r+") as f:
        del f.attrs["schema_version"]
    with pytest.raises(SchemaVersionError, match="lacks the root attribute 'schema_version'"):
        Session.open(path)


def test_newer_minor_version_opens_with_a_warning(tmp_path: Path,
                                                  caplog: pytest.LogCaptureFixture) -> None:
    path = _session_with_version(tmp_path, "1.3.0")
    caplog.set_level(logging.WARNING, logger="lab")
    with Session.open(path) as s:
        np.testing.assert_array_equal(s.read_array("/sync/trigger_ns").data, [1, 2, 3])
        assert s.schema_version == "1.3.0"
    assert any("1.3.0" in r.getMessage() and "newer" in r.getMessage() for r in caplog.records)


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "nope.h5"
    for mode in ("r", "r+"):
        with pytest.raises(SessionError, match="does not exist") as info:
            Session.open(path, mode)
        assert str(path) in str(info.value)
    assert not path.exists()
    with pytest.raises(SessionError, match=r"directory .*missing.* does not exist"):
        Session.create(tmp_path / "missing" / "s.h5")


def test_session_dataset_without_dims_is_reported(sess_path: Path) -> None:
    with h5py.File(sess_path, "r+") as f:
        f["sync/raw"] = [1, 2]
        f["sync/bad"] = [[1, 2]]
        f["sync/bad"].attrs["dims"] = np.array(["frame"], dtype=h5py.string_dtype())
        f["sync/bad"].attrs["units"] = "1"
    with Session.open(sess_path) as s:
        with pytest.raises(SessionError, match=r"'/sync/raw' in .* has no 'dims' attribute"):
            s.read_array("/sync/raw")
        with pytest.raises(SessionError, match=r"'dims' \['frame'\] for 1 axes but its shape"):
            s.read_array("/sync/bad")


# ---------------------------------------------------------------------- golden file


def test_golden_file_reads_with_documented_values() -> None:
    digest = sha256(GOLDEN)
    assert GOLDEN.stat().st_size < 64 * 1024
    with Session.open(GOLDEN) as s:
        attrs = s.read_attrs("/")
        assert attrs == {"schema": "lab-session", "schema_version": "1.0.0",
                         "session_id": "5e55101d00c0ffee0123456789abcdef",
                         "created_utc": "2024-03-01T09:30:00.000000Z", "lab_version": "0.1.0",
                         "modified_utc": "2024-03-01T09:31:00.000000Z"}
        assert s.rig_toml is not None and s.rig_toml.startswith('name = "golden"')
        assert s.runs("labels") == ["manual"] and s.latest_run("labels") == "manual"
        uv = s.read_array("/labels/manual/uv")
        assert uv.dims == UVDIMS and uv.units == "px" and uv.data.shape == (3, 2, 4, 2)
        np.testing.assert_array_equal(uv.data[0, 0, 0], [100.0, 200.0])
        np.testing.assert_array_equal(uv.data[1, 1, 3], [111.75, 211.75])
        assert np.isnan(uv.data[1, 0, 2]).all() and np.isnan(uv.data[2, 1]).all()
        assert np.isnan(uv.data).sum() == 2 + 4 * 2
        names = s.read_array("/labels/manual/marker_names")
        assert names.data.tolist() == ["snout", "ear_L", "ear_R", "tail_base"]
        assert names.dims == ("marker",)
        frame = s.read_array("/labels/manual/frame")
        assert frame.data.tolist() == [0, 5, 10] and frame.data.dtype == np.int64
        run_attrs = s.read_attrs("/labels/manual")
        assert run_attrs["kind"] == "labels" and run_attrs["created_utc"].endswith("Z")
        cam = s.read_attrs("/acquisition/cameras/cam0")
        assert cam["width"] == 640 and cam["pixel_format"] == "Mono8"
        assert s.read_array("/acquisition/cameras/cam0/trigger_index").data.tolist() == \
            [0, 1, 2, -1, 4]
        trig = s.read_array("/sync/trigger_ns")
        assert trig.units == "ns" and trig.data.tolist() == [0, 10**7, 2 * 10**7, 3 * 10**7,
                                                             4 * 10**7]
        (record,) = s.provenance()
    assert record["command"] == "label" and record["status"] == "ok"
    assert record["parameters"] == {"source": "manual", "annotator": "Käthe",
                                    "frames": [0, 5, 10]}
    assert sha256(GOLDEN) == digest


def test_golden_file_is_what_its_script_writes(tmp_path: Path) -> None:
    script = load_golden_script()
    fresh = tmp_path / "fresh.h5"
    script.write_golden(fresh)
    assert snapshot(fresh) == snapshot(GOLDEN)
    with Session.open(GOLDEN) as s:
        np.testing.assert_array_equal(s.read_array("/labels/manual/uv").data, script.golden_uv())
        assert s.provenance() == [script.PROVENANCE]
