"""Per-frame pose fitting: the paper's "joint angle model" (acm-model.md section 6, ablations).

Each frame is fitted alone, with the learned skeleton fixed and the joint angle limits as box
constraints, starting from the previous frame's solution (the first frame, and any frame after
a gap, starts from its own observations, :mod:`recon.initialise`). Observations count when
finite and more confident than a threshold (0.9 by the ACM's rule). The fit minimises the sum
of squared pixel residuals by bounded Levenberg-Marquardt with analytic Jacobians
(:mod:`recon.gauss_newton`). Used as a baseline and to initialise the temporal smoother.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from lab.errors import InputDataError
from recon.camera import CameraSet
from recon.gauss_newton import ReprojectionProblem, Scales, levenberg_marquardt
from recon.initialise import initial_poses
from recon.kinematics import KinematicTree
from recon.skeleton import Skeleton

log = logging.getLogger(__name__)

_SCALES = Scales(length_mm=10.0, root_mm=500.0, rotation_rad=math.pi / 2)


@dataclass(frozen=True)
class PoseFitOptions:
    """Settings of the per-frame fit.

    Attributes
    ----------
    confidence_threshold
        Observations with confidence above it are used (0.9, the ACM's rule).
    min_observations
        Frames with fewer valid 2D points keep the previous pose (flagged not fitted).
    max_iterations
        Levenberg-Marquardt iterations per frame.
    restart_rms_px
        When the fit started from the previous frame ends above this RMS error, the frame is
        also fitted from its own observations and the better result is kept.
    """

    confidence_threshold: float = 0.9
    min_observations: int = 8
    max_iterations: int = 15
    restart_rms_px: float = 12.0


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """Per-frame poses.

    Attributes
    ----------
    frames
        (T,) frame indices.
    root_position, rotations
        (T, 3) mm and (T, B, 3) rad.
    joints, markers
        (T, J, 3) and (T, M, 3) mm, arena frame.
    rms_px
        (T,) RMS reprojection error over the frame's valid observations (NaN if none).
    observations
        (T,) number of valid 2D points used.
    fitted
        (T,) False where the frame had too few observations (the previous pose was kept).
    wall_time_s
        Time of the whole fit.
    """

    frames: np.ndarray
    root_position: np.ndarray
    rotations: np.ndarray
    joints: np.ndarray
    markers: np.ndarray
    rms_px: np.ndarray
    observations: np.ndarray
    fitted: np.ndarray
    wall_time_s: float


def fit_poses(skeleton: Skeleton, cameras: CameraSet, frames: np.ndarray, uv: np.ndarray,
              confidence: np.ndarray, group_lengths: np.ndarray, marker_offsets: np.ndarray, *,
              options: PoseFitOptions = PoseFitOptions(), limits: np.ndarray | None = None,
              progress: Callable[[int, int], None] | None = None) -> PoseTrack:
    """Fit every frame alone, each starting from the previous frame's pose.

    Parameters
    ----------
    skeleton, cameras
        The model; ``uv``'s camera axis follows ``cameras``.
    frames
        (T,) frame indices.
    uv, confidence
        (T, C, M, 2) px and (T, C, M) detections in the skeleton's marker order.
    group_lengths, marker_offsets
        (G,) mm and (M, 3) mm: the learned animal.
    options
        See :class:`PoseFitOptions`.
    limits
        Optional (B, 3, 2) rad joint limits replacing the skeleton's (the ablations relax
        them); infinite entries are unbounded.
    progress
        Called as ``progress(done, total)`` every 50 frames.
    """
    started = time.perf_counter()
    uv = np.asarray(uv, dtype=float)
    confidence = np.asarray(confidence, dtype=float)
    T = uv.shape[0]
    if uv.shape[1:] != (len(cameras), skeleton.n_markers, 2) or confidence.shape != uv.shape[:-1]:
        raise InputDataError(f"detections: expected uv (frame, {len(cameras)}, {skeleton.n_markers}, 2) and "
                             f"confidence (frame, {len(cameras)}, {skeleton.n_markers}); got {uv.shape} and "
                             f"{confidence.shape}")
    valid = np.isfinite(uv[..., 0]) & (confidence > options.confidence_threshold)
    weights = valid.astype(float)
    observed = np.where(valid[..., None], uv, np.nan)
    free = np.flatnonzero(skeleton.free.reshape(-1))
    offsets = np.asarray(marker_offsets, dtype=float).reshape(-1)
    problem = ReprojectionProblem(skeleton, cameras, observed, weights, np.zeros((offsets.size, 0)), offsets,
                                  free, _SCALES)
    glob = np.asarray(group_lengths, dtype=float) / _SCALES.length_mm
    glob_bounds = np.stack([glob, glob], 1)
    box = skeleton.limits if limits is None else np.asarray(limits, dtype=float)
    if box.shape != skeleton.limits.shape:
        raise ValueError(f"limits must have shape {skeleton.limits.shape}, got {box.shape}")
    limits = box.reshape(-1, 2)[free] / _SCALES.rotation_rad
    pose_bounds = np.concatenate([np.full((3, 2), [-np.inf, np.inf]), limits], 0)
    pose_bounds = np.where(np.isfinite(pose_bounds), pose_bounds, np.array([-np.inf, np.inf]))
    root0, rot0, usable = initial_poses(skeleton, cameras, observed, weights)
    own = np.concatenate([root0 / _SCALES.root_mm, rot0.reshape(T, -1)[:, free] / _SCALES.rotation_rad], 1)
    own = np.clip(own, pose_bounds[:, 0], pose_bounds[:, 1])
    n_obs = valid.sum(axis=(1, 2))
    poses = np.zeros_like(own)
    rms = np.full(T, np.nan)
    fitted = np.zeros(T, dtype=bool)
    previous = None

    def solve(t: int, start: np.ndarray) -> tuple[np.ndarray, float]:
        result = levenberg_marquardt(problem.select_frames(slice(t, t + 1)), glob, start[None], glob_bounds,
                                     pose_bounds, optimise_global=False, max_iterations=options.max_iterations,
                                     tolerance=1e-8)
        return result.x[len(glob):], math.sqrt(result.cost / max(2 * n_obs[t], 1))

    for t in range(T):
        if n_obs[t] < options.min_observations:
            poses[t] = previous if previous is not None else own[t]
            continue
        start = previous if previous is not None else own[t]
        pose, error = solve(t, start)
        if previous is not None and error > options.restart_rms_px and usable[t]:
            other, other_error = solve(t, own[t])
            if other_error < error:
                pose, error = other, other_error
        poses[t], rms[t], fitted[t] = pose, error, True
        previous = pose
        if progress is not None and (t + 1) % 50 == 0:
            progress(t + 1, T)
    x = torch.as_tensor(poses, dtype=torch.float64)
    with torch.no_grad():
        lengths, off, root, rotations = problem.decode(torch.as_tensor(glob, dtype=torch.float64), x)
        tree = KinematicTree(skeleton)
        geometry = tree.forward(root, rotations, tree.bone_lengths(lengths))
        markers = tree.markers(geometry, off)
    log.info("fitted %d of %d frames alone (median RMS %.2f px)", int(fitted.sum()), T,
             float(np.nanmedian(rms)) if fitted.any() else math.nan)
    return PoseTrack(frames=np.asarray(frames, dtype=np.int64), root_position=root.numpy(),
                     rotations=rotations.numpy(), joints=geometry.joints.numpy(), markers=markers.numpy(),
                     rms_px=rms, observations=n_obs, fitted=fitted, wall_time_s=time.perf_counter() - started)
