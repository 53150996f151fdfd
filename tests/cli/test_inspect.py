"""Tests of ``lab inspect`` and the tree description behind it (lab.inspect_tree)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from lab.cli.main import run
from lab.errors import SessionError
from lab.inspect_tree import render_text, session_tree
from lab.session import Session

GOLDEN = Path(__file__).resolve().parents[1] / "fixtures" / "session-schema-1.0.0.h5"


@pytest.fixture
def session_file(tmp_path: Path) -> Path:
    path = tmp_path / "rec.h5"
    with Session.create(path, rig_toml='name = "sim"\n') as s:
        gyro = s.create_stream("/acquisition/imu/tibia_L/gyro", dtype="float64", row_shape=(3,),
                               dims=("sample", "xyz"), units="rad/s")
        gyro.append(np.zeros((6, 3)))
        s.write_attrs("/acquisition/imu/tibia_L", {"placement": "tibia_L"})
        with s.step("simulate", {"seed": 7, "rig": "rigs/sim.toml"}) as step:
            with s.new_run("reconstruction", "ukf") as r:
                step.add_output(r.write_array("joints", np.zeros((4, 5, 3)),
                                              dims=("frame", "joint", "xyz"), units="mm"))
                r.write_attrs("", {"method": "unscented RTS"})
    return path


def test_tree_lists_datasets_runs_and_provenance(session_file: Path) -> None:
    with Session.open(session_file) as s:
        text = render_text(session_tree(s))
    lines = [line.strip() for line in text.splitlines()]
    assert "gyro  (6, 3)  float64  dims (sample, xyz)  units rad/s" in lines
    assert "joints  (4, 5, 3)  float64  dims (frame, joint, xyz)  units mm" in lines
    assert "@kind = reconstruction" in lines and "@method = unscented RTS" in lines
    assert "@placement = tibia_L" in lines
    assert "schema = lab-session" in lines and "schema_version = 1.0.0" in lines
    assert "provenance (1 record)" in lines
    assert any(line.startswith("1. simulate  [ok]") for line in lines)
    assert "seed = 7" in lines and "/reconstruction/ukf/joints" in lines


def test_tree_marks_incomplete_runs(session_file: Path) -> None:
    with h5py.File(session_file, "r+") as f:
        f.create_group("labels/.tmp-x-00000000")
    with Session.open(session_file) as s:
        text = render_text(session_tree(s))
    assert ".tmp-x-00000000  (incomplete run left by an interrupted step" in text


def test_tree_shortens_long_values_unless_full(session_file: Path) -> None:
    with Session.open(session_file, "r+") as s:
        s.write_attrs("/acquisition", {"note": "x" * 200})
    with Session.open(session_file) as s:
        short = render_text(session_tree(s, max_value_chars=40))
        full = render_text(session_tree(s, max_value_chars=None))
    assert "@note = " + "x" * 39 + "…" in short and "x" * 41 not in short
    assert "@note = " + "x" * 200 in full


def test_cli_inspect_prints_the_tree(session_file: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    code = run(["inspect", str(session_file)])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "rec.h5" in out
    assert "gyro  (6, 3)  float64  dims (sample, xyz)  units rad/s" in out
    assert "joints  (4, 5, 3)  float64  dims (frame, joint, xyz)  units mm" in out
    assert "1. simulate  [ok]" in out and "seed = 7" in out


def test_cli_inspect_reads_the_golden_file(capsys: pytest.CaptureFixture[str]) -> None:
    code = run(["inspect", str(GOLDEN)])
    out, _ = capsys.readouterr()
    assert code == 0
    assert "uv  (3, 2, 4, 2)  float64  dims (frame, camera, marker, xy)  units px" in out
    assert "marker_names  (4,)  str  dims (marker)  units 1" in out
    assert "1. label  [ok]" in out and "annotator = Käthe" in out


@pytest.mark.parametrize("content", [b"just some notes\n", None])
def test_cli_inspect_refuses_a_non_session(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                           content: bytes | None) -> None:
    path = tmp_path / "notes.h5"
    if content is None:
        with h5py.File(path, "w") as f:
            f["x"] = [1]
    else:
        path.write_bytes(content)
    code = run(["inspect", str(path)])
    out, err = capsys.readouterr()
    assert code == SessionError.exit_code == 4
    joined = " ".join(err.split())
    assert joined.startswith("error:") and "notes.h5" in joined
    assert "not a kinelab session" in joined
    assert "Traceback" not in err and out == ""


def test_cli_inspect_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = run(["inspect", str(tmp_path / "absent.h5")])
    _, err = capsys.readouterr()
    assert code == 4
    assert "absent.h5" in err and "does not exist" in " ".join(err.split())
    assert "Traceback" not in err
