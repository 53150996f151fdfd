"""Per-camera intrinsics from planar board views (OpenCV), and board poses by PnP.

Frames and units: board corners in the board frame (mm, z = 0); a board pose per view is
board to camera, ``X_c = R(rvec) B + tvec`` (rad, mm); image points px with the origin at
the centre of the top-left pixel (OpenCV's convention, as :mod:`recon.camera`).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from lab.errors import InputDataError, NumericalError

logger = logging.getLogger(__name__)

#: Fewest views ``cv2.calibrateCamera`` is given (it needs 3 for a planar target in theory).
MIN_INTRINSIC_VIEWS = 3
#: Re-fits of ``cv2.calibrateCamera`` after dropping corners beyond ``OUTLIER_SIGMAS`` robust
#: sigmas (and at least ``MIN_OUTLIER_PX``).
OUTLIER_ROUNDS = 2
OUTLIER_SIGMAS = 5.0
MIN_OUTLIER_PX = 2.0
#: Per-camera PnP poses reprojecting worse than this (px) are not used for initialisation.
MAX_PNP_RMS_PX = 10.0
#: A view whose board points' second singular value (centred) is below this fraction of the
#: first is (nearly) collinear: it gives no homography and is not used.
COLLINEARITY_RATIO = 0.05


@dataclass(frozen=True, eq=False)
class IntrinsicsEstimate:
    """Initial intrinsics of one camera from ``cv2.calibrateCamera``.

    Attributes
    ----------
    camera_name
        The camera.
    image_size
        ``(width, height)``, px.
    camera_matrix
        K, ``(3, 3)``, px.
    distortion
        ``(k1, k2, p1, p2, k3)``, ``(coefficient,)``.
    rms_px
        OpenCV's RMS reprojection error over the views and corners of the fit kept, px.
    views_used
        Indices (into the views given) that went into the fit kept, ``(view,)`` int.
    """

    camera_name: str
    image_size: tuple[int, int]
    camera_matrix: np.ndarray
    distortion: np.ndarray
    rms_px: float
    views_used: np.ndarray


def is_well_spread(board_points_mm: np.ndarray) -> bool:
    """Whether planar board points ``(corner, xyz)`` mm span two dimensions (not collinear)."""
    if len(board_points_mm) < 4:
        return False
    centred = board_points_mm[:, :2] - board_points_mm[:, :2].mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    return bool(singular[0] > 0 and singular[1] > COLLINEARITY_RATIO * singular[0])


def _spread_subset(candidates: np.ndarray, limit: int) -> np.ndarray:
    """At most ``limit`` of ``candidates``, evenly spaced in the given (recording) order."""
    if len(candidates) <= limit:
        return candidates
    return candidates[np.unique(np.round(np.linspace(0, len(candidates) - 1, limit)).astype(int))]


_PINHOLE_ONLY = (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
                 | cv2.CALIB_ZERO_TANGENT_DIST)


def _calibrate(camera_name: str, objects: list[np.ndarray], images: list[np.ndarray],
               size: tuple[int, int], flags: int, camera_matrix: np.ndarray | None,
               distortion: np.ndarray | None) -> tuple:
    """``cv2.calibrateCamera`` with errors as NumericalError."""
    try:
        return cv2.calibrateCamera(
            objects, images, size, camera_matrix, distortion, flags=flags,
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    except cv2.error as error:
        raise NumericalError(f"camera {camera_name!r}: cv2.calibrateCamera failed on "
                             f"{len(objects)} views: {error}") from error


def _plausible(camera_matrix: np.ndarray, size: tuple[int, int]) -> bool:
    """Positive focal lengths within a factor 2 of each other, principal point on the sensor."""
    fx, fy, cx, cy = camera_matrix[0, 0], camera_matrix[1, 1], camera_matrix[0, 2], \
        camera_matrix[1, 2]
    return bool(np.all(np.isfinite(camera_matrix)) and fx > 0 and fy > 0 and 0.5 < fx / fy < 2
                and 0 <= cx <= size[0] and 0 <= cy <= size[1])


def estimate_intrinsics(camera_name: str, image_size: tuple[int, int],
                        object_points_mm: Sequence[np.ndarray],
                        image_points_px: Sequence[np.ndarray], *,
                        free_tangential: bool = False, free_k3: bool = False,
                        max_views: int = 40) -> IntrinsicsEstimate:
    """Intrinsics of one camera with ``cv2.calibrateCamera`` on its board views.

    Parameters
    ----------
    camera_name
        For messages.
    image_size
        ``(width, height)``, px.
    object_points_mm
        Per view the detected corners in the board frame, ``(corner, xyz)`` mm, z = 0.
    image_points_px
        Per view the same corners in the image, ``(corner, xy)`` px.
    free_tangential, free_k3
        Estimate ``p1, p2`` / ``k3`` (fixed at zero by default: ``CALIB_ZERO_TANGENT_DIST``,
        ``CALIB_FIX_K3``).
    max_views
        At most this many views (non-collinear ones, evenly spread over the recording) go
        into ``calibrateCamera``: its cost grows quickly with the view count and the bundle
        adjustment uses every view anyway.

    Returns
    -------
    IntrinsicsEstimate

    Raises
    ------
    InputDataError
        If fewer than :data:`MIN_INTRINSIC_VIEWS` views have non-collinear corners.
    NumericalError
        If OpenCV fails or returns a non-finite or non-positive focal length.

    Notes
    -----
    A pinhole fit (no distortion) starts the fit with the distortion coefficients free.
    ``calibrateCamera`` is not robust, so after each fit corners reprojecting further than
    ``max(OUTLIER_SIGMAS * sigma, MIN_OUTLIER_PX)`` (sigma from the median error, Rayleigh)
    are dropped and the fit is repeated, up to ``OUTLIER_ROUNDS`` times. A fit that comes out
    worse than the one before it (RMS) or implausible is discarded; this is an initial guess
    for the bundle adjustment, which refines it on every view.
    """
    usable = np.array([i for i, points in enumerate(object_points_mm) if is_well_spread(points)],
                      dtype=int)
    if len(usable) < MIN_INTRINSIC_VIEWS:
        raise InputDataError(
            f"camera {camera_name!r}: only {len(usable)} board views with at least 4 "
            f"non-collinear corners; at least {MIN_INTRINSIC_VIEWS} are needed (record the "
            f"board in front of camera {camera_name!r}, tilted, over the whole image)")
    chosen = _spread_subset(usable, max_views)
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | (0 if free_k3 else cv2.CALIB_FIX_K3)
    if not free_tangential:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    objects = [np.asarray(object_points_mm[i], dtype=np.float32) for i in chosen]
    images = [np.asarray(image_points_px[i], dtype=np.float32).reshape(-1, 1, 2) for i in chosen]
    size = (int(image_size[0]), int(image_size[1]))
    # A pinhole fit first (distortion fixed at zero): freeing k1, k2 from OpenCV's own
    # homography start occasionally runs into a far-off local minimum (fx doubled). Each later
    # fit starts from the best so far and is kept only if it does not fit worse (OpenCV's
    # Levenberg-Marquardt sometimes diverges from a good start).
    rms, camera_matrix = _calibrate(camera_name, objects, images, size, _PINHOLE_ONLY,
                                    None, None)[:2]
    distortion, views_used = np.zeros(5), chosen
    for _ in range(OUTLIER_ROUNDS + 1):
        fit = _calibrate(camera_name, objects, images, size, flags, camera_matrix.copy(),
                         distortion.copy())  # OpenCV writes into its guess
        if not (fit[0] <= 1.01 * rms and _plausible(fit[1], size)):
            break
        rms, camera_matrix, distortion, rvecs, tvecs = fit
        views_used = chosen
        # Gross outliers bias OpenCV's (non-robust) fit: drop them and fit again.
        errors = [np.linalg.norm(cv2.projectPoints(o, r, t, camera_matrix, distortion)[0]
                                 - i, axis=-1).ravel()
                  for o, i, r, t in zip(objects, images, rvecs, tvecs, strict=True)]
        sigma = float(np.median(np.concatenate(errors))) / np.sqrt(2 * np.log(2))  # Rayleigh
        threshold = max(OUTLIER_SIGMAS * sigma, MIN_OUTLIER_PX)
        kept = [(view, o[e <= threshold], i[e <= threshold]) for view, o, i, e in
                zip(chosen, objects, images, errors, strict=True)]
        kept = [(view, o, i) for view, o, i in kept if is_well_spread(o)]
        if sum(len(o) for _, o, _ in kept) == sum(len(o) for o in objects) \
                or len(kept) < MIN_INTRINSIC_VIEWS:
            break
        chosen = np.array([view for view, _, _ in kept], dtype=int)
        objects, images = [o for _, o, _ in kept], [i for _, _, i in kept]
    camera_matrix = np.asarray(camera_matrix, dtype=np.float64)
    coefficients = np.zeros(5)
    flat = np.ravel(distortion)
    coefficients[:min(5, flat.size)] = flat[:5]
    if not (np.all(np.isfinite(camera_matrix)) and np.all(np.isfinite(coefficients))
            and camera_matrix[0, 0] > 0 and camera_matrix[1, 1] > 0):
        raise NumericalError(f"camera {camera_name!r}: cv2.calibrateCamera returned an invalid "
                             f"camera matrix {camera_matrix.tolist()}")
    logger.info("camera %r: initial intrinsics from %d views, RMS %.3f px, fx %.1f fy %.1f px",
                camera_name, len(objects), rms, camera_matrix[0, 0], camera_matrix[1, 1])
    return IntrinsicsEstimate(camera_name=camera_name, image_size=tuple(image_size),
                              camera_matrix=camera_matrix, distortion=coefficients,
                              rms_px=float(rms), views_used=views_used)


def estimate_board_pose(camera_matrix: np.ndarray, distortion: np.ndarray,
                        object_points_mm: np.ndarray, image_points_px: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Board-to-camera pose of one view by planar PnP (IPPE), refined by Levenberg-Marquardt.

    Parameters
    ----------
    camera_matrix, distortion
        K ``(3, 3)`` px and ``(k1, k2, p1, p2, k3)``.
    object_points_mm
        Detected corners in the board frame, ``(corner, xyz)`` mm, z = 0; at least 4,
        non-collinear.
    image_points_px
        The same corners in the image, ``(corner, xy)`` px.

    Returns
    -------
    (rvec, tvec_mm, rms_px) or None
        Rotation vector ``(3,)`` rad, translation ``(3,)`` mm and RMS reprojection error px;
        None if the points are collinear, PnP fails, or the board lands behind the camera.
    """
    if not is_well_spread(object_points_mm):
        return None
    objects = np.asarray(object_points_mm, dtype=np.float64).reshape(-1, 1, 3)
    images = np.asarray(image_points_px, dtype=np.float64).reshape(-1, 1, 2)
    try:
        ok, rvec, tvec = cv2.solvePnP(objects, images, camera_matrix, distortion,
                                      flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(objects, images, camera_matrix, distortion, rvec, tvec)
    except cv2.error:
        return None
    rvec, tvec = np.ravel(rvec).astype(np.float64), np.ravel(tvec).astype(np.float64)
    if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec)) and tvec[2] > 0):
        return None
    projected, _ = cv2.projectPoints(objects, rvec, tvec, camera_matrix, distortion)
    rms = float(np.sqrt(np.mean(np.sum((projected - images) ** 2, axis=-1))))
    return rvec, tvec, rms


def initialise_cameras(camera_names: Sequence[str], image_sizes: Sequence[tuple[int, int]],
                       board_points_mm: np.ndarray, view_count: int,
                       observation_camera: np.ndarray, observation_view: np.ndarray,
                       observation_corner: np.ndarray, observation_uv_px: np.ndarray, *,
                       free_tangential: bool = False, free_k3: bool = False,
                       max_views: int = 40
                       ) -> tuple[tuple[IntrinsicsEstimate, ...], np.ndarray, np.ndarray]:
    """Per camera: initial intrinsics (:func:`estimate_intrinsics`) and a board pose per view.

    Parameters
    ----------
    camera_names, image_sizes
        One per camera.
    board_points_mm
        ``(corner, xyz)`` board frame, mm, z = 0.
    view_count
        Number of views.
    observation_camera, observation_view, observation_corner, observation_uv_px
        The detections to use, ``(observation,)`` int and ``(observation, xy)`` px.
    free_tangential, free_k3, max_views
        As :func:`estimate_intrinsics`.

    Returns
    -------
    estimates : tuple of IntrinsicsEstimate
        One per camera.
    board_rvecs, board_tvecs_mm : numpy.ndarray
        Board-to-camera pose ``(camera, view, xyz)`` rad / mm; NaN where PnP failed or
        reprojected worse than :data:`MAX_PNP_RMS_PX`.
    """
    count = len(camera_names)
    rvecs, tvecs = np.full((count, view_count, 3), np.nan), np.full((count, view_count, 3), np.nan)
    estimates = []
    for c, name in enumerate(camera_names):
        rows = np.flatnonzero(observation_camera == c)
        rows = rows[np.argsort(observation_view[rows], kind="stable")]
        views, starts = np.unique(observation_view[rows], return_index=True)
        groups = np.split(rows, starts[1:])
        objects = [board_points_mm[observation_corner[g]] for g in groups]
        images = [observation_uv_px[g] for g in groups]
        estimate = estimate_intrinsics(name, image_sizes[c], objects, images,
                                       free_tangential=free_tangential, free_k3=free_k3,
                                       max_views=max_views)
        estimates.append(estimate)
        for v, board, uv in zip(views, objects, images, strict=True):
            pose = estimate_board_pose(estimate.camera_matrix, estimate.distortion, board, uv)
            if pose is not None and pose[2] <= MAX_PNP_RMS_PX:
                rvecs[c, v], tvecs[c, v] = pose[0], pose[1]
    return tuple(estimates), rvecs, tvecs
