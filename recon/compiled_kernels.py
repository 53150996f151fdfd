"""numba kernels of the compiled smoother (wrapped by :mod:`recon.compiled_measurement`).

The measurement function h per pose, its batched drivers, the R M-step statistic, the
sigma-point spreads, the cubature filter and the RTS smoother. Importing this module needs
numba (it is imported lazily, only when numba is present); the functions compile on first use
and are cached on disk next to this file. The table arguments are
:meth:`recon.compiled_measurement.MeasurementTables.arguments`.

Parallelism: the batched drivers split their poses (or frames) into ``blocks`` blocks (one per
numba thread), each with its own work arrays; the filter and the smoother run in the calling
thread (their steps are sequential and small).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from recon.latent import ROOT_SCALE_MM, ROTATION_SCALE_RAD

_ERF_GAIN = math.sqrt(math.pi) / 2.0
_JIT = dict(cache=True, nogil=True, error_model="numpy")
#: For the pose and projection arithmetic: reassociation and fused multiply-adds (round-off
#: level changes only); no flag that assumes finite values, so NaN/inf tests stay exact.
_FAST = dict(_JIT, fastmath={"contract", "reassoc", "nsz", "arcp"})


@numba.njit(**_JIT)
def _work_arrays(n_bones, width):
    """Per-thread scratch: rotation vectors, chains, frames, joints, one local rotation, one
    full native output row."""
    return (np.empty((n_bones, 3)), np.empty((n_bones, 3, 3)), np.empty((n_bones, 3, 3)),
            np.empty((n_bones + 1, 3)), np.empty((3, 3)), np.empty(width))


@numba.njit(**_FAST)
def _pose(state, rvec, chain, frame, joint, local, free_flat_index, bounded, centre, half_range, bone_order,
          bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths):
    """One latent state (n,) -> its rotation vectors ``rvec`` (B, 3) rad, bone frames ``frame``
    (B, 3, 3) and joints ``joint`` (J, 3) mm (``chain`` and ``local`` are scratch)."""
    n_bones = bone_order.shape[0]
    # latent state -> rotation vectors (fixed components 0) and root position
    rvec[:, :] = 0.0
    for k in range(free_flat_index.shape[0]):
        value = state[3 + k]
        if bounded[k]:
            value = centre[k] + half_range[k] * math.erf(_ERF_GAIN * value)
        else:
            value = ROTATION_SCALE_RAD * value
        rvec[free_flat_index[k] // 3, free_flat_index[k] % 3] = value
    for a in range(3):
        joint[0, a] = ROOT_SCALE_MM * state[a]
    # forward kinematics, parents first: Rodrigues, chain = parent chain @ local,
    # frame = chain @ C0 (not inherited), child joint = parent joint + length * frame z axis
    for i in range(n_bones):
        b = bone_order[i]
        x, y, z = rvec[b, 0], rvec[b, 1], rvec[b, 2]
        theta_squared = max(x * x + y * y + z * z, 1e-300)
        theta = math.sqrt(theta_squared)
        c = math.cos(theta)
        s = math.sin(theta) / theta
        q = (1.0 - c) / theta_squared
        local[0, 0] = c + q * x * x
        local[0, 1] = -s * z + q * x * y
        local[0, 2] = s * y + q * x * z
        local[1, 0] = s * z + q * y * x
        local[1, 1] = c + q * y * y
        local[1, 2] = -s * x + q * y * z
        local[2, 0] = -s * y + q * z * x
        local[2, 1] = s * x + q * z * y
        local[2, 2] = c + q * z * z
        parent = bone_parent_bone[b]
        if parent < 0:
            chain[b, :, :] = local
        else:
            for r in range(3):
                for col in range(3):
                    chain[b, r, col] = (chain[parent, r, 0] * local[0, col] + chain[parent, r, 1] * local[1, col]
                                        + chain[parent, r, 2] * local[2, col])
        for r in range(3):
            for col in range(3):
                frame[b, r, col] = (chain[b, r, 0] * rest_rotation[b, 0, col]
                                    + chain[b, r, 1] * rest_rotation[b, 1, col]
                                    + chain[b, r, 2] * rest_rotation[b, 2, col])
        start = bone_parent_joint[b]
        for a in range(3):
            joint[b + 1, a] = joint[start, a] + bone_lengths[b] * frame[b, a, 2]


@numba.njit(**_FAST)
def _project(full, frame, joint, marker_joint, marker_bone, marker_offsets, rotation, translation, focal,
             principal, distortion, inverse_half_size, floor_slot, floor_height, floor_inverse_sd):
    """Frames and joints of one pose -> ``full`` (M * C * 2 + K,): the normalised positions in the
    native layout, then the K floor markers' penetrations (:mod:`recon.floor`)."""
    n_markers = marker_joint.shape[0]
    n_cameras = rotation.shape[0]
    # markers X_j + C_b v_m and their projections (OpenCV's five-coefficient model)
    for m in range(n_markers):
        j = marker_joint[m]
        b = marker_bone[m]
        px, py, pz = joint[j, 0], joint[j, 1], joint[j, 2]
        ox, oy, oz = marker_offsets[m, 0], marker_offsets[m, 1], marker_offsets[m, 2]
        if b >= 0:
            px += frame[b, 0, 0] * ox + frame[b, 0, 1] * oy + frame[b, 0, 2] * oz
            py += frame[b, 1, 0] * ox + frame[b, 1, 1] * oy + frame[b, 1, 2] * oz
            pz += frame[b, 2, 0] * ox + frame[b, 2, 1] * oy + frame[b, 2, 2] * oz
        else:                                      # a marker on the root joint: identity frame
            px += ox
            py += oy
            pz += oz
        slot = floor_slot[m]
        if slot >= 0:                              # a floor marker: its penetration min(0, z - h) / sd
            below = pz - floor_height[slot]
            full[n_markers * n_cameras * 2 + slot] = 0.0 if below >= 0.0 else below * floor_inverse_sd[slot]  # NaN stays
        for cam in range(n_cameras):
            xc = rotation[cam, 0, 0] * px + rotation[cam, 0, 1] * py + rotation[cam, 0, 2] * pz + translation[cam, 0]
            yc = rotation[cam, 1, 0] * px + rotation[cam, 1, 1] * py + rotation[cam, 1, 2] * pz + translation[cam, 1]
            zc = rotation[cam, 2, 0] * px + rotation[cam, 2, 1] * py + rotation[cam, 2, 2] * pz + translation[cam, 2]
            at = (m * n_cameras + cam) * 2
            if not zc > 0.0:                       # behind the camera (or NaN)
                full[at] = np.nan
                full[at + 1] = np.nan
                continue
            inverse_depth = 1.0 / zc
            xn = xc * inverse_depth
            yn = yc * inverse_depth
            r2 = xn * xn + yn * yn
            k1, k2, p1, p2, k3 = (distortion[cam, 0], distortion[cam, 1], distortion[cam, 2],
                                  distortion[cam, 3], distortion[cam, 4])
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
            yd = yn * radial + 2.0 * p2 * xn * yn + p1 * (r2 + 2.0 * yn * yn)
            full[at] = (focal[cam, 0] * xd + principal[cam, 0]) * inverse_half_size[cam, 0] - 1.0
            full[at + 1] = (focal[cam, 1] * yd + principal[cam, 1]) * inverse_half_size[cam, 1] - 1.0


@numba.njit(**_JIT)
def _one_pose(state, full, rvec, chain, frame, joint, local, free_flat_index, bounded, centre, half_range,
              bone_order, bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths, marker_joint,
              marker_bone, marker_offsets, rotation, translation, focal, principal, distortion,
              inverse_half_size, floor_slot, floor_height, floor_inverse_sd):
    """One latent state (n,) -> ``full`` (M * C * 2 + K,), see :func:`_project`."""
    _pose(state, rvec, chain, frame, joint, local, free_flat_index, bounded, centre, half_range, bone_order,
          bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths)
    _project(full, frame, joint, marker_joint, marker_bone, marker_offsets, rotation, translation, focal,
             principal, distortion, inverse_half_size,
             floor_slot, floor_height, floor_inverse_sd)


@numba.njit(parallel=True, **_JIT)
def measure_poses(states, entries, out, blocks, free_flat_index, bounded, centre, half_range, bone_order,
                  bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths, marker_joint, marker_bone,
                  marker_offsets, rotation, translation, focal, principal, distortion, inverse_half_size,
                  floor_slot, floor_height, floor_inverse_sd):
    """(N, n) states -> ``out`` (N, k): the native entries ``entries`` (k,) of each pose's h."""
    n_poses = states.shape[0]
    width = marker_joint.shape[0] * rotation.shape[0] * 2 + floor_height.shape[0]
    for block in numba.prange(blocks):
        rvec, chain, frame, joint, local, full = _work_arrays(bone_order.shape[0], width)
        for p in range(block * n_poses // blocks, (block + 1) * n_poses // blocks):
            _one_pose(states[p], full, rvec, chain, frame, joint, local, free_flat_index, bounded, centre,
                      half_range, bone_order, bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths,
                      marker_joint, marker_bone, marker_offsets, rotation, translation, focal, principal,
                      distortion, inverse_half_size,
                      floor_slot, floor_height, floor_inverse_sd)
            for k in range(entries.shape[0]):
                out[p, k] = full[entries[k]]


@numba.njit(**_JIT)
def measure_poses_serial(states, entries, out, free_flat_index, bounded, centre, half_range, bone_order,
                         bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths, marker_joint,
                         marker_bone, marker_offsets, rotation, translation, focal, principal, distortion,
                         inverse_half_size, floor_slot, floor_height, floor_inverse_sd):
    """:func:`measure_poses` in the calling thread, for the few poses of one filter step (where
    waking the thread pool costs more than it saves)."""
    width = marker_joint.shape[0] * rotation.shape[0] * 2 + floor_height.shape[0]
    rvec, chain, frame, joint, local, full = _work_arrays(bone_order.shape[0], width)
    for p in range(states.shape[0]):
        _one_pose(states[p], full, rvec, chain, frame, joint, local, free_flat_index, bounded, centre,
                  half_range, bone_order, bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths,
                  marker_joint, marker_bone, marker_offsets, rotation, translation, focal, principal,
                  distortion, inverse_half_size,
                  floor_slot, floor_height, floor_inverse_sd)
        for k in range(entries.shape[0]):
            out[p, k] = full[entries[k]]


@numba.njit(parallel=True, **_JIT)
def mean_squared_residuals(points, observations, entries, out, blocks, free_flat_index, bounded, centre, half_range,
                           bone_order, bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths,
                           marker_joint, marker_bone, marker_offsets, rotation, translation, focal, principal,
                           distortion, inverse_half_size, floor_slot, floor_height, floor_inverse_sd):
    """Per frame, the mean over its sigma points of ``(y - h(point))**2``.

    ``points`` (F, P, n) states, ``observations`` (F, k) y at the native ``entries`` (k,);
    ``out`` (F, k) receives the means (NaN where a point projected behind a camera).
    """
    n_frames, n_points = points.shape[0], points.shape[1]
    width = marker_joint.shape[0] * rotation.shape[0] * 2 + floor_height.shape[0]
    for block in numba.prange(blocks):
        rvec, chain, frame, joint, local, full = _work_arrays(bone_order.shape[0], width)
        for f in range(block * n_frames // blocks, (block + 1) * n_frames // blocks):
            for k in range(entries.shape[0]):
                out[f, k] = 0.0
            for p in range(n_points):
                _one_pose(points[f, p], full, rvec, chain, frame, joint, local, free_flat_index, bounded, centre,
                          half_range, bone_order, bone_parent_joint, bone_parent_bone, rest_rotation,
                          bone_lengths, marker_joint, marker_bone, marker_offsets, rotation, translation, focal,
                          principal, distortion, inverse_half_size,
                          floor_slot, floor_height, floor_inverse_sd)
                for k in range(entries.shape[0]):
                    residual = observations[f, k] - full[entries[k]]
                    out[f, k] += residual * residual
            for k in range(entries.shape[0]):
                out[f, k] /= n_points


@numba.njit(parallel=True, **_JIT)
def joint_and_rotation_spread(points, joint_std, rotation_std, blocks, free_flat_index, bounded, centre,
                              half_range, bone_order, bone_parent_joint, bone_parent_bone, rest_rotation,
                              bone_lengths):
    """Per frame, the (population) standard deviations over its points of the joints and rotations.

    ``points`` (F, P, n) states; ``joint_std`` (F, J, 3) mm and ``rotation_std`` (F, B, 3) rad
    receive them (two passes over the points: no cancellation).
    """
    n_frames, n_points = points.shape[0], points.shape[1]
    n_bones = bone_order.shape[0]
    for block in numba.prange(blocks):
        rvec, chain, frame, joint, local, _ = _work_arrays(n_bones, 0)
        joints = np.empty((n_points, n_bones + 1, 3))
        rotations = np.empty((n_points, n_bones, 3))
        for f in range(block * n_frames // blocks, (block + 1) * n_frames // blocks):
            for p in range(n_points):
                _pose(points[f, p], rvec, chain, frame, joint, local, free_flat_index, bounded, centre,
                      half_range, bone_order, bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths)
                joints[p] = joint
                rotations[p] = rvec
            for j in range(n_bones + 1):
                for a in range(3):
                    mean = 0.0
                    for p in range(n_points):
                        mean += joints[p, j, a]
                    mean /= n_points
                    spread = 0.0
                    for p in range(n_points):
                        spread += (joints[p, j, a] - mean) ** 2
                    joint_std[f, j, a] = math.sqrt(spread / n_points)
            for b in range(n_bones):
                for a in range(3):
                    mean = 0.0
                    for p in range(n_points):
                        mean += rotations[p, b, a]
                    mean /= n_points
                    spread = 0.0
                    for p in range(n_points):
                        spread += (rotations[p, b, a] - mean) ** 2
                    rotation_std[f, b, a] = math.sqrt(spread / n_points)


# ----------------------------------------------------------------------------------- the filter
@numba.njit(**_JIT)
def _jittered_cholesky(a, jitter_start, jitter_max):
    """Lower Cholesky factor of the symmetric (n, n) ``a``; on failure ``a + j * mean(diag) * I``
    with ``j`` from ``jitter_start`` growing tenfold up to ``jitter_max``. Returns the factor
    and the relative jitter used (0 if none; -1 and a zero factor when even the largest fails)."""
    try:
        return np.linalg.cholesky(a), 0.0
    except Exception:  # noqa: BLE001 - numba raises LinAlgError for a matrix that is not PD
        pass
    n = a.shape[0]
    scale = max(abs(np.trace(a) / n), 1e-300)
    jitter = jitter_start
    while jitter <= jitter_max:
        shifted = a.copy()
        for i in range(n):
            shifted[i, i] += jitter * scale
        try:
            return np.linalg.cholesky(shifted), jitter
        except Exception:  # noqa: BLE001
            jitter *= 10.0
    return np.zeros_like(a), -1.0


@numba.njit(**_JIT)
def _forward_substitute(factor, rhs):
    """Solve ``factor @ x = rhs`` in place for lower-triangular ``factor`` (k, k) and ``rhs``
    (k, r) (row operations over the r right-hand sides, which vectorise)."""
    k, r = rhs.shape
    for i in range(k):
        for j in range(i):
            f = factor[i, j]
            if f != 0.0:
                for c in range(r):
                    rhs[i, c] -= f * rhs[j, c]
        inverse = 1.0 / factor[i, i]
        for c in range(r):
            rhs[i, c] *= inverse


@numba.njit(**_JIT)
def _backward_substitute_transposed(factor, rhs):
    """Solve ``factor.T @ x = rhs`` in place (``factor`` lower triangular (k, k), ``rhs`` (k, r))."""
    k, r = rhs.shape
    for i in range(k - 1, -1, -1):
        for j in range(i + 1, k):
            f = factor[j, i]
            if f != 0.0:
                for c in range(r):
                    rhs[i, c] -= f * rhs[j, c]
        inverse = 1.0 / factor[i, i]
        for c in range(r):
            rhs[i, c] *= inverse


@numba.njit(**_JIT)
def cubature_filter(observations, weights, initial_mean, initial_covariance, transition_covariance,
                    observation_variance, entries, means, covariances, log_likelihood, status, jitter_start,
                    jitter_max, free_flat_index, bounded, centre, half_range, bone_order, bone_parent_joint,
                    bone_parent_bone, rest_rotation, bone_lengths, marker_joint, marker_bone, marker_offsets,
                    rotation, translation, focal, principal, distortion, inverse_half_size, floor_slot,
                    floor_height, floor_inverse_sd):
    """The cubature Kalman filter of :func:`recon.unscented.unscented_filter`, chain by chain.

    Parameters (K chains, T frames, d entries, n states)
    ----------------------------------------------------
    observations, weights
        (K, T, d) y and 1.0 where observed, else 0.0 (y there is ignored).
    initial_mean, initial_covariance
        (K, n) and (K, n, n).
    transition_covariance, observation_variance
        (n, n) Q and (d,) diag R.
    entries
        (d,) the native entries of h the observations are.
    means, covariances, log_likelihood
        Outputs (K, T + 1, n), (K, T + 1, n, n), (K, T); index 0 is the prior state.
    status
        (K, 3) output per chain: largest relative jitter, entries dropped because a sigma point
        projected behind a camera, and the first step (1-based) whose Cholesky failed (0: none).
    """
    n_chains, n_frames, d = observations.shape
    n = initial_mean.shape[1]
    width = marker_joint.shape[0] * rotation.shape[0] * 2 + floor_height.shape[0]
    log_2pi = math.log(2.0 * math.pi)
    spread = math.sqrt(n)
    for k in range(n_chains):
        rvec, chain, frame, joint, local, full = _work_arrays(bone_order.shape[0], width)
        predicted_y = np.empty((d, 2 * n))          # (entry, point): the loops below run along rows
        point = np.empty(n)
        m = initial_mean[k].copy()
        p = 0.5 * (initial_covariance[k] + initial_covariance[k].T)
        means[k, 0] = m
        covariances[k, 0] = p
        status[k, 0] = 0.0
        status[k, 1] = 0.0
        status[k, 2] = 0.0
        observed = np.empty(d, dtype=np.int64)
        for t in range(n_frames):
            predicted = p + transition_covariance
            factor, jitter = _jittered_cholesky(predicted, jitter_start, jitter_max)
            if jitter < 0.0:
                status[k, 2] = t + 1
                break
            status[k, 0] = max(status[k, 0], jitter)
            count = 0
            for j in range(d):
                if weights[k, t, j] > 0.0:
                    count += 1
            if count == 0:                           # a pure prediction
                p = factor @ factor.T
                means[k, t + 1] = m
                covariances[k, t + 1] = p
                log_likelihood[k, t] = 0.0
                continue
            # h at the 2n cubature points m +- sqrt(n) L[:, i]
            for i in range(2 * n):
                sign = 1.0 if i < n else -1.0
                column = i % n
                for a in range(n):
                    point[a] = m[a] + sign * spread * factor[a, column]
                _one_pose(point, full, rvec, chain, frame, joint, local, free_flat_index, bounded, centre,
                          half_range, bone_order, bone_parent_joint, bone_parent_bone, rest_rotation,
                          bone_lengths, marker_joint, marker_bone, marker_offsets, rotation, translation, focal,
                          principal, distortion, inverse_half_size,
                          floor_slot, floor_height, floor_inverse_sd)
                for j in range(d):
                    predicted_y[j, i] = full[entries[j]]
            # the observed entries whose h is finite at every point
            used = 0
            for j in range(d):
                if weights[k, t, j] > 0.0:
                    finite = True
                    for i in range(2 * n):
                        if not np.isfinite(predicted_y[j, i]):
                            finite = False
                            break
                    if finite:
                        observed[used] = j
                        used += 1
                    else:
                        status[k, 1] += 1.0
            if used == 0:                            # every observed entry dropped: a pure prediction
                p = factor @ factor.T
                means[k, t + 1] = m
                covariances[k, t + 1] = p
                log_likelihood[k, t] = 0.0
                continue
            # Ys (used, 2n) = (h_i - y_hat) / sqrt(2n R), residual rs = (y - y_hat) / sqrt(R)
            ys = np.empty((used, 2 * n))
            rs = np.empty(used)
            log_r = 0.0
            for c in range(used):
                j = observed[c]
                y_hat = 0.0
                for i in range(2 * n):
                    y_hat += predicted_y[j, i]
                y_hat /= 2 * n
                inverse_sd = 1.0 / math.sqrt(observation_variance[j])
                point_scale = inverse_sd / math.sqrt(2.0 * n)
                for i in range(2 * n):
                    ys[c, i] = (predicted_y[j, i] - y_hat) * point_scale
                rs[c] = (observations[k, t, j] - y_hat) * inverse_sd
                log_r += math.log(observation_variance[j])
            info = ys.T @ ys
            for i in range(2 * n):
                info[i, i] += 1.0
            info_factor, jitter = _jittered_cholesky(info, jitter_start, jitter_max)   # eigenvalues >= 1, but
            if jitter < 0.0:                                                          # round-off on huge ones
                status[k, 2] = t + 1
                break
            status[k, 0] = max(status[k, 0], jitter)
            b = rs @ ys
            u = b.copy().reshape(2 * n, 1)
            _forward_substitute(info_factor, u)
            _backward_substitute_transposed(info_factor, u)
            # m += X u with X = [L, -L] / sqrt(2);  P = W^T W with W = F^-1 X^T
            difference = (u[:n, 0] - u[n:, 0]) / math.sqrt(2.0)
            m = m + factor @ difference
            w = np.empty((2 * n, n))
            for i in range(n):
                for a in range(n):
                    w[i, a] = factor[a, i] / math.sqrt(2.0)
                    w[n + i, a] = -factor[a, i] / math.sqrt(2.0)
            _forward_substitute(info_factor, w)
            p = w.T @ w
            means[k, t + 1] = m
            covariances[k, t + 1] = p
            log_det = log_r
            for i in range(2 * n):
                log_det += 2.0 * math.log(info_factor[i, i])
            quadratic = 0.0
            for c in range(used):
                quadratic += rs[c] * rs[c]
            for i in range(2 * n):
                quadratic -= b[i] * u[i, 0]
            log_likelihood[k, t] = -0.5 * (used * log_2pi + log_det + quadratic)


# ----------------------------------------------------------------------------------- the smoother
@numba.njit(**_JIT)
def rts_smoother(means, covariances, transition_covariance, smoothed_means, smoothed_covariances,
                 cross_covariances, status, jitter_start, jitter_max):
    """The RTS smoother of the random walk (:func:`recon.unscented.rts_smoother`), chain by chain.

    ``means`` (K, T + 1, n) and ``covariances`` (K, T + 1, n, n) filtered; ``transition_covariance``
    (n, n) Q. Outputs: ``smoothed_means``, ``smoothed_covariances`` shaped like the inputs,
    ``cross_covariances`` (K, T, n, n) ``Cov(z_t, z_t-1)``, ``status`` (K, 2) the largest
    relative jitter and the first step (1-based) whose Cholesky failed (0: none).
    """
    n_chains, n_steps = means.shape[0], means.shape[1] - 1
    for k in range(n_chains):
        status[k, 0] = 0.0
        status[k, 1] = 0.0
        smoothed_means[k, n_steps] = means[k, n_steps]
        smoothed_covariances[k, n_steps] = covariances[k, n_steps]
        for t in range(n_steps - 1, -1, -1):
            filtered = covariances[k, t]
            predicted = filtered + transition_covariance
            predicted = 0.5 * (predicted + predicted.T)
            factor, jitter = _jittered_cholesky(predicted, jitter_start, jitter_max)
            if jitter < 0.0:
                status[k, 1] = t + 1
                break
            if jitter > 0.0:
                status[k, 0] = max(status[k, 0], jitter)
                predicted = factor @ factor.T
            # G^T = (P_t + Q)^-1 P_t
            gain_t = filtered.copy()
            _forward_substitute(factor, gain_t)
            _backward_substitute_transposed(factor, gain_t)
            gain = np.ascontiguousarray(gain_t.T)
            smoothed_means[k, t] = means[k, t] + gain @ (smoothed_means[k, t + 1] - means[k, t])
            update = filtered + gain @ (smoothed_covariances[k, t + 1] - predicted) @ gain_t
            smoothed_covariances[k, t] = 0.5 * (update + update.T)
            cross_covariances[k, t] = smoothed_covariances[k, t + 1] @ gain_t
