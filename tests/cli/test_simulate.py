"""`lab simulate` and `lab demo`: a complete, consistent, deterministic session; nothing half-written."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from lab.cli.main import run
from lab.rig import load_rig
from lab.session import Session
from lab.workflows import simulation

ROOT = Path(__file__).resolve().parents[2]
SIM_RIG = ROOT / "rigs" / "sim-4cam.toml"
ACM_RIG = ROOT / "rigs" / "acm-table-2021.toml"


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def session_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "session.h5"
    assert run(["-q", "simulate", "--rig", str(SIM_RIG), "--frames", "400", "--labels", "50",
                "--seed", "3", "--out", str(out)]) == 0
    return out


def test_session_has_every_part(session_path: Path) -> None:
    with Session.open(session_path) as s:
        assert s.rig_toml == SIM_RIG.read_text()
        assert s.read_array("/sync/trigger_ns").data.shape == (400,)
        for cam in ("cam0", "cam1", "cam2", "cam3"):
            ids = s.read_array(f"/acquisition/cameras/{cam}/frame_id").data
            np.testing.assert_array_equal(ids, np.arange(1, 401))
            np.testing.assert_array_equal(s.read_array(f"/acquisition/cameras/{cam}/trigger_index").data,
                                          np.arange(400))
        uv = s.read_array("/detection/sim/uv")
        assert uv.data.shape == (400, 4, 43, 2) and uv.units == "px"
        assert uv.dims == ("frame", "camera", "marker", "xy")
        labels = s.read_array("/labels/sim/uv").data
        assert labels.shape == (50, 4, 43, 2)
        truth = s.read_array("/ground_truth/sim/joints")
        assert truth.data.shape == (400, 29, 3) and truth.units == "mm"
        assert s.read_array("/ground_truth/sim/rotations").units == "rad"
        assert s.read_array("/ground_truth/sim/group_lengths").data.shape == (19,)
        assert s.read_array("/ground_truth/sim/marker_offsets").data.shape == (43, 3)
        assert s.read_attrs("/ground_truth/sim")["species"] == "rat"
        records = s.provenance()
        assert [r["command"] for r in records] == ["simulate"]
        assert records[0]["parameters"]["frames"] == 400
        assert "/detection/sim" in records[0]["outputs"]


def test_camera_clocks_drift_as_the_rig_says(session_path: Path) -> None:
    with Session.open(session_path) as s:
        triggers = s.read_array("/sync/trigger_ns").data.astype(float)
        stamps = s.read_array("/acquisition/cameras/cam2/timestamp_ns").data.astype(float)
    slope = np.polyfit(triggers - triggers[0], stamps - stamps[0], 1)[0]
    assert (slope - 1.0) * 1e6 == pytest.approx(35.0, abs=1.0)  # cam2: clock_drift_ppm = 35
    assert np.diff(triggers).tolist() == [1e7] * 399  # 100 Hz, integer-microsecond timer


def test_consistency_against_known_noise(session_path: Path) -> None:
    check = simulation.check_simulated_session(session_path)
    # labels have isotropic Gaussian noise of 0.8 px per axis: the distance is Rayleigh
    # distributed, median 0.8 * sqrt(2 ln 2) = 0.942 px, 95th percentile 0.8 * sqrt(2 ln 20) = 1.96 px
    assert check.label_error_px[0] == pytest.approx(0.8 * math.sqrt(2 * math.log(2)), rel=0.06)
    assert check.label_error_px[1] == pytest.approx(0.8 * math.sqrt(2 * math.log(20)), rel=0.08)
    # confident detections triangulate to the true markers within a few mm (1.5 px noise at ~1.5 m)
    assert check.triangulation_error_mm[0] < 5.0
    assert check.triangulated_fraction > 0.7


def test_occlusion_and_outlier_rates(session_path: Path) -> None:
    with Session.open(session_path) as s:
        visible = s.read_array("/ground_truth/sim/visible").data
        outlier = s.read_array("/ground_truth/sim/outlier").data
        confidence = s.read_array("/detection/sim/confidence").data
    occluded = 1.0 - visible.mean()
    assert 0.2 <= occluded <= 0.5  # >= 20 % occluded observations, as real data have
    assert 0.001 < outlier.mean() < 0.01
    assert np.all(confidence[outlier] > 0.9)  # outliers are confident: that is what makes them hard
    assert np.mean(confidence[~visible] > 0.9) < 0.01


def test_same_seed_same_session_other_seed_other_animal(tmp_path: Path, session_path: Path) -> None:
    again = tmp_path / "again.h5"
    other = tmp_path / "other.h5"
    assert run(["-q", "simulate", "--rig", str(SIM_RIG), "-n", "400", "--labels", "50", "--seed", "3",
                "--out", str(again)]) == 0
    assert run(["-q", "simulate", "--rig", str(SIM_RIG), "-n", "400", "--labels", "50", "--seed", "4",
                "--out", str(other)]) == 0
    with Session.open(session_path) as a, Session.open(again) as b, Session.open(other) as c:
        for path in ("/detection/sim/uv", "/ground_truth/sim/joints", "/labels/sim/uv"):
            np.testing.assert_array_equal(a.read_array(path).data, b.read_array(path).data)
        assert not np.allclose(a.read_array("/ground_truth/sim/group_lengths").data,
                               c.read_array("/ground_truth/sim/group_lengths").data)


def test_realistic_labeller_changes_only_the_labels(tmp_path: Path, session_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "realistic.h5"
    assert run(["-q", "simulate", "--rig", str(SIM_RIG), "-n", "400", "--labels", "50", "--seed", "3",
                "--label-noise", "realistic", "--out", str(out)]) == 0
    with Session.open(session_path) as gaussian, Session.open(out) as realistic:
        for path in ("/detection/sim/uv", "/ground_truth/sim/joints"):
            np.testing.assert_array_equal(gaussian.read_array(path).data, realistic.read_array(path).data)
        a = gaussian.read_array("/labels/sim/uv").data
        b = realistic.read_array("/labels/sim/uv").data
        assert realistic.provenance()[-1]["parameters"]["label_noise"]["mislabel_fraction"] == 0.01
    both = np.isfinite(a[..., 0]) & np.isfinite(b[..., 0])
    moved = np.linalg.norm(a - b, axis=-1)[both]
    # 1 % clicked 15-40 px away, and 6 px labels beyond 15 px now and then; a 0.8 / 1.5 px pair never
    assert 0.008 < (moved > 15).mean() < 0.02
    assert run(["simulate", "--out", str(tmp_path / "x.h5"), "--label-noise", "sloppy"]) == 2
    assert "--label-noise" in capsys.readouterr().err


def test_existing_session_is_kept_without_overwrite(tmp_path: Path, session_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "keep.h5"
    target.write_bytes(session_path.read_bytes())
    before = _sha(target)
    assert run(["simulate", "--rig", str(SIM_RIG), "-n", "50", "--out", str(target)]) == 4
    err = capsys.readouterr().err
    assert "already exists" in err and "--overwrite" in err
    assert _sha(target) == before


def test_a_real_rig_is_refused_and_nothing_is_written(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "never.h5"
    assert run(["simulate", "--rig", str(ACM_RIG), "-n", "50", "--out", str(target)]) == 3
    err = capsys.readouterr().err
    assert "acm-table-2021.toml" in err and "simulated cameras" in err and "cam1" in err
    assert "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_a_failure_midway_leaves_the_old_session_and_no_debris(tmp_path: Path, session_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "old.h5"
    target.write_bytes(session_path.read_bytes())
    before = _sha(target)

    def disk_full(*args: object, **kwargs: object) -> str:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(simulation, "write_ground_truth", disk_full)
    with pytest.raises(OSError):
        simulation.simulate_session(load_rig(SIM_RIG), target,
                                    simulation.SimulationSettings(frames=60, labelled_frames=5),
                                    overwrite=True)
    assert _sha(target) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.h5"]


def test_demo_prints_a_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["-q", "demo", "--out", str(tmp_path / "demo"), "--frames", "200", "--reconstruct-frames", "100"]) == 0
    out = capsys.readouterr().out
    assert "200 frames at 100 Hz" in out
    assert "triangulating confident detections" in out
    assert (tmp_path / "demo" / "session.h5").is_file()
    median_mm = float(out.split("median ")[1].split(" mm")[0])
    assert 0.0 < median_mm < 5.0
    assert "/skeleton/learned" in out
    body_error = float(out.split("mm (")[1].split(" mm without the tail")[0])
    assert body_error < 2.0  # learned bone lengths against the simulated animal
    assert "/reconstruction/acm: first 100 frames with the ACM and the learned skeleton" in out
    joint_median = float(out.split("error vs truth: median ")[1].split(" mm")[0])
    assert joint_median < 5.0  # the ACM with the learned skeleton against the true joints


@pytest.mark.parametrize("edit,fragments", [
    (lambda t: t.replace("frame_rate_hz = 100", "frame_rate_hz = \"fast\""),
     ["sync.frame_rate_hz", "expected a number", "'fast'"]),
    (lambda t: t.replace("[animal]", "[animal\n"), ["invalid TOML at line"]),
    (lambda t: t.replace("weight_g = 300", "weight = 300"),
     ["animal.weight: unknown key", "did you mean 'weight_g'", "animal.weight_g: required key is missing"]),
    (lambda t: t.replace('skeleton = "acm-rodent"', 'skeleton = "broken.toml"'),
     ["broken.toml", "bones[0]"]),
])
def test_bad_rig_or_skeleton_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                           edit, fragments: list[str]) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text(edit(SIM_RIG.read_text()))
    (tmp_path / "broken.toml").write_text("[skeleton]\nname = 'x'\nroot = 'a'\n[[bones]]\nname = 'b'\n")
    out = tmp_path / "out"
    out.mkdir()
    assert run(["simulate", "--rig", str(rig), "-n", "20", "--out", str(out / "s.h5")]) == 3
    err = capsys.readouterr().err
    for fragment in fragments:
        assert fragment in err
    assert "Traceback" not in err
    assert list(out.iterdir()) == []


def test_user_mistakes_on_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["simulate", "--rig", str(SIM_RIG), "--seed", "-1", "--out", str(tmp_path / "s.h5")]) == 2
    assert run(["simulate", "--rig", str(SIM_RIG), "--out", str(tmp_path), "--overwrite"]) == 4
    assert "it is a folder" in capsys.readouterr().err
    a_file = tmp_path / "notes.txt"
    a_file.write_text("keep me")
    assert run(["demo", "--out", str(a_file)]) == 4
    err = capsys.readouterr().err
    assert "expected a folder" in err and "Traceback" not in err
    assert a_file.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_a_skeleton_the_simulator_cannot_animate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    builtin = ROOT / "recon" / "skeletons" / "acm-rodent.toml"
    # a valid skeleton without tails: fine for reconstruction, not animatable by the simulator
    text = builtin.read_text()
    start = text.index('[[bones]]\nname = "tail_1"')
    end = text.index('[[bones]]\nname = "metacarpal_L"')
    text = text[:start] + text[end:]
    for i in range(1, 6):
        text = text.replace(f"tail_{i} = ", f"unused_{i} = ")
    markers = text.index('[[markers]]\nname = "tail_001"')
    text = text[:markers] + "\n"  # drop the tail markers too (the last ones in the file)
    text = text.replace(", unused_1 = 7.3, unused_2 = 18.2, unused_3 = 16.7, unused_4 = 16.6, unused_5 = 7.2", "")
    (tmp_path / "tailless.toml").write_text(text)
    rig = tmp_path / "rig.toml"
    rig.write_text(SIM_RIG.read_text().replace('skeleton = "acm-rodent"', 'skeleton = "tailless.toml"'))
    out = tmp_path / "s.h5"
    assert run(["simulate", "--rig", str(rig), "-n", "20", "--out", str(out)]) == 3
    err = capsys.readouterr().err
    assert f"{rig}: animal.skeleton" in err and "tail_1" in err and "Traceback" not in err
    assert not out.exists()
