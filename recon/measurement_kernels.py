"""numba kernels of the compiled measurement function (see :mod:`recon.compiled_measurement`).

Importing this module needs numba (it is imported lazily, only when numba is present); the
functions compile on first use and are cached on disk next to this file. The table
arguments ``*tables`` are :meth:`recon.compiled_measurement.MeasurementTables.arguments`.

Parallelism: the drivers split their poses (or frames) into ``blocks`` blocks (one per
numba thread), each with its own work arrays.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from recon.latent import ROOT_SCALE_MM, ROTATION_SCALE_RAD

_ERF_GAIN = math.sqrt(math.pi) / 2.0
_JIT = dict(cache=True, nogil=True, error_model="numpy")


@numba.njit(**_JIT)
def _work_arrays(n_bones, width):
    """Per-thread scratch: rotation vectors, chains, frames, joints, one local rotation, one
    full native output row."""
    return (np.empty((n_bones, 3)), np.empty((n_bones, 3, 3)), np.empty((n_bones, 3, 3)),
            np.empty((n_bones + 1, 3)), np.empty((3, 3)), np.empty(width))


@numba.njit(inline="always", **_JIT)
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


@numba.njit(inline="always", **_JIT)
def _project(full, frame, joint, marker_joint, marker_bone, marker_offsets, rotation, translation, focal,
             principal, distortion, inverse_half_size):
    """Frames and joints of one pose -> ``full`` (M * C * 2,) normalised positions, native layout."""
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


@numba.njit(inline="always", **_JIT)
def _one_pose(state, full, rvec, chain, frame, joint, local, free_flat_index, bounded, centre, half_range,
              bone_order, bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths, marker_joint,
              marker_bone, marker_offsets, rotation, translation, focal, principal, distortion,
              inverse_half_size):
    """One latent state (n,) -> ``full`` (M * C * 2,) normalised positions, native layout."""
    _pose(state, rvec, chain, frame, joint, local, free_flat_index, bounded, centre, half_range, bone_order,
          bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths)
    _project(full, frame, joint, marker_joint, marker_bone, marker_offsets, rotation, translation, focal,
             principal, distortion, inverse_half_size)


@numba.njit(parallel=True, **_JIT)
def measure_poses(states, entries, out, blocks, free_flat_index, bounded, centre, half_range, bone_order,
                  bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths, marker_joint, marker_bone,
                  marker_offsets, rotation, translation, focal, principal, distortion, inverse_half_size):
    """(N, n) states -> ``out`` (N, k): the native entries ``entries`` (k,) of each pose's h."""
    n_poses = states.shape[0]
    width = marker_joint.shape[0] * rotation.shape[0] * 2
    for block in numba.prange(blocks):
        rvec, chain, frame, joint, local, full = _work_arrays(bone_order.shape[0], width)
        for p in range(block * n_poses // blocks, (block + 1) * n_poses // blocks):
            _one_pose(states[p], full, rvec, chain, frame, joint, local, free_flat_index, bounded, centre,
                      half_range, bone_order, bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths,
                      marker_joint, marker_bone, marker_offsets, rotation, translation, focal, principal,
                      distortion, inverse_half_size)
            for k in range(entries.shape[0]):
                out[p, k] = full[entries[k]]


@numba.njit(parallel=True, **_JIT)
def mean_squared_residuals(points, observations, entries, out, blocks, free_flat_index, bounded, centre, half_range,
                           bone_order, bone_parent_joint, bone_parent_bone, rest_rotation, bone_lengths,
                           marker_joint, marker_bone, marker_offsets, rotation, translation, focal, principal,
                           distortion, inverse_half_size):
    """Per frame, the mean over its sigma points of ``(y - h(point))**2``.

    ``points`` (F, P, n) states, ``observations`` (F, k) y at the native ``entries`` (k,);
    ``out`` (F, k) receives the means (NaN where a point projected behind a camera).
    """
    n_frames, n_points = points.shape[0], points.shape[1]
    width = marker_joint.shape[0] * rotation.shape[0] * 2
    for block in numba.prange(blocks):
        rvec, chain, frame, joint, local, full = _work_arrays(bone_order.shape[0], width)
        for f in range(block * n_frames // blocks, (block + 1) * n_frames // blocks):
            for k in range(entries.shape[0]):
                out[f, k] = 0.0
            for p in range(n_points):
                _one_pose(points[f, p], full, rvec, chain, frame, joint, local, free_flat_index, bounded, centre,
                          half_range, bone_order, bone_parent_joint, bone_parent_bone, rest_rotation,
                          bone_lengths, marker_joint, marker_bone, marker_offsets, rotation, translation, focal,
                          principal, distortion, inverse_half_size)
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
