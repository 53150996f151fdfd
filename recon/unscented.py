"""The unscented (cubature) Kalman filter and the exact RTS smoother of a random walk.

acm-model.md section 6. The state model is a random walk with a full transition
covariance and a diagonal observation covariance::

    z_0 ~ N(mu0, V0)                  (the prior state, one step before the first frame)
    z_t = z_{t-1} + e_t,   e_t ~ N(0, Q)              t = 1 ... T
    y_t = h(z_t) + d_t,    d_t ~ N(0, diag(R))        only the observed entries of y_t

Sigma points are the cubature rule (alpha = 1, beta = 0, kappa = 0): the centre point has
weight 0 in the mean and the covariance, so only the ``2n`` points ``m +- sqrt(n) L e_i``
(``L`` the Cholesky factor of the predicted covariance, redrawn at every step) are
evaluated.

The update never forms or inverts the innovation covariance ``S = Y Y^T + R`` (rank
``2n`` plus a diagonal, up to a few hundred rows). With the centred, weighted sigma-point
deviations ``X`` (n, 2n) and ``Y`` (d, 2n), ``X X^T`` is the predicted covariance and the
Woodbury identity gives, with ``Ys = R^-1/2 Y``, ``M = I + Ys^T Ys`` (2n, 2n)::

    m_t = m_t^- + X M^-1 Ys^T R^-1/2 (y - y_hat)
    P_t = X M^-1 X^T                                   (positive semi-definite by construction)
    log N(y; y_hat, S) = -1/2 (d log 2 pi + sum log R + log det M + r^T S^-1 r)

Unobserved entries are handled by masking: their rows of ``Ys`` and of the residual are
zero, which is exactly the same as dropping them (they add nothing to ``M`` or to the
quadratic form, and are not counted in ``d`` or ``sum log R``). A frame without any
observation is a pure prediction.

All tensors are torch float64; no Python loop runs over sigma points or state entries, only
over time steps (the filter is sequential by nature). The smoother's gains are computed for
all steps at once.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from lab.errors import NumericalError
from recon.compiled_measurement import compiled_rts_smoother

log = logging.getLogger(__name__)

#: h: (N, n) states -> (N, d) predicted observations.
MeasurementFunction = Callable[[torch.Tensor], torch.Tensor]

_LOG_2PI = math.log(2.0 * math.pi)
#: Smallest jitter (relative to the mean diagonal) tried when a Cholesky factorisation fails.
JITTER_START = 1e-12
#: Largest jitter tried before giving up (relative to the mean diagonal).
JITTER_MAX = 1e-4


@dataclass(frozen=True, eq=False)
class NoiseParameters:
    """The parameters learned by EM, in normalised state and observation units.

    Several chains (independent stretches of one recording) may be smoothed together: they
    share ``Q`` and ``R`` and each has its own prior state.

    Attributes
    ----------
    initial_mean
        (n,) or (K, n) ``mu0``, the mean of the prior state 0 (of each of K chains).
    initial_covariance
        (n, n) or (K, n, n) ``V0``.
    transition_covariance
        (n, n) ``Q``, full.
    observation_variance
        (d,) the diagonal of ``R``.
    """

    initial_mean: torch.Tensor
    initial_covariance: torch.Tensor
    transition_covariance: torch.Tensor
    observation_variance: torch.Tensor

    @classmethod
    def create(cls, initial_mean: torch.Tensor, initial_covariance: torch.Tensor,
               transition_covariance: torch.Tensor, observation_variance: torch.Tensor) -> NoiseParameters:
        """Check shapes and finiteness and return float64 copies."""
        mu0 = torch.as_tensor(initial_mean, dtype=torch.float64).clone()
        v0 = torch.as_tensor(initial_covariance, dtype=torch.float64).clone()
        q = torch.as_tensor(transition_covariance, dtype=torch.float64).clone()
        r = torch.as_tensor(observation_variance, dtype=torch.float64).clone()
        n = mu0.shape[-1] if mu0.ndim in (1, 2) else -1
        if (mu0.ndim not in (1, 2) or v0.shape != mu0.shape + (n,) or q.shape != (n, n) or r.ndim != 1):
            raise ValueError(f"expected mu0 ([K,] n), V0 ([K,] n, n), Q (n, n), R (d,); got {tuple(mu0.shape)}, "
                             f"{tuple(v0.shape)}, {tuple(q.shape)}, {tuple(r.shape)}")
        for name, value in (("mu0", mu0), ("V0", v0), ("Q", q), ("R", r)):
            if not bool(torch.isfinite(value).all()):
                raise NumericalError(f"noise parameter {name} has non-finite entries")
        if bool((r <= 0).any()):
            raise NumericalError("observation variances R must be positive")
        return cls(mu0, v0, q, r)

    @classmethod
    def isotropic(cls, initial_mean: torch.Tensor, n_observations: int, variance: float = 1e-4) -> NoiseParameters:
        """``V0 = Q = variance * I`` and ``R = variance`` (the ACM's start: 1e-4)."""
        mu0 = torch.as_tensor(initial_mean, dtype=torch.float64)
        n = int(mu0.shape[-1])
        eye = torch.eye(n, dtype=torch.float64)
        return cls.create(mu0, (variance * eye).expand(mu0.shape + (n,)), variance * eye,
                          torch.full((n_observations,), variance, dtype=torch.float64))

    @property
    def n_state(self) -> int:
        return int(self.initial_mean.shape[-1])

    @property
    def n_observations(self) -> int:
        return int(self.observation_variance.shape[0])

    @property
    def batched(self) -> bool:
        """Whether the prior is given per chain (K, n)."""
        return self.initial_mean.ndim == 2


@dataclass(frozen=True, eq=False)
class FilterResult:
    """The unscented filter's output; index 0 is the prior state, index t is frame t - 1.

    Arrays have a leading chain axis K when the input had one.

    Attributes
    ----------
    mean
        ([K,] T + 1, n) filtered means ``m_t``.
    covariance
        ([K,] T + 1, n, n) filtered covariances ``P_t``.
    log_likelihood
        ([K,] T) ``log p(y_t | y_1..t-1)`` of each frame (0 where nothing was observed).
    max_jitter
        The largest relative jitter that any Cholesky factorisation needed (0 if none).
    dropped_entries
        Observed entries left out of an update because ``h`` was not finite at one of the
        step's sigma points (a marker behind a camera).
    """

    mean: torch.Tensor
    covariance: torch.Tensor
    log_likelihood: torch.Tensor
    max_jitter: float
    dropped_entries: int = 0

    @property
    def total_log_likelihood(self) -> float:
        return float(self.log_likelihood.sum())


@dataclass(frozen=True, eq=False)
class SmootherResult:
    """The RTS smoother's output; index 0 is the prior state, index t is frame t - 1.

    Arrays have a leading chain axis K when the input had one.

    Attributes
    ----------
    mean
        ([K,] T + 1, n) smoothed means ``m^s_t``.
    covariance
        ([K,] T + 1, n, n) smoothed covariances ``P^s_t``.
    cross_covariance
        ([K,] T, n, n) ``Cov(z_t, z_{t-1} | y_1..T) = P^s_t G_{t-1}^T`` for t = 1 ... T.
    filtered
        The filter pass it was computed from.
    """

    mean: torch.Tensor
    covariance: torch.Tensor
    cross_covariance: torch.Tensor
    filtered: FilterResult

    @property
    def log_likelihood(self) -> float:
        """The marginal log-likelihood ``log p(y_1..T)`` of the parameters used (all chains)."""
        return self.filtered.total_log_likelihood


# ----------------------------------------------------------------------------------------- helpers
def symmetrise(a: torch.Tensor) -> torch.Tensor:
    """``(A + A^T) / 2`` over the last two axes."""
    return 0.5 * (a + a.transpose(-1, -2))


def robust_cholesky(a: torch.Tensor, what: str) -> tuple[torch.Tensor, float]:
    """Lower Cholesky factor of the symmetric matrix (or batch) ``a``, adding jitter if needed.

    Each matrix that fails gets a jitter of :data:`JITTER_START` times its mean diagonal,
    growing tenfold up to :data:`JITTER_MAX` (the others are left as they are); it is logged.
    Raises :class:`~lab.errors.NumericalError` beyond that.

    Returns
    -------
    factor, relative_jitter
        (..., n, n) and the largest relative jitter used (0.0 when none was needed).
    """
    factor, info = torch.linalg.cholesky_ex(a)
    failed = info != 0
    if not bool(failed.any()):
        return factor, 0.0
    if not bool(torch.isfinite(a).all()):
        raise NumericalError(f"{what}: the covariance has non-finite entries")
    batch = a.reshape(-1, *a.shape[-2:])
    factors, pending = factor.reshape(batch.shape).clone(), failed.reshape(-1).nonzero()[:, 0]
    eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
    jitter, used = JITTER_START, 0.0
    while len(pending) and jitter <= JITTER_MAX:
        chosen = batch[pending]
        scale = torch.diagonal(chosen, dim1=-2, dim2=-1).mean(-1).abs().clamp_min(1e-300)[:, None, None]
        retried, info = torch.linalg.cholesky_ex(chosen + jitter * scale * eye)
        ok = info == 0
        factors[pending[ok]] = retried[ok]
        if bool(ok.any()):
            used = jitter
        pending = pending[~ok]
        jitter *= 10.0
    if len(pending):
        raise NumericalError(f"{what}: the covariance is not positive definite even with a relative jitter "
                             f"of {JITTER_MAX:g}; the noise parameters have degenerated")
    log.debug("%s: Cholesky needed a relative jitter of up to %.1e", what, used)
    return factors.reshape(a.shape), used


def cubature_points(mean: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """The ``2n`` cubature points ``m +- sqrt(n) L e_i``.

    Parameters
    ----------
    mean
        (..., n).
    factor
        (..., n, n) a square root ``L`` of the covariance (``L L^T = P``).

    Returns
    -------
    torch.Tensor
        (..., 2n, n): first ``m + sqrt(n) L[:, i]``, then ``m - sqrt(n) L[:, i]``.
    """
    n = mean.shape[-1]
    spread = math.sqrt(n) * factor.transpose(-1, -2)
    return torch.cat([mean.unsqueeze(-2) + spread, mean.unsqueeze(-2) - spread], dim=-2)


def chain_priors(parameters: NoiseParameters, observations: torch.Tensor, observed: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """``mu0`` (K, n) and ``V0`` (K, n, n) for each of the K chains of (K, T, d) ``observations``.

    Raises
    ------
    ValueError
        If the observations, the mask and the parameters disagree in shape.
    """
    K, T, d = observations.shape
    mu0, v0 = parameters.initial_mean, parameters.initial_covariance
    if not parameters.batched:
        mu0, v0 = mu0.expand(K, -1), v0.expand(K, -1, -1)
    if observed.shape != (K, T, d) or parameters.n_observations != d or mu0.shape[0] != K:
        raise ValueError(f"observations {tuple(observations.shape)}, mask {tuple(observed.shape)}, mu0 "
                         f"{tuple(parameters.initial_mean.shape)} and R ({parameters.n_observations},) disagree")
    return mu0, v0


# ----------------------------------------------------------------------------------------- filter
def unscented_filter(measure: MeasurementFunction, observations: torch.Tensor, observed: torch.Tensor,
                     parameters: NoiseParameters) -> FilterResult:
    """Run the cubature Kalman filter forward over ``T`` frames (of one or of K chains at once).

    Parameters
    ----------
    measure
        ``h``: (N, n) states -> (N, d) predicted observations (batched over N).
    observations
        ([K,] T, d) ``y_t``; entries where ``observed`` is False are ignored (may be NaN).
        Chains of different lengths are padded at the end with unobserved frames (pure
        predictions, which leave the smoothed earlier frames unchanged).
    observed
        ([K,] T, d) bool.
    parameters
        ``mu0, V0, Q, R``; ``mu0`` and ``V0`` per chain when there is a chain axis.

    Returns
    -------
    FilterResult
    """
    y_all = torch.as_tensor(observations, dtype=torch.float64)
    mask_all = torch.as_tensor(observed, dtype=torch.bool)
    single = y_all.ndim == 2
    if single:
        y_all, mask_all = y_all[None], mask_all[None]
    mu0, v0 = chain_priors(parameters, y_all, mask_all)
    weight = torch.where(mask_all, 1.0, 0.0).to(torch.float64)
    y_all = torch.where(mask_all, y_all, 0.0)
    compiled = getattr(measure, "cubature_filter", None)
    if compiled is not None:                       # the same filter, compiled (recon.compiled_measurement)
        means, covariances, log_likelihood, status = compiled(
            y_all, weight, mu0, v0, parameters.transition_covariance, parameters.observation_variance,
            JITTER_START, JITTER_MAX)
        failed = status[:, 2][status[:, 2] > 0]
        if len(failed):
            raise NumericalError(f"filter step {int(failed.min())}: the covariance is not positive definite even "
                                 f"with a relative jitter of {JITTER_MAX:g}; the noise parameters have degenerated")
        max_jitter, dropped_entries = float(status[:, 0].max()), int(status[:, 1].sum())
        if max_jitter:
            log.debug("filter: Cholesky needed a relative jitter of up to %.1e", max_jitter)
    else:
        means, covariances, log_likelihood, max_jitter, dropped_entries = _filter_steps(
            measure, y_all, mask_all, weight, mu0, v0, parameters)
    if dropped_entries:
        log.warning("filter: %d observed entries were dropped because a sigma point projected behind a "
                    "camera", dropped_entries)
    if single:
        means, covariances, log_likelihood = means[0], covariances[0], log_likelihood[0]
    return FilterResult(means, covariances, log_likelihood, max_jitter, dropped_entries)


def _filter_steps(measure: MeasurementFunction, y_all: torch.Tensor, mask_all: torch.Tensor, weight: torch.Tensor,
                  mu0: torch.Tensor, v0: torch.Tensor, parameters: NoiseParameters
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float, int]:
    """The filter's time loop in torch, for any ``measure``: (K, T, d) inputs -> means, covariances,
    log-likelihoods, the largest jitter and the dropped entries."""
    K, T, d = y_all.shape
    n = parameters.n_state
    inv_sqrt_r = parameters.observation_variance.rsqrt()
    log_r = parameters.observation_variance.log()
    q = parameters.transition_covariance
    eye2n = torch.eye(2 * n, dtype=torch.float64)
    deviation_scale = 1.0 / math.sqrt(2.0)     # X = [L, -L] / sqrt(2): X X^T = L L^T
    point_scale = 1.0 / math.sqrt(2 * n)
    means = torch.empty(K, T + 1, n, dtype=torch.float64)
    covariances = torch.empty(K, T + 1, n, n, dtype=torch.float64)
    log_likelihood = torch.zeros(K, T, dtype=torch.float64)
    m, p = mu0.clone(), symmetrise(v0)
    means[:, 0], covariances[:, 0] = m, p
    any_observed = mask_all.any(dim=2).any(dim=0).tolist()
    max_jitter = 0.0
    dropped_entries = 0
    for t in range(T):
        predicted = p + q
        factor, jitter = robust_cholesky(predicted, f"filter step {t + 1}")
        max_jitter = max(max_jitter, jitter)
        if not any_observed[t]:                   # a pure prediction: the mean stays, P grows by Q
            p = symmetrise(factor @ factor.transpose(-1, -2))
            means[:, t + 1], covariances[:, t + 1] = m, p
            continue
        points = cubature_points(m, factor)                              # (K, 2n, n)
        predicted_y = measure(points.reshape(K * 2 * n, n)).reshape(K, 2 * n, d)
        y_hat = predicted_y.mean(1)                                      # (K, d)
        step_weight = weight[:, t]
        if not bool(torch.isfinite(y_hat).all()):  # a sigma point behind a camera: drop those entries
            finite = torch.isfinite(predicted_y).all(1)
            dropped_entries += int((step_weight * ~finite).sum())
            step_weight = step_weight * finite
            predicted_y = torch.where(finite[:, None, :], predicted_y, 0.0)
            y_hat = predicted_y.mean(1)
        scale = step_weight * inv_sqrt_r                                 # (K, d), 0 where unobserved
        ys = (predicted_y - y_hat[:, None, :]).transpose(1, 2) * (scale * point_scale)[..., None]   # (K, d, 2n)
        rs = (y_all[:, t] - y_hat) * scale                               # (K, d)
        info = eye2n + ys.transpose(1, 2) @ ys                           # (K, 2n, 2n)
        info_factor, jitter = robust_cholesky(info, f"filter step {t + 1} (innovation)")
        max_jitter = max(max_jitter, jitter)
        b = (ys.transpose(1, 2) @ rs[..., None])                         # (K, 2n, 1)
        u = torch.cholesky_solve(b, info_factor)                         # (K, 2n, 1)
        x_dev = torch.cat([factor, -factor], dim=2) * deviation_scale   # (K, n, 2n)
        m = m + (x_dev @ u)[..., 0]
        w = torch.linalg.solve_triangular(info_factor, x_dev.transpose(1, 2), upper=False)   # (K, 2n, n)
        p = w.transpose(1, 2) @ w
        means[:, t + 1], covariances[:, t + 1] = m, p
        log_det = 2.0 * torch.log(torch.diagonal(info_factor, dim1=-2, dim2=-1)).sum(-1) + step_weight @ log_r
        quadratic = (rs * rs).sum(-1) - (b * u)[..., 0].sum(-1)
        log_likelihood[:, t] = -0.5 * (step_weight.sum(-1) * _LOG_2PI + log_det + quadratic)
    return means, covariances, log_likelihood, max_jitter, dropped_entries


# ----------------------------------------------------------------------------------------- smoother
def rts_smoother(filtered: FilterResult, transition_covariance: torch.Tensor) -> SmootherResult:
    """The exact RTS smoother of the random walk, down to the prior state 0.

    With identity dynamics the predicted mean of step t + 1 is ``m_t`` and its covariance
    ``P_t + Q``; the gain is ``G_t = P_t (P_t + Q)^-1``. Runs in compiled code when numba is
    present (:func:`recon.compiled_measurement.compiled_rts_smoother`), else in torch.

    Parameters
    ----------
    filtered
        The filter's output (with or without a chain axis).
    transition_covariance
        (n, n) ``Q`` (the one the filter used).

    Returns
    -------
    SmootherResult
    """
    m, p = filtered.mean, filtered.covariance
    single = m.ndim == 2
    compiled = compiled_rts_smoother(m[None] if single else m, p[None] if single else p, transition_covariance,
                                     JITTER_START, JITTER_MAX)
    if compiled is None:
        return _rts_smoother_torch(filtered, transition_covariance)
    smoothed_mean, smoothed_cov, cross, status = compiled
    failed = status[:, 1][status[:, 1] > 0]
    if len(failed):
        raise NumericalError(f"smoother gains: the covariance is not positive definite even with a relative "
                             f"jitter of {JITTER_MAX:g}; the noise parameters have degenerated")
    if status[:, 0].max() > 0:
        log.debug("smoother gains: Cholesky needed a relative jitter of up to %.1e", status[:, 0].max())
    if single:
        smoothed_mean, smoothed_cov, cross = smoothed_mean[0], smoothed_cov[0], cross[0]
    return SmootherResult(smoothed_mean, smoothed_cov, cross, filtered)


def _rts_smoother_torch(filtered: FilterResult, transition_covariance: torch.Tensor) -> SmootherResult:
    """:func:`rts_smoother` in torch (without numba), the gains of all steps at once."""
    m, p = filtered.mean, filtered.covariance
    T = m.shape[-2] - 1
    predicted = symmetrise(p[..., :-1, :, :] + transition_covariance)   # ([K,] T, n, n): for steps 1..T
    factor, jitter = robust_cholesky(predicted, "smoother gains")
    if jitter:
        predicted = factor @ factor.transpose(-1, -2)
    # G_t^T = (P_t + Q)^-1 P_t  (both symmetric)
    gains = torch.cholesky_solve(p[..., :-1, :, :], factor).transpose(-1, -2)   # G_0 .. G_{T-1}
    smoothed_mean = torch.empty_like(m)
    smoothed_cov = torch.empty_like(p)
    smoothed_mean[..., T, :], smoothed_cov[..., T, :, :] = m[..., T, :], p[..., T, :, :]
    for t in range(T - 1, -1, -1):
        g = gains[..., t, :, :]
        smoothed_mean[..., t, :] = m[..., t, :] + (g @ (smoothed_mean[..., t + 1, :] - m[..., t, :])[..., None])[..., 0]
        smoothed_cov[..., t, :, :] = symmetrise(
            p[..., t, :, :] + g @ (smoothed_cov[..., t + 1, :, :] - predicted[..., t, :, :]) @ g.transpose(-1, -2))
    cross = smoothed_cov[..., 1:, :, :] @ gains.transpose(-1, -2)       # Cov(z_t, z_{t-1}), t = 1..T
    return SmootherResult(smoothed_mean, smoothed_cov, cross, filtered)


def smooth(measure: MeasurementFunction, observations: torch.Tensor, observed: torch.Tensor,
           parameters: NoiseParameters) -> SmootherResult:
    """Filter forward, then smooth back (one E-step)."""
    filtered = unscented_filter(measure, observations, observed, parameters)
    return rts_smoother(filtered, parameters.transition_covariance)
