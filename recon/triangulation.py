"""Multi-view linear (DLT) triangulation with per-camera weights and missing observations.

Each observation is first undistorted exactly (:func:`recon.projection.undistort_points`);
every camera then contributes the two DLT rows ``x P3 - P1`` and ``y P3 - P2`` in
normalised coordinates, scaled by its weight (e.g. a detector confidence). A NaN
observation, a failed undistortion, or a weight of 0 or NaN removes the camera's rows.
The world is conditioned before the SVD (Hartley): shifted to the centroid of the camera
centres and scaled by their RMS spread, and the solution is mapped back.

Frames and units: world (arena) frame in mm; image points in px with the origin at the
centre of the top-left pixel (OpenCV). Shapes use the axis names of :mod:`lab.axes`.
"""

from __future__ import annotations

import logging

import numpy as np
import numpy.typing as npt

from lab.errors import InputDataError, NumericalError
from recon.camera import CameraSet
from recon.projection import project, undistort_points

logger = logging.getLogger(__name__)

#: Fewest cameras with positive weight that a point needs by default.
MIN_CAMERAS = 2
# |w| of the unit homogeneous solution below which the point is at infinity (conditioned
# units, where points in the rig's working volume have |w| of order 0.5).
_AT_INFINITY = 1e-12


def _observations(uv_px: npt.ArrayLike, cameras: CameraSet) -> np.ndarray:
    if not isinstance(cameras, CameraSet):
        raise TypeError(f"cameras must be a CameraSet; got {type(cameras)}")
    try:
        uv = np.array(uv_px, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InputDataError("uv_px must be a numeric array of shape (..., camera, xy)") from error
    if uv.ndim < 2 or uv.shape[-2:] != (len(cameras), 2):
        raise InputDataError(
            f"uv_px must have shape (..., camera, xy) with {len(cameras)} cameras "
            f"({', '.join(cameras.names)}); got shape {uv.shape}")
    return uv


def _weights(weights: npt.ArrayLike | None, shape: tuple[int, ...]) -> np.ndarray:
    """Weights broadcast to ``shape`` = (..., camera), NaN replaced by 0, validated."""
    if weights is None:
        return np.ones(shape)
    try:
        array = np.broadcast_to(np.asarray(weights, dtype=np.float64), shape)
    except (TypeError, ValueError) as error:
        raise InputDataError(
            f"weights must be numeric and broadcast to the observations' shape (..., camera) "
            f"= {shape}; got shape {np.shape(weights)}") from error
    array = np.nan_to_num(array, nan=0.0, posinf=np.inf, neginf=-np.inf)
    if np.any(array < 0) or not np.all(np.isfinite(array)):
        raise InputDataError("weights must be finite and non-negative (NaN counts as 0)")
    return array


def conditioning_transform(cameras: CameraSet) -> tuple[np.ndarray, float]:
    """World shift and scale that make the DLT well conditioned.

    Parameters
    ----------
    cameras
        The rig.

    Returns
    -------
    centroid_mm : numpy.ndarray
        Centroid of the camera centres, shape ``(xyz,)``, mm.
    scale_mm : float
        RMS distance of the camera centres from the centroid, mm (1 mm if they coincide).
        Conditioned coordinates are ``(X - centroid_mm) / scale_mm``.
    """
    centres = cameras.centres_mm
    centroid = centres.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.sum((centres - centroid) ** 2, axis=-1))))
    return centroid, spread if spread > 0 else 1.0


def _conditioned_projection_matrices(cameras: CameraSet, centroid: np.ndarray,
                                     scale: float) -> np.ndarray:
    """Normalised-coordinate projection matrices acting on conditioned points, (camera, 3, 4).

    ``X_c = R X + t = scale (R X' + (R centroid + t) / scale)`` with ``X = centroid + scale X'``;
    the overall factor ``scale`` does not change the projection.
    """
    rotation = cameras.rotation
    translation = (rotation @ centroid + cameras.translation_mm) / scale
    return np.concatenate([rotation, translation[:, :, None]], axis=-1)


def triangulate(uv_px: npt.ArrayLike, cameras: CameraSet, weights: npt.ArrayLike | None = None,
                *, min_cameras: int = MIN_CAMERAS) -> np.ndarray:
    """Triangulate points seen in several cameras by weighted, conditioned linear DLT.

    Parameters
    ----------
    uv_px
        Observed (distorted) image points, shape ``(..., camera, xy)``, px, cameras in the
        order of ``cameras``; NaN marks a missing observation.
    cameras
        The rig.
    weights
        Non-negative weight per observation (e.g. detector confidence), broadcastable to
        ``(..., camera)``; each camera's two DLT rows are multiplied by it. 0 or NaN drops
        the observation. Default: all 1.
    min_cameras
        Fewest cameras with a valid observation and positive weight a point needs (>= 2).

    Returns
    -------
    numpy.ndarray
        World points, shape ``(..., xyz)``, mm; NaN where fewer than ``min_cameras`` cameras
        contribute or the solution is at infinity. The solution minimises the weighted
        algebraic error; it is not checked to lie in front of the cameras (see
        :func:`reprojection_errors`, which is NaN for a camera the point is behind).

    Raises
    ------
    InputDataError
        On wrong shapes, negative or infinite weights, or ``min_cameras`` < 2.
    NumericalError
        If the SVD does not converge.
    """
    if isinstance(min_cameras, bool) or not isinstance(min_cameras, int | np.integer) \
            or min_cameras < 2:
        raise InputDataError(f"min_cameras must be an integer >= 2; got {min_cameras!r}")
    uv = _observations(uv_px, cameras)
    batch_shape, camera_count = uv.shape[:-2], len(cameras)
    weight = _weights(weights, uv.shape[:-1])
    normalised = undistort_points(uv, cameras)
    valid = np.all(np.isfinite(normalised), axis=-1) & (weight > 0)
    views = valid.sum(axis=-1)
    points = np.full(batch_shape + (3,), np.nan)
    solvable = views >= min_cameras
    if camera_count < min_cameras or not np.any(solvable):
        return points

    # Normalise the weights per point so that their overall scale cannot under/overflow.
    weight = np.where(valid, weight, 0.0)[solvable]
    weight = weight / weight.max(axis=-1, keepdims=True)
    normalised = np.where(valid[..., None], normalised, 0.0)[solvable]  # (point, camera, xy)
    centroid, scale = conditioning_transform(cameras)
    projection = _conditioned_projection_matrices(cameras, centroid, scale)
    rows = normalised[..., None] * projection[:, None, 2, :] - projection[:, :2, :]
    design = (rows * weight[..., None, None]).reshape(-1, 2 * camera_count, 4)
    try:
        _, _, right_vectors = np.linalg.svd(design, full_matrices=False)
    except np.linalg.LinAlgError as error:
        raise NumericalError(f"triangulation SVD did not converge: {error}") from error
    homogeneous = right_vectors[:, -1, :]
    at_infinity = np.abs(homogeneous[:, 3]) <= _AT_INFINITY
    safe_w = np.where(at_infinity, 1.0, homogeneous[:, 3])
    solved = centroid + scale * homogeneous[:, :3] / safe_w[:, None]
    solved[at_infinity] = np.nan
    points[solvable] = solved
    logger.debug("triangulated %d of %d points (%d at infinity)", int(solvable.sum()),
                 solvable.size, int(at_infinity.sum()))
    return points


def reprojection_errors(points_mm: npt.ArrayLike, uv_px: npt.ArrayLike,
                        cameras: CameraSet) -> np.ndarray:
    """Distance between observed image points and the projections of world points.

    Parameters
    ----------
    points_mm
        World points, shape ``(..., xyz)``, mm (e.g. from :func:`triangulate`).
    uv_px
        Observed (distorted) image points, shape ``(..., camera, xy)``, px, same leading
        shape as ``points_mm``.
    cameras
        The rig.

    Returns
    -------
    numpy.ndarray
        Euclidean error per camera, shape ``(..., camera)``, px; NaN where the observation
        or the point is NaN, or the point is behind that camera.

    Raises
    ------
    InputDataError
        On wrong or mismatched shapes.
    """
    uv = _observations(uv_px, cameras)
    projected = project(points_mm, cameras)
    if projected.shape != uv.shape:
        raise InputDataError(
            f"points_mm (..., xyz) and uv_px (..., camera, xy) must share leading axes; got "
            f"{np.shape(points_mm)} and {uv.shape}")
    return np.linalg.norm(projected - uv, axis=-1)
