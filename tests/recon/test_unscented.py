"""Oracle tests of the unscented filter/smoother and of EM's M-step (acm-model.md section 6).

With a linear measurement function the cubature filter must be the Kalman filter and the
smoother the RTS smoother; these are written out here independently, the textbook way
(explicit innovation covariance and inverse), in numpy.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from recon.em import (
    EMOptions,
    expectation_maximisation,
    maximise,
    observation_variance_update,
    relative_parameter_change,
    transition_covariance_update,
)
from recon.unscented import NoiseParameters, cubature_points, smooth, unscented_filter


def _random_spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T / n + 0.2 * np.eye(n))


def _linear_problem(seed: int = 0, n: int = 5, d: int = 9, T: int = 40, missing: float = 0.3):
    rng = np.random.default_rng(seed)
    H = rng.normal(size=(d, n))
    c = rng.normal(size=d)
    mu0 = rng.normal(size=n)
    V0 = _random_spd(rng, n, 0.5)
    Q = _random_spd(rng, n, 0.05)
    R = rng.uniform(0.05, 0.3, size=d)
    z = mu0 + np.linalg.cholesky(V0) @ rng.normal(size=n)
    ys = []
    for _ in range(T):
        z = z + np.linalg.cholesky(Q) @ rng.normal(size=n)
        ys.append(H @ z + c + np.sqrt(R) * rng.normal(size=d))
    y = np.array(ys)
    observed = rng.random((T, d)) > missing
    observed[5] = False            # a frame with nothing observed: a pure prediction
    y[~observed] = np.nan
    return H, c, mu0, V0, Q, R, y, observed


def _kalman_reference(H, c, mu0, V0, Q, R, y, observed):
    """Textbook Kalman filter + RTS smoother with explicit S^-1, only observed rows."""
    T = y.shape[0]
    n = mu0.size
    m, P = [mu0], [V0]
    ll = 0.0
    for t in range(T):
        mp, Pp = m[-1], P[-1] + Q
        o = observed[t]
        if not o.any():
            m.append(mp)
            P.append(Pp)
            continue
        Ho = H[o]
        S = Ho @ Pp @ Ho.T + np.diag(R[o])
        K = Pp @ Ho.T @ np.linalg.inv(S)
        r = y[t, o] - (Ho @ mp + c[o])
        m.append(mp + K @ r)
        P.append(Pp - K @ S @ K.T)
        _, logdet = np.linalg.slogdet(S)
        ll += -0.5 * (o.sum() * np.log(2 * np.pi) + logdet + r @ np.linalg.solve(S, r))
    ms, Ps = [None] * (T + 1), [None] * (T + 1)
    ms[T], Ps[T] = m[T], P[T]
    G = [None] * T
    for t in range(T - 1, -1, -1):
        Pp = P[t] + Q
        G[t] = P[t] @ np.linalg.inv(Pp)
        ms[t] = m[t] + G[t] @ (ms[t + 1] - m[t])
        Ps[t] = P[t] + G[t] @ (Ps[t + 1] - Pp) @ G[t].T
    cross = np.array([Ps[t + 1] @ G[t].T for t in range(T)])
    return np.array(m), np.array(P), ll, np.array(ms), np.array(Ps), cross, n


def _linear_measure(H, c):
    Ht, ct = torch.tensor(H), torch.tensor(c)
    return lambda z: z @ Ht.T + ct


def _padded_chains(chains, length: int):
    """(K, length, d) observations and mask of chains given as (y, observed) pairs, each padded
    at the end with unobserved frames."""
    d = chains[0][0].shape[1]
    pad_y = np.full((len(chains), length, d), np.nan)
    pad_o = np.zeros((len(chains), length, d), dtype=bool)
    for k, (yy, oo) in enumerate(chains):
        pad_y[k, :len(yy)], pad_o[k, :len(oo)] = yy, oo
    return pad_y, pad_o


def _chain_parameters(mus, V0, Q, R) -> NoiseParameters:
    """Parameters with one prior mean per chain (shared V0, Q, R)."""
    return NoiseParameters.create(torch.tensor(np.stack(mus)), torch.tensor(np.stack([V0] * len(mus))),
                                  torch.tensor(Q), torch.tensor(R))


def _parameters(mu0, V0, Q, R) -> NoiseParameters:
    return NoiseParameters.create(torch.tensor(mu0), torch.tensor(V0), torch.tensor(Q), torch.tensor(R))


def test_cubature_points_reproduce_mean_and_covariance():
    rng = np.random.default_rng(1)
    P = _random_spd(rng, 4, 1.0)
    m = rng.normal(size=4)
    pts = cubature_points(torch.tensor(m), torch.linalg.cholesky(torch.tensor(P))).numpy()
    assert pts.shape == (8, 4)
    np.testing.assert_allclose(pts.mean(0), m, atol=1e-14)
    np.testing.assert_allclose((pts - m).T @ (pts - m) / 8, P, atol=1e-13)


def test_linear_measurement_unscented_filter_equals_kalman_filter():
    H, c, mu0, V0, Q, R, y, observed = _linear_problem()
    m, P, ll, *_ = _kalman_reference(H, c, mu0, V0, Q, R, y, observed)
    result = unscented_filter(_linear_measure(H, c), torch.tensor(y), torch.tensor(observed),
                              _parameters(mu0, V0, Q, R))
    np.testing.assert_allclose(result.mean.numpy(), m, atol=1e-9, rtol=0)
    np.testing.assert_allclose(result.covariance.numpy(), P, atol=1e-9, rtol=0)
    assert result.total_log_likelihood == pytest.approx(ll, abs=1e-9)
    assert result.log_likelihood[5] == 0.0     # nothing observed: no evidence
    assert result.max_jitter == 0.0


def test_linear_measurement_smoother_equals_rts_smoother():
    H, c, mu0, V0, Q, R, y, observed = _linear_problem(seed=3)
    *_, ms, Ps, cross, _ = _kalman_reference(H, c, mu0, V0, Q, R, y, observed)
    result = smooth(_linear_measure(H, c), torch.tensor(y), torch.tensor(observed), _parameters(mu0, V0, Q, R))
    np.testing.assert_allclose(result.mean.numpy(), ms, atol=1e-9, rtol=0)
    np.testing.assert_allclose(result.covariance.numpy(), Ps, atol=1e-9, rtol=0)
    np.testing.assert_allclose(result.cross_covariance.numpy(), cross, atol=1e-9, rtol=0)


def test_unobserved_dimensions_are_dropped_not_zeroed():
    """A NaN observation that is masked must have no effect, whatever value it holds."""
    H, c, mu0, V0, Q, R, y, observed = _linear_problem(seed=4)
    params = _parameters(mu0, V0, Q, R)
    a = unscented_filter(_linear_measure(H, c), torch.tensor(y), torch.tensor(observed), params)
    y2 = np.where(observed, y, 1e6)
    b = unscented_filter(_linear_measure(H, c), torch.tensor(y2), torch.tensor(observed), params)
    np.testing.assert_array_equal(a.mean.numpy(), b.mean.numpy())
    assert np.isfinite(a.mean.numpy()).all() and np.isfinite(a.covariance.numpy()).all()


def _pair_moments_by_cubature(smoothed, t: int) -> np.ndarray:
    """E[(z_t - z_{t-1})(...)^T] by the 4n cubature points of the joint Gaussian of the pair."""
    n = smoothed.mean.shape[1]
    mean = torch.cat([smoothed.mean[t], smoothed.mean[t - 1]])
    cov = torch.zeros(2 * n, 2 * n, dtype=torch.float64)
    cov[:n, :n] = smoothed.covariance[t]
    cov[n:, n:] = smoothed.covariance[t - 1]
    cov[:n, n:] = smoothed.cross_covariance[t - 1]
    cov[n:, :n] = smoothed.cross_covariance[t - 1].T
    pts = cubature_points(mean, torch.linalg.cholesky(cov)).numpy()
    diff = pts[:, :n] - pts[:, n:]
    return diff.T @ diff / len(pts)


def test_transition_update_matches_pair_cubature_and_monte_carlo():
    H, c, mu0, V0, Q, R, y, observed = _linear_problem(seed=5, T=12)
    smoothed = smooth(_linear_measure(H, c), torch.tensor(y), torch.tensor(observed), _parameters(mu0, V0, Q, R))
    closed = transition_covariance_update(smoothed).numpy()
    cubature = np.mean([_pair_moments_by_cubature(smoothed, t) for t in range(1, 13)], axis=0)
    np.testing.assert_allclose(closed, cubature, atol=1e-12)
    # brute force: draw whole trajectories from the smoothing posterior of pairs
    rng = np.random.default_rng(0)
    n = mu0.size
    draws = 200_000
    mc = np.zeros((n, n))
    for t in range(1, 13):
        mean = np.concatenate([smoothed.mean[t].numpy(), smoothed.mean[t - 1].numpy()])
        cov = np.block([[smoothed.covariance[t].numpy(), smoothed.cross_covariance[t - 1].numpy()],
                        [smoothed.cross_covariance[t - 1].numpy().T, smoothed.covariance[t - 1].numpy()]])
        s = rng.multivariate_normal(mean, cov, size=draws)
        diff = s[:, :n] - s[:, n:]
        mc += diff.T @ diff / draws
    mc /= 12
    assert np.abs(closed - mc).max() < 0.02 * np.abs(closed).max()


def test_observation_update_matches_monte_carlo():
    """Nonlinear h: the cubature R update agrees with brute-force expectations (small covariance)."""
    H, c, mu0, V0, Q, R, y, observed = _linear_problem(seed=6, T=10, n=3, d=4)
    Ht = torch.tensor(H)

    def measure(z):
        return torch.sin(z @ Ht.T) + 0.1 * (z ** 2).sum(-1, keepdim=True)

    smoothed = smooth(measure, torch.tensor(y), torch.tensor(observed), _parameters(mu0, V0, Q, R))
    r_cub = observation_variance_update(measure, smoothed, torch.tensor(y), torch.tensor(observed),
                                        torch.tensor(R)).numpy()
    rng = np.random.default_rng(1)
    total = np.zeros(4)
    for t in range(10):
        s = rng.multivariate_normal(smoothed.mean[t + 1].numpy(), smoothed.covariance[t + 1].numpy(), 100_000)
        pred = measure(torch.tensor(s)).numpy()
        e = np.where(observed[t], (np.nan_to_num(y[t]) - pred) ** 2, 0.0)
        total += e.mean(0)
    r_mc = total / observed.sum(0)
    np.testing.assert_allclose(r_cub, r_mc, rtol=0.03)
    # and with a linear h the cubature rule is exact: compare to the analytic expectation
    lin = _linear_measure(H, c)
    sm = smooth(lin, torch.tensor(y), torch.tensor(observed), _parameters(mu0, V0, Q, R))
    r_lin = observation_variance_update(lin, sm, torch.tensor(y), torch.tensor(observed), torch.tensor(R)).numpy()
    expect = np.zeros(4)
    for t in range(10):
        m, P = sm.mean[t + 1].numpy(), sm.covariance[t + 1].numpy()
        e = (np.nan_to_num(y[t]) - (H @ m + c)) ** 2 + np.einsum("ij,jk,ik->i", H, P, H)
        expect += np.where(observed[t], e, 0.0)
    np.testing.assert_allclose(r_lin, expect / observed.sum(0), rtol=1e-10)


def test_em_never_decreases_the_log_likelihood_and_recovers_the_noise():
    rng = np.random.default_rng(7)
    n, d, T = 3, 8, 250
    H = rng.normal(size=(d, n))
    c = np.zeros(d)
    Q = np.diag([0.02, 0.05, 0.01])
    R = rng.uniform(0.05, 0.2, size=d)
    z = np.zeros(n)
    y = []
    for _ in range(T):
        z = z + np.sqrt(np.diag(Q)) * rng.normal(size=n)
        y.append(H @ z + np.sqrt(R) * rng.normal(size=d))
    y = np.array(y)
    observed = rng.random((T, d)) > 0.2
    y[~observed] = np.nan
    start = NoiseParameters.isotropic(torch.zeros(n), d, 1e-2)
    result = expectation_maximisation(_linear_measure(H, c), torch.tensor(y), torch.tensor(observed), start,
                                      EMOptions(stop="likelihood", likelihood_tolerance=1e-6, max_iterations=40))
    ll = result.log_likelihood
    assert np.all(np.diff(ll) >= -1e-8 * np.abs(ll[:-1])), np.diff(ll)
    assert ll[-1] > ll[0] + 100
    np.testing.assert_allclose(result.parameters.observation_variance.numpy(), R, rtol=0.35)
    q = result.parameters.transition_covariance.numpy()
    np.testing.assert_allclose(np.diag(q), np.diag(Q), rtol=0.5)


def test_parameter_stop_rule_and_relative_change():
    a = NoiseParameters.isotropic(torch.ones(2), 3, 1e-4)
    b = NoiseParameters.create(torch.full((2,), 1.1), 1.1e-4 * torch.eye(2, dtype=torch.float64),
                               1.1e-4 * torch.eye(2, dtype=torch.float64), torch.full((3,), 1.1e-4))
    assert relative_parameter_change(a, b) == pytest.approx(0.1)
    H, c, mu0, V0, Q, R, y, observed = _linear_problem(seed=8)
    result = expectation_maximisation(_linear_measure(H, c), torch.tensor(y), torch.tensor(observed),
                                      _parameters(mu0, V0, Q, R), EMOptions(max_iterations=100))
    assert result.converged and result.parameter_change[-1] < 0.05
    assert np.all(result.parameter_change[:-1] >= 0.05)
    assert len(result.log_likelihood) == result.iterations + 1


def test_m_step_keeps_variance_of_never_observed_entries():
    H, c, mu0, V0, Q, R, y, observed = _linear_problem(seed=9)
    observed[:, 2] = False
    y[:, 2] = np.nan
    params = _parameters(mu0, V0, Q, R)
    sm = smooth(_linear_measure(H, c), torch.tensor(y), torch.tensor(observed), params)
    new = maximise(_linear_measure(H, c), sm, torch.tensor(y), torch.tensor(observed), params)
    assert new.observation_variance[2] == pytest.approx(R[2])
    np.testing.assert_allclose(new.initial_mean.numpy(), sm.mean[0].numpy())


def test_chains_filtered_together_equal_chains_filtered_alone_and_padding_is_harmless():
    """K chains in one batch (shared Q, R, own priors), one of them padded at the end."""
    H, c, mu0, V0, Q, R, y, observed = _linear_problem(seed=10, T=30)
    measure = _linear_measure(H, c)
    a_y, a_o = y[:30], observed[:30]
    b_y, b_o = y[:18].copy(), observed[:18].copy()
    mu_b = mu0 + 0.3
    alone_a = smooth(measure, torch.tensor(a_y), torch.tensor(a_o), _parameters(mu0, V0, Q, R))
    alone_b = smooth(measure, torch.tensor(b_y), torch.tensor(b_o), _parameters(mu_b, V0, Q, R))
    pad_y, pad_o = _padded_chains([(a_y, a_o), (b_y, b_o)], 30)
    batched = _chain_parameters([mu0, mu_b], V0, Q, R)
    together = smooth(measure, torch.tensor(pad_y), torch.tensor(pad_o), batched)
    np.testing.assert_allclose(together.mean[0].numpy(), alone_a.mean.numpy(), atol=1e-10)
    np.testing.assert_allclose(together.mean[1, :19].numpy(), alone_b.mean.numpy(), atol=1e-10)
    np.testing.assert_allclose(together.covariance[1, :19].numpy(), alone_b.covariance.numpy(), atol=1e-10)
    assert together.log_likelihood == pytest.approx(alone_a.log_likelihood + alone_b.log_likelihood, abs=1e-8)
    # the pooled Q leaves the padding transitions out
    real = torch.tensor(pad_o.any(-1) | (np.arange(30) < np.array([[30], [18]])))
    pooled = transition_covariance_update(together, real).numpy()
    expect = (transition_covariance_update(alone_a).numpy() * 30 + transition_covariance_update(alone_b).numpy() * 18) / 48
    np.testing.assert_allclose(pooled, expect, atol=1e-12)
