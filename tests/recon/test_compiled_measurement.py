"""The compiled measurement function (numba) equals the differentiable torch path, and the
smoother gives the same answer with either."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("numba", reason="numba is not installed: the compiled measurement is not used")

import recon.compiled_measurement as compiled_module
from recon.camera import CameraSet, look_at
from recon.em import EMOptions, expectation_maximisation, observation_variance_update
from recon.latent import PoseSpace
from recon.measurement import MarkerObservationModel
from recon.skeleton import load_skeleton
from recon.unscented import NoiseParameters, smooth

F64 = torch.float64


@pytest.fixture(scope="module")
def model() -> MarkerObservationModel:
    skeleton = load_skeleton("acm-rodent")
    cameras = CameraSet.create([
        look_at(f"cam{i}", (sx * 800.0, sy * 560.0, 1250.0), (sx * 100.0, sy * 70.0, 0.0),
                focal_px=1300.0 + 40 * i, image_size=(1280, 1024) if i % 2 else (1440, 1080),
                distortion=(-0.2, 0.1, 1e-3, -2e-3, -0.02))
        for i, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1)))])
    rng = np.random.default_rng(3)
    lengths = rng.uniform(5.0, 40.0, len(skeleton.length_groups))
    offsets = rng.uniform(-8.0, 8.0, (skeleton.n_markers, 3))      # root markers too (identity frame)
    return MarkerObservationModel.create(PoseSpace.create(skeleton), cameras, lengths, offsets)


def _states(model: MarkerObservationModel, count: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    z = torch.randn(count, model.n_state, generator=gen, dtype=F64) * 1.2
    z[:, :3] = torch.tensor([0.1, -0.05, 0.08], dtype=F64) + 0.1 * torch.randn(count, 3, generator=gen, dtype=F64)
    z[:3, 2] = torch.tensor([2.6, 3.0, 5.0], dtype=F64)        # near and behind the cameras (z = 1250 mm)
    return z


def test_compiled_h_equals_the_torch_path_including_points_behind_a_camera(model) -> None:
    z = _states(model, 257, 0)
    entries = torch.arange(model.n_observations)
    with torch.no_grad():
        for chosen in (model.in_native_order(entries), entries[::3], torch.flip(entries, (0,))[:50]):
            fast = model.selected(chosen)
            slow = model.selected(chosen, compiled=False)
            assert isinstance(fast, compiled_module.CompiledMeasurement)
            a, b = fast(z), slow(z)
            assert a.shape == b.shape == (len(z), len(chosen))
            np.testing.assert_array_equal(a.isnan().numpy(), b.isnan().numpy())
            assert bool(a.isnan().any()) and bool(a[3:].isfinite().all())   # only the placed ones
            np.testing.assert_allclose(a.nan_to_num().numpy(), b.nan_to_num().numpy(), rtol=1e-12, atol=1e-12)
        # the full measurement in the (camera, marker, xy) order of __call__, and leading axes kept
        full = model.selected(entries)(z.reshape(257, 1, -1))
        assert full.shape == (257, 1, model.n_observations)
        np.testing.assert_allclose(full[:, 0].nan_to_num().numpy(), model(z).nan_to_num().numpy(), rtol=1e-12,
                                   atol=1e-12)


def test_fused_mean_squared_residuals_and_spreads_equal_their_plain_formulas(model) -> None:
    z = _states(model, 6 * 20, 1)[3:].reshape(-1, 13, model.n_state)[:, :12]   # (F, P, n), all in front
    entries = model.in_native_order(torch.arange(0, model.n_observations, 2))
    fast, slow = model.selected(entries), model.selected(entries, compiled=False)
    gen = torch.Generator().manual_seed(5)
    y = torch.randn(z.shape[0], len(entries), generator=gen, dtype=F64) * 0.3
    with torch.no_grad():
        expected = ((y[:, None, :] - slow(z)) ** 2).mean(1)
        np.testing.assert_allclose(fast.mean_squared_residuals(z, y).numpy(), expected.numpy(), rtol=1e-12,
                                   atol=1e-14)
        joint_std, rotation_std = model.compiled().joint_and_rotation_spread(z)
        geometry, _ = model.geometry(z)
        _, rotations = model.space.to_pose(z)
    np.testing.assert_allclose(joint_std, geometry.joints.std(1, correction=0).numpy(), rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(rotation_std, rotations.std(1, correction=0).numpy(), rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="observations"):
        fast.mean_squared_residuals(z, y[:, :3])


def test_compiled_h_refuses_a_graph_and_can_be_switched_off(model, monkeypatch) -> None:
    z = _states(model, 4, 2).requires_grad_(True)
    with pytest.raises(RuntimeError, match="no gradients"):
        model.selected(torch.arange(10))(z)
    monkeypatch.setenv(compiled_module.ENVIRONMENT_SWITCH, "0")
    compiled_module._kernels.cache_clear()
    try:
        assert model.compiled() is None
        torch_path = model.selected(torch.arange(10))
        assert not isinstance(torch_path, compiled_module.CompiledMeasurement)
        torch_path(z).sum().backward()                        # the torch path has gradients
        assert z.grad is not None and bool(z.grad.abs().sum() > 0)
    finally:
        monkeypatch.delenv(compiled_module.ENVIRONMENT_SWITCH)
        compiled_module._kernels.cache_clear()
    assert model.compiled() is not None


def test_smoother_and_em_give_the_same_answer_on_either_path(model) -> None:
    T = 25
    gen = torch.Generator().manual_seed(7)
    truth = torch.cumsum(0.01 * torch.randn(T, model.n_state, generator=gen, dtype=F64), 0)
    truth[:, :3] += torch.tensor([0.1, -0.05, 0.08], dtype=F64)
    entries = model.in_native_order(torch.arange(model.n_observations))
    with torch.no_grad():
        y = model.selected(entries, compiled=False)(truth) + 0.002 * torch.randn(T, len(entries), generator=gen,
                                                                                 dtype=F64)
    observed = torch.rand(T, len(entries), generator=gen) > 0.2
    initial = NoiseParameters.isotropic(truth[0], len(entries))
    results = {}
    with torch.no_grad():
        for compiled in (True, False):
            measure = model.selected(entries, compiled=compiled)
            smoothed = smooth(measure, y, observed, initial)
            r = observation_variance_update(measure, smoothed, y, observed, initial.observation_variance)
            em = expectation_maximisation(measure, y, observed, initial, EMOptions(max_iterations=2))
            results[compiled] = (smoothed, r, em)
    (s1, r1, e1), (s0, r0, e0) = results[True], results[False]
    np.testing.assert_allclose(s1.mean.numpy(), s0.mean.numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(s1.covariance.numpy(), s0.covariance.numpy(), rtol=0, atol=1e-12)
    assert s1.log_likelihood == pytest.approx(s0.log_likelihood, rel=1e-10)
    np.testing.assert_allclose(r1.numpy(), r0.numpy(), rtol=1e-9)
    np.testing.assert_allclose(e1.log_likelihood, e0.log_likelihood, rtol=1e-9)
    np.testing.assert_allclose(e1.smoothed.mean.numpy(), e0.smoothed.mean.numpy(), rtol=0, atol=1e-8)
    # and the EM-smoothed states track the truth they were simulated from (the test is not vacuous)
    error = (e1.smoothed.mean[1:] - truth).abs()
    assert float(error[:, :3].max()) * 500 < 2.0                    # root within 2 mm
    standing_still = (truth - truth[0]).abs()                        # the prior mean held throughout
    assert float(error.median()) < 0.5 * float(standing_still.median())


def test_compiled_filter_matches_torch_with_chains_padding_and_points_behind_a_camera(model) -> None:
    K, T = 2, 8
    gen = torch.Generator().manual_seed(11)
    entries = model.in_native_order(torch.arange(0, model.n_observations))
    start = torch.zeros(K, model.n_state, dtype=F64)
    start[:, :3] = torch.tensor([[0.1, -0.05, 0.08], [0.05, 0.0, 2.2]], dtype=F64)   # chain 1: near the cameras
    truth = start[:, None, :] + torch.cumsum(0.01 * torch.randn(K, T, model.n_state, generator=gen, dtype=F64), 1)
    with torch.no_grad():
        y = model.selected(entries, compiled=False)(truth)
    observed = (torch.rand(K, T, len(entries), generator=gen) > 0.3) & y.isfinite()
    observed[1, 5:] = False                                           # chain 1 padded at the end
    v0 = torch.stack([1e-4 * torch.eye(model.n_state, dtype=F64), 4e-2 * torch.eye(model.n_state, dtype=F64)])
    parameters = NoiseParameters.create(start, v0, 1e-4 * torch.eye(model.n_state, dtype=F64),
                                        torch.full((len(entries),), 1e-4, dtype=F64))
    with torch.no_grad():
        fast = smooth(model.selected(entries), y, observed, parameters)
        slow = smooth(model.selected(entries, compiled=False), y, observed, parameters)
    assert fast.filtered.dropped_entries == slow.filtered.dropped_entries > 0
    np.testing.assert_allclose(fast.filtered.mean[0].numpy(), slow.filtered.mean[0].numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(fast.filtered.covariance[0].numpy(), slow.filtered.covariance[0].numpy(), rtol=0,
                               atol=1e-12)
    # chain 1's sigma points straddle the camera planes: huge, ill-conditioned updates whose
    # round-off differs between the two paths (a logic difference would show at order 1)
    np.testing.assert_allclose(fast.filtered.mean[1].numpy(), slow.filtered.mean[1].numpy(), rtol=0, atol=1e-4)
    np.testing.assert_allclose(fast.filtered.log_likelihood[0].numpy(), slow.filtered.log_likelihood[0].numpy(),
                               rtol=1e-10)
    assert bool((fast.filtered.log_likelihood[1, 5:] == 0).all())    # padding: pure predictions


def test_compiled_smoother_equals_the_torch_smoother(model) -> None:
    from recon.unscented import FilterResult, _rts_smoother_torch, rts_smoother

    gen = torch.Generator().manual_seed(4)
    K, T, n = 3, 12, 7
    a = torch.randn(K, T + 1, n, n, generator=gen, dtype=F64)
    covariance = a @ a.transpose(-1, -2) / n + 0.01 * torch.eye(n, dtype=F64)
    mean = torch.randn(K, T + 1, n, generator=gen, dtype=F64)
    b = torch.randn(n, n, generator=gen, dtype=F64)
    q = b @ b.T / n + 0.1 * torch.eye(n, dtype=F64)
    for filtered in (FilterResult(mean, covariance, torch.zeros(K, T, dtype=F64), 0.0),
                     FilterResult(mean[0], covariance[0], torch.zeros(T, dtype=F64), 0.0)):
        fast, slow = rts_smoother(filtered, q), _rts_smoother_torch(filtered, q)
        for x, y in ((fast.mean, slow.mean), (fast.covariance, slow.covariance),
                     (fast.cross_covariance, slow.cross_covariance)):
            assert x.shape == y.shape
            np.testing.assert_allclose(x.numpy(), y.numpy(), rtol=0, atol=1e-11)
        # the last state is not smoothed; earlier ones are pulled towards later ones
        np.testing.assert_array_equal(fast.mean[..., -1, :].numpy(), filtered.mean[..., -1, :].numpy())
        assert not np.allclose(fast.mean[..., 0, :].numpy(), filtered.mean[..., 0, :].numpy())
