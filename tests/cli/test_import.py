"""`lab import acm` and `lab import dlc`: runs written, provenance, summaries, and bad input
that leaves the session unchanged (or not created)."""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from detect.session_io import read_detections, read_labels
from lab.cli.main import run
from lab.session import Session
from recon.camera import CameraSet, look_at
from recon.rotations import rotation_matrix_from_rvec
from recon.session_io import read_calibration
from recon.skeleton import load_skeleton

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data" / "acm-rig-20210511"
ACM_RIG = ROOT / "rigs" / "acm-table-2021.toml"
SIM_RIG = ROOT / "rigs" / "sim-4cam.toml"  # cam0..cam3, 1280 x 1024, 40 mm squares
realdata = pytest.mark.skipif(not DATA.exists(), reason=f"real ACM data not found at {DATA}")

SKELETON = load_skeleton("acm-rodent")
SPOTS = sorted(a for a in SKELETON.marker_aliases if a.startswith("spot_"))


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _save_object(path: Path, value: object) -> Path:
    np.save(path, np.array(value, dtype=object), allow_pickle=True)
    return path


# ------------------------------------------------------------------------------ small files


@pytest.fixture
def acm_files(tmp_path: Path) -> dict[str, object]:
    """Tiny ACM files for the 4 cameras of the simulated rig."""
    folder = tmp_path / "acm"
    folder.mkdir()
    cameras = CameraSet.create(
        look_at(f"cam{i}", (900 * np.cos(a), 900 * np.sin(a), 800), (0, 0, 0),
                focal_px=1500.0, image_size=(1280, 1024))
        for i, a in enumerate(np.linspace(0, 2 * np.pi, 4, endpoint=False)))
    coord = rotation_matrix_from_rvec(np.array([0.1, 0.2, 0.3]))
    origin = np.array([1.0, 2.0, 3.0])
    rotations = np.stack([c.rotation @ coord.T for c in cameras])
    _save_object(folder / "multicalibration.npy", {
        "A_fit": np.array([[c.fx, c.cx, c.fy, c.cy] for c in cameras]),
        "k_fit": np.zeros((4, 5)), "RX1_fit": rotations,
        "tX1_fit": np.stack([c.translation_mm / 40.0 - r @ origin
                             for c, r in zip(cameras, rotations)]),
        "headers": [{"w": 1280, "h": 1024} for _ in range(4)]})
    _save_object(folder / "origin_coord.npy", {"origin": origin, "coord": coord})
    uv = np.full((4, 2), np.nan)
    uv[1] = [100.0, 200.0]
    np.savez(folder / "labels_manual.npz", np.array(
        {20: {"spot_knee_left": uv, "spot_unknown": uv},
         10: {"spot_head_001": np.arange(8.0).reshape(4, 2)}}, dtype=object))
    values = np.full((2, 4, len(SPOTS), 3), 0.5)
    values[..., :2] = 321.0
    _save_object(folder / "labels_dlc_000010_000011.npy",
                 {"frame_list": np.array([10, 11]), "labels_all": values})
    return {"dir": folder, "labels": folder / "labels_manual.npz",
            "detections": folder / "labels_dlc_000010_000011.npy", "cameras": cameras}


def test_acm_import_creates_a_session_with_every_run(tmp_path: Path, acm_files,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "session.h5"
    code = run(["import", "acm", str(session), "--rig", str(SIM_RIG), "--calibration-dir",
                str(acm_files["dir"]), "--labels", str(acm_files["labels"]), "--detections",
                str(acm_files["detections"])])
    out = capsys.readouterr().out
    assert code == 0, out
    assert f"created session: {session}" in out
    assert "/labels/acm-manual  2 frames, 4 cameras (cam0, cam1, cam2, cam3), 5 labelled " \
           "points; 2 marker names mapped" in out
    assert "unknown names (ignored): spot_unknown" in out
    assert "40 mm per board square" in out  # the rig's board by default
    with Session.open(session) as s:
        assert s.rig_toml == SIM_RIG.read_text()
        cameras = read_calibration(s, "acm")
        labels = read_labels(s, "acm-manual")
        detections = read_detections(s, "labels_dlc_000010_000011")
        records = s.provenance()
    np.testing.assert_allclose(cameras.translation_mm, acm_files["cameras"].translation_mm,
                               atol=1e-9)
    assert cameras.names == ("cam0", "cam1", "cam2", "cam3")
    np.testing.assert_array_equal(labels.frames, [10, 20])
    np.testing.assert_array_equal(labels.uv[0, :, SKELETON.marker_index("head_001")],
                                  np.arange(8.0).reshape(4, 2))
    np.testing.assert_array_equal(labels.uv[1, 1, SKELETON.marker_index("knee_L")], [100, 200])
    assert detections.uv.shape == (2, 4, 43, 2) and detections.model == "DeepLabCut (ACM export)"
    assert np.all(detections.uv == 321.0) and np.all(detections.confidence == 0.5)
    assert [r["command"] for r in records] == ["import acm"]
    assert sorted(records[0]["outputs"]) == [
        "/calibration/acm", "/detection/labels_dlc_000010_000011", "/labels/acm-manual"]
    assert records[0]["parameters"]["square_mm"] == 40.0


def test_acm_import_into_an_existing_session(tmp_path: Path, acm_files,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "session.h5"
    labels = str(acm_files["labels"])
    assert run(["import", "acm", str(session), "--rig", str(SIM_RIG), "--labels", labels]) == 0
    before = _sha(session)
    assert run(["import", "acm", str(session), "--labels", labels]) == 4  # run exists
    assert "already has the labels run 'acm-manual'" in capsys.readouterr().err
    assert _sha(session) == before
    assert run(["import", "acm", str(session), "--labels", labels, "--labels-name", "again",
                "--multicalibration", str(acm_files["dir"] / "multicalibration.npy"),
                "--origin", str(acm_files["dir"] / "origin_coord.npy"), "--square-mm", "65"]) == 0
    assert "updated session" in capsys.readouterr().out
    assert run(["import", "acm", str(session), "--labels", labels, "--overwrite"]) == 0
    with Session.open(session) as s:
        assert s.runs("labels") == ["acm-manual", "again"]
        assert s.read_attrs("/calibration/acm")["source"].startswith("ACM calibration")
        assert s.provenance()[1]["parameters"]["square_mm"] == 65.0
        assert len(s.provenance()) == 3
    assert run(["import", "acm", str(session), "--rig", str(ACM_RIG), "--labels", labels,
                "--labels-name", "x"]) == 4
    assert "was created with another rig" in capsys.readouterr().err


@pytest.mark.parametrize("existing", [False, True], ids=["new session", "existing session"])
@pytest.mark.parametrize("break_input", ["cameras", "evil", "truncated", "missing"])
def test_bad_input_exits_5_and_changes_nothing(tmp_path: Path, acm_files, existing: bool,
                                               break_input: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "session.h5"
    if existing:
        assert run(["import", "acm", str(session), "--rig", str(SIM_RIG), "--labels",
                    str(acm_files["labels"]), "--labels-name", "first"]) == 0
        before = _sha(session)
    bad = tmp_path / "bad_labels.npz"
    target = tmp_path / "ran"
    if break_input == "cameras":
        np.savez(bad, np.array({1: {"spot_knee_left": np.zeros((3, 2))}}, dtype=object))
    elif break_input == "evil":
        np.savez(bad, np.array({1: {"spot_knee_left": _Evil(target)}}, dtype=object))
    elif break_input == "truncated":
        data = acm_files["labels"].read_bytes()
        bad.write_bytes(data[: len(data) // 2])
    capsys.readouterr()
    # the calibration and detections are fine; the bad labels must stop everything
    code = run(["import", "acm", str(session), "--rig", str(SIM_RIG), "--calibration-dir",
                str(acm_files["dir"]), "--detections", str(acm_files["detections"]),
                "--labels", str(bad)] if not existing else
               ["import", "acm", str(session), "--calibration-dir", str(acm_files["dir"]),
                "--detections", str(acm_files["detections"]), "--labels", str(bad)])
    err = capsys.readouterr().err
    assert code == 5, err
    assert "error: " in err and "bad_labels.npz" in err and "Traceback" not in err
    assert not target.exists()
    if existing:
        assert _sha(session) == before
    else:
        assert not session.exists()
        assert not list(tmp_path.glob(".session.h5*"))


class _Evil:
    def __init__(self, target: Path) -> None:
        self.target = target

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return os.system, (f"touch '{self.target}'",)


def test_usage_and_session_errors(tmp_path: Path, acm_files,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "s.h5"
    labels = str(acm_files["labels"])
    assert run(["import", "acm", str(session), "--labels", labels]) == 4  # no session, no rig
    assert "does not exist; give --rig" in capsys.readouterr().err
    assert run(["import", "acm", str(session), "--rig", str(SIM_RIG)]) == 2
    assert "nothing to import" in capsys.readouterr().err
    assert run(["import", "acm", str(session), "--rig", str(SIM_RIG), "--calibration-dir",
                str(acm_files["dir"]), "--origin", "x.npy"]) == 2
    assert run(["import", "acm", str(session), "--rig", str(SIM_RIG), "--multicalibration",
                "x.npy"]) == 2
    assert run(["import", "acm", str(session), "--rig", str(SIM_RIG), "--name", "d",
                "--labels", labels]) == 2
    assert not session.exists()
    assert run(["import", "acm", str(tmp_path / "t.h5"), "--rig", str(tmp_path / "no.toml"),
                "--labels", labels]) == 3
    assert not (tmp_path / "t.h5").exists()


def test_a_stored_rig_with_a_relative_skeleton_needs_skeleton(tmp_path: Path, acm_files,
                                                              capsys) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text(SIM_RIG.read_text().replace('skeleton = "acm-rodent"', 'skeleton = "my.toml"'))
    (tmp_path / "my.toml").write_text(SKELETON.definition_toml)
    session = tmp_path / "s.h5"
    labels = str(acm_files["labels"])
    assert run(["import", "acm", str(session), "--rig", str(rig), "--labels", labels]) == 0
    capsys.readouterr()
    assert run(["import", "acm", str(session), "--labels", labels, "--labels-name", "b"]) == 3
    assert "give --skeleton" in capsys.readouterr().err
    assert run(["import", "acm", str(session), "--labels", labels, "--labels-name", "b",
                "--skeleton", str(tmp_path / "my.toml")]) == 0
    assert run(["import", "acm", str(session), "--labels", labels, "--labels-name", "c",
                "--skeleton", "acm-rodent"]) == 0


# ------------------------------------------------------------------------------ DeepLabCut


LABELS_CSV = """scorer,,,me,me,me,me
bodyparts,,,knee_L,knee_L,nose,nose
coords,,,x,y,x,y
labeled-data,{video},img0003.png,1.5,2.5,9,9
labeled-data,{video},img0001.png,3,4,,
"""
DETECTIONS_CSV = """scorer,DLC_net,DLC_net,DLC_net
bodyparts,spot_knee_right,spot_knee_right,spot_knee_right
coords,x,y,likelihood
0,10,20,0.95
1,11,21,0.5
"""


def test_dlc_import(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "s.h5"
    files = []
    for cam in ("cam0", "cam2"):
        labels = tmp_path / f"CollectedData_me_{cam}.csv"
        labels.write_text(LABELS_CSV.format(video=cam))
        detections = tmp_path / f"{cam}DLC_net.csv"
        detections.write_text(DETECTIONS_CSV)
        files += ["--labels", f"{cam}={labels}", "--detections", f"{cam}={detections}"]
    code = run(["import", "dlc", str(session), "--rig", str(SIM_RIG), *files])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "/labels/dlc  2 frames, 4 cameras (cam0, cam1, cam2, cam3), 4 labelled points" in out
    assert "unknown names (ignored): nose" in out
    assert "cameras without a file (NaN): cam1, cam3" in out
    assert "2 with confidence > 0.9" in out
    with Session.open(session) as s:
        labels_read = read_labels(s, "dlc")
        detections_read = read_detections(s, "dlc")
        assert s.provenance()[0]["command"] == "import dlc"
    knee_l, knee_r = SKELETON.marker_index("knee_L"), SKELETON.marker_index("knee_R")
    np.testing.assert_array_equal(labels_read.frames, [1, 3])
    np.testing.assert_array_equal(labels_read.uv[:, 2, knee_l], [[3, 4], [1.5, 2.5]])
    assert np.isnan(labels_read.uv[:, [1, 3]]).all()
    np.testing.assert_array_equal(detections_read.confidence[:, 0, knee_r], [0.95, 0.5])
    assert detections_read.model == "DeepLabCut (DLC_net)"


def test_dlc_bad_input(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                       capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "s.h5"
    labels = tmp_path / "CollectedData_me.csv"
    labels.write_text(LABELS_CSV.format(video="v"))
    assert run(["import", "dlc", str(session), "--rig", str(SIM_RIG), "--labels", str(labels)]) == 2
    assert "expected CAM=FILE" in capsys.readouterr().err
    assert run(["import", "dlc", str(session), "--rig", str(SIM_RIG), "--labels",
                f"cam9={labels}"]) == 5
    assert "'cam9' of the files are not among the cameras cam0, cam1, cam2, cam3" in \
        capsys.readouterr().err
    multi = tmp_path / "multi.csv"
    multi.write_text("scorer,,,me,me\nindividuals,,,a,a\nbodyparts,,,knee_L,knee_L\n"
                     "coords,,,x,y\nlabeled-data,v,img1.png,1,2\n")
    assert run(["import", "dlc", str(session), "--rig", str(SIM_RIG), "--labels",
                f"cam0={multi}"]) == 5
    assert "multi-animal DeepLabCut projects are not supported yet" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "pandas", None)
    h5 = tmp_path / "CollectedData_me.h5"
    h5.write_bytes(b"")
    assert run(["import", "dlc", str(session), "--rig", str(SIM_RIG), "--labels",
                f"cam0={h5}"]) == 7
    assert "pip install 'kinelab[dlc]'" in capsys.readouterr().err
    assert not session.exists()


# ------------------------------------------------------------------------------ real data


@realdata
@pytest.mark.realdata
def test_real_acm_import(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "table.h5"
    code = run(["import", "acm", str(session), "--rig", str(ACM_RIG), "--calibration-dir",
                str(DATA), "--labels", str(DATA / "table_1" / "labels_manual.npz"),
                "--detections", str(DATA / "table_2" / "labels_dlc_081600_082400.npy")])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "188 frames, 4 cameras (cam1, cam2, cam3, cam4), 17248 labelled points; 43 marker " \
           "names mapped" in out
    assert "unknown names" not in out and "markers not in the file" not in out
    assert "65 mm per board square, images 1280x1024 px" in out
    with Session.open(session) as s:
        cameras = read_calibration(s, "acm")
        labels = read_labels(s, "acm-manual")
        detections = read_detections(s, "labels_dlc_081600_082400")
    assert cameras.names == ("cam1", "cam2", "cam3", "cam4")
    assert np.all(cameras.centres_mm[:, 2] > 500)
    assert labels.n_labels == 17_248 and labels.uv.shape == (188, 4, 43, 2)
    assert detections.uv.shape[1:] == (4, 43, 2) and detections.frames[0] == 81600
