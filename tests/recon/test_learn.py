"""Skeleton learning against simulated ground truth, and the analytic Jacobians against autograd."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from detect.session_io import read_labels
from lab.cli.main import run
from lab.errors import InputDataError
from lab.session import Session
from recon.camera import CameraSet, look_at
from recon.jacobians import MarkerJacobian
from recon.kinematics import KinematicTree
from recon.learn import LearningOptions, ResidualStatistics, learn_skeleton
from recon.projection import project_torch, project_with_jacobian_torch
from recon.session_io import read_calibration
from recon.skeleton import load_skeleton

ROOT = Path(__file__).resolve().parents[2]
F64 = torch.float64


@pytest.fixture(scope="module")
def rodent():
    return load_skeleton("acm-rodent")


def test_marker_jacobians_equal_autograd(rodent) -> None:
    jac, tree = MarkerJacobian(rodent), KinematicTree(rodent)
    gen = torch.Generator().manual_seed(0)
    root = torch.randn(2, 3, dtype=F64, generator=gen) * 100
    rotations = torch.randn(2, 28, 3, dtype=F64, generator=gen) * 0.7 * torch.tensor(rodent.free, dtype=F64)
    lengths = torch.tensor(rodent.typical_lengths("rat", 300.0), dtype=F64)
    offsets = torch.randn(43, 3, dtype=F64, generator=gen) * 3
    got = jac.evaluate(root, rotations, lengths, offsets)
    free = np.flatnonzero(rodent.free.reshape(-1))

    def by_rotation(values):
        flat = rotations.reshape(2, -1).clone()
        flat[:, free] = values
        return tree.markers(tree.forward(root, flat.reshape(2, 28, 3), tree.bone_lengths(lengths)), offsets)

    full = torch.autograd.functional.jacobian(by_rotation, rotations.reshape(2, -1)[:, free])
    expected = torch.stack([full[f, :, :, f, :] for f in range(2)]).permute(0, 3, 1, 2)
    np.testing.assert_allclose(got.d_rotation.numpy(), expected.numpy(), atol=1e-10)
    by_length = torch.autograd.functional.jacobian(
        lambda g: tree.markers(tree.forward(root, rotations, tree.bone_lengths(g)), offsets), lengths)
    np.testing.assert_allclose(got.d_length.numpy(), by_length.permute(0, 3, 1, 2).numpy(), atol=1e-12)
    by_offset = torch.autograd.functional.jacobian(
        lambda o: tree.markers(tree.forward(root, rotations, tree.bone_lengths(lengths)), o), offsets)
    diagonal = torch.stack([torch.stack([by_offset[f, m, :, m, :] for m in range(43)]) for f in range(2)])
    np.testing.assert_allclose(got.d_offset.numpy(), diagonal.numpy(), atol=1e-12)


def test_projection_jacobian_equals_autograd() -> None:
    cameras = CameraSet.create([
        look_at("a", (800, 560, 1250), (100, 70, 0), focal_px=(1300, 1290), image_size=(1280, 1024),
                distortion=(-0.2, 0.1, 1e-3, -2e-3, -0.02)),
        look_at("b", (-800, 560, 1250), (-100, 70, 0), focal_px=1310, image_size=(1280, 1024))])
    points = torch.randn(5, 3, dtype=F64) * 100
    uv, jacobian, _ = project_with_jacobian_torch(points, cameras)
    full = torch.autograd.functional.jacobian(lambda x: project_torch(x, cameras).uv_px, points)
    expected = torch.stack([full[i, :, :, i, :] for i in range(5)])
    np.testing.assert_allclose(jacobian.numpy(), expected.numpy(), atol=1e-12)
    np.testing.assert_allclose(uv.numpy(), project_torch(points, cameras).uv_px.numpy())


def test_residual_statistics_known_values() -> None:
    s = ResidualStatistics.of(np.array([3.0, 4.0, np.nan, 0.0, 5.0]))
    assert (s.count, s.mean, s.median) == (4, 3.0, 3.5)
    assert s.rmse == pytest.approx(math.sqrt(50 / 4))


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("learn") / "session.h5"
    assert run(["-q", "simulate", "--rig", str(ROOT / "rigs" / "sim-4cam.toml"), "-n", "1200", "--labels", "60",
                "--seed", "7", "--out", str(path)]) == 0
    return path


@pytest.mark.parametrize("start_scale", [1.0, 0.8], ids=["typical-start", "start-20%-short"])
def test_learning_recovers_the_simulated_animal(simulated: Path, rodent, start_scale: float) -> None:
    with Session.open(simulated) as s:
        cameras = read_calibration(s, "truth")
        labels = read_labels(s, "sim")
        true_lengths = s.read_array("/ground_truth/sim/group_lengths").data
        true_offsets = s.read_array("/ground_truth/sim/marker_offsets").data
    learned = learn_skeleton(rodent, cameras, labels.frames, labels.uv, species="rat", weight_g=300.0,
                             options=LearningOptions(max_iterations=800, initial_length_scale=start_scale))
    # labels carry 0.8 px Gaussian noise per axis: a right fit leaves about that (Rayleigh median 0.94 px)
    assert learned.overall.median == pytest.approx(0.94, abs=0.15)
    error = np.abs(learned.group_lengths - true_lengths)
    limbs = [rodent.length_groups.index(g) for g in ("humerus", "radius", "femur", "tibia", "head", "thoracic")]
    assert np.median(error) < 1.5 and np.max(error[limbs]) < 2.0  # mm; the MRI comparison was 4.5 +- 3.5 mm
    observed_markers = np.isfinite(labels.uv[..., 0]).any(axis=(0, 1))
    assert np.median(np.abs(learned.marker_offsets - true_offsets)[observed_markers]) < 1.0
    assert np.all(learned.length_binding() == 0)  # a 300 g rat's lengths are well inside the boxes
    assert learned.errors.shape == labels.uv.shape[:-1]


def test_soft_l1_resists_mislabelled_points(simulated: Path, rodent) -> None:
    """2 % of the labels moved 40 px away (clicks on the wrong spot): the mean squared error
    objective bends the skeleton towards them, the soft-L1 polish much less."""
    with Session.open(simulated) as s:
        cameras = read_calibration(s, "truth")
        labels = read_labels(s, "sim")
        true_lengths = s.read_array("/ground_truth/sim/group_lengths").data
    uv = labels.uv.copy()
    rng = np.random.default_rng(3)
    labelled = np.argwhere(np.isfinite(uv[..., 0]))
    bad = labelled[rng.choice(len(labelled), size=len(labelled) // 50, replace=False)]
    angle = rng.uniform(0, 2 * np.pi, len(bad))
    uv[tuple(bad.T)] += 40.0 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    errors = {}
    for loss in ("mse", "soft_l1"):
        learned = learn_skeleton(rodent, cameras, labels.frames, uv, species="rat", weight_g=300.0,
                                 options=LearningOptions(max_iterations=600, loss=loss, loss_scale_px=5.0))
        body = [not g.startswith("tail") for g in rodent.length_groups]
        errors[loss] = float(np.abs(learned.group_lengths - true_lengths)[body].mean())
    assert errors["soft_l1"] < 0.8 * errors["mse"], errors     # measured: 0.73-0.76 (floor on or off)
    with pytest.raises(ValueError, match="loss"):
        learn_skeleton(rodent, cameras, labels.frames, uv, species="rat", weight_g=300.0,
                       options=LearningOptions(loss="huber"))


def test_learn_skeleton_command_stores_the_run(simulated: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["-q", "learn-skeleton", str(simulated), "--labels", "sim", "--calibration", "truth",
                "--max-iterations", "300"]) == 0
    out = capsys.readouterr().out
    assert "/skeleton/learned" in out and "reprojection error" in out and "humerus" in out
    assert "soft-L1 polish, scale 10 px" in " ".join(out.split())  # the default objective, with the figures
    with Session.open(simulated) as s:
        lengths = s.read_array("/skeleton/learned/group_lengths")
        assert lengths.units == "mm" and lengths.data.shape == (19,)
        assert s.read_array("/skeleton/learned/per_camera").data.shape == (4, 5)
        attrs = s.read_attrs("/skeleton/learned")
        assert attrs["rmse_px"] < 2.0
        assert attrs["loss"] == "soft_l1" and attrs["loss_scale_px"] == 10.0
        assert attrs["floor_px_per_mm"] == 1.0 and attrs["floor_height_mm"] == 0.0   # the floor, by default
        assert s.provenance()[-1]["command"] == "learn-skeleton"
        assert s.provenance()[-1]["parameters"]["loss"] == "soft_l1"
    # the reference's objective on request, recorded as such
    assert run(["-q", "learn-skeleton", str(simulated), "--labels", "sim", "--calibration", "truth",
                "--max-iterations", "50", "--loss", "mse", "--name", "mse", "--floor-px-per-mm", "0"]) == 0
    assert "mean squared error" in " ".join(capsys.readouterr().out.split())
    with Session.open(simulated) as s:
        assert s.read_attrs("/skeleton/mse")["loss"] == "mse"
        assert s.read_attrs("/skeleton/mse")["floor_px_per_mm"] == 0.0
    # a second run of the same name is refused before any work; nothing changes
    before = simulated.read_bytes()
    assert run(["learn-skeleton", str(simulated)]) == 4
    assert "already has a skeleton run 'learned'" in capsys.readouterr().err
    assert simulated.read_bytes() == before


def test_bad_labels_are_refused(rodent) -> None:
    cameras = CameraSet.create([look_at("a", (0, -900, 900), (0, 0, 0), focal_px=1300, image_size=(1280, 1024)),
                                look_at("b", (0, 900, 900), (0, 0, 0), focal_px=1300, image_size=(1280, 1024))])
    with pytest.raises(InputDataError, match="expected uv of shape"):
        learn_skeleton(rodent, cameras, np.arange(2), np.zeros((2, 3, 43, 2)), species="rat", weight_g=300)
    with pytest.raises(InputDataError, match="every frame is empty"):
        learn_skeleton(rodent, cameras, np.arange(2), np.full((2, 2, 43, 2), np.nan), species="rat",
                       weight_g=300)
