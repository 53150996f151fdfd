"""A final smoothing pass that linearises the measurement about the smoothed posterior.

The unscented filter (:mod:`recon.unscented`) linearises ``h`` over the sigma points of each
frame's PREDICTION ``N(m_t-1, P_t-1 + Q)``. When that prediction is wide (a coarse time
step, a fast movement) and ``h`` is curved over it, the update is biased: the mean of ``h``
over a wide spread of rotations is not ``h`` at the mean, and the filter moves the state
until that mean, not ``h`` of the state, matches the detections. On the real rig at dt = 5
this sets every reconstructed marker about 2 mm off the triangulated detections, in the same
direction (``benchmarks/RESULTS.md``, "A systematic offset of the unscented pass").

This pass runs once more after EM, with EM's parameters, but linearises ``h`` by statistical
linear regression (SLR) over the cubature points of the SMOOTHED posterior
``N(m^s_t, P^s_t)`` of the unscented pass, which is far narrower:

    h(z) ~ A_t z + b_t + e,  e ~ N(0, Omega_t),

with ``A_t``, ``b_t`` and ``Omega_t`` the regression's slope, intercept and residual
covariance. A linear Kalman filter with ``R + Omega_t`` and the exact RTS smoother follow.
This is one step of the iterated posterior-linearisation smoother (García-Fernández,
Svensson and Särkkä, "Iterated posterior linearization smoother", IEEE Transactions on
Automatic Control, 2017; the filter: García-Fernández, Svensson, Morelande and Särkkä,
"Posterior linearization filter: principles and implementation using sigma points", IEEE
Transactions on Signal Processing, 2015). With a linear ``h`` it is the Kalman filter and
RTS smoother exactly.

For the cubature points ``m +- sqrt(n) L e_i`` the regression has a closed form. With
``D_i = h(m + sqrt(n) L e_i) - h(m - sqrt(n) L e_i)`` and ``S_i = (h(+) + h(-)) / 2 - mean``:

    A = D^T L^-1 / (2 sqrt(n)),   b = mean - A m,   Omega = (1 / n) sum_i S_i S_i^T,

so ``Omega`` has rank <= n and the innovation covariance ``A P A^T + Omega + R`` keeps the
low-rank-plus-diagonal form that the filter's information-form update needs (no d x d
matrix is formed or inverted).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from lab.errors import NumericalError
from recon.unscented import (
    FilterResult,
    MeasurementFunction,
    NoiseParameters,
    SmootherResult,
    chain_priors,
    cubature_points,
    robust_cholesky,
    rts_smoother,
    symmetrise,
)

log = logging.getLogger(__name__)

_LOG_2PI = math.log(2.0 * math.pi)

#: frame-chain pairs whose linearisation is computed at once; memory ~ chunk * d * (2n + 5n) floats
#: (the values at the 2n points, then slope, residual factor and their weighted copies)
LINEARISATION_CHUNK = 100


@dataclass(frozen=True, eq=False)
class Linearisation:
    """``h(z) ~ A z + b + e``, ``e ~ N(0, E^T E)``, about one Gaussian per frame.

    Attributes
    ----------
    slope
        (..., d, n) ``A``.
    intercept
        (..., d) ``b``.
    residual_factor
        (..., n, d) ``E``: the residual covariance is ``Omega = E^T E``.
    finite
        (..., d) bool: False where ``h`` was not finite at one of the cubature points (a
        marker behind a camera); those entries must not be used.
    """

    slope: torch.Tensor
    intercept: torch.Tensor
    residual_factor: torch.Tensor
    finite: torch.Tensor


def statistical_linearisation(measure: MeasurementFunction, mean: torch.Tensor, factor: torch.Tensor
                              ) -> Linearisation:
    """Statistical linear regression of ``h`` over the cubature points of ``N(mean, L L^T)``.

    Parameters
    ----------
    measure
        ``h``: (N, n) states -> (N, d) observations, batched over N.
    mean
        (..., n) the Gaussian's mean (normalised latent units).
    factor
        (..., n, n) a lower-triangular square root ``L`` of its covariance (invertible).

    Returns
    -------
    Linearisation
        The slope, intercept and residual factor per leading index; exact for a linear ``h``
        (slope = its matrix, residual 0).
    """
    n = mean.shape[-1]
    batch = mean.shape[:-1]
    points = cubature_points(mean, factor)                                   # (..., 2n, n)
    values = measure(points.reshape(-1, n)).reshape(*batch, 2 * n, -1)     # (..., 2n, d)
    # (..., d): the sum over the points is finite iff every value is (one too large to sum
    # also counts as not finite, so its entry is dropped: the safe side); cheaper than isfinite
    # of every value
    finite = torch.isfinite(values.sum(-2))
    if not bool(finite.all()):
        values = torch.where(finite.unsqueeze(-2), values, 0.0)
    plus, minus = values[..., :n, :], values[..., n:, :]                     # (..., n, d) each
    centre = values.mean(-2)                                                 # (..., d)
    difference = plus - minus                                                # row i: D_i
    # A^T = L^-T D / (2 sqrt(n))
    slope_t = torch.linalg.solve_triangular(factor.transpose(-1, -2), difference, upper=True) / (2.0 * math.sqrt(n))
    slope = slope_t.transpose(-1, -2)                                        # (..., d, n)
    intercept = centre - (slope @ mean.unsqueeze(-1))[..., 0]
    residual_factor = (0.5 * (plus + minus) - centre.unsqueeze(-2)) / math.sqrt(n)
    return Linearisation(slope, intercept, residual_factor, finite)


@dataclass(frozen=True, eq=False)
class FrameInformation:
    """What the observations of each frame say about its state, under a linearisation.

    With ``N = R + Omega`` restricted to the frame's used entries and ``u = y - b``:

    Attributes
    ----------
    precision
        (..., n, n) ``J = A^T N^-1 A``.
    shift
        (..., n) ``j = A^T N^-1 u``.
    quadratic
        (...) ``u^T N^-1 u``.
    log_det
        (...) ``log det N``.
    count
        (...) the number of used entries.
    """

    precision: torch.Tensor
    shift: torch.Tensor
    quadratic: torch.Tensor
    log_det: torch.Tensor
    count: torch.Tensor


def frame_information(lin: Linearisation, y: torch.Tensor, weight: torch.Tensor,
                      observation_variance: torch.Tensor) -> FrameInformation:
    """:class:`FrameInformation` of a batch of frames, by Woodbury on ``N = R + E^T E``.

    Parameters
    ----------
    lin
        The frames' linearisations, leading shape (...).
    y
        (..., d) observations (any finite value where ``weight`` is 0).
    weight
        (..., d) 1 for a used entry, 0 for one left out (unobserved, or ``h`` not finite).
    observation_variance
        (d,) ``R``.

    Returns
    -------
    FrameInformation
    """
    w = weight / observation_variance                                        # (..., d) = diag of R^-1, masked
    slope, factor = lin.slope, lin.residual_factor                           # (..., d, n), (..., n, d)
    n = slope.shape[-1]
    u = torch.where(weight > 0, y - lin.intercept, 0.0)
    wa = slope * w[..., None]                                                # W A
    wu = w * u
    ewa = factor @ wa                                                        # E W A (..., n, n)
    ewu = (factor @ wu[..., None])[..., 0]                                   # E W u (..., n)
    inner = torch.eye(n, dtype=slope.dtype) + factor @ (factor.transpose(-1, -2) * w[..., :, None])   # I + E W E^T
    inner_factor, _ = robust_cholesky(symmetrise(inner), "linearised pass (residual covariance)")
    solved = torch.cholesky_solve(torch.cat([ewa, ewu[..., None]], dim=-1), inner_factor)   # G^-1 [EWA, EWu]
    precision = slope.transpose(-1, -2) @ wa - ewa.transpose(-1, -2) @ solved[..., :n]
    shift = (slope.transpose(-1, -2) @ wu[..., None])[..., 0] - (ewa.transpose(-1, -2) @ solved[..., n:])[..., 0]
    quadratic = (u * wu).sum(-1) - (ewu * solved[..., n:][..., 0]).sum(-1)
    log_det = (weight * observation_variance.log()).sum(-1) \
        + 2.0 * torch.log(torch.diagonal(inner_factor, dim1=-2, dim2=-1)).sum(-1)
    return FrameInformation(symmetrise(precision), shift, quadratic, log_det, weight.sum(-1))


def linearised_filter(linearise: Callable[[int, int], Linearisation], observations: torch.Tensor,
                      observed: torch.Tensor, parameters: NoiseParameters,
                      chunk: int = LINEARISATION_CHUNK) -> FilterResult:
    """The Kalman filter of the random walk with a per-frame linearised measurement.

    What each frame's observations contribute (:func:`frame_information`) is computed for a
    chunk of frames at once; the sequential part only handles n x n matrices. With
    ``L L^T = P^- = P + Q`` and ``M = I + L^T J L``::

        P_t = L M^-1 L^T,   m_t = m^- + L M^-1 L^T (j - J m^-),
        log p(y_t | ...) = -1/2 (k log 2 pi + log det N + log det M + r^T N^-1 r - g^T L M^-1 L^T g)

    with ``g = j - J m^-`` and ``r^T N^-1 r = u^T N^-1 u - 2 m^-T j + m^-T J m^-``.

    Parameters
    ----------
    linearise
        ``linearise(a, b)``: the :class:`Linearisation` of frames ``a .. b-1``, with a
        leading (K, b - a) shape; called chunk by chunk, in order.
    observations, observed
        (K, T, d) ``y_t`` and bool: which entries are observed (others are ignored); the
        chain axis K is required (K = 1 for one chain).
    parameters
        ``mu0, V0, Q, R``, with ``mu0`` and ``V0`` per chain (K, n) and (K, n, n) or shared.
    chunk
        Frame-chain pairs linearised at once: ``chunk // K`` frames of all K chains.

    Returns
    -------
    FilterResult
        Index 0 is the prior state; the log-likelihood is the linearised model's.

    Raises
    ------
    ValueError
        If the shapes of the observations, the mask and the parameters disagree.
    NumericalError
        If a covariance stays indefinite even with the largest jitter.
    """
    y_all = torch.as_tensor(observations, dtype=torch.float64)
    mask_all = torch.as_tensor(observed, dtype=torch.bool)
    K, T, _ = y_all.shape
    n = parameters.n_state
    mu0, v0 = chain_priors(parameters, y_all, mask_all)
    frames_per_chunk = max(1, chunk // K)
    q = parameters.transition_covariance
    eye = torch.eye(n, dtype=torch.float64)
    means = torch.empty(K, T + 1, n, dtype=torch.float64)
    covariances = torch.empty(K, T + 1, n, n, dtype=torch.float64)
    log_likelihood = torch.zeros(K, T, dtype=torch.float64)
    m, p = mu0.clone(), symmetrise(v0)
    means[:, 0], covariances[:, 0] = m, p
    max_jitter, dropped_entries = 0.0, 0
    for a in range(0, T, frames_per_chunk):
        b = min(T, a + frames_per_chunk)
        lin = linearise(a, b)
        observed_chunk = mask_all[:, a:b].to(torch.float64)
        weight = observed_chunk * lin.finite
        dropped_entries += int((observed_chunk - weight).sum())
        info = frame_information(lin, torch.where(weight > 0, y_all[:, a:b], 0.0), weight,
                                 parameters.observation_variance)
        used = (weight.sum(-1) > 0).any(0).tolist()                           # per frame of the chunk
        for t in range(a, b):
            i = t - a
            factor, jitter = robust_cholesky(symmetrise(p + q), f"linearised filter step {t + 1}")
            max_jitter = max(max_jitter, jitter)
            if not used[i]:                            # nothing observed: a pure prediction
                m, p = m, factor @ factor.transpose(-1, -2)
                means[:, t + 1], covariances[:, t + 1] = m, p
                continue
            precision, shift = info.precision[:, i], info.shift[:, i]
            inner = eye + factor.transpose(-1, -2) @ precision @ factor            # M (K, n, n)
            inner_factor, jitter = robust_cholesky(symmetrise(inner), f"linearised filter step {t + 1} (update)")
            max_jitter = max(max_jitter, jitter)
            half = torch.linalg.solve_triangular(inner_factor, factor.transpose(-1, -2), upper=False)  # C^-1 L^T
            g = shift - (precision @ m[..., None])[..., 0]
            hg = (half @ g[..., None])[..., 0]
            mq = (m * (precision @ m[..., None])[..., 0]).sum(-1)
            # r^T N^-1 r by expansion (a difference of terms; fine in float64 for normalised pixels
            # and latent states of order 1; the covariances do not depend on it)
            residual_quadratic = info.quadratic[:, i] - 2.0 * (m * shift).sum(-1) + mq
            log_likelihood[:, t] = -0.5 * (info.count[:, i] * _LOG_2PI + info.log_det[:, i]
                                           + 2.0 * torch.log(torch.diagonal(inner_factor, dim1=-2, dim2=-1)).sum(-1)
                                           + residual_quadratic - (hg * hg).sum(-1))
            m = m + (half.transpose(-1, -2) @ hg[..., None])[..., 0]
            p = half.transpose(-1, -2) @ half
            means[:, t + 1], covariances[:, t + 1] = m, p
    if dropped_entries:
        log.warning("linearised filter: %d observed entries were dropped because a cubature point projected "
                    "behind a camera", dropped_entries)
    return FilterResult(means, covariances, log_likelihood, max_jitter, dropped_entries)


def posterior_linearised_smooth(measure: MeasurementFunction, observations: torch.Tensor, observed: torch.Tensor,
                                parameters: NoiseParameters, about: SmootherResult,
                                chunk: int = LINEARISATION_CHUNK) -> SmootherResult:
    """Filter and smooth once more, linearising ``h`` about the smoothed posterior ``about``.

    Parameters
    ----------
    measure
        ``h``: (N, n) -> (N, d).
    observations, observed
        ([K,] T, d) as for :func:`recon.unscented.smooth`.
    parameters
        The noise parameters (EM's), as for :func:`recon.unscented.smooth`.
    about
        A smoothed posterior of the same frames (index 0 the prior state), e.g. the
        unscented E-step's with the same parameters.
    chunk
        Frame-chain pairs linearised at once (memory).

    Returns
    -------
    SmootherResult
        The linear RTS smoother's output, with the same layout as ``about``.

    Raises
    ------
    NumericalError
        If a covariance stays indefinite even with the largest jitter.
    """
    y = torch.as_tensor(observations, dtype=torch.float64)
    mask = torch.as_tensor(observed, dtype=torch.bool)
    single = y.ndim == 2
    if single:
        y, mask = y[None], mask[None]
    centre = about.mean[None] if single else about.mean
    spread = about.covariance[None] if single else about.covariance
    if centre.shape[:2] != (y.shape[0], y.shape[1] + 1):
        raise ValueError(f"the posterior to linearise about has {tuple(centre.shape[:2])} (chain, step) "
                         f"entries; the observations need {(y.shape[0], y.shape[1] + 1)}")

    def linearise(a: int, b: int) -> Linearisation:
        factor, _ = robust_cholesky(symmetrise(spread[:, a + 1:b + 1]), "smoothed posterior (linearisation)")
        return statistical_linearisation(measure, centre[:, a + 1:b + 1], factor)

    try:
        filtered = linearised_filter(linearise, y, mask, parameters, chunk)
    except torch.linalg.LinAlgError as error:
        raise NumericalError(f"linearised final pass: {error}") from error
    smoothed = rts_smoother(filtered, parameters.transition_covariance)
    if single:
        f = smoothed.filtered
        filtered_single = FilterResult(f.mean[0], f.covariance[0], f.log_likelihood[0], f.max_jitter,
                                       f.dropped_entries)
        return SmootherResult(smoothed.mean[0], smoothed.covariance[0], smoothed.cross_covariance[0],
                              filtered_single)
    return smoothed
