"""`lab reconstruct`: the ACM and its ablations over a detections run, stored segment by segment."""

from __future__ import annotations

import contextlib
import hashlib
import io
import shutil
from pathlib import Path

import numpy as np
import pytest

from detect.observations import MarkerDetections
from detect.session_io import read_detections, write_detections
from lab.cli.main import run
from lab.errors import NumericalError
from lab.session import Session
from recon.learn import LearnedSkeleton
from recon.projection import project
from recon.reconstruction_io import read_reconstruction
from recon.session_io import read_calibration, write_learned_skeleton
from recon.skeleton import Skeleton, load_skeleton

ROOT = Path(__file__).resolve().parents[2]
SIM_RIG = ROOT / "rigs" / "sim-4cam.toml"


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _write_skeleton(path: Path, name: str, skeleton: Skeleton, *, offsets: np.ndarray | None = None) -> None:
    """A skeleton run holding the simulated animal's true lengths and offsets (no fit needed)."""
    with Session.open(path, "r+") as s:
        lengths = s.read_array("/ground_truth/sim/group_lengths").data
        true_offsets = s.read_array("/ground_truth/sim/marker_offsets").data if offsets is None else offsets
        cameras = tuple(str(c) for c in s.read_array("/calibration/truth/camera_names").data)
        learned = LearnedSkeleton(
            lengths, np.stack([lengths, lengths], -1), true_offsets, np.stack([true_offsets, true_offsets], -1),
            np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, skeleton.n_bones, 3)),
            np.zeros((0, len(cameras), skeleton.n_markers)), cameras, 0, 0, 0.0, True, "ground truth", np.zeros(0))
        write_learned_skeleton(s, name, skeleton, learned, attrs={"source": "ground truth (test)"})


def _write_detections(path: Path, name: str, edit) -> None:
    """A detections run derived from 'sim' by ``edit(frames, uv, confidence, cameras, markers)``."""
    with Session.open(path, "r+") as s:
        d = read_detections(s, "sim")
        parts = edit(d.frames.copy(), d.uv.copy(), d.confidence.copy(), list(d.camera_names), list(d.marker_names))
        write_detections(s, name, MarkerDetections.create(*parts, model="edited"))


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """120 simulated frames with the true animal stored as the skeleton run 'truth'."""
    path = tmp_path_factory.mktemp("reconstruct") / "session.h5"
    assert run(["-q", "simulate", "--rig", str(SIM_RIG), "-n", "120", "--labels", "0", "--seed", "11",
                "--out", str(path)]) == 0
    _write_skeleton(path, "truth", load_skeleton("acm-rodent"))
    return path


@pytest.fixture()
def session(base: Path, tmp_path: Path) -> Path:
    path = tmp_path / "session.h5"
    shutil.copy(base, path)
    return path


@pytest.fixture(scope="module")
def acm(base: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The ACM on the first 60 frames (run once; its stdout kept)."""
    path = tmp_path_factory.mktemp("acm") / "session.h5"
    shutil.copy(base, path)
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        assert run(["-q", "reconstruct", str(path), "--stop", "60", "--max-iterations", "20"]) == 0
    return path, buffer.getvalue()


def test_acm_lands_on_the_true_joints(acm: tuple[Path, str]) -> None:
    path, out = acm
    assert "/reconstruction/acm: 60 frames (0 to 59, step 1)" in out and "EM iterations" in out
    median_px = float(out.split("median ")[1].split(" px")[0])
    assert 0.3 < median_px < 3.0          # 1.5 px detector noise
    with Session.open(path) as s:
        stored = read_reconstruction(s, "acm")
        truth = s.read_array("/ground_truth/sim/joints").data[:60]
    error = np.linalg.norm(stored.joints - truth, axis=-1)
    assert np.median(error) < 2.5 and np.percentile(error, 95) < 8.0
    # the posterior SD is finite, positive and of the size of the errors (mm, not normalised units)
    assert np.isfinite(stored.joint_std).all() and (stored.joint_std > 0).all()
    assert 0.1 < np.median(stored.joint_std) < 10.0
    assert np.isfinite(stored.rotation_std).all()
    segment, = stored.segments
    assert segment.error == "" and 1 <= segment.iterations <= 20
    assert len(segment.log_likelihood) == segment.iterations + 1
    assert len(segment.parameter_change) == segment.iterations
    assert np.all(np.diff(segment.log_likelihood) > -1e-6 * abs(segment.log_likelihood[-1]))


def test_the_run_holds_every_array_with_dims_and_units(acm: tuple[Path, str]) -> None:
    path, _ = acm
    T, n, J, B, M, C = 60, 50, 29, 28, 43, 4
    expected = {
        "frame": ((T,), ("frame",), "1"),
        "state_mean": ((T, n), ("frame", "state"), "1"),
        "state_covariance": ((T, n, n), ("frame", "state", "state2"), "1"),
        "root_position": ((T, 3), ("frame", "xyz"), "mm"),
        "joints": ((T, J, 3), ("frame", "joint", "xyz"), "mm"),
        "joint_std": ((T, J, 3), ("frame", "joint", "xyz"), "mm"),
        "markers": ((T, M, 3), ("frame", "marker", "xyz"), "mm"),
        "rotations": ((T, B, 3), ("frame", "bone", "xyz"), "rad"),
        "rotation_std": ((T, B, 3), ("frame", "bone", "xyz"), "rad"),
        "uv": ((T, C, M, 2), ("frame", "camera", "marker", "xy"), "px"),
        "rms_px": ((T,), ("frame",), "px"),
        "segments/start_frame": ((1,), ("segment",), "1"),
        "segments/stop_frame": ((1,), ("segment",), "1"),
        "segments/mu0": ((1, n), ("segment", "state"), "1"),
        "segments/V0": ((1, n, n), ("segment", "state", "state2"), "1"),
        "segments/Q": ((1, n, n), ("segment", "state", "state2"), "1"),
        "segments/R": ((1, C, M, 2), ("segment", "camera", "marker", "xy"), "1"),
        "segments/observed_dimensions": ((1, C, M, 2), ("segment", "camera", "marker", "xy"), "1"),
        "segments/log_likelihood": ((1, 21), ("segment", "iteration"), "1"),
        "segments/parameter_change": ((1, 20), ("segment", "iteration"), "1"),
        "segments/iterations": ((1,), ("segment",), "1"),
        "segments/converged": ((1,), ("segment",), "1"),
        "segments/wall_time_s": ((1,), ("segment",), "s"),
        "segments/error": ((1,), ("segment",), "1"),
    }
    with Session.open(path) as s:
        for key, (shape, dims, units) in expected.items():
            info = s.describe(f"/reconstruction/acm/{key}")
            assert (info.shape, info.dims, info.units) == (shape, dims, units), key
        attrs = s.read_attrs("/reconstruction/acm")
        stored = read_reconstruction(s, "acm", state=True)
        cameras = read_calibration(s, "truth")
        record = s.provenance()[-1]
        sim = read_detections(s, "sim")
    assert attrs["variant"] == "acm" and "temporal model" in attrs["method"]
    assert attrs["uncertainty"].startswith("cubature sigma points of the smoothing posterior through forward "
                                           "kinematics, given the skeleton run")
    assert (attrs["detections_run"], attrs["skeleton_run"], attrs["calibration_run"]) == (
        "/detection/sim", "/skeleton/truth", "/calibration/truth")
    assert attrs["confidence_threshold"] == 0.9 and attrs["step"] == 1 and attrs["stop_rule"] == "parameters"
    assert attrs["wall_time_s"] > 0 and attrs["failed_segments"] == 0
    assert len(attrs["state_names"]) == n and attrs["state_names"][0] == "root.x"
    assert len(attrs["joint_names"]) == J and len(attrs["bone_names"]) == B
    assert len(attrs["marker_names"]) == M and attrs["camera_names"] == ["cam0", "cam1", "cam2", "cam3"]
    np.testing.assert_array_equal(stored.frames, np.arange(60))
    # uv is the stored markers projected into each camera, in px
    np.testing.assert_allclose(stored.uv, project(stored.markers, cameras).transpose(0, 2, 1, 3), atol=1e-6)
    valid = sim.valid()[:60]
    distance = np.linalg.norm(stored.uv - sim.uv[:60], axis=-1)[valid]
    assert np.median(distance) < 3.0                      # px, against the detections in px
    np.testing.assert_allclose(stored.root_position, stored.joints[:, 0])
    assert np.isfinite(stored.state_covariance).all()
    segment = stored.segments[0]
    assert (segment.start_frame, segment.stop_frame) == (0, 60)
    assert np.isfinite(segment.mu0).all() and np.isfinite(segment.Q).all()
    assert np.all(segment.R[segment.observed_dimensions] > 0)
    assert stored.observations.sum() == valid.sum()
    assert record["command"] == "reconstruct" and record["outputs"] == ["/reconstruction/acm"]
    assert record["parameters"]["variant"] == "acm" and record["parameters"]["stop"] == 60


def test_range_step_and_segments(session: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["-q", "reconstruct", str(session), "--start", "10", "--stop", "90", "--step", "2",
                "--segment-frames", "20", "--max-iterations", "2", "--stop-rule", "likelihood",
                "--chain-frames", "8", "--name", "coarse"]) == 0
    assert "40 frames (10 to 88, step 2)" in capsys.readouterr().out
    with Session.open(session) as s:
        stored = read_reconstruction(s, "coarse")
        attrs = s.read_attrs("/reconstruction/coarse")
    np.testing.assert_array_equal(stored.frames, np.arange(10, 90, 2))
    # each segment owns start_frame <= frame < stop_frame, stop_frame = its last frame + 1
    assert [(g.start_frame, g.stop_frame) for g in stored.segments] == [(10, 49), (50, 89)]
    assert all(g.iterations <= 2 for g in stored.segments)
    assert np.isfinite(stored.joints).all()
    assert (attrs["step"], attrs["start_frame"], attrs["stop_frame"], attrs["stop_rule"]) == (2, 10, 89,
                                                                                            "likelihood")
    assert attrs["chain_frames"] == 8


def test_segments_side_by_side_in_worker_processes(session: Path) -> None:
    common = ["-q", "reconstruct", str(session), "--stop", "40", "--segment-frames", "20", "--max-iterations", "2"]
    assert run(common + ["--name", "alone"]) == 0
    assert run(common + ["--workers", "2", "--name", "side"]) == 0
    with Session.open(session) as s:
        alone, side = read_reconstruction(s, "alone"), read_reconstruction(s, "side")
        record = s.provenance()[-1]
    assert [(g.start_frame, g.stop_frame) for g in side.segments] == [(0, 20), (20, 40)]
    assert np.abs(side.joints - alone.joints).max() < 1e-6
    assert np.abs(side.joint_std - alone.joint_std).max() < 1e-6
    assert record["parameters"]["workers"] == 2 and record["outputs"] == ["/reconstruction/side"]


@pytest.mark.parametrize("variant", ["temporal", "joint-angle", "naive", "surface"])
def test_the_ablations(session: Path, variant: str) -> None:
    assert run(["-q", "reconstruct", str(session), "--variant", variant, "--stop", "30",
                "--max-iterations", "3"]) == 0
    with Session.open(session) as s:
        stored = read_reconstruction(s, variant)
        truth = s.read_array("/ground_truth/sim/joints").data[:30]
        markers = s.read_array("/ground_truth/sim/markers").data[:30]
    assert stored.attrs["variant"] == variant
    if variant == "surface":
        assert np.isnan(stored.joints).all()
        seen = np.isfinite(stored.markers[..., 0])
        assert seen.mean() > 0.7
        assert np.median(np.linalg.norm(stored.markers - markers, axis=-1)[seen]) < 5.0
        return
    assert np.median(np.linalg.norm(stored.joints - truth, axis=-1)) < 6.0
    if variant == "temporal":
        assert np.isfinite(stored.joint_std).all()
    else:
        assert np.isnan(stored.joint_std).all() and stored.attrs["uncertainty"].startswith("none")


def test_a_failed_segment_is_recorded_and_the_others_kept(session: Path, capsys: pytest.CaptureFixture[str],
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    import recon.reconstruct as algorithm

    real = algorithm.expectation_maximisation
    calls = []

    def failing_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise NumericalError("EM iteration 1: the log-likelihood is not finite")
        return real(*args, **kwargs)

    monkeypatch.setattr(algorithm, "expectation_maximisation", failing_second)
    assert run(["-q", "reconstruct", str(session), "--stop", "40", "--segment-frames", "20",
                "--max-iterations", "2"]) == 8
    captured = capsys.readouterr()
    assert "1 of 2 segments of the reconstruction failed (frames 20-39:" in captured.err
    assert "log-likelihood is not finite" in captured.err and "Traceback" not in captured.err
    assert "FAILED frames 20-39" in captured.out and "/reconstruction/acm: 40 frames" in captured.out
    with Session.open(session) as s:
        stored = read_reconstruction(s, "acm")
        record = s.provenance()[-1]
    assert np.isfinite(stored.joints[:20]).all() and np.isnan(stored.joints[20:]).all()
    assert stored.segments[0].error == "" and "not finite" in stored.segments[1].error
    assert stored.attrs["failed_segments"] == 1
    assert record["command"] == "reconstruct" and record["parameters"]["failed_segments"] == [[20, 40]]


def test_every_segment_failing_writes_nothing(session: Path, capsys: pytest.CaptureFixture[str],
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    import recon.reconstruct as algorithm

    assert run(["-q", "reconstruct", str(session), "--variant", "surface", "--stop", "20", "--name", "acm"]) == 0
    with Session.open(session) as s:
        before = s.read_array("/reconstruction/acm/markers").data
        steps = len(s.provenance())

    def diverging(*args, **kwargs):
        raise NumericalError("EM diverged")

    monkeypatch.setattr(algorithm, "expectation_maximisation", diverging)
    assert run(["-q", "reconstruct", str(session), "--stop", "40", "--segment-frames", "20", "--overwrite"]) == 8
    err = capsys.readouterr().err
    assert "failed in every segment, nothing was written" in err and "frames 0-19: EM diverged" in err
    with Session.open(session) as s:       # the run replaced with --overwrite survives intact
        np.testing.assert_array_equal(s.read_array("/reconstruction/acm/markers").data, before)
        assert s.read_attrs("/reconstruction/acm")["variant"] == "surface"
        assert len(s.provenance()) == steps
        assert s.children("/reconstruction", include_hidden=True) == ["acm"]


def _one_camera(frames, uv, confidence, cameras, markers):
    return frames, uv[:, :1], confidence[:, :1], cameras[:1], markers


def _all_missing(frames, uv, confidence, cameras, markers):
    uv[:60] = np.nan
    return frames, uv, confidence, cameras, markers


@pytest.mark.parametrize("arguments,prepare,code,fragments", [
    (["--detections", "one"], lambda p: _write_detections(p, "one", _one_camera), 5,
     ["/detection/one", "at least two calibrated cameras", "the run has 1 (cam0)"]),
    (["--start", "500"], None, 5, ["start frame 500 (--start) is outside the run", "0 to 119 (120 frames)"]),
    (["--stop", "121"], None, 5, ["stop frame 121", "outside the run", "expected 1 to 120"]),
    (["--start", "50", "--stop", "50"], None, 5, ["frames 50 to 50", "empty range"]),
    (["--start", "118", "--step", "5"], None, 5, ["select 1 frame(s)", "at least two"]),
    (["--skeleton", "other-markers"], "other-markers", 5,
     ["/detection/sim: marker_names: ankle_R are not markers of the skeleton", "--skeleton"]),
    (["--skeleton", "nan-offsets"], "nan-offsets", 5,
     ["/skeleton/nan-offsets/marker_offsets", "expected finite mm values", "1 non-finite"]),
    (["--detections", "blank", "--stop", "60"], lambda p: _write_detections(p, "blank", _all_missing), 5,
     ["/detection/blank", "none of the 0 finite detections of frames 0 to 59", "more confident than 0.9"]),
    (["--confidence", "1.0"], None, 5, ["/detection/sim", "more confident than 1 (--confidence)"]),
    (["--detections", "late"], "late-bad-confidence", 5,
     ["/detection/late (frames 110 to 119)", "confidence: expected finite values in [0, 1]"]),
    (["--detections", "short"], "short-uv", 5,
     ["/detection/short: uv: expected shape (frame, camera, marker, xy) = (120, 4, 43, 2)", "got (100, 4, 43, 2)"]),
    (["--calibration", "broken"], "broken-calibration", 5,
     ["/calibration/broken", "camera 'cam1'", "'camera_matrix' must be finite"]),
    (["--skeleton", "nope"], None, 4, ["has no skeleton run 'nope'", "truth"]),
], ids=["one-camera", "start-after-end", "stop-after-end", "empty-range", "one-frame", "other-markers",
        "nan-offsets", "all-nan", "none-confident", "late-bad-confidence", "short-uv", "nan-calibration",
        "missing-run"])
def test_bad_inputs_are_refused_before_anything_is_written(session: Path, capsys: pytest.CaptureFixture[str],
                                                           monkeypatch: pytest.MonkeyPatch, arguments, prepare,
                                                           code, fragments) -> None:
    if prepare == "other-markers":
        text = load_skeleton("acm-rodent").definition_toml.replace(
            'name = "ankle_R"\njoint = "ankle_R"\nmirror = "ankle_L"\naliases = ["spot_ankle_right"]',
            'name = "heel_R"\njoint = "ankle_R"\nmirror = "ankle_L"')
        assert "heel_R" in text
        _write_skeleton(session, "other-markers", Skeleton.from_toml(text, source="test"))
    elif prepare == "nan-offsets":
        with Session.open(session) as s:
            offsets = s.read_array("/ground_truth/sim/marker_offsets").data.copy()
        offsets[3, 1] = np.nan
        _write_skeleton(session, "nan-offsets", load_skeleton("acm-rodent"), offsets=offsets)
    elif prepare == "late-bad-confidence":      # the run is read a stretch at a time: the last one is bad
        monkeypatch.setattr("recon.detection_stretches.SCAN_FRAMES", 10)
        with Session.open(session, "r+") as s, s.new_run("detection", "late") as r:
            for key in ("frame", "uv", "confidence", "camera_names", "marker_names"):
                a = s.read_array(f"/detection/sim/{key}")
                data = a.data.copy()
                if key == "confidence":
                    data[115, 1, 2] = 1.5
                r.write_array(key, data, dims=a.dims, units=a.units)
    elif prepare == "short-uv":                 # checked whole before any stretch is read
        with Session.open(session, "r+") as s, s.new_run("detection", "short") as r:
            for key in ("frame", "uv", "confidence", "camera_names", "marker_names"):
                a = s.read_array(f"/detection/sim/{key}")
                r.write_array(key, a.data[:100] if key == "uv" else a.data, dims=a.dims, units=a.units)
    elif prepare == "broken-calibration":
        with Session.open(session, "r+") as s, s.new_run("calibration", "broken") as r:
            for key in ("camera_names", "K", "distortion", "rvec", "tvec", "image_size"):
                a = s.read_array(f"/calibration/truth/{key}")
                data = a.data.copy()
                if key == "K":
                    data[1, 0, 0] = np.nan
                r.write_array(key, data, dims=a.dims, units=a.units)
    elif prepare is not None:
        prepare(session)
    before = _sha(session)
    assert run(["reconstruct", str(session), *arguments, "--max-iterations", "1"]) == code
    err = capsys.readouterr().err
    for fragment in fragments:
        assert fragment in " ".join(err.split()), (fragment, err)
    assert "Traceback" not in err
    assert _sha(session) == before


def test_an_existing_run_needs_overwrite(session: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["-q", "reconstruct", str(session), "--variant", "surface", "--stop", "10"]) == 0
    before = _sha(session)
    assert run(["reconstruct", str(session), "--variant", "surface", "--stop", "20"]) == 4
    err = capsys.readouterr().err
    assert "already has a reconstruction run 'surface'" in err and "--overwrite" in err and "Traceback" not in err
    assert _sha(session) == before
    assert run(["-q", "reconstruct", str(session), "--variant", "surface", "--stop", "20", "--overwrite"]) == 0
    with Session.open(session) as s:
        assert s.read_array("/reconstruction/surface/frame").data.shape == (20,)


def test_a_session_without_a_skeleton_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "s.h5"
    assert run(["-q", "simulate", "--rig", str(SIM_RIG), "-n", "20", "--labels", "0", "--out", str(path)]) == 0
    capsys.readouterr()
    assert run(["reconstruct", str(path)]) == 4
    err = capsys.readouterr().err
    assert "has no skeleton run" in err and "Traceback" not in err


def test_the_cli_offers_the_algorithms_variants() -> None:
    from lab.cli.reconstruct import Variant
    from recon.reconstruct import VARIANTS

    assert tuple(v.value for v in Variant) == VARIANTS


def test_an_interrupted_reconstruction_leaves_nothing(session: Path, capsys: pytest.CaptureFixture[str],
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    import recon.reconstruct as algorithm

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(algorithm, "expectation_maximisation", interrupted)
    with Session.open(session) as s:
        steps = len(s.provenance())
    assert run(["-q", "reconstruct", str(session), "--stop", "20"]) == 130
    with Session.open(session) as s:
        assert not s.has("/reconstruction") and len(s.provenance()) == steps


def test_markers_without_detections_are_named(session: Path, capsys: pytest.CaptureFixture[str]) -> None:
    def drop_a_marker(frames, uv, confidence, cameras, markers):
        return frames, uv[:, :, 1:], confidence[:, :, 1:], cameras, markers[1:]

    _write_detections(session, "fewer", drop_a_marker)
    assert run(["-q", "reconstruct", str(session), "--detections", "fewer", "--variant", "surface",
                "--stop", "10"]) == 0
    assert "markers without detections (model only): ankle_L" in capsys.readouterr().out
    with Session.open(session) as s:
        assert s.read_attrs("/reconstruction/surface")["missing_markers"] == ["ankle_L"]
        assert np.isnan(s.read_array("/reconstruction/surface/markers").data[:, 0]).all()


def test_the_cli_offers_the_algorithms_final_passes() -> None:
    from lab.cli.reconstruct import FinalPass
    from recon.reconstruct import FINAL_PASSES

    assert tuple(v.value for v in FinalPass) == FINAL_PASSES


def test_the_final_pass_is_selectable_recorded_and_the_linearised_one_is_closer(
        session: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Every 3rd frame (wide predictions): both passes land near the truth, the linearised one
    (the default) closer; each run records which pass it reports; a bad value exits 2."""
    assert run(["-q", "reconstruct", str(session), "--step", "3", "--name", "lin"]) == 0
    assert run(["-q", "reconstruct", str(session), "--step", "3", "--name", "ukf", "--final-pass", "unscented"]) == 0
    with Session.open(session) as s:
        truth = s.read_array("/ground_truth/sim/joints").data
        runs = {name: read_reconstruction(s, name) for name in ("lin", "ukf")}
        attrs = {name: s.read_attrs(f"/reconstruction/{name}") for name in ("lin", "ukf")}
    assert str(attrs["lin"]["final_pass"]).startswith("linearised")
    assert str(attrs["ukf"]["final_pass"]).startswith("unscented")
    errors = {name: np.linalg.norm(r.joints - truth[r.frames], axis=-1) for name, r in runs.items()}
    assert np.median(errors["ukf"]) < 3.0
    assert np.median(errors["lin"]) < np.median(errors["ukf"])
    assert np.isfinite(runs["lin"].joint_std).all() and (runs["lin"].joint_std > 0).all()
    capsys.readouterr()
    assert run(["reconstruct", str(session), "--final-pass", "extended", "--name", "bad"]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_the_detections_are_read_a_stretch_at_a_time(session: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A long run is never read whole: the check reads SCAN_FRAMES frames at a time, each segment
    its own frames; the result equals the reconstruction of the whole run held in memory."""
    import recon.detection_stretches as stretches
    from lab.workflows.alignment import align_detections
    from lab.workflows.reconstruction import reconstruct_session
    from recon.em import EMOptions
    from recon.reconstruct import ReconstructionOptions, reconstruct

    monkeypatch.setattr(stretches, "SCAN_FRAMES", 25)
    reads: list[tuple[str, int, int]] = []
    whole: list[str] = []
    read_rows, read_array = Session.read_rows, Session.read_array

    def spy_rows(self, path, start, stop, step=1):
        rows = read_rows(self, path, start, stop, step)
        reads.append((path, step, len(rows)))
        return rows

    def spy_array(self, path):
        whole.append(path)
        return read_array(self, path)

    monkeypatch.setattr(Session, "read_rows", spy_rows)
    monkeypatch.setattr(Session, "read_array", spy_array)
    options = ReconstructionOptions(segment_frames=20, overlap_frames=5, em=EMOptions(max_iterations=2))
    outcome = reconstruct_session(session, start=10, stop=110, step=2, name="stretches", options=options)
    monkeypatch.undo()
    assert not [p for p in whole if p.startswith("/detection/sim/") and p.rsplit("/", 1)[1] in ("uv", "confidence")]
    uv_reads = [(step, rows) for path, step, rows in reads if path == "/detection/sim/uv"]
    # 50 frames, every 2nd row: the check in 2 stretches of 25; segments 0-19, 20-39, 40-49 with 5 frames
    # of overlap (25, 30, 15 read); each segment's own frames again for the summary (20, 20, 10)
    assert sorted(uv_reads) == sorted((2, n) for n in (25, 25, 25, 30, 15, 20, 20, 10))
    with Session.open(session) as s:
        stored = read_reconstruction(s, "stretches")
        detections = read_detections(s, "sim")
        cameras = read_calibration(s, "truth")
        lengths = s.read_array("/skeleton/truth/group_lengths").data
        offsets = s.read_array("/skeleton/truth/marker_offsets").data
    skeleton = load_skeleton("acm-rodent")
    uv, confidence, cameras, _ = align_detections(detections, cameras, skeleton, "sim")
    pick = slice(10, 110, 2)
    memory = reconstruct(skeleton, cameras, detections.frames[pick], uv[pick], confidence[pick], lengths, offsets,
                         options=options)
    np.testing.assert_array_equal(stored.frames, np.arange(10, 110, 2))
    assert np.abs(stored.joints - memory.joints).max() < 1e-9
    valid = np.isfinite(uv[pick]).all(-1) & (confidence[pick] > 0.9)
    assert outcome.detections_used == int(valid.sum())
    error = np.linalg.norm(memory.reprojected_px - uv[pick], axis=-1)[valid]
    assert outcome.reprojection_px == pytest.approx((np.median(error), np.percentile(error, 95)), rel=1e-5)


def test_a_run_that_changes_while_it_is_read_is_refused(session: Path) -> None:
    """The frames checked are the frames used: a stretch whose frame indices differ is an error."""
    from lab.errors import InputDataError
    from lab.workflows.alignment import plan_detection_alignment
    from lab.workflows.reconstruction import _StoredDetections

    with Session.open(session) as s:
        d = read_detections(s, "sim")
        cameras = read_calibration(s, "truth")
        plan = plan_detection_alignment(d.camera_names, d.marker_names, cameras, load_skeleton("acm-rodent"), "sim")
        positions = np.arange(0, 120, 3)
        stored = _StoredDetections(s, "sim", positions, d.frames[positions], plan)
        uv, confidence = stored.read(4, 9)
        np.testing.assert_array_equal(uv, plan.apply(d.uv, d.confidence)[0][positions[4:9]])
        assert confidence.shape == (5, 4, 43)
        shifted = _StoredDetections(s, "sim", positions, d.frames[positions] + 1, plan)
        with pytest.raises(InputDataError, match="changed while it was being reconstructed"):
            shifted.read(4, 9)
        with pytest.raises(ValueError, match="evenly spaced"):
            _StoredDetections(s, "sim", np.array([0, 1, 3]), d.frames[[0, 1, 3]], plan)


def test_the_floor_is_on_by_default_recorded_and_selectable(session: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """By default the feet are kept above arena z = 0 (recorded with the run); a raised floor
    lifts them onto it; --floor-sd-mm 0 turns it off; a bad value exits 2 without a traceback."""
    common = ["-q", "reconstruct", str(session), "--stop", "40", "--max-iterations", "10"]
    assert run(common + ["--name", "floor"]) == 0
    assert run(common + ["--name", "raised", "--floor-height-mm", "8", "--floor-sd-mm", "0.5"]) == 0
    assert run(common + ["--name", "free", "--floor-sd-mm", "0", "--floor-height-mm", "8"]) == 0   # off is off
    skeleton = load_skeleton("acm-rodent")
    feet = list(skeleton.floor_markers)
    with Session.open(session) as s:
        attrs = {name: s.read_attrs(f"/reconstruction/{name}") for name in ("floor", "raised", "free")}
        runs = {name: read_reconstruction(s, name) for name in ("floor", "raised", "free")}
    assert float(attrs["floor"]["floor_sd_mm"]) == 3.0 and float(attrs["floor"]["floor_height_mm"]) == 0.0
    assert list(attrs["floor"]["floor_markers"]) == [skeleton.marker_names[m] for m in feet]
    assert float(attrs["free"]["floor_sd_mm"]) == 0.0 and len(attrs["free"]["floor_markers"]) == 0
    lowest = {name: r.markers[:, feet, 2].min(axis=1) for name, r in runs.items()}
    assert np.median(lowest["free"]) < 3.0 and np.median(lowest["floor"]) < 3.0   # the true floor: z = 0
    assert np.median(lowest["raised"]) > 6.0
    capsys.readouterr()
    for bad in (["--floor-sd-mm", "-1"], ["--floor-sd-mm", "inf"], ["--floor-sd-mm", "nan"],
                ["--floor-height-mm", "nan"]):
        assert run(["reconstruct", str(session), "--name", "bad"] + bad) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err and bad[0] in err


def test_a_skeleton_run_without_floor_markers_is_reconstructed_without_a_floor(
        session: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A skeleton learned before the floor (its stored definition lists no floor markers): the
    run says so in a warning and records no floor."""
    text = load_skeleton("acm-rodent").definition_toml
    start = text.index("floor_markers")
    old = Skeleton.from_toml(text[:start] + text[text.index("]", start) + 1:])
    _write_skeleton(session, "old", old)
    with caplog.at_level("WARNING", logger="lab"):
        assert run(["reconstruct", str(session), "--skeleton", "old", "--stop", "30", "--max-iterations", "5",
                    "--name", "old"]) == 0
    assert any("no floor markers" in r.getMessage() and "/skeleton/old" in r.getMessage() for r in caplog.records)
    with Session.open(session) as s:
        attrs = s.read_attrs("/reconstruction/old")
    assert float(attrs["floor_sd_mm"]) == 0.0 and len(attrs["floor_markers"]) == 0
