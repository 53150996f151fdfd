"""Tests of the provenance log (lab.provenance) through Session.log_step / Session.step."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

import lab
from lab.provenance import format_utc, to_jsonable
from lab.session import Session


def test_log_step_appends_json_records_in_order(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    start = dt.datetime(2024, 5, 1, 12, 0, tzinfo=dt.UTC)
    with Session.create(path) as s:
        s.log_step("simulate", {"seed": np.int64(3), "rate": np.float32(0.5), "out": Path("/x/y"),
                                "flags": np.array([True, False]), "cams": ("a", "b")},
                   start, start + dt.timedelta(seconds=2), outputs=["/ground_truth/sim"])
        s.log_step("calibrate", {}, "2024-05-01T14:00:00+02:00", "2024-05-01T12:00:05Z",
                   status="failed")
    with h5py.File(path, "r") as f:  # raw: one JSON text per element
        raw = [json.loads(t) for t in f["provenance/log"].asstr()[()]]
        assert f["provenance/log"].maxshape == (None,)
    with Session.open(path) as s:
        records = s.provenance()
    assert records == raw
    assert [r["command"] for r in records] == ["simulate", "calibrate"]
    first = records[0]
    assert first["parameters"] == {"seed": 3, "rate": 0.5, "out": "/x/y", "flags": [True, False],
                                   "cams": ["a", "b"]}
    assert first["started_utc"] == "2024-05-01T12:00:00.000000Z"
    assert first["ended_utc"] == "2024-05-01T12:00:02.000000Z"
    assert first["lab_version"] == lab.__version__ and first["status"] == "ok"
    assert first["outputs"] == ["/ground_truth/sim"]
    assert records[1]["started_utc"] == "2024-05-01T12:00:00.000000Z"  # converted to UTC
    assert records[1]["status"] == "failed"


def test_step_records_only_successful_blocks(tmp_path: Path) -> None:
    with Session.create(tmp_path / "s.h5") as s:
        with s.step("simulate", {"frames": 10}) as step:
            with s.new_run("ground_truth", "sim") as run:
                step.add_output(run.write_array("joints", np.zeros((10, 2, 3)),
                                                dims=("frame", "joint", "xyz"), units="mm"))
            step.parameters["seed_used"] = 42
        with pytest.raises(ZeroDivisionError), s.step("reconstruct", {"iterations": 5}):
            _ = 1 / 0
        records = s.provenance()
    assert [r["command"] for r in records] == ["simulate"]
    rec = records[0]
    assert rec["parameters"] == {"frames": 10, "seed_used": 42}
    assert rec["outputs"] == ["/ground_truth/sim/joints"]
    assert rec["started_utc"] <= rec["ended_utc"]


def test_unserialisable_parameters_are_rejected_up_front(tmp_path: Path) -> None:
    ran = []
    with Session.create(tmp_path / "s.h5") as s:
        with pytest.raises(TypeError, match=r"parameters\.solver\.callback is a builtins"):
            with s.step("fit", {"solver": {"callback": print}}):
                ran.append(True)
        with pytest.raises(ValueError, match=r"parameters\.tol is nan"):
            s.log_step("fit", {"tol": float("nan")}, "2024-01-01T00:00:00Z",
                       "2024-01-01T00:00:01Z")
        with pytest.raises(TypeError, match="keys must be str"):
            s.log_step("fit", {"map": {1: "a"}}, "2024-01-01T00:00:00Z", "2024-01-01T00:00:01Z")
        with pytest.raises(ValueError, match="no timezone"):
            s.log_step("fit", {}, dt.datetime(2024, 1, 1), dt.datetime(2024, 1, 1))
        with pytest.raises(ValueError, match="ends .* before it starts"):
            s.log_step("fit", {}, "2024-01-01T00:00:05Z", "2024-01-01T00:00:01Z")
        assert s.provenance() == [] and not s.has("/provenance")
    assert ran == []


def test_to_jsonable_converts_numpy_paths_and_models() -> None:
    class Model:  # quacks like a pydantic model
        def model_dump(self, mode: str) -> dict[str, object]:
            assert mode == "json"
            return {"fps": 100}

    converted = to_jsonable({"a": np.float64(1.5), "b": [np.int32(2), Path("x/y")],
                             "c": {"d": np.bool_(True)}, "m": Model(), "s": {"b", "a"}})
    assert converted == {"a": 1.5, "b": [2, "x/y"], "c": {"d": True}, "m": {"fps": 100},
                         "s": ["a", "b"]}
    assert json.loads(json.dumps(converted)) == converted
    assert type(converted["a"]) is float and type(converted["b"][0]) is int


def test_format_utc_normalises_to_utc_with_z() -> None:
    assert format_utc("2024-05-01T14:00:00+02:00") == "2024-05-01T12:00:00.000000Z"
    assert format_utc(dt.datetime(2024, 5, 1, 12, tzinfo=dt.UTC)) == \
        "2024-05-01T12:00:00.000000Z"
    with pytest.raises(ValueError, match="not ISO 8601"):
        format_utc("yesterday")
