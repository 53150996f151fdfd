"""Camera poses of a rig: initialisation through the camera graph, and the arena frame.

Frames and units
----------------
* A board pose seen by camera ``c`` in view ``v`` is board to camera:
  ``X_c = R_cv B + t_cv`` (rad as rotation vectors, mm).
* Camera poses are world to camera, ``X_c = R_c X + t_c`` (as :class:`recon.camera.Camera`);
  during initialisation and bundle adjustment the world is the reference camera's frame.
* The relative pose of camera ``j`` to camera ``i`` maps ``X_j = R_ij X_i + t_ij``; from one
  shared view ``R_ij = R_jv R_iv^T`` and ``t_ij = t_jv - R_ij t_iv``.
* The arena frame is mm with z up (cameras above the floor have positive z); an
  :class:`ArenaFrame` maps world points to it, ``X_a = R_a X + t_a``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from lab.errors import InputDataError
from recon.camera import Camera, CameraSet
from recon.projection import project
from recon.rotations import rotation_matrix_from_rvec, rvec_from_rotation_matrix

logger = logging.getLogger(__name__)

#: Relative rotations further than this from a pair's robust mean (rad), and further than
#: four times the pair's median deviation, are left out of the average.
MIN_ROTATION_INLIER_RAD = np.deg2rad(1.0)
#: Reprojection errors above this (px) count as this much when choosing a view's pose.
_TRUNCATE_PX = 10.0


def project_to_rotation(matrix: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius norm) to a ``(3, 3)`` matrix, by SVD."""
    u, _, vt = np.linalg.svd(matrix)
    correction = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    return u @ correction @ vt


def rotation_angle(rotations: np.ndarray) -> np.ndarray:
    """Angle (rad) of rotation matrices ``(..., 3, 3)`` -> ``(...)``."""
    cosine = (np.trace(rotations, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cosine, -1.0, 1.0))


@dataclass(frozen=True, eq=False)
class PairwisePoses:
    """Robust relative poses of every camera pair from their shared board views.

    Attributes
    ----------
    shared_views
        ``(camera, camera)`` int: views in which both cameras have a board pose.
    rotation
        ``(camera, camera, 3, 3)``: ``R_ij`` (NaN where the pair shares no view).
    translation_mm
        ``(camera, camera, xyz)`` mm: ``t_ij`` (NaN likewise).
    rotation_spread_rad, translation_spread_mm
        ``(camera, camera)``: median deviation of the single-view estimates from the average.
    """

    shared_views: np.ndarray
    rotation: np.ndarray
    translation_mm: np.ndarray
    rotation_spread_rad: np.ndarray
    translation_spread_mm: np.ndarray


def _average_relative_pose(rotation_i: np.ndarray, translation_i: np.ndarray,
                           rotation_j: np.ndarray, translation_j: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Robust ``R_ij, t_ij`` and spreads from per-view board poses ``(view, 3, 3)``, ``(view, 3)``."""
    candidates = rotation_j @ np.swapaxes(rotation_i, -1, -2)
    first = project_to_rotation(np.median(candidates, axis=0))
    deviation = rotation_angle(candidates @ first.T)
    keep = deviation <= max(4.0 * float(np.median(deviation)), MIN_ROTATION_INLIER_RAD)
    rotation = project_to_rotation(candidates[keep].mean(axis=0))
    translations = translation_j - np.einsum("ij,vj->vi", rotation, translation_i)
    translation = np.median(translations[keep], axis=0)
    rotation_spread = float(np.median(rotation_angle(candidates @ rotation.T)))
    translation_spread = float(np.median(np.linalg.norm(translations - translation, axis=1)))
    return rotation, translation, rotation_spread, translation_spread


def pairwise_poses(board_rvecs: np.ndarray, board_tvecs_mm: np.ndarray) -> PairwisePoses:
    """Relative camera poses from per-camera board poses of synchronised views.

    Parameters
    ----------
    board_rvecs, board_tvecs_mm
        Board-to-camera pose per camera and view, ``(camera, view, xyz)`` rad / mm; NaN where
        the camera has no pose for the view.

    Returns
    -------
    PairwisePoses
        For each pair, the chordal mean of the single-view relative rotations after leaving
        out those far from their median, and the component-wise median of the translations.
    """
    cameras, views = board_rvecs.shape[:2]
    posed = np.all(np.isfinite(board_rvecs), axis=2) & np.all(np.isfinite(board_tvecs_mm), axis=2)
    rotations = np.full((cameras, views, 3, 3), np.nan)
    rotations[posed] = rotation_matrix_from_rvec(board_rvecs[posed])
    shared = (posed[:, None, :] & posed[None, :, :]).sum(axis=2)
    rotation = np.full((cameras, cameras, 3, 3), np.nan)
    translation = np.full((cameras, cameras, 3), np.nan)
    rotation_spread = np.full((cameras, cameras), np.nan)
    translation_spread = np.full((cameras, cameras), np.nan)
    for i in range(cameras):
        rotation[i, i], translation[i, i] = np.eye(3), 0.0
        rotation_spread[i, i] = translation_spread[i, i] = 0.0
        for j in range(cameras):
            both = posed[i] & posed[j]
            if i == j or not both.any():
                continue
            rotation[i, j], translation[i, j], rotation_spread[i, j], translation_spread[i, j] = \
                _average_relative_pose(rotations[i, both], board_tvecs_mm[i, both],
                                       rotations[j, both], board_tvecs_mm[j, both])
    return PairwisePoses(shared, rotation, translation, rotation_spread, translation_spread)


def maximum_spanning_tree(shared_views: np.ndarray, root: int, min_shared_views: int = 1,
                          names: tuple[str, ...] | None = None) -> tuple[tuple[int, int], ...]:
    """Edges ``(parent, child)`` of a maximum spanning tree of the camera graph (Prim).

    Parameters
    ----------
    shared_views
        ``(camera, camera)`` edge weights (shared view counts); pairs below
        ``min_shared_views`` are not edges.
    root
        Where the tree starts; edges come in the order they were added, so every parent comes
        before its children.
    names
        Camera names for the error message (default: indices).

    Raises
    ------
    InputDataError
        If some camera cannot be reached from ``root``.
    """
    count = len(shared_views)
    weights = np.where(np.asarray(shared_views) >= min_shared_views, shared_views, 0)
    in_tree = np.zeros(count, dtype=bool)
    in_tree[root] = True
    edges: list[tuple[int, int]] = []
    while not in_tree.all():
        candidates = np.where(in_tree[:, None] & ~in_tree[None, :], weights, 0)
        parent, child = np.unravel_index(np.argmax(candidates), candidates.shape)
        if candidates[parent, child] <= 0:
            label = (lambda nodes: [names[i] for i in nodes]) if names else list
            raise InputDataError(
                f"cameras {label(np.flatnonzero(~in_tree).tolist())} share no board views with "
                f"a usable board pose (at least {min_shared_views}) with cameras "
                f"{label(np.flatnonzero(in_tree).tolist())}; record the board where both "
                f"groups see it at the same time")
        in_tree[child] = True
        edges.append((int(parent), int(child)))
    return tuple(edges)


def connected_groups(linked: np.ndarray) -> tuple[tuple[int, ...], ...]:
    """Connected components of a symmetric boolean adjacency matrix ``(node, node)``, each
    sorted, ordered by their first node."""
    unseen, groups = set(range(len(linked))), []
    while unseen:
        stack, members = [min(unseen)], set()
        while stack:
            node = stack.pop()
            if node not in members:
                members.add(node)
                stack.extend(int(j) for j in np.flatnonzero(linked[node]) if j not in members)
        unseen -= members
        groups.append(tuple(sorted(members)))
    return tuple(groups)


@dataclass(frozen=True, eq=False)
class CameraPosesInit:
    """Initial world-to-camera poses in the reference camera's frame.

    Attributes
    ----------
    reference
        Index of the reference camera (identity pose).
    rotation
        ``(camera, 3, 3)`` world-to-camera R.
    translation_mm
        ``(camera, xyz)`` mm.
    tree
        ``(parent, child)`` edges along which the poses were composed.
    pairwise
        The relative poses used.
    """

    reference: int
    rotation: np.ndarray
    translation_mm: np.ndarray
    tree: tuple[tuple[int, int], ...]
    pairwise: PairwisePoses


def initialise_camera_poses(board_rvecs: np.ndarray, board_tvecs_mm: np.ndarray, *,
                            reference: int | None = None, min_shared_views: int = 1,
                            names: tuple[str, ...] | None = None) -> CameraPosesInit:
    """Camera poses by composing pairwise relative poses along a maximum spanning tree.

    Parameters
    ----------
    board_rvecs, board_tvecs_mm
        Board-to-camera pose per camera and view, ``(camera, view, xyz)`` rad / mm, NaN = none.
    reference
        Camera whose frame becomes the world; default the best-connected camera (most views
        shared with the others).
    min_shared_views
        Pairs sharing fewer views are not edges of the camera graph.
    names
        Camera names for messages.

    Raises
    ------
    InputDataError
        If the camera graph is not connected.
    """
    pairwise = pairwise_poses(board_rvecs, board_tvecs_mm)
    shared = np.where(pairwise.shared_views >= min_shared_views, pairwise.shared_views, 0)
    np.fill_diagonal(shared, 0)
    if reference is None:
        reference = int(np.argmax(shared.sum(axis=1)))
    tree = maximum_spanning_tree(shared, reference, min_shared_views, names)
    count = len(shared)
    rotation = np.zeros((count, 3, 3))
    translation = np.zeros((count, 3))
    rotation[reference] = np.eye(3)
    for parent, child in tree:
        relative_r = pairwise.rotation[parent, child]
        relative_t = pairwise.translation_mm[parent, child]
        rotation[child] = relative_r @ rotation[parent]
        translation[child] = relative_r @ translation[parent] + relative_t
        logger.info("camera %s from camera %s: %d shared views, spread %.2f deg / %.1f mm",
                    names[child] if names else child, names[parent] if names else parent,
                    shared[parent, child],
                    np.rad2deg(pairwise.rotation_spread_rad[parent, child]),
                    pairwise.translation_spread_mm[parent, child])
    return CameraPosesInit(reference, rotation, translation, tree, pairwise)


def initialise_view_poses(cameras: CameraSet, board_points_mm: np.ndarray,
                          board_rvecs: np.ndarray, board_tvecs_mm: np.ndarray,
                          observation_camera: np.ndarray, observation_view: np.ndarray,
                          observation_corner: np.ndarray, observation_uv_px: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """One board-to-world pose per view, from the camera whose estimate reprojects best.

    Each camera with a board pose for a view proposes ``R = R_c^T R_cv``,
    ``t = R_c^T (t_cv - t_c)``; the proposal with the smallest mean squared reprojection error
    (truncated at 10 px) over all cameras that observed the view wins, which also discards
    the occasional flipped planar-PnP solution.

    Parameters
    ----------
    cameras
        Initial cameras in the world (reference) frame.
    board_points_mm
        ``(corner, xyz)`` board frame, mm.
    board_rvecs, board_tvecs_mm
        Board-to-camera poses ``(camera, view, xyz)``, NaN = none.
    observation_camera, observation_view, observation_corner, observation_uv_px
        The observed corners, ``(observation,)`` int and ``(observation, xy)`` px.

    Returns
    -------
    view_rvecs, view_tvecs_mm : numpy.ndarray
        ``(view, xyz)`` rad / mm; NaN for views no camera has a pose for.
    """
    count, views = board_rvecs.shape[:2]
    best_score = np.full(views, np.inf)
    view_rvecs = np.full((views, 3), np.nan)
    view_tvecs = np.full((views, 3), np.nan)
    points = board_points_mm[observation_corner]
    for c in range(count):
        posed = np.all(np.isfinite(board_rvecs[c]), axis=1) & \
            np.all(np.isfinite(board_tvecs_mm[c]), axis=1)
        if not posed.any():
            continue
        r_c, t_c = cameras.rotation[c], cameras.translation_mm[c]
        rotation = np.full((views, 3, 3), np.nan)
        rotation[posed] = r_c.T @ rotation_matrix_from_rvec(board_rvecs[c, posed])
        translation = (board_tvecs_mm[c] - t_c) @ r_c  # R_c^T (t_cv - t_c), row-wise
        world = np.einsum("oij,oj->oi", rotation[observation_view], points) \
            + translation[observation_view]
        keep = np.isfinite(world[:, 0])
        uv = project(world[keep], cameras)[np.arange(int(keep.sum())), observation_camera[keep]]
        error = np.minimum(np.sum((uv - observation_uv_px[keep]) ** 2, axis=1), _TRUNCATE_PX ** 2)
        error = np.where(np.isfinite(error), error, _TRUNCATE_PX ** 2)
        sums = np.bincount(observation_view[keep], error, minlength=views)
        counts = np.bincount(observation_view[keep], minlength=views)
        with np.errstate(invalid="ignore", divide="ignore"):
            score = np.where(posed & (counts > 0), sums / counts, np.inf)
        better = score < best_score
        best_score[better] = score[better]
        view_rvecs[better] = rvec_from_rotation_matrix(rotation[better])
        view_tvecs[better] = translation[better]
    return view_rvecs, view_tvecs


# --------------------------------------------------------------------------- arena frame


@dataclass(frozen=True, eq=False)
class ArenaFrame:
    """The arena frame (mm, z up) relative to a world frame: ``X_a = R X + t``.

    Build it with :func:`arena_frame_from_board_pose` or :func:`arena_frame_from_points`.

    Attributes
    ----------
    rotation
        World-to-arena rotation, ``(3, 3)``.
    translation_mm
        ``(xyz,)`` mm.
    """

    rotation: np.ndarray
    translation_mm: np.ndarray

    def points(self, points_mm: np.ndarray) -> np.ndarray:
        """World points ``(..., xyz)`` mm in the arena frame."""
        return np.asarray(points_mm) @ self.rotation.T + self.translation_mm

    def cameras(self, cameras: CameraSet) -> CameraSet:
        """The same cameras with their poses in the arena frame (intrinsics unchanged).

        ``X_c = R X + t = R R_a^T (X_a - t_a) + t``, so ``R' = R R_a^T`` and ``t' = t - R' t_a``.
        """
        moved = []
        for camera in cameras:
            rotation = camera.rotation @ self.rotation.T
            moved.append(Camera.create(
                camera.name, fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy,
                image_size=camera.image_size, distortion=camera.distortion,
                rotation=project_to_rotation(rotation),
                translation_mm=camera.translation_mm - rotation @ self.translation_mm))
        return CameraSet.create(moved)

    def poses(self, rvecs: np.ndarray, tvecs_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Board-to-world poses ``(n, xyz)`` rad / mm as board-to-arena poses (NaN stays NaN)."""
        rvecs, tvecs = np.asarray(rvecs, dtype=np.float64), np.asarray(tvecs_mm, dtype=np.float64)
        out_r, out_t = np.full_like(rvecs, np.nan), np.full_like(tvecs, np.nan)
        ok = np.all(np.isfinite(rvecs), axis=1) & np.all(np.isfinite(tvecs), axis=1)
        out_r[ok] = rvec_from_rotation_matrix(self.rotation @ rotation_matrix_from_rvec(rvecs[ok]))
        out_t[ok] = self.points(tvecs[ok])
        return out_r, out_t


def _frame_from_axes(origin: np.ndarray, x_axis: np.ndarray, z_axis: np.ndarray) -> ArenaFrame:
    z_axis = z_axis / np.linalg.norm(z_axis)
    x_axis = x_axis - z_axis * (x_axis @ z_axis)
    x_axis = x_axis / np.linalg.norm(x_axis)
    rotation = np.stack([x_axis, np.cross(z_axis, x_axis), z_axis])
    return ArenaFrame(rotation=rotation, translation_mm=-rotation @ origin)


def arena_frame_from_board_pose(board_rvec: np.ndarray, board_tvec_mm: np.ndarray,
                                camera_centres_mm: np.ndarray, *,
                                origin_board_mm: np.ndarray = (0.0, 0.0, 0.0),
                                floor_points_mm: np.ndarray | None = None) -> ArenaFrame:
    """Arena frame from a board lying on the floor.

    The arena origin is the board point ``origin_board_mm``; its x axis is the board's x axis;
    its z axis is the board's normal, signed so that the cameras that saw the board (which
    must look at its printed face) are above the floor (positive z); y completes a
    right-handed frame. (OpenCV's usual board frame has z pointing into the board, away from
    the cameras: then arena z = -board z and arena y = -board y.)

    Parameters
    ----------
    board_rvec, board_tvec_mm
        Board-to-world pose of the floor view, ``(xyz,)`` rad / mm.
    camera_centres_mm
        ``(camera, xyz)`` world centres of the cameras that saw the floor view.
    origin_board_mm
        Board-frame point (mm) that becomes the arena origin.
    floor_points_mm
        Optional world points on the floor, ``(point, xyz)`` mm (e.g. the corners of several
        board placements on the floor): the floor plane is then fitted to them (least squares),
        which pins the z axis down much better than one board pose; the origin is the board
        point projected onto that plane, the x axis the board's x axis projected into it.

    Raises
    ------
    InputDataError
        If the pose is not finite, the floor points do not span a plane, or the cameras lie
        in the floor plane on average.
    """
    rvec, tvec = np.asarray(board_rvec, dtype=np.float64), np.asarray(board_tvec_mm, dtype=float)
    if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        raise InputDataError("the floor board view has no solved pose; choose a view that the "
                             "calibration solved (a finite board pose)")
    rotation = rotation_matrix_from_rvec(rvec)
    origin = rotation @ np.asarray(origin_board_mm, dtype=np.float64) + tvec
    normal = rotation[:, 2]
    if floor_points_mm is not None:
        points = np.asarray(floor_points_mm, dtype=np.float64)
        points = points[np.all(np.isfinite(points), axis=1)]
        centroid = points.mean(axis=0) if len(points) else origin
        singular, axes = (np.linalg.svd(points - centroid)[1:] if len(points) >= 3
                          else (np.zeros(3), np.eye(3)))
        if len(points) < 3 or singular[1] <= 1e-6 * max(singular[0], 1e-300):
            raise InputDataError("the floor points do not span a plane; give board views "
                                 "that lie flat on the floor")
        fitted = axes[2] * np.sign(axes[2] @ normal)
        normal = fitted
        origin = origin - normal * ((origin - centroid) @ normal)
    height = float(np.mean((np.asarray(camera_centres_mm) - origin) @ normal))
    if abs(height) < 1e-6:
        raise InputDataError("the cameras lie in the plane of the floor board on average; the "
                             "floor view cannot tell up from down")
    return _frame_from_axes(origin, rotation[:, 0], normal * np.sign(height))


def arena_frame_from_floor_views(board_points_mm: np.ndarray, view_rvecs: np.ndarray,
                                 view_tvecs_mm: np.ndarray, camera_centres_mm: np.ndarray, *,
                                 origin_board_mm: np.ndarray = (0.0, 0.0, 0.0)) -> ArenaFrame:
    """Arena frame from one or more board views lying flat on the floor.

    The first view gives the origin and the x axis (:func:`arena_frame_from_board_pose`);
    with more views the floor plane is fitted to the corners of all of them.

    Parameters
    ----------
    board_points_mm
        ``(corner, xyz)`` board frame, mm.
    view_rvecs, view_tvecs_mm
        Board-to-world poses of the floor views, ``(view, xyz)`` rad / mm.
    camera_centres_mm, origin_board_mm
        As :func:`arena_frame_from_board_pose`.
    """
    rvecs = np.atleast_2d(np.asarray(view_rvecs, dtype=np.float64))
    tvecs = np.atleast_2d(np.asarray(view_tvecs_mm, dtype=np.float64))
    floor_points = None
    if len(rvecs) > 1:
        posed = np.all(np.isfinite(rvecs), axis=1) & np.all(np.isfinite(tvecs), axis=1)
        floor_points = (np.einsum("vij,kj->vki", rotation_matrix_from_rvec(rvecs[posed]),
                                  board_points_mm) + tvecs[posed][:, None, :]).reshape(-1, 3)
    return arena_frame_from_board_pose(rvecs[0], tvecs[0], camera_centres_mm,
                                       origin_board_mm=origin_board_mm,
                                       floor_points_mm=floor_points)


def arena_frame_from_points(origin_mm: np.ndarray, x_axis_point_mm: np.ndarray,
                            xy_plane_point_mm: np.ndarray,
                            camera_centres_mm: np.ndarray | None = None) -> ArenaFrame:
    """Arena frame from three marked floor points, world coordinates (mm).

    x points from ``origin_mm`` to ``x_axis_point_mm``; ``xy_plane_point_mm`` lies in the x-y
    plane on the +y side; z = x cross (point - origin), up.

    Parameters
    ----------
    origin_mm, x_axis_point_mm, xy_plane_point_mm
        ``(xyz,)`` mm, in the world frame of the calibration.
    camera_centres_mm
        If given, ``(camera, xyz)``: the cameras must come out above the floor on average.

    Raises
    ------
    InputDataError
        If the points are (nearly) coincident or collinear, or the cameras come out below.
    """
    origin, x_point, plane_point = (np.asarray(p, dtype=np.float64)
                                    for p in (origin_mm, x_axis_point_mm, xy_plane_point_mm))
    x_axis = x_point - origin
    in_plane = plane_point - origin
    normal = np.cross(x_axis, in_plane)
    scale = np.linalg.norm(x_axis) * np.linalg.norm(in_plane)
    if np.linalg.norm(x_axis) < 1e-6 or not np.linalg.norm(normal) > 1e-6 * max(scale, 1e-300):
        raise InputDataError("the three arena points must be distinct and not collinear "
                             f"(origin {origin.tolist()}, +x {x_point.tolist()}, x-y plane "
                             f"{plane_point.tolist()} mm)")
    frame = _frame_from_axes(origin, x_axis, normal)
    if camera_centres_mm is not None:
        height = float(np.mean(frame.points(np.asarray(camera_centres_mm))[:, 2]))
        if height <= 0:
            raise InputDataError(
                f"with these arena points the cameras are below the floor (mean z {height:.0f} "
                f"mm): the x-y plane point must lie on the +y side (counter-clockwise from +x "
                f"seen from above)")
    return frame
