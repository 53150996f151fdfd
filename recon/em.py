"""Expectation-maximisation of the smoother's noise parameters (acm-model.md section 6).

E-step: the unscented filter and RTS smoother (:mod:`recon.unscented`). M-step, in closed
form::

    mu0 <- m^s_0,    V0 <- P^s_0
    Q   <- mean_t E[(z_t - z_{t-1})(z_t - z_{t-1})^T]
         = mean_t [ dm dm^T + P^s_t + P^s_{t-1} - C_t - C_t^T ],  dm = m^s_t - m^s_{t-1},
           C_t = Cov(z_t, z_{t-1}) = P^s_t G_{t-1}^T
    R_i <- mean over the frames where i is observed of E[(y_ti - h_i(z_t))^2],
           z_t ~ N(m^s_t, P^s_t), by the cubature rule

The expectation for ``Q`` is of a linear function of the pair ``(z_t, z_{t-1})``, for which
the 4n-point cubature rule of the pair is exact; the closed form is that rule's value
(a test checks both against each other and against Monte Carlo).

Stopping: the reference's rule (mean relative change of mu0, diag V0, diag Q and diag R
below 0.05, at most 100 iterations) or a relative log-likelihood tolerance. The marginal
log-likelihood is recorded at every iteration.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from lab.errors import NumericalError
from recon.threads import single_threaded
from recon.unscented import (
    MeasurementFunction,
    NoiseParameters,
    SmootherResult,
    cubature_points,
    robust_cholesky,
    smooth,
    symmetrise,
)

log = logging.getLogger(__name__)

StopRule = Literal["parameters", "likelihood"]
#: progress(iteration, log-likelihood, mean relative parameter change)
EMProgress = Callable[[int, float, float], None]
#: Floor of the learned observation variances (normalised px^2; 1e-12 is ~ 1e-3 px).
MIN_OBSERVATION_VARIANCE = 1e-12


@dataclass(frozen=True)
class EMOptions:
    """Settings of :func:`expectation_maximisation`.

    Attributes
    ----------
    stop
        ``"parameters"``: the reference's rule, mean relative change of
        (mu0, diag V0, diag Q, diag R) below ``parameter_tolerance``;
        ``"likelihood"``: relative log-likelihood gain below ``likelihood_tolerance``.
    parameter_tolerance
        0.05, the reference's.
    likelihood_tolerance
        Relative change of the log-likelihood.
    max_iterations
        100, the reference's.
    chunk_frames
        Frames per batch in the M-step's sigma-point evaluation (bounds memory).
    """

    stop: StopRule = "parameters"
    parameter_tolerance: float = 0.05
    likelihood_tolerance: float = 1e-4
    max_iterations: int = 100
    chunk_frames: int = 200


@dataclass(frozen=True, eq=False)
class EMResult:
    """Learned parameters and the final smoothing pass with them.

    Attributes
    ----------
    parameters
        The learned mu0, V0, Q, R.
    smoothed
        The smoothing pass with ``parameters`` (the output to use).
    log_likelihood
        (iterations + 1,) the marginal log-likelihood of the parameters of each E-step: entry
        k is that of the parameters after k M-steps (the last is the unscented final pass;
        :mod:`recon.posterior_linearisation` may smooth once more after it).
    parameter_change
        (iterations,) the mean relative parameter change of each M-step.
    iterations
        Number of M-steps done.
    converged
        Whether the stopping rule was met before ``max_iterations``.
    wall_time_s
        Time of the whole EM, final pass included.
    """

    parameters: NoiseParameters
    smoothed: SmootherResult
    log_likelihood: np.ndarray
    parameter_change: np.ndarray
    iterations: int
    converged: bool
    wall_time_s: float


def transition_covariance_update(smoothed: SmootherResult, real: torch.Tensor | None = None) -> torch.Tensor:
    """The M-step's ``Q``: mean over the transitions of ``E[(z_t - z_{t-1})(z_t - z_{t-1})^T]``, (n, n).

    Parameters
    ----------
    smoothed
        The E-step (with or without a chain axis K).
    real
        Optional ([K,] T) bool, False for the padding frames at the end of a shorter chain;
        transitions into them are left out.
    """
    mean, cov, cross = smoothed.mean, smoothed.covariance, smoothed.cross_covariance
    if mean.ndim == 2:
        mean, cov, cross = mean[None], cov[None], cross[None]
    n = mean.shape[-1]
    dm = (mean[:, 1:] - mean[:, :-1]).reshape(-1, n)                      # (K T, n)
    expected = cov[:, 1:] + cov[:, :-1] - cross - cross.transpose(-1, -2)  # (K, T, n, n)
    expected = expected.reshape(-1, n, n)
    if real is None:
        weight = torch.ones(dm.shape[0], dtype=torch.float64)
    else:
        weight = torch.as_tensor(real, dtype=torch.bool).reshape(-1).to(torch.float64)
    total = (dm * weight[:, None]).T @ dm + (expected * weight[:, None, None]).sum(0)
    return symmetrise(total / weight.sum())


def _mean_squared_residuals(measure: MeasurementFunction, points: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(F, P, n) points and (F, d) observations -> (F, d) mean over the points of (y - h)**2; a
    measure with a fused ``mean_squared_residuals`` (the compiled one) never stores h."""
    fused = getattr(measure, "mean_squared_residuals", None)
    if fused is not None:
        return fused(points, y)
    k, p2, n = points.shape
    predicted = measure(points.reshape(k * p2, n)).reshape(k, p2, -1)
    return ((y[:, None, :] - predicted) ** 2).mean(1)


def observation_variance_update(measure: MeasurementFunction, smoothed: SmootherResult, observations: torch.Tensor,
                                observed: torch.Tensor, previous: torch.Tensor, chunk_frames: int = 200,
                                fixed: torch.Tensor | None = None) -> torch.Tensor:
    """The M-step's diagonal ``R`` by the cubature rule over ``N(m^s_t, P^s_t)``, (d,).

    ``observations``/``observed`` are ([K,] T, d); all chains are pooled. Entries never
    observed, and those ``fixed`` marks ((d,) bool, e.g. the floor's pseudo-observations),
    keep their ``previous`` value.
    """
    d = observations.shape[-1]
    n = smoothed.mean.shape[-1]
    mask = torch.as_tensor(observed, dtype=torch.bool).reshape(-1, d)
    y = torch.where(mask, torch.as_tensor(observations, dtype=torch.float64).reshape(-1, d), 0.0)
    means = smoothed.mean[..., 1:, :].reshape(-1, n)
    covariances = smoothed.covariance[..., 1:, :, :].reshape(-1, n, n)
    frames = mask.any(1).nonzero()[:, 0]                                  # only frames with observations
    total = torch.zeros(d, dtype=torch.float64)
    counts = torch.zeros(d, dtype=torch.float64)
    for start in range(0, len(frames), chunk_frames):
        rows = frames[start:start + chunk_frames]
        factor, _ = robust_cholesky(symmetrise(covariances[rows]), "M-step (R)")
        points = cubature_points(means[rows], factor)                      # (k, 2n, n)
        expected = _mean_squared_residuals(measure, points, y[rows])       # (k, d); NaN if a point is
        usable = mask[rows] & torch.isfinite(expected)                       # behind a camera
        total += torch.where(usable, expected, 0.0).sum(0)
        counts += usable.sum(0)
    updated = torch.where(counts > 0, total / counts.clamp_min(1), previous).clamp_min(MIN_OBSERVATION_VARIANCE)
    return updated if fixed is None else torch.where(torch.as_tensor(fixed, dtype=torch.bool), previous, updated)


def maximise(measure: MeasurementFunction, smoothed: SmootherResult, observations: torch.Tensor,
             observed: torch.Tensor, previous: NoiseParameters, chunk_frames: int = 200,
             real: torch.Tensor | None = None, fixed_observation: torch.Tensor | None = None) -> NoiseParameters:
    """One closed-form M-step (``real`` as in :func:`transition_covariance_update`; the
    ``fixed_observation`` entries of R keep their value)."""
    return NoiseParameters.create(
        smoothed.mean[..., 0, :], symmetrise(smoothed.covariance[..., 0, :, :]),
        transition_covariance_update(smoothed, real),
        observation_variance_update(measure, smoothed, observations, observed, previous.observation_variance,
                                    chunk_frames, fixed_observation))


def relative_parameter_change(old: NoiseParameters, new: NoiseParameters,
                              fixed_observation: torch.Tensor | None = None) -> float:
    """The reference's convergence measure: mean of |new - old| / |old| over mu0, diag V0,
    diag Q and diag R (entries with old = 0, and the ``fixed_observation`` entries of R, which
    are not learned, are skipped)."""
    def values(p: NoiseParameters) -> torch.Tensor:
        def diag(a: torch.Tensor) -> torch.Tensor:
            return torch.diagonal(a, dim1=-2, dim2=-1).reshape(-1)

        r = p.observation_variance
        if fixed_observation is not None:
            r = r[~torch.as_tensor(fixed_observation, dtype=torch.bool)]
        return torch.cat([p.initial_mean.reshape(-1), diag(p.initial_covariance), diag(p.transition_covariance), r])

    old_values, new_values = values(old), values(new)
    keep = old_values != 0
    return float(((new_values[keep] - old_values[keep]).abs() / old_values[keep].abs()).mean())


def expectation_maximisation(measure: MeasurementFunction, observations: torch.Tensor, observed: torch.Tensor,
                             initial: NoiseParameters, options: EMOptions = EMOptions(),
                             progress: EMProgress | None = None, real: torch.Tensor | None = None,
                             fixed_observation: torch.Tensor | None = None) -> EMResult:
    """Learn mu0, V0, Q, R by EM, then smooth once more with them.

    Parameters
    ----------
    measure
        ``h``: (N, n) -> (N, d).
    observations, observed
        ([K,] T, d) values and bool mask (K chains sharing Q and R, each with its own prior).
    initial
        Starting parameters (e.g. :meth:`NoiseParameters.isotropic`).
    options
        See :class:`EMOptions`.
    progress
        Called after every M-step.
    real
        ([K,] T) bool, False on the padding frames of shorter chains.
    fixed_observation
        (d,) bool: entries of R that are not learned (they keep ``initial``'s value, e.g. the
        floor's pseudo-observations, :mod:`recon.floor`).
    """
    with single_threaded():
        return _expectation_maximisation(measure, observations, observed, initial, options, progress, real,
                                         fixed_observation)


def _expectation_maximisation(measure: MeasurementFunction, observations: torch.Tensor, observed: torch.Tensor,
                              initial: NoiseParameters, options: EMOptions, progress: EMProgress | None,
                              real: torch.Tensor | None, fixed_observation: torch.Tensor | None) -> EMResult:
    started = time.perf_counter()
    y = torch.as_tensor(observations, dtype=torch.float64)
    mask = torch.as_tensor(observed, dtype=torch.bool)
    parameters = initial
    smoothed = smooth(measure, y, mask, parameters)
    likelihoods = [smoothed.log_likelihood]
    changes: list[float] = []
    converged = False
    for iteration in range(1, options.max_iterations + 1):
        updated = maximise(measure, smoothed, y, mask, parameters, options.chunk_frames, real, fixed_observation)
        change = relative_parameter_change(parameters, updated, fixed_observation)
        parameters = updated
        smoothed = smooth(measure, y, mask, parameters)
        likelihoods.append(smoothed.log_likelihood)
        changes.append(change)
        if not math.isfinite(likelihoods[-1]):
            raise NumericalError(f"EM iteration {iteration}: the log-likelihood is not finite")
        log.info("EM iteration %d: log-likelihood %.3f, mean relative parameter change %.4f", iteration,
                 likelihoods[-1], change)
        if progress is not None:
            progress(iteration, likelihoods[-1], change)
        if options.stop == "parameters":
            done = change < options.parameter_tolerance
        else:
            done = abs(likelihoods[-1] - likelihoods[-2]) <= options.likelihood_tolerance * abs(likelihoods[-2])
        if done:
            converged = True
            break
    return EMResult(parameters=parameters, smoothed=smoothed, log_likelihood=np.array(likelihoods),
                    parameter_change=np.array(changes), iterations=len(changes), converged=converged,
                    wall_time_s=time.perf_counter() - started)
