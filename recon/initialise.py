"""Starting poses for fits: each frame from ITS OWN 2D observations (acm-model.md section 5).

The snout (the root joint) is triangulated from the markers attached to it, or from the
head's markers; the body axis runs from the trunk's markers to the snout. The global
rotation puts the skeleton's rest axis (bones along +z, caudal) along that body axis with
the back up; every other joint starts at the centre of its limits (a mid-range, standing
posture), and unbounded components other than the global rotation at 0. (The reference
implementation started every frame from the first frame's labels; that is the bug this
avoids.)
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial.transform import Rotation

from recon.camera import CameraSet
from recon.skeleton import Skeleton
from recon.triangulation import triangulate

log = logging.getLogger(__name__)

#: Depth (in bones from the root) from which a marker counts as "trunk" for the body axis.
_TRUNK_DEPTH = 3


def neutral_rotations(skeleton: Skeleton) -> np.ndarray:
    """(B, 3) rad: every bounded free component at the centre of its limits, the rest 0."""
    lo, hi = skeleton.limits[..., 0], skeleton.limits[..., 1]
    bounded = skeleton.free & np.isfinite(lo) & np.isfinite(hi)
    centre = np.zeros_like(lo)
    centre[bounded] = 0.5 * (lo[bounded] + hi[bounded])
    return centre


def _global_rotation(caudal: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations taking the rest frame (x right, y dorsal, z caudal) onto a body axis."""
    z = caudal / np.linalg.norm(caudal, axis=-1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    y = up - (z @ up)[:, None] * z
    norm = np.linalg.norm(y, axis=-1, keepdims=True)
    # a vertical body axis (a rearing animal seen straight): any dorsal direction will do
    fallback = np.cross(z, np.array([1.0, 0.0, 0.0]))
    y = np.where(norm > 1e-6, y / np.maximum(norm, 1e-12), fallback / np.linalg.norm(fallback, axis=-1,
                                                                                        keepdims=True))
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)


def initial_poses(skeleton: Skeleton, cameras: CameraSet, uv: np.ndarray, weights: np.ndarray | None,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Initial pose of every frame from that frame's own observations.

    Parameters
    ----------
    skeleton
        The skeleton.
    cameras
        The calibrated cameras, in the order of ``uv``'s camera axis.
    uv
        (F, C, M, 2) px observations in the skeleton's marker order, NaN where missing.
    weights
        (F, C, M) weights of the observations (e.g. 1 for labels, confidence-thresholded
        detections); None for all 1.

    Returns
    -------
    root_position : numpy.ndarray
        (F, 3) mm.
    rotations : numpy.ndarray
        (F, B, 3) rad.
    usable : numpy.ndarray
        (F,) bool: the frame had enough triangulated markers for its own initialisation;
        other frames get the median position of the usable ones, facing +x.
    """
    F = uv.shape[0]
    points = triangulate(np.swapaxes(uv, 1, 2), cameras,
                         None if weights is None else np.swapaxes(weights, 1, 2))  # (F, M, 3)
    seen = np.isfinite(points[..., 0])
    depth = np.concatenate([[-1], skeleton.bone_depth])[skeleton.marker_joint]  # -1 on the root
    on_root = depth < 0
    head = depth <= 1
    trunk = depth >= _TRUNK_DEPTH

    def mean_of(mask: np.ndarray) -> np.ndarray:
        chosen = seen & mask[None, :]
        count = chosen.sum(1)
        total = np.where(chosen[..., None], points, 0.0).sum(1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(count[:, None] > 0, total / count[:, None], np.nan)

    snout = mean_of(on_root)
    snout = np.where(np.isfinite(snout), snout, mean_of(head))
    body = mean_of(trunk)
    axis = snout - body
    usable = np.isfinite(snout[:, 0]) & np.isfinite(body[:, 0]) & (np.linalg.norm(np.nan_to_num(axis), axis=1) > 1.0)
    if not usable.any():
        log.warning("no frame has enough triangulated markers to initialise its pose; starting all "
                    "frames at the origin, facing +x")
        snout[:] = 0.0
        axis[:] = [1.0, 0.0, 0.0]
    else:
        fill = np.median(snout[usable], axis=0)
        snout[~usable] = fill
        axis[~usable] = [1.0, 0.0, 0.0]
    rotations = np.repeat(neutral_rotations(skeleton)[None], F, axis=0)
    # the bone(s) leaving the root carry the global rotation (the head, in the ACM skeleton)
    root_bones = np.flatnonzero(skeleton.bone_depth == 0)
    rotations[:, root_bones] = Rotation.from_matrix(_global_rotation(-axis)).as_rotvec()[:, None]
    rotations = np.where(skeleton.free[None], rotations, 0.0)
    log.debug("initial poses: %d of %d frames from their own observations", int(usable.sum()), F)
    return snout, rotations, usable
