"""Starting poses for fits: each frame from ITS OWN 2D observations (acm-model.md section 5).

The snout (the root joint) is triangulated from the markers attached to it, or from the
head's markers; the body axis runs from the trunk's markers to the snout. The global
rotation puts the skeleton's rest axis (bones along +z, caudal) along that body axis with
the back up; every other joint starts in a typical rodent posture (:data:`RODENT_POSTURE_DEG`)
where the skeleton has those bones and at the centre of its limits elsewhere. (The reference
implementation started every frame from the first frame's labels; that is the bug this
avoids.)
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial.transform import Rotation

from recon.camera import CameraSet
from recon.rotations import MIRROR_ROTATION_VECTOR
from recon.skeleton import Skeleton
from recon.triangulation import triangulate

log = logging.getLogger(__name__)

#: A typical rodent posture: relative joint angles (degrees) of the LEFT side and the axial
#: chain, the median posture of the published rig's rat (the reference's learned poses of
#: table_1), left/right symmetrised. Bones not listed start at the centre of their limits.
RODENT_POSTURE_DEG: dict[str, tuple[float, float, float]] = {
    "cervical": (0.0, 0.0, 0.0),
    "thoracic": (-24.0, 0.0, 0.0),
    "lumbar": (72.0, 0.0, 0.0),
    "sacrum": (-25.0, 0.0, 0.0),
    "humerus_L": (78.0, -5.0, 5.0),
    "radius_L": (80.0, 0.0, -37.0),
    "metacarpal_L": (-27.0, 2.0, 0.0),
    "femur_L": (76.0, 13.0, -44.0),
    "tibia_L": (-75.0, 0.0, 0.0),
    "metatarsus_L": (110.0, 0.0, 0.0),
    "toe_L": (0.0, 0.0, 0.0),
    "tail_1": (3.0, 0.0, 0.0),
    "tail_2": (-8.0, 0.0, 0.0),
    "tail_3": (-2.0, 0.0, 0.0),
    "tail_4": (3.0, 0.0, 0.0),
    "tail_5": (5.0, 0.0, 0.0),
}

#: Depth (in bones from the root) from which a marker counts as "trunk" for the body axis.
_TRUNK_DEPTH = 3


def neutral_rotations(skeleton: Skeleton) -> np.ndarray:
    """(B, 3) rad: every bounded free component at the centre of its limits, the rest 0."""
    lo, hi = skeleton.limits[..., 0], skeleton.limits[..., 1]
    bounded = skeleton.free & np.isfinite(lo) & np.isfinite(hi)
    centre = np.zeros_like(lo)
    centre[bounded] = 0.5 * (lo[bounded] + hi[bounded])
    return centre


def typical_rotations(skeleton: Skeleton) -> np.ndarray:
    """(B, 3) rad: :data:`RODENT_POSTURE_DEG` for the bones the skeleton has (their mirrors too),
    the centre of the limits elsewhere; clipped into the limits, fixed components 0."""
    rotations = neutral_rotations(skeleton)
    for name, angles in RODENT_POSTURE_DEG.items():
        if name not in skeleton.bone_names:
            continue
        b = skeleton.bone_index(name)
        rotations[b] = np.radians(angles)
        partner = skeleton.mirror_bone[b]
        if partner != b:
            rotations[partner] = np.radians(angles) * MIRROR_ROTATION_VECTOR
    clipped = np.clip(rotations, skeleton.limits[..., 0], skeleton.limits[..., 1])
    return np.where(skeleton.free, clipped, 0.0)


def _global_rotation(caudal: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations taking the rest frame (x right, y dorsal, z caudal) onto a body axis."""
    z = caudal / np.linalg.norm(caudal, axis=-1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    y = up - (z @ up)[:, None] * z
    norm = np.linalg.norm(y, axis=-1, keepdims=True)
    # a vertical body axis (a rearing animal seen straight): any dorsal direction will do
    helper = np.where(np.abs(z[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    fallback = np.cross(z, helper)
    y = np.where(norm > 1e-6, y / np.maximum(norm, 1e-12), fallback / np.linalg.norm(fallback, axis=-1,
                                                                                        keepdims=True))
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)


def initial_poses(skeleton: Skeleton, cameras: CameraSet, uv: np.ndarray, weights: np.ndarray | None,
                  posture: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
    posture
        (B, 3) rad relative joint angles to start from; :func:`typical_rotations` by default.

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
    start = typical_rotations(skeleton) if posture is None else np.asarray(posture, dtype=float)
    rotations = np.repeat(start[None], F, axis=0)
    # the bone(s) leaving the root carry the global rotation (the head, in the ACM skeleton)
    root_bones = np.flatnonzero(skeleton.bone_depth == 0)
    rotations[:, root_bones] = Rotation.from_matrix(_global_rotation(-axis)).as_rotvec()[:, None]
    rotations = np.where(skeleton.free[None], rotations, 0.0)
    log.debug("initial poses: %d of %d frames from their own observations", int(usable.sum()), F)
    return snout, rotations, usable
