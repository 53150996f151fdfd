"""Exploration, not part of kinelab: does an iterated E-step help the ACM at dt = 5?

The ACM's E-step (acm-model.md 6) is the unscented filter, whose update linearises the
measurement function over the sigma points of the PREDICTION, and the exact RTS smoother.
This script tries the iterated posterior-linearisation smoother: after each E-step the
measurement function is linearised again by statistical linear regression over the sigma
points of the SMOOTHED posterior (h(z) ~ A z + b + e, e ~ N(0, Omega)), then a linear
Kalman filter and the RTS smoother run with that linearisation. Same model, same M-step
(recon.em.maximise), same start and stopping rule; only the E-step's approximation differs.
The implementation is a plain per-frame numpy loop (dense S of up to 344 x 344): a
prototype for measuring accuracy, not speed.

Run (needs ../shared/data):
  .venv/bin/python benchmarks/explore_iterated_smoother.py [--step 5] [--run 81600]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_reconstruction as bench

SEQUENCES = {"81600": ("labels_dlc_081600_082400", 81600, 82400),
             "114800": ("labels_dlc_114800_115700", 114800, 115700)}


def _problem(skeleton, cameras, lengths, offsets, uv, conf):
    import recon.reconstruct as rr

    valid = np.isfinite(uv[..., 0]) & (conf > 0.9)
    problem = rr._SegmentProblem(skeleton, cameras, uv, valid, lengths, offsets, "acm")
    model, T = problem.model, len(uv)
    y = model.normalise(uv).reshape(T, -1)
    observed = torch.as_tensor(np.repeat(valid[..., None], 2, axis=-1).reshape(T, -1))
    keep = model.in_native_order(torch.nonzero(observed.any(0))[:, 0])
    return problem, model.selected(keep), y[:, keep], observed[:, keep], rr._initial_state(problem, slice(0, T))


def _relinearised_pass(measure, y, observed, parameters, previous):
    """Linearise h around ``previous`` (a SmootherResult), then filter and smooth linearly."""
    from recon.unscented import FilterResult, cubature_points, rts_smoother, symmetrise

    T, d = y.shape
    n = parameters.n_state
    Q = parameters.transition_covariance.numpy()
    R = parameters.observation_variance.numpy()
    m = np.zeros((T + 1, n))
    P = np.zeros((T + 1, n, n))
    log_likelihood = np.zeros(T)
    m[0], P[0] = parameters.initial_mean.numpy(), parameters.initial_covariance.numpy()
    factor = torch.linalg.cholesky(symmetrise(previous.covariance[1:]) + 1e-12 * torch.eye(n, dtype=torch.float64))
    points = cubature_points(previous.mean[1:], factor)                       # (T, 2n, n)
    with torch.no_grad():
        h = measure(points.reshape(-1, n)).reshape(T, 2 * n, d).numpy()
    points = points.numpy()
    for t in range(T):
        predicted_mean, predicted_cov = m[t], P[t] + Q
        o = observed[t].numpy()
        if not o.any():
            m[t + 1], P[t + 1] = predicted_mean, predicted_cov
            continue
        zc = points[t] - points[t].mean(0)
        ht = h[t][:, o]
        hc = ht - ht.mean(0)
        pz, psi, phi = zc.T @ zc / (2 * n), zc.T @ hc / (2 * n), hc.T @ hc / (2 * n)
        A = np.linalg.solve(pz, psi).T                                          # (d_o, n)
        b = ht.mean(0) - A @ points[t].mean(0)
        S = A @ predicted_cov @ A.T + np.diag(R[o]) + (phi - A @ pz @ A.T)
        S = 0.5 * (S + S.T)
        chol = np.linalg.cholesky(S)
        innovation = y[t].numpy()[o] - (A @ predicted_mean + b)
        gain = np.linalg.solve(S, A @ predicted_cov).T
        m[t + 1] = predicted_mean + gain @ innovation
        P[t + 1] = predicted_cov - gain @ S @ gain.T
        P[t + 1] = 0.5 * (P[t + 1] + P[t + 1].T)
        w = np.linalg.solve(chol, innovation)
        log_likelihood[t] = -0.5 * w @ w - np.log(np.diag(chol)).sum() - 0.5 * o.sum() * math.log(2 * math.pi)
    filtered = FilterResult(torch.as_tensor(m), torch.as_tensor(P), torch.as_tensor(log_likelihood), 0.0)
    return rts_smoother(filtered, parameters.transition_covariance)


def _em(measure, y, observed, mu0, relinearisations: int):
    from recon.em import maximise, relative_parameter_change
    from recon.unscented import NoiseParameters, smooth

    def e_step(parameters):
        smoothed = smooth(measure, y, observed, parameters)
        for _ in range(relinearisations):
            smoothed = _relinearised_pass(measure, y, observed, parameters, smoothed)
        return smoothed

    parameters = NoiseParameters.isotropic(mu0, y.shape[1], 1e-4)
    smoothed = e_step(parameters)
    for iteration in range(1, 101):
        updated = maximise(measure, smoothed, y, observed, parameters, 200, None)
        change = relative_parameter_change(parameters, updated)
        parameters = updated
        smoothed = e_step(parameters)
        if change < 0.05:
            break
    return smoothed, iteration


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--run", choices=tuple(SEQUENCES), default="81600")
    parser.add_argument("--step", type=int, default=5)
    parser.add_argument("--relinearisations", type=int, nargs="+", default=[0, 1, 2])
    args = parser.parse_args()
    if not bench.DATA.exists():
        print(f"skipped: {bench.DATA} not found")
        return
    from recon.projection import project

    torch.set_num_threads(2)
    run, start, stop = SEQUENCES[args.run]
    with tempfile.TemporaryDirectory() as tmp:
        session = bench._real_session(Path(tmp))
        skeleton, cameras, lengths, offsets, _, uv, conf = bench.load_real(session, run, start, stop, args.step)
    confident = np.isfinite(uv[..., 0]) & (conf > 0.9)
    for relinearisations in args.relinearisations:
        row = {"run": run, "step": args.step, "relinearisations": relinearisations}
        for leave_out in (None, 0):
            used = conf.copy()
            if leave_out is not None:
                used[:, leave_out] = 0.0
            problem, measure, y, observed, mu0 = _problem(skeleton, cameras, lengths, offsets, uv, used)
            started = time.perf_counter()
            smoothed, iterations = _em(measure, y, observed, mu0, relinearisations)
            with torch.no_grad():
                _, markers = problem.model.geometry(smoothed.mean[1:])
            error = np.linalg.norm(project(markers.numpy(), cameras).transpose(0, 2, 1, 3) - uv, axis=-1)
            cams = [leave_out] if leave_out is not None else list(range(len(cameras)))
            e = error[:, cams][confident[:, cams]]
            key = "all_cameras" if leave_out is None else "cam1_left_out"
            row[key] = {"median_px": float(np.median(e)), "p95_px": float(np.percentile(e, 95)),
                        "em_iterations": iterations, "log_likelihood": smoothed.log_likelihood,
                        "wall_s": time.perf_counter() - started}
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
