"""Synthetic images of a ChArUco board seen through a known camera, and random board poses.

Rendering is by inverse mapping: every image pixel is undistorted to a ray with the
camera's own model (:func:`recon.projection.undistort_points`), the ray is intersected with the
board plane, and the board's area-anti-aliased reflectance texture
(:meth:`recon.calibration.board.CharucoBoard.reflectance`) is sampled there. Each pixel
averages ``supersampling**2`` such samples spread evenly over its area (a box filter, as a
sensor pixel integrates light), then optional Gaussian blur and noise follow.

Conventions: image coordinates in px with the origin at the centre of the top-left pixel
(pixel ``(col, row)`` covers ``[col - 0.5, col + 0.5] x [row - 0.5, row + 0.5]``), so a board
corner rendered here is found by OpenCV exactly where :func:`recon.projection.project` puts it.
Board poses map the board frame (see :mod:`recon.calibration.board`) to the world frame:
``X_world = rotation @ X_board + translation_mm``, mm.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np
import numpy.typing as npt
from scipy.interpolate import RectBivariateSpline

from lab.errors import InputDataError
from recon.calibration.board import CharucoBoard
from recon.camera import Camera, CameraSet
from recon.projection import project, undistort_points
from recon.rotations import rotation_matrix_from_rvec

logger = logging.getLogger(__name__)

__all__ = ["BoardPose", "random_board_poses", "render_board_view"]

#: Spacing (px) of the grid on which pixels are undistorted exactly before bicubic spline
#: interpolation to every sample; the interpolation error is below 1e-5 px for real lenses.
_UNDISTORT_GRID_PX = 8
#: Points per call of :func:`recon.projection.undistort_points` (torch's intra-op threads make
#: much larger calls many times slower per point on a busy machine).
_UNDISTORT_CHUNK = 8192


class BoardPose(NamedTuple):
    """Pose of a board in the world: ``X_world = rotation @ X_board + translation_mm``."""

    rotation: np.ndarray  #: board-to-world rotation, shape (3, 3); columns are the board axes
    translation_mm: np.ndarray  #: world position of the board origin, shape (xyz,), mm

    def to_world(self, points_board_mm: npt.ArrayLike) -> np.ndarray:
        """Board-frame points (..., xyz) mm to world points (..., xyz) mm."""
        return np.asarray(points_board_mm, dtype=np.float64) @ self.rotation.T + self.translation_mm


def _pose_arrays(rotation: npt.ArrayLike, translation_mm: npt.ArrayLike
                 ) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation_mm, dtype=np.float64)
    if r.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(r))
                                                    and np.all(np.isfinite(t))):
        raise InputDataError("board pose: expected a finite (3, 3) board_to_world_rotation and a "
                             f"finite (3,) board_to_world_translation_mm, got shapes {r.shape} "
                             f"and {t.shape}")
    if np.abs(r.T @ r - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(r) - 1) > 1e-6:
        raise InputDataError("board pose: board_to_world_rotation must be a proper rotation "
                             f"matrix (orthonormal, det +1), got det {np.linalg.det(r):.6g}")
    return r, t


class _Undistorter:
    """Ideal normalised coordinates of arbitrary sample positions of one camera's image."""

    def __init__(self, camera: Camera) -> None:
        width, height = camera.image_size
        step = _UNDISTORT_GRID_PX
        self._camera = camera
        self._cols = np.arange(-2 * step, width + 2 * step, step, dtype=np.float64)
        self._rows = np.arange(-2 * step, height + 2 * step, step, dtype=np.float64)
        grid = np.stack(np.meshgrid(self._cols, self._rows), axis=-1)
        normalised = _undistort_chunked(grid, camera)
        self._splines: tuple[RectBivariateSpline, RectBivariateSpline] | None = None
        if np.all(np.isfinite(normalised)):
            self._splines = (RectBivariateSpline(self._rows, self._cols, normalised[..., 0]),
                             RectBivariateSpline(self._rows, self._cols, normalised[..., 1]))
        else:  # part of the image has no preimage (beyond the lens fold): solve every sample
            logger.debug("camera %r: exact undistortion of every sample (fold in view)",
                         camera.name)

    def __call__(self, cols: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Normalised (x, y) of the grid of image positions ``cols`` x ``rows`` (px, each
        within half a pixel of the image), shape (row, col, xy); NaN where the lens model
        has no preimage."""
        if self._splines is not None:
            return np.stack([spline(rows, cols) for spline in self._splines], axis=-1)
        return _undistort_chunked(np.stack(np.meshgrid(cols, rows), axis=-1), self._camera)


def _undistort_chunked(uv_px: np.ndarray, camera: Camera) -> np.ndarray:
    """:func:`recon.projection.undistort_points` of (..., xy) px in blocks of
    :data:`_UNDISTORT_CHUNK` points (large single calls can be much slower per point)."""
    flat = uv_px.reshape(-1, 2)
    parts = [undistort_points(flat[start:start + _UNDISTORT_CHUNK], camera)
             for start in range(0, len(flat), _UNDISTORT_CHUNK)]
    return np.concatenate(parts).reshape(uv_px.shape) if parts else np.zeros(uv_px.shape)


def render_board_view(board: CharucoBoard, camera: Camera,
                      board_to_world_rotation: npt.ArrayLike,
                      board_to_world_translation_mm: npt.ArrayLike, *,
                      pixels_per_mm: float = 10.0, margin_mm: float | None = None,
                      supersampling: int = 4, blur_sigma_px: float = 0.0, noise_sd: float = 0.0,
                      rng: np.random.Generator | None = None, background: float = 128.0,
                      black: float = 20.0, white: float = 235.0) -> np.ndarray:
    """Render the image a camera takes of a board, with the camera's distortion.

    Parameters
    ----------
    board
        The board.
    camera
        The camera (intrinsics, distortion, world-to-camera pose, image size).
    board_to_world_rotation, board_to_world_translation_mm
        Board pose, ``X_world = R X_board + t``: (3, 3) rotation and (xyz,) mm.
    pixels_per_mm
        Resolution of the board texture, px per mm; it should be several times finer than
        the board appears in the image (bilinear sampling of a finer texture).
    margin_mm
        White paper around the printed pattern, mm (default half a square).
    supersampling
        Samples per pixel along each image axis (>= 1), averaged (a box filter).
    blur_sigma_px
        Standard deviation of a Gaussian blur applied afterwards, px (0: none).
    noise_sd
        Standard deviation of additive Gaussian noise, grey levels (0: none).
    rng
        Random generator for the noise (default: a fresh unseeded one).
    background
        Grey level of pixels that do not see the board's printed side (off the board, behind
        the camera, the board's back, or beyond the lens model's field of view).
    black, white
        Grey levels of the printed black and of the white paper.

    Returns
    -------
    numpy.ndarray
        uint8, shape (row, col) = ``(height, width)`` of ``camera.image_size``.

    Raises
    ------
    InputDataError
        If the pose is not a finite rotation and translation, or a setting is out of range.
    """
    rotation, translation = _pose_arrays(board_to_world_rotation, board_to_world_translation_mm)
    if int(supersampling) != supersampling or supersampling < 1:
        raise InputDataError(f"supersampling must be an integer >= 1, got {supersampling}")
    if blur_sigma_px < 0 or noise_sd < 0:
        raise InputDataError(f"blur_sigma_px and noise_sd must be >= 0, got {blur_sigma_px} "
                             f"and {noise_sd}")
    margin = 0.5 * board.definition.square_mm if margin_mm is None else float(margin_mm)
    width, height = camera.image_size
    image = np.full((height, width), float(background), dtype=np.float64)
    # Board plane (x, y, 1) to camera frame: X_c = R_cam (R_b X_b + t_b) + t_cam.
    to_camera = camera.rotation @ rotation
    offset = camera.rotation @ translation + camera.translation_mm
    homography = np.column_stack([to_camera[:, 0], to_camera[:, 1], offset])
    camera_in_board = rotation.T @ (camera.centre_mm - translation)
    rows, cols = _board_region(board, camera, rotation, translation, margin)
    if camera_in_board[2] >= 0 or abs(np.linalg.det(homography)) < 1e-12 * np.abs(
            homography).max() ** 3 or rows.start == rows.stop or cols.start == cols.stop:
        logger.debug("camera %r sees the board's back or edge, or not at all: background only",
                     camera.name)
    else:
        inverse = np.linalg.inv(homography)
        texture = board.reflectance(pixels_per_mm, margin)
        board_w, board_h = board.size_mm
        undistorter = _Undistorter(camera)
        offsets = (np.arange(supersampling) + 0.5) / supersampling - 0.5
        total = np.zeros((rows.stop - rows.start, cols.stop - cols.start), dtype=np.float64)
        for row_offset in offsets:
            for col_offset in offsets:
                normalised = undistorter(np.arange(cols.start, cols.stop) + col_offset,
                                         np.arange(rows.start, rows.stop) + row_offset)
                q = (normalised[..., 0, None] * inverse[:, 0] + normalised[..., 1, None]
                     * inverse[:, 1] + inverse[:, 2])
                with np.errstate(invalid="ignore", divide="ignore"):
                    xy = q[..., :2] / q[..., 2:]
                    inside = ((q[..., 2] > 0) & (xy[..., 0] >= -margin)
                              & (xy[..., 0] <= board_w + margin) & (xy[..., 1] >= -margin)
                              & (xy[..., 1] <= board_h + margin))
                tex = np.where(inside[..., None], (xy + margin) * pixels_per_mm - 0.5, -10.0)
                sampled = cv2.remap(texture, tex[..., 0].astype(np.float32),
                                    tex[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REPLICATE)
                total += np.where(inside, black + (white - black) * sampled, background)
        image[rows, cols] = total / supersampling ** 2
    if blur_sigma_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
    if noise_sd > 0:
        image = image + (rng if rng is not None else np.random.default_rng()).normal(
            0.0, noise_sd, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def _board_region(board: CharucoBoard, camera: Camera, rotation: np.ndarray,
                  translation: np.ndarray, margin: float) -> tuple[slice, slice]:
    """Image rows and columns that can see the board (with its paper margin): the bounding
    box of its densely projected outline, or the whole image when part of the board plane
    lies behind the camera."""
    width, height = camera.image_size
    board_w, board_h = board.size_mm
    edge = np.linspace(0.0, 1.0, 65)
    x0, x1, y0, y1 = -margin, board_w + margin, -margin, board_h + margin
    outline = np.concatenate([
        np.column_stack([x0 + (x1 - x0) * edge, np.full_like(edge, y0)]),
        np.column_stack([x0 + (x1 - x0) * edge, np.full_like(edge, y1)]),
        np.column_stack([np.full_like(edge, x0), y0 + (y1 - y0) * edge]),
        np.column_stack([np.full_like(edge, x1), y0 + (y1 - y0) * edge])])
    world = np.column_stack([outline, np.zeros(len(outline))]) @ rotation.T + translation
    uv = project(world, camera)
    if not np.all(np.isfinite(uv)):
        return slice(0, height), slice(0, width)
    low = np.floor(uv.min(axis=0)).astype(np.int64) - 2
    high = np.ceil(uv.max(axis=0)).astype(np.int64) + 3
    cols = slice(int(np.clip(low[0], 0, width)), int(np.clip(high[0], 0, width)))
    rows = slice(int(np.clip(low[1], 0, height)), int(np.clip(high[1], 0, height)))
    return rows, cols


def _cameras(cameras: Camera | CameraSet | Sequence[Camera]) -> tuple[Camera, ...]:
    result = (cameras,) if isinstance(cameras, Camera) else tuple(cameras)
    if not result or not all(isinstance(camera, Camera) for camera in result):
        raise InputDataError("random_board_poses: expected a Camera, a CameraSet or a sequence "
                             "of Camera objects")
    return result


def _closest_point_to_axes(cameras: tuple[Camera, ...]) -> np.ndarray:
    """The point nearest (least squares) to every camera's optical axis, world mm."""
    normal = np.zeros((3, 3))
    rhs = np.zeros(3)
    for camera in cameras:
        axis = camera.optical_axis
        projector = np.eye(3) - np.outer(axis, axis)
        normal += projector
        rhs += projector @ camera.centre_mm
    if len(cameras) < 2 or np.linalg.cond(normal) > 1e8:
        raise InputDataError("random_board_poses: the cameras' optical axes do not meet near "
                             "one point (a single camera, or parallel axes); give centre_mm")
    return np.linalg.solve(normal, rhs)


def _perpendicular_basis(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([0.0, 0.0, 1.0]) if abs(direction[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    first = np.cross(direction, helper)
    first /= np.linalg.norm(first)
    return first, np.cross(direction, first)


def random_board_poses(board: CharucoBoard, cameras: Camera | CameraSet | Sequence[Camera],
                       count: int, *, seed: int = 0, centre_mm: npt.ArrayLike | None = None,
                       spread_mm: npt.ArrayLike | None = None, max_tilt_deg: float = 60.0,
                       max_roll_deg: float = 180.0) -> list[BoardPose]:
    """Varied, realistic poses of a board held in the arena, deterministic given ``seed``.

    Each pose puts the board centre at a uniform random point of the box
    ``centre_mm +- spread_mm`` and turns its printed side towards one randomly chosen
    camera, then tilts it away from that camera's line of sight by a uniform random angle up
    to ``max_tilt_deg`` (about a random axis) and rolls it about its normal by up to
    ``max_roll_deg``. Near the box edges the board is partly out of view of some cameras,
    and cameras far from the chosen one see it obliquely or from behind, as in real
    calibration videos.

    Parameters
    ----------
    board
        The board (its size sets the board-frame centre, ``(width/2, height/2, 0)``).
    cameras
        The rig: a camera, a camera set or a sequence of cameras.
    count
        Number of poses (>= 0).
    seed
        Seed of the random generator.
    centre_mm
        Centre of the box of board positions, world (xyz,) mm; by default the point nearest
        to all optical axes (needs at least two non-parallel cameras).
    spread_mm
        Half-widths of the box along world x, y, z, mm: one number or three; by default a
        quarter of the median camera distance from ``centre_mm`` horizontally and half
        that vertically.
    max_tilt_deg, max_roll_deg
        Largest tilt away from the facing direction and largest roll, degrees.

    Returns
    -------
    list of BoardPose
        ``count`` board-to-world poses.

    Raises
    ------
    InputDataError
        If the cameras are not cameras, ``count`` is negative, or the default centre is
        undefined.
    """
    rig = _cameras(cameras)
    if int(count) != count or count < 0:
        raise InputDataError(f"random_board_poses: count must be an integer >= 0, got {count}")
    centre = _closest_point_to_axes(rig) if centre_mm is None \
        else np.asarray(centre_mm, dtype=np.float64).reshape(3)
    distances = np.array([np.linalg.norm(camera.centre_mm - centre) for camera in rig])
    if spread_mm is None:
        horizontal = 0.25 * float(np.median(distances))
        spread = np.array([horizontal, horizontal, 0.5 * horizontal])
    else:
        spread = np.broadcast_to(np.asarray(spread_mm, dtype=np.float64), (3,)).copy()
    board_centre = np.array([board.size_mm[0] / 2, board.size_mm[1] / 2, 0.0])
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(int(count)):
        position = centre + rng.uniform(-1.0, 1.0, 3) * spread
        facing = rig[int(rng.integers(len(rig)))].centre_mm - position
        facing /= np.linalg.norm(facing)
        first, second = _perpendicular_basis(facing)
        azimuth = rng.uniform(0.0, 2 * np.pi)
        tilt_axis = np.cos(azimuth) * first + np.sin(azimuth) * second
        front = rotation_matrix_from_rvec(tilt_axis * np.radians(rng.uniform(0.0, max_tilt_deg))) @ facing
        z_axis = -front  # the printed side faces board -z (see recon.calibration.board)
        first, second = _perpendicular_basis(z_axis)
        roll = np.radians(rng.uniform(-max_roll_deg, max_roll_deg))
        x_axis = np.cos(roll) * first + np.sin(roll) * second
        rotation = np.column_stack([x_axis, np.cross(z_axis, x_axis), z_axis])
        poses.append(BoardPose(rotation, position - rotation @ board_centre))
    return poses
