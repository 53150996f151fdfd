"""Oracle tests of the posterior-linearised final pass (recon.posterior_linearisation).

The regression's closed form is checked against the generic definition of statistical linear
regression (A = Psi^T P^-1, b = mean h - A m, Omega = Phi - A P A^T over the same points),
the filter against a textbook Kalman filter with an explicit innovation covariance that
includes Omega, and the whole pass against the Kalman filter / RTS smoother for a linear h.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from recon.posterior_linearisation import (
    linearised_filter,
    posterior_linearised_smooth,
    statistical_linearisation,
)
from recon.unscented import NoiseParameters, cubature_points, smooth

from .test_unscented import (
    _chain_parameters,
    _kalman_reference,
    _linear_measure,
    _linear_problem,
    _padded_chains,
    _parameters,
    _random_spd,
)


def _curved_measure(H: np.ndarray, c: np.ndarray):
    """A smooth nonlinear h: a linear map followed by a sine and a square (d from n)."""
    Ht, ct = torch.tensor(H), torch.tensor(c)

    def h(z: torch.Tensor) -> torch.Tensor:
        a = z @ Ht.T + ct
        return torch.sin(a) + 0.3 * a * a
    return h


def _dense_regression(measure, m: np.ndarray, P: np.ndarray):
    """SLR the textbook way: moments over the cubature points, explicit inverse."""
    L = np.linalg.cholesky(P)
    points = cubature_points(torch.tensor(m), torch.tensor(L)).numpy()
    values = measure(torch.tensor(points)).numpy()
    zc, hc = points - points.mean(0), values - values.mean(0)
    count = len(points)
    pz, psi, phi = zc.T @ zc / count, zc.T @ hc / count, hc.T @ hc / count
    A = psi.T @ np.linalg.inv(pz)
    b = values.mean(0) - A @ m
    omega = phi - A @ pz @ A.T
    return A, b, omega


def test_regression_closed_form_equals_the_generic_definition():
    rng = np.random.default_rng(2)
    n, d = 4, 7
    H, c = rng.normal(size=(d, n)), rng.normal(size=d)
    measure = _curved_measure(H, c)
    m, P = rng.normal(size=n), _random_spd(rng, n, 0.3)
    lin = statistical_linearisation(measure, torch.tensor(m), torch.linalg.cholesky(torch.tensor(P)))
    A, b, omega = _dense_regression(measure, m, P)
    np.testing.assert_allclose(lin.slope.numpy(), A, atol=1e-12)
    np.testing.assert_allclose(lin.intercept.numpy(), b, atol=1e-12)
    E = lin.residual_factor.numpy()
    np.testing.assert_allclose(E.T @ E, omega, atol=1e-12)
    assert np.linalg.norm(omega) > 1e-3          # the curvature is really there
    assert lin.finite.numpy().all()


def test_regression_of_a_linear_function_is_exact():
    rng = np.random.default_rng(3)
    H, c = rng.normal(size=(6, 3)), rng.normal(size=6)
    m = rng.normal(size=(5, 3))                                   # a batch of five Gaussians
    L = torch.linalg.cholesky(torch.tensor(np.stack([_random_spd(rng, 3, 1.0) for _ in range(5)])))
    lin = statistical_linearisation(_linear_measure(H, c), torch.tensor(m), L)
    np.testing.assert_allclose(lin.slope.numpy(), np.broadcast_to(H, (5, 6, 3)), atol=1e-12)
    np.testing.assert_allclose(lin.intercept.numpy(), np.broadcast_to(c, (5, 6)), atol=1e-12)
    np.testing.assert_allclose(lin.residual_factor.numpy(), 0.0, atol=1e-12)


def test_non_finite_values_are_flagged_and_never_propagate():
    H = np.eye(3)

    def h(z: torch.Tensor) -> torch.Tensor:
        out = z @ torch.tensor(H).T
        return torch.where((z[:, :1] > 0.5) & (torch.arange(3) == 1), torch.inf, out)
    lin = statistical_linearisation(h, torch.zeros(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64))
    assert lin.finite.tolist() == [True, False, True]
    assert torch.isfinite(lin.slope).all() and torch.isfinite(lin.intercept).all()
    # the finite entries are regressed as if the other were not there (here: the identity)
    np.testing.assert_allclose(lin.slope.numpy()[[0, 2]], np.eye(3)[[0, 2]], atol=1e-12)
    np.testing.assert_allclose(lin.intercept.numpy()[[0, 2]], 0.0, atol=1e-12)
    np.testing.assert_allclose(lin.residual_factor.numpy()[:, [0, 2]], 0.0, atol=1e-12)


def test_linearised_filter_equals_a_kalman_filter_with_the_residual_covariance():
    """Per-frame (A_t, b_t, Omega_t) given: the filter is the Kalman filter with R + Omega_t."""
    rng = np.random.default_rng(5)
    n, d, T = 4, 8, 25
    mu0, V0, Q = rng.normal(size=n), _random_spd(rng, n, 0.4), _random_spd(rng, n, 0.05)
    R = rng.uniform(0.05, 0.2, size=d)
    A = rng.normal(size=(T, d, n))
    b = rng.normal(size=(T, d))
    E = 0.2 * rng.normal(size=(T, n, d))
    y = rng.normal(size=(T, d))
    observed = rng.random((T, d)) > 0.3
    observed[7] = False

    from recon.posterior_linearisation import Linearisation

    def linearise(a, c):
        return Linearisation(torch.tensor(A[None, a:c]), torch.tensor(b[None, a:c]), torch.tensor(E[None, a:c]),
                             torch.ones(1, c - a, d, dtype=torch.bool))
    result = linearised_filter(linearise, torch.tensor(y[None]), torch.tensor(observed[None]),
                               _parameters(mu0[None], V0[None], Q, R), chunk=10)      # chunks of 10, 10, 5
    m, P, ll = mu0, V0, 0.0
    for t in range(T):
        mp, Pp = m, P + Q
        o = observed[t]
        if o.any():
            Ao = A[t][o]
            S = Ao @ Pp @ Ao.T + (E[t].T @ E[t])[np.ix_(o, o)] + np.diag(R[o])
            K = Pp @ Ao.T @ np.linalg.inv(S)
            r = y[t, o] - (Ao @ mp + b[t, o])
            m, P = mp + K @ r, Pp - K @ S @ K.T
            ll += -0.5 * (o.sum() * np.log(2 * np.pi) + np.linalg.slogdet(S)[1] + r @ np.linalg.solve(S, r))
        else:
            m, P = mp, Pp
        np.testing.assert_allclose(result.mean[0, t + 1].numpy(), m, atol=1e-10)
        np.testing.assert_allclose(result.covariance[0, t + 1].numpy(), P, atol=1e-10)
    assert result.total_log_likelihood == pytest.approx(ll, abs=1e-9)
    assert result.log_likelihood[0, 7] == 0.0


def test_with_a_linear_measurement_the_pass_is_the_kalman_smoother():
    H, c, mu0, V0, Q, R, y, observed = _linear_problem(seed=6)
    m, P, ll, ms, Ps, cross, _ = _kalman_reference(H, c, mu0, V0, Q, R, y, observed)
    measure, parameters = _linear_measure(H, c), _parameters(mu0, V0, Q, R)
    first = smooth(measure, torch.tensor(y), torch.tensor(observed), parameters)
    # linearised about a posterior that is NOT the answer: for a linear h that must not matter
    shifted = type(first)(first.mean + 0.5, 2.0 * first.covariance, first.cross_covariance, first.filtered)
    result = posterior_linearised_smooth(measure, torch.tensor(y), torch.tensor(observed), parameters, shifted,
                                         chunk=7)
    np.testing.assert_allclose(result.filtered.mean.numpy(), m, atol=1e-9)
    np.testing.assert_allclose(result.mean.numpy(), ms, atol=1e-9)
    np.testing.assert_allclose(result.covariance.numpy(), Ps, atol=1e-9)
    np.testing.assert_allclose(result.cross_covariance.numpy(), cross, atol=1e-9)
    assert result.log_likelihood == pytest.approx(ll, abs=1e-9)


def test_the_pass_removes_the_bias_of_the_unscented_update_on_a_curved_measurement():
    """A static state seen through a strongly curved h, starting from a wide prior: the
    unscented pass is pulled off the truth by the curvature over the wide prediction; one
    relinearisation about its (narrow) posterior moves it back onto the truth."""
    rng = np.random.default_rng(8)
    n, d, T = 2, 6, 30
    H = rng.normal(size=(d, n))
    truth = np.array([0.4, -0.3])

    def h(z: torch.Tensor) -> torch.Tensor:
        a = z @ torch.tensor(H).T
        return torch.exp(a)                    # convex: a wide spread biases the mean upwards
    R = np.full(d, 1e-4)
    y = h(torch.tensor(truth[None]))[0].numpy() + np.sqrt(R) * rng.normal(size=(T, d))
    observed = np.ones((T, d), dtype=bool)
    parameters = NoiseParameters.create(torch.zeros(n, dtype=torch.float64), torch.eye(n, dtype=torch.float64),
                                        torch.eye(n, dtype=torch.float64) * 1e-8, torch.tensor(R))
    unscented = smooth(h, torch.tensor(y), torch.tensor(observed), parameters)
    linearised = posterior_linearised_smooth(h, torch.tensor(y), torch.tensor(observed), parameters, unscented)
    before = np.abs(unscented.mean[-1].numpy() - truth).max()
    after = np.abs(linearised.mean[-1].numpy() - truth).max()
    assert after < 0.2 * before
    assert after < 5e-3


def test_shape_mismatch_is_an_error():
    H, c, mu0, V0, Q, R, y, observed = _linear_problem(seed=7)
    measure, parameters = _linear_measure(H, c), _parameters(mu0, V0, Q, R)
    first = smooth(measure, torch.tensor(y), torch.tensor(observed), parameters)
    with pytest.raises(ValueError, match="linearise about"):
        posterior_linearised_smooth(measure, torch.tensor(y[:-1]), torch.tensor(observed[:-1]), parameters, first)


def test_entries_not_finite_at_a_point_are_dropped_like_unobserved_ones():
    """A Linearisation entry flagged not finite (with garbage in its slope) must act exactly as an
    unobserved entry; the dropped count is reported."""
    from recon.posterior_linearisation import Linearisation

    rng = np.random.default_rng(11)
    n, d, T = 3, 6, 12
    mu0, V0, Q = rng.normal(size=n), _random_spd(rng, n, 0.4), _random_spd(rng, n, 0.05)
    R = rng.uniform(0.05, 0.2, size=d)
    A, b = rng.normal(size=(T, d, n)), rng.normal(size=(T, d))
    E = 0.2 * rng.normal(size=(T, n, d))
    y = rng.normal(size=(T, d))
    observed = np.ones((T, d), dtype=bool)
    finite = rng.random((T, d)) > 0.25
    garbage = A.copy()
    garbage[~finite] = 1e6

    def lin(slopes, flags):
        return lambda a, c: Linearisation(torch.tensor(slopes[None, a:c]), torch.tensor(b[None, a:c]),
                                          torch.tensor(E[None, a:c]), torch.tensor(flags[None, a:c]))
    parameters = _parameters(mu0[None], V0[None], Q, R)
    flagged = linearised_filter(lin(garbage, finite), torch.tensor(y[None]), torch.tensor(observed[None]),
                                parameters, chunk=5)
    masked = linearised_filter(lin(A, np.ones((T, d), dtype=bool)), torch.tensor(y[None]),
                               torch.tensor(finite[None]), parameters, chunk=5)
    np.testing.assert_allclose(flagged.mean.numpy(), masked.mean.numpy(), atol=1e-12)
    np.testing.assert_allclose(flagged.covariance.numpy(), masked.covariance.numpy(), atol=1e-12)
    assert flagged.total_log_likelihood == pytest.approx(masked.total_log_likelihood, abs=1e-9)
    assert flagged.dropped_entries == int((~finite).sum()) and masked.dropped_entries == 0


def test_chains_with_padding_each_equal_their_own_kalman_smoother():
    """Two chains in one batch (own priors, shared Q and R), the second padded at the end and
    observed alone in some frames, through the whole pass with a linear h."""
    H, c, mu0, V0, Q, R, y, observed = _linear_problem(seed=12, T=24)
    measure = _linear_measure(H, c)
    b_y, b_o = y[:15].copy(), observed[:15].copy()
    a_y, a_o = y.copy(), observed.copy()
    a_o[[2, 9]] = False                                   # frames where only chain b sees anything
    a_y[~a_o] = np.nan
    mu_b = mu0 - 0.4
    pad_y, pad_o = _padded_chains([(a_y, a_o), (b_y, b_o)], 24)
    batched = _chain_parameters([mu0, mu_b], V0, Q, R)
    about = smooth(measure, torch.tensor(pad_y), torch.tensor(pad_o), batched)
    result = posterior_linearised_smooth(measure, torch.tensor(pad_y), torch.tensor(pad_o), batched, about, chunk=9)
    for k, (yy, oo, mu) in enumerate(((a_y, a_o, mu0), (b_y, b_o, mu_b))):
        *_, ms, Ps, _, _ = _kalman_reference(H, c, mu, V0, Q, R, yy, oo)
        steps = len(yy) + 1
        np.testing.assert_allclose(result.mean[k, :steps].numpy(), ms, atol=1e-9)
        np.testing.assert_allclose(result.covariance[k, :steps].numpy(), Ps, atol=1e-9)
