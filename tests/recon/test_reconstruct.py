"""Pose reconstruction (ACM smoother and its ablations) against simulated ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from detect.session_io import read_detections
from lab.cli.main import run
from lab.errors import InputDataError
from lab.session import Session
from recon.em import EMOptions
from recon.latent import PoseSpace
from recon.measurement import MarkerObservationModel
from recon.reconstruct import ReconstructionOptions, plan_segments, reconstruct, variant_limits
from recon.session_io import read_calibration
from recon.skeleton import load_skeleton

ROOT = Path(__file__).resolve().parents[2]
FRAMES = 100


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp("reconstruct") / "session.h5"
    assert run(["-q", "simulate", "--rig", str(ROOT / "rigs" / "sim-4cam.toml"), "-n", str(FRAMES), "--labels", "0",
                "--seed", "5", "--out", str(path)]) == 0
    with Session.open(path) as s:
        truth = {k: s.read_array(f"/ground_truth/sim/{k}").data
                 for k in ("joints", "markers", "group_lengths", "marker_offsets", "rotations")}
        return load_skeleton("acm-rodent"), read_calibration(s, "truth"), read_detections(s, "sim"), truth


def _run(simulated, variant: str, **kwargs):
    skeleton, cameras, det, truth = simulated
    options = ReconstructionOptions(variant=variant, em=EMOptions(max_iterations=kwargs.pop("iterations", 8)),
                                    **kwargs)
    return reconstruct(skeleton, cameras, det.frames, kwargs.pop("uv", det.uv), det.confidence,
                       truth["group_lengths"], truth["marker_offsets"], options=options)


@pytest.fixture(scope="module")
def acm(simulated):
    return _run(simulated, "acm")


def test_acm_finds_the_true_joints_and_em_raises_the_likelihood(simulated, acm) -> None:
    _, _, det, truth = simulated
    error = np.linalg.norm(acm.joints - truth["joints"], axis=-1)
    assert np.median(error) < 2.0 and np.percentile(error, 95) < 6.0
    ll = acm.segments[0].log_likelihood
    assert len(ll) == acm.segments[0].iterations + 1 and ll[-1] > ll[0]
    assert np.all(np.diff(ll) > -1e-6 * np.abs(ll[:-1]))      # EM does not lose likelihood
    # the reprojection is in pixels: it matches the confident detections to a few px
    valid = det.confidence > 0.9
    residual = np.linalg.norm(acm.reprojected_px - det.uv, axis=-1)[valid]
    assert np.median(residual) < 3.0
    assert np.isfinite(acm.state_covariance).all()


def test_acm_respects_the_limits_and_reports_honest_uncertainty(simulated, acm) -> None:
    skeleton, _, _, truth = simulated
    lo, hi = skeleton.limits[..., 0], skeleton.limits[..., 1]
    bounded = skeleton.free & np.isfinite(lo)
    assert np.all(acm.rotations[:, bounded] >= lo[bounded] - 1e-9)
    assert np.all(acm.rotations[:, bounded] <= hi[bounded] + 1e-9)
    assert np.all(acm.joint_std > 0) and np.all(acm.rotation_std[:, bounded] > 0)
    # calibrated to within a factor: most truth coordinates lie inside 3 posterior SDs
    z = np.abs(acm.joints - truth["joints"]) / acm.joint_std
    assert 0.6 < np.mean(z < 3.0) <= 1.0


def test_sigma_point_uncertainty_matches_posterior_draws(simulated, acm) -> None:
    """The cubature SDs of the joints agree with 4,000 draws of the posterior through FK."""
    skeleton, cameras, _, truth = simulated
    model = MarkerObservationModel.create(PoseSpace.create(skeleton), cameras, truth["group_lengths"],
                                          truth["marker_offsets"])
    t = 40
    rng = np.random.default_rng(0)
    draws = rng.multivariate_normal(acm.state_mean[t], acm.state_covariance[t], size=4000)
    with torch.no_grad():
        geometry, _ = model.geometry(torch.tensor(draws))
    sd = geometry.joints.numpy().std(0)
    np.testing.assert_allclose(acm.joint_std[t], sd, rtol=0.15, atol=0.05)


def test_variants_order_and_limits(simulated, acm) -> None:
    skeleton, _, _, truth = simulated
    errors = {"acm": np.median(np.linalg.norm(acm.joints - truth["joints"], axis=-1))}
    for variant in ("temporal", "joint-angle", "naive"):
        result = _run(simulated, variant)
        assert np.isfinite(result.joints).all() and np.isfinite(result.state_mean).all(), variant
        errors[variant] = np.median(np.linalg.norm(result.joints - truth["joints"], axis=-1))
    assert errors["acm"] <= errors["joint-angle"] + 0.2
    assert max(errors.values()) < 8.0, errors
    relaxed = variant_limits(skeleton, "temporal")
    bounded = np.isfinite(skeleton.limits[..., 0])
    assert np.all(relaxed[bounded] == [-np.pi, np.pi]) and np.array_equal(variant_limits(skeleton, "acm"),
                                                                           skeleton.limits)
    surface = _run(simulated, "surface")
    assert np.isnan(surface.joints).all() and np.isnan(surface.joint_std).all()
    marker_error = np.linalg.norm(surface.markers - truth["markers"], axis=-1)
    assert np.nanmedian(marker_error) < 3.0
    assert np.isnan(marker_error).any()                 # occluded markers cannot be triangulated


def test_segments_are_stitched_and_a_failed_segment_loses_nothing_else(simulated) -> None:
    skeleton, cameras, det, truth = simulated
    uv = det.uv.copy()
    uv[:50] = np.nan                       # the first segment (frames 0-44 with its overlap) sees nothing
    options = ReconstructionOptions(variant="acm", segment_frames=40, overlap_frames=5,
                                    em=EMOptions(max_iterations=5))
    result = reconstruct(skeleton, cameras, det.frames, uv, det.confidence, truth["group_lengths"],
                         truth["marker_offsets"], options=options)
    assert [(s.start, s.stop) for s in result.segments] == [(0, 40), (40, 80), (80, 100)]
    assert result.segments[0].error is not None and "no confident detection" in result.segments[0].error
    assert result.segments[1].error is None and result.segments[2].error is None
    assert np.isnan(result.joints[:40]).all() and np.isfinite(result.joints[40:]).all()
    error = np.linalg.norm(result.joints[55:] - truth["joints"][55:], axis=-1)
    assert np.median(error) < 2.0
    assert plan_segments(100, 40, 5) == [(0, 40, 0, 45), (40, 80, 35, 85), (80, 100, 75, 100)]
    assert plan_segments(88, 40, 5) == [(0, 40, 0, 45), (40, 88, 35, 88)]     # a short tail joins


def test_segments_in_worker_processes_match_one_process(simulated) -> None:
    skeleton, cameras, det, truth = simulated
    uv = det.uv.copy()
    uv[:50] = np.nan                       # the first segment fails, in a worker too
    settings = dict(variant="acm", segment_frames=40, overlap_frames=5, em=EMOptions(max_iterations=5))
    serial = reconstruct(skeleton, cameras, det.frames, uv, det.confidence, truth["group_lengths"],
                         truth["marker_offsets"], options=ReconstructionOptions(**settings))
    calls: list[tuple[str, int, int]] = []
    parallel = reconstruct(skeleton, cameras, det.frames, uv, det.confidence, truth["group_lengths"],
                           truth["marker_offsets"], options=ReconstructionOptions(**settings, workers=2),
                           progress=lambda *call: calls.append(call))
    assert [(s.start, s.stop) for s in parallel.segments] == [(0, 40), (40, 80), (80, 100)]
    assert parallel.segments[0].error is not None and "no confident detection" in parallel.segments[0].error
    assert np.isnan(parallel.joints[:40]).all()
    assert [s.iterations for s in parallel.segments] == [s.iterations for s in serial.segments]
    # the same numbers up to round-off (the workers' kernels sum in other blocks)
    assert np.abs(parallel.joints[40:] - serial.joints[40:]).max() < 1e-6
    assert np.abs(parallel.joint_std[40:] - serial.joint_std[40:]).max() < 1e-6
    assert calls == [("segment", 0, 3), ("segment", 1, 3), ("segment", 2, 3), ("segment", 3, 3)]
    with pytest.raises(ValueError, match="workers"):
        ReconstructionOptions(workers=0)


def test_chains_smoothed_side_by_side_agree_with_one_chain(simulated, acm) -> None:
    _, _, _, truth = simulated
    chained = _run(simulated, "acm", chain_frames=40, chain_overlap=15)
    difference = np.linalg.norm(chained.joints - acm.joints, axis=-1)
    assert np.median(difference) < 0.5
    error = np.linalg.norm(chained.joints - truth["joints"], axis=-1)
    assert np.median(error) < 2.0


def test_bad_inputs_are_refused(simulated) -> None:
    skeleton, cameras, det, truth = simulated
    with pytest.raises(InputDataError, match="no detection"):
        reconstruct(skeleton, cameras, det.frames, det.uv, np.zeros_like(det.confidence), truth["group_lengths"],
                    truth["marker_offsets"])
    with pytest.raises(InputDataError, match="expected uv"):
        reconstruct(skeleton, cameras, det.frames, det.uv[:, :2], det.confidence, truth["group_lengths"],
                    truth["marker_offsets"])
    with pytest.raises(ValueError, match="variant"):
        ReconstructionOptions(variant="magic")  # type: ignore[arg-type]


def test_selected_measurement_entries_match_the_full_observation_vector(simulated) -> None:
    skeleton, cameras, _, truth = simulated
    model = MarkerObservationModel.create(PoseSpace.create(skeleton), cameras, truth["group_lengths"],
                                          truth["marker_offsets"])
    z = torch.tensor(np.random.default_rng(2).normal(scale=0.2, size=(5, model.n_state)))
    entries = torch.tensor([0, 1, 7, 86, 87, 150, model.n_observations - 1])
    with torch.no_grad():
        np.testing.assert_allclose(model.selected(entries)(z).numpy(), model(z)[:, entries].numpy(), atol=1e-14)
        # and the layout is (camera, marker, xy) of normalised pixels
        full = model(z).reshape(5, *model.observation_shape)
        uv = model.to_pixels(full)
        _, markers = model.geometry(z)
    from recon.projection import project
    np.testing.assert_allclose(uv.numpy(), project(markers.numpy(), cameras).transpose(0, 2, 1, 3), atol=1e-9)
