"""Per-frame pose fitting (the joint angle model) against simulated ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from detect.session_io import read_detections
from lab.cli.main import run
from lab.session import Session
from recon.posefit import PoseFitOptions, fit_poses
from recon.session_io import read_calibration
from recon.skeleton import load_skeleton

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("posefit") / "session.h5"
    assert run(["-q", "simulate", "--rig", str(ROOT / "rigs" / "sim-4cam.toml"), "-n", "120", "--labels", "0",
                "--seed", "11", "--out", str(path)]) == 0
    return path


def _model(path: Path):
    """The true animal and cameras of a simulated session, and its detections."""
    with Session.open(path) as s:
        return (load_skeleton("acm-rodent"), read_calibration(s, "truth"), read_detections(s, "sim"),
                s.read_array("/ground_truth/sim/group_lengths").data,
                s.read_array("/ground_truth/sim/marker_offsets").data)


def test_each_frame_fitted_alone_lands_on_the_truth(session: Path) -> None:
    skeleton, cameras, detections, lengths, offsets = _model(session)
    with Session.open(session) as s:
        joints = s.read_array("/ground_truth/sim/joints").data
        outliers = s.read_array("/ground_truth/sim/outlier").data
    track = fit_poses(skeleton, cameras, detections.frames, detections.uv, detections.confidence, lengths, offsets)
    assert track.fitted.all()
    error = np.linalg.norm(track.joints - joints, axis=-1)  # (T, J) mm
    # 1.5 px detector noise at ~1.5 m: the joints of a well-seen animal are found within a few mm
    assert np.median(error) < 4.0
    assert np.percentile(error, 90) < 15.0
    assert np.median(track.rms_px) < 3.0
    # every rotation respects the limits, fixed components stay 0
    lo, hi = skeleton.limits[..., 0], skeleton.limits[..., 1]
    bounded = skeleton.free & np.isfinite(lo)
    assert np.all(track.rotations[:, bounded] >= lo[bounded] - 1e-9)
    assert np.all(track.rotations[:, bounded] <= hi[bounded] + 1e-9)
    assert np.all(track.rotations[:, ~skeleton.free] == 0)
    assert outliers.any()  # the detections it coped with contained confident outliers


def test_frames_without_observations_keep_the_previous_pose(session: Path) -> None:
    skeleton, cameras, detections, lengths, offsets = _model(session)
    uv = detections.uv[:6].copy()
    uv[3] = np.nan
    track = fit_poses(skeleton, cameras, detections.frames[:6], uv, detections.confidence[:6], lengths, offsets,
                      options=PoseFitOptions())
    assert track.fitted.tolist() == [True, True, True, False, True, True]
    np.testing.assert_array_equal(track.rotations[3], track.rotations[2])
    assert np.isnan(track.rms_px[3]) and track.observations[3] == 0


def test_fit_poses_command_writes_a_reconstruction_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "s.h5"
    assert run(["-q", "simulate", "--rig", str(ROOT / "rigs" / "sim-4cam.toml"), "-n", "60", "--labels", "30",
                "--seed", "12", "--out", str(path)]) == 0
    assert run(["-q", "learn-skeleton", str(path), "--max-iterations", "200"]) == 0
    assert run(["-q", "fit-poses", str(path)]) == 0
    assert "/reconstruction/joint-angle" in capsys.readouterr().out
    with Session.open(path) as s:
        joints = s.read_array("/reconstruction/joint-angle/joints")
        truth = s.read_array("/ground_truth/sim/joints").data
        assert joints.units == "mm" and joints.data.shape == truth.shape
        assert s.read_array("/reconstruction/joint-angle/uv").data.shape == (60, 4, 43, 2)
        assert "joint angle model" in s.read_attrs("/reconstruction/joint-angle")["method"]
        assert [r["command"] for r in s.provenance()] == ["simulate", "learn-skeleton", "fit-poses"]
    assert np.median(np.linalg.norm(joints.data - truth, axis=-1)) < 8.0  # learned skeleton, 30 labelled frames
    assert run(["fit-poses", str(path)]) == 4  # the run exists: refused without --overwrite
