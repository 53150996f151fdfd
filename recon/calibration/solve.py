"""Multi-camera ChArUco calibration: observations, pre-flight statistics, the whole solve.

Pipeline of :func:`calibrate` (pure algorithms on in-memory arrays):

1. :func:`preflight`: detections per camera, corners per detection, image coverage, views
   shared by camera pairs, connectivity; :meth:`PreflightReport.check` refuses hopeless input.
2. Per camera: ``cv2.calibrateCamera`` on its views (:mod:`recon.calibration.intrinsics`) and a
   board pose per view by planar PnP.
3. Camera poses through the camera graph (:mod:`recon.calibration.extrinsics`): robust pairwise
   relative poses from shared views, composed along a maximum spanning tree from the reference
   camera; one board pose per view.
4. Joint bundle adjustment with outlier rejection (:mod:`recon.calibration.bundle`).
5. Optionally the arena frame (:func:`arena_frame_for_floor_view`,
   :meth:`CalibrationResult.in_arena_frame`).

Frames and units: board corners in the board frame (mm, z = 0); image points px, origin at the
centre of the top-left pixel; solved cameras world-to-camera ``X_c = R X + t`` (mm) with the
world the reference camera's frame until the arena frame is applied (mm, z up); board poses
per view are board to world. Views are synchronised frames: view ``v`` of every camera is the
same instant.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from lab.errors import InputDataError, NumericalError
from recon.calibration.bundle import BundleOptions, bundle_adjust
from recon.calibration.extrinsics import (
    ArenaFrame,
    arena_frame_from_floor_views,
    connected_groups,
    initialise_camera_poses,
    initialise_view_poses,
)
from recon.calibration.intrinsics import IntrinsicsEstimate, initialise_cameras
from recon.camera import Camera, CameraSet

logger = logging.getLogger(__name__)

#: Detected corners may lie this far (px) outside the sensor's pixel-centre range.
_EDGE_TOLERANCE_PX = 1.0

Detection = tuple[npt.ArrayLike, npt.ArrayLike] | None


# --------------------------------------------------------------------------- observations


def _readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class BoardObservations:
    """Board corners detected by every camera in every synchronised view, as one flat table.

    Build it with :meth:`create` (ragged detections) or :meth:`from_dense`; every
    construction is validated and raises :class:`lab.errors.InputDataError` naming the camera,
    view and field. Observations are sorted by camera, view, corner.

    Attributes
    ----------
    camera_names
        ``(camera,)`` unique names.
    image_sizes
        Per camera ``(width, height)`` px.
    board_points_mm
        ``(corner, xyz)`` board frame, mm, z = 0, read-only.
    view_count
        Number of synchronised views (frames).
    camera, view, corner
        ``(observation,)`` int: who saw which board corner when.
    uv_px
        ``(observation, xy)`` px, origin at the centre of the top-left pixel.
    """

    camera_names: tuple[str, ...]
    image_sizes: tuple[tuple[int, int], ...]
    board_points_mm: np.ndarray
    view_count: int
    camera: np.ndarray
    view: np.ndarray
    corner: np.ndarray
    uv_px: np.ndarray

    def __post_init__(self) -> None:
        names = tuple(self.camera_names)
        if not names or any(not isinstance(n, str) or not n.strip() for n in names):
            raise InputDataError(f"board observations: 'camera_names' must be non-empty strings; "
                                 f"got {list(names)!r}")
        if len(set(names)) != len(names):
            raise InputDataError(f"board observations: camera names repeat: {list(names)}")
        sizes = tuple(tuple(int(v) for v in size) for size in self.image_sizes)
        if len(sizes) != len(names) or any(len(s) != 2 or min(s) <= 0 for s in sizes):
            raise InputDataError(f"board observations: 'image_sizes' must hold one positive "
                                 f"(width, height) per camera; got {list(self.image_sizes)}")
        board = np.array(self.board_points_mm, dtype=np.float64)
        if board.ndim != 2 or board.shape[1] != 3 or len(board) < 4 \
                or not np.all(np.isfinite(board)):
            raise InputDataError(f"board observations: 'board_points_mm' must be finite, shape "
                                 f"(corner, 3) with at least 4 corners; got shape {board.shape}")
        if np.any(np.abs(board[:, 2]) > 1e-9):
            raise InputDataError("board observations: 'board_points_mm' must be planar with z = 0 "
                                 "(the board frame)")
        if len(np.unique(board, axis=0)) != len(board):
            raise InputDataError("board observations: 'board_points_mm' has repeated corners")
        view_count = int(self.view_count)
        columns = [np.asarray(getattr(self, f)) for f in ("camera", "view", "corner")]
        if any(c.ndim != 1 or (c.size and not np.issubdtype(c.dtype, np.integer))
               for c in columns):
            raise InputDataError("board observations: 'camera', 'view', 'corner' must be 1-D "
                                 "integer arrays")
        camera, view, corner = (c.astype(np.intp) for c in columns)
        uv = np.array(self.uv_px, dtype=np.float64).reshape(-1, 2) if np.size(self.uv_px) \
            else np.zeros((0, 2))
        if not len(camera) == len(view) == len(corner) == len(uv):
            raise InputDataError("board observations: 'camera', 'view', 'corner' and 'uv_px' "
                                 "must have one row per observation")
        for label, index, bound in (("camera", camera, len(names)), ("view", view, view_count),
                                    ("corner", corner, len(board))):
            if index.size and (index.min() < 0 or index.max() >= bound):
                raise InputDataError(f"board observations: '{label}' indices must lie in "
                                     f"[0, {bound}); got {index.min()}..{index.max()}")
        if not np.all(np.isfinite(uv)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(uv), axis=1))[0])
            raise InputDataError(f"board observations: camera {names[camera[bad]]!r} view "
                                 f"{view[bad]}: corner {corner[bad]} has a non-finite position")
        limits = np.array(sizes, dtype=np.float64)[camera] - 0.5 + _EDGE_TOLERANCE_PX
        outside = np.any((uv < -0.5 - _EDGE_TOLERANCE_PX) | (uv > limits), axis=1)
        if outside.any():
            bad = int(np.flatnonzero(outside)[0])
            raise InputDataError(
                f"board observations: camera {names[camera[bad]]!r} view {view[bad]}: corner "
                f"{corner[bad]} at {uv[bad].tolist()} px lies outside the "
                f"{sizes[camera[bad]][0]}x{sizes[camera[bad]][1]} image")
        order = np.lexsort((corner, view, camera))
        camera, view, corner, uv = camera[order], view[order], corner[order], uv[order]
        repeated = (np.diff(camera) == 0) & (np.diff(view) == 0) & (np.diff(corner) == 0)
        if repeated.any():
            bad = int(np.flatnonzero(repeated)[0])
            raise InputDataError(f"board observations: camera {names[camera[bad]]!r} view "
                                 f"{view[bad]}: corner id {corner[bad]} is detected twice")
        for name, value in (("camera_names", names), ("image_sizes", sizes),
                            ("board_points_mm", _readonly(board)), ("view_count", view_count),
                            ("camera", _readonly(camera)), ("view", _readonly(view)),
                            ("corner", _readonly(corner)), ("uv_px", _readonly(uv))):
            object.__setattr__(self, name, value)

    @classmethod
    def create(cls, camera_names: Sequence[str], image_sizes: Sequence[tuple[int, int]],
               board_points_mm: npt.ArrayLike,
               detections: Sequence[Sequence[Detection]]) -> BoardObservations:
        """Build validated observations from ragged per-camera, per-view detections.

        Parameters
        ----------
        camera_names, image_sizes
            One name and ``(width, height)`` px per camera.
        board_points_mm
            ``(corner, xyz)`` board frame, mm, z = 0; a corner id indexes this array.
        detections
            ``detections[camera][view]`` is None (board not found) or ``(ids, uv_px)`` with
            ids ``(k,)`` int and uv ``(k, xy)`` px. Every camera has the same number of views.

        Raises
        ------
        InputDataError
            On wrong shapes, counts, ids, repeated ids, or points outside the image.
        """
        if len(detections) != len(camera_names):
            raise InputDataError(f"board observations: got detections for {len(detections)} "
                                 f"cameras but {len(camera_names)} camera names")
        view_counts = {len(per_view) for per_view in detections}
        if len(view_counts) > 1:
            raise InputDataError(
                "board observations: every camera needs the same number of synchronised views; "
                f"got {dict(zip(camera_names, map(len, detections), strict=True))}")
        rows: list[tuple[np.ndarray, ...]] = []
        for c, per_view in enumerate(detections):
            for v, detection in enumerate(per_view):
                if detection is None:
                    continue
                ids = np.asarray(detection[0])
                uv = np.asarray(detection[1], dtype=np.float64)
                if ids.ndim != 1 or uv.shape != (len(ids), 2) or \
                        (ids.size and not np.issubdtype(ids.dtype, np.integer)):
                    raise InputDataError(
                        f"board observations: camera {camera_names[c]!r} view {v}: ids must be "
                        f"(k,) integers and uv (k, 2) px; got shapes {ids.shape} and {uv.shape}")
                rows.append((np.full(len(ids), c), np.full(len(ids), v), ids.astype(np.intp), uv))
        columns = [np.concatenate([r[i] for r in rows]) if rows else np.zeros(0, np.intp)
                   for i in range(3)]
        uv_all = np.concatenate([r[3] for r in rows]) if rows else np.zeros((0, 2))
        return cls(camera_names=tuple(camera_names), image_sizes=tuple(image_sizes),
                   board_points_mm=board_points_mm,  # type: ignore[arg-type]
                   view_count=view_counts.pop() if view_counts else 0,
                   camera=columns[0], view=columns[1], corner=columns[2], uv_px=uv_all)

    @classmethod
    def from_dense(cls, camera_names: Sequence[str], image_sizes: Sequence[tuple[int, int]],
                   board_points_mm: npt.ArrayLike, uv_px: npt.ArrayLike) -> BoardObservations:
        """Build observations from ``uv_px`` of shape ``(camera, view, corner, xy)``, NaN = missing."""
        uv = np.asarray(uv_px, dtype=np.float64)
        if uv.ndim != 4 or uv.shape[3] != 2:
            raise InputDataError(f"board observations: dense uv_px must have shape (camera, "
                                 f"view, corner, 2); got {uv.shape}")
        seen = np.all(np.isfinite(uv), axis=3)
        camera, view, corner = np.nonzero(seen)
        return cls(camera_names=tuple(camera_names), image_sizes=tuple(image_sizes),
                   board_points_mm=board_points_mm,  # type: ignore[arg-type]
                   view_count=uv.shape[1], camera=camera, view=view, corner=corner,
                   uv_px=uv[seen])

    @property
    def camera_count(self) -> int:
        """Number of cameras."""
        return len(self.camera_names)

    def corner_counts(self) -> np.ndarray:
        """Detected corners per camera and view, ``(camera, view)`` int (0 = not seen)."""
        counts = np.zeros((self.camera_count, self.view_count), dtype=np.int64)
        np.add.at(counts, (self.camera, self.view), 1)
        return counts

    def detection(self, camera: int | str, view: int) -> tuple[np.ndarray, np.ndarray]:
        """Corner ids ``(k,)`` and positions ``(k, xy)`` px of one camera in one view."""
        c = self.camera_names.index(camera) if isinstance(camera, str) else int(camera)
        rows = (self.camera == c) & (self.view == view)
        return self.corner[rows], self.uv_px[rows]


# --------------------------------------------------------------------------- pre-flight


@dataclass(frozen=True, eq=False)
class PreflightReport:
    """What the detections allow, before any solving (from :func:`preflight`).

    Attributes
    ----------
    camera_names, image_sizes
        As the observations.
    min_corners, min_detections, min_shared_views
        Thresholds used: a detection is usable with ``>= min_corners`` corners; a camera needs
        ``>= min_detections`` usable detections; two cameras are linked when they share
        ``>= min_shared_views`` views usable in both.
    corner_counts
        ``(camera, view)`` detected corners (0 = not seen).
    usable
        ``(camera, view)`` bool, ``corner_counts >= min_corners``.
    detections_per_camera
        ``(camera,)`` usable detections.
    coverage_histogram
        ``(camera, row, col)`` corners of usable detections per image cell (a regular grid
        over ``[-0.5, width - 0.5] x [-0.5, height - 0.5]`` px; row 0 at the image top).
    coverage_fraction
        ``(camera,)`` fraction of cells holding at least one corner.
    shared_views
        ``(camera, camera)`` views usable in both cameras (diagonal: ``detections_per_camera``).
    groups
        Connected groups of camera names (one group when the rig is connected).
    """

    camera_names: tuple[str, ...]
    image_sizes: tuple[tuple[int, int], ...]
    min_corners: int
    min_detections: int
    min_shared_views: int
    corner_counts: np.ndarray
    usable: np.ndarray
    detections_per_camera: np.ndarray
    coverage_histogram: np.ndarray
    coverage_fraction: np.ndarray
    shared_views: np.ndarray
    groups: tuple[tuple[str, ...], ...] = field(default=())

    def corners_per_detection(self, camera: int | str) -> np.ndarray:
        """Corner counts of one camera's usable detections, ``(detection,)`` int."""
        c = self.camera_names.index(camera) if isinstance(camera, str) else int(camera)
        return self.corner_counts[c][self.usable[c]]

    def cell_edges_px(self, camera: int | str) -> tuple[np.ndarray, np.ndarray]:
        """Column and row cell edges of the coverage grid, ``(col + 1,)`` and ``(row + 1,)`` px."""
        c = self.camera_names.index(camera) if isinstance(camera, str) else int(camera)
        width, height = self.image_sizes[c]
        rows, cols = self.coverage_histogram.shape[1:]
        return (np.linspace(-0.5, width - 0.5, cols + 1), np.linspace(-0.5, height - 0.5, rows + 1))

    def problems(self) -> list[str]:
        """Why the detections cannot calibrate the rig, one sentence each (empty if they can)."""
        found = []
        if len(self.camera_names) < 2:
            found.append(f"multi-camera calibration needs at least 2 cameras; got "
                         f"{len(self.camera_names)} ({list(self.camera_names)}); for one camera's "
                         f"intrinsics use recon.calibration.intrinsics.estimate_intrinsics")
        for c, name in enumerate(self.camera_names):
            if self.detections_per_camera[c] < self.min_detections:
                found.append(
                    f"camera {name!r} has {self.detections_per_camera[c]} board detections with "
                    f">= {self.min_corners} corners; at least {self.min_detections} are needed: "
                    f"record more views of the board in front of camera {name!r}, tilted in "
                    f"different directions and covering the whole image (corners so far in "
                    f"{100 * self.coverage_fraction[c]:.0f} % of the image cells)")
        if len(self.groups) > 1:
            listed = " and ".join(str(list(group)) for group in self.groups)
            found.append(
                f"the cameras form {len(self.groups)} groups that share no board views (at least "
                f"{self.min_shared_views} views with >= {self.min_corners} corners in both "
                f"cameras link a pair): {listed}; record the board where cameras of different "
                f"groups see it at the same time")
        return found

    def check(self) -> None:
        """Raise :class:`lab.errors.InputDataError` listing every problem, if there are any."""
        found = self.problems()
        if found:
            raise InputDataError("cannot calibrate: " + "; ".join(found))


def preflight(observations: BoardObservations, *, min_corners: int = 6,
              min_detections: int = 10, min_shared_views: int = 3,
              coverage_grid: tuple[int, int] = (8, 10)) -> PreflightReport:
    """Statistics of the detections that decide whether a calibration can work.

    Parameters
    ----------
    observations
        The detections.
    min_corners, min_detections, min_shared_views
        Thresholds, as the attributes of :class:`PreflightReport`.
    coverage_grid
        ``(rows, cols)`` of the image-coverage histogram.

    Returns
    -------
    PreflightReport
    """
    if min(min_corners, min_detections, min_shared_views, *coverage_grid) < 1:
        raise InputDataError("preflight thresholds and coverage_grid must be positive integers")
    counts = observations.corner_counts()
    usable = counts >= min_corners
    rows, cols = coverage_grid
    histogram = np.zeros((observations.camera_count, rows, cols), dtype=np.int64)
    keep = usable[observations.camera, observations.view]
    sizes = np.array(observations.image_sizes, dtype=np.float64)[observations.camera[keep]]
    uv = observations.uv_px[keep]
    col = np.clip(((uv[:, 0] + 0.5) / sizes[:, 0] * cols).astype(int), 0, cols - 1)
    row = np.clip(((uv[:, 1] + 0.5) / sizes[:, 1] * rows).astype(int), 0, rows - 1)
    np.add.at(histogram, (observations.camera[keep], row, col), 1)
    shared = usable.astype(np.int64) @ usable.T.astype(np.int64)
    linked = shared >= min_shared_views
    np.fill_diagonal(linked, False)
    report = PreflightReport(
        camera_names=observations.camera_names, image_sizes=observations.image_sizes,
        min_corners=min_corners, min_detections=min_detections,
        min_shared_views=min_shared_views, corner_counts=counts, usable=usable,
        detections_per_camera=usable.sum(axis=1), coverage_histogram=histogram,
        coverage_fraction=(histogram > 0).mean(axis=(1, 2)), shared_views=shared,
        groups=tuple(tuple(observations.camera_names[i] for i in group)
                     for group in connected_groups(linked)))
    for name, detections, coverage in zip(report.camera_names, report.detections_per_camera,
                                          report.coverage_fraction, strict=True):
        logger.info("camera %r: %d usable detections, %.0f %% of the image covered", name,
                    detections, 100 * coverage)
    return report


# --------------------------------------------------------------------------- result


@dataclass(frozen=True, eq=False)
class ReprojectionStats:
    """Reprojection errors (Euclidean, px) of the inlier corners, grouped along one axis.

    Attributes
    ----------
    count
        ``(group,)`` inlier corners.
    mean_px, median_px, rms_px
        ``(group,)`` px; NaN for groups without inliers.
    """

    count: np.ndarray
    mean_px: np.ndarray
    median_px: np.ndarray
    rms_px: np.ndarray

    @classmethod
    def of(cls, errors_px: np.ndarray, group: np.ndarray, groups: int) -> ReprojectionStats:
        """Statistics of ``errors_px`` ``(n,)`` by ``group`` ``(n,)`` int in ``[0, groups)``."""
        count = np.bincount(group, minlength=groups)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.bincount(group, errors_px, minlength=groups) / count
            rms = np.sqrt(np.bincount(group, errors_px ** 2, minlength=groups) / count)
        order = np.lexsort((errors_px, group))
        sorted_errors, starts = errors_px[order], np.concatenate([[0], np.cumsum(count)])
        median = np.array([np.median(sorted_errors[starts[g]:starts[g + 1]]) if count[g]
                           else np.nan for g in range(groups)])
        return cls(count=count, mean_px=mean, median_px=median, rms_px=rms)


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """A solved rig (from :func:`calibrate`).

    Attributes
    ----------
    cameras
        The calibrated cameras; world frame named by ``frame``.
    frame
        ``"reference"`` (the reference camera's frame) or ``"arena"`` (mm, z up).
    reference_camera
        Name of the gauge camera of the bundle adjustment.
    view_rvecs, view_tvecs_mm
        Board-to-world pose per view, ``(view, xyz)`` rad / mm; NaN where unsolved.
    observations
        The input.
    residuals_px
        ``(observation, xy)`` projected minus observed, px (rejected outliers included);
        NaN for observations not considered or in views without a solved pose.
    inlier
        ``(observation,)`` bool: used in the final solve.
    considered
        ``(observation,)`` bool: from a usable detection (so inlier or rejected outlier).
    per_camera, per_view
        :class:`ReprojectionStats` along ``camera`` / ``view``.
    rms_px, mean_px, median_px
        Over all inliers, px.
    used_corners, rejected_corners
        ``(camera,)`` int: inliers, and considered observations rejected as outliers.
    intrinsics_init
        The per-camera initial intrinsics.
    status, message, nfev, njev, rounds
        Bundle-adjustment solver report (see :class:`recon.calibration.bundle.BundleResult`).
    bundle_wall_s, total_wall_s
        Wall time of the bundle adjustment and of the whole solve, s.
    """

    cameras: CameraSet
    frame: str
    reference_camera: str
    view_rvecs: np.ndarray
    view_tvecs_mm: np.ndarray
    observations: BoardObservations
    residuals_px: np.ndarray
    inlier: np.ndarray
    considered: np.ndarray
    per_camera: ReprojectionStats
    per_view: ReprojectionStats
    rms_px: float
    mean_px: float
    median_px: float
    used_corners: np.ndarray
    rejected_corners: np.ndarray
    intrinsics_init: tuple[IntrinsicsEstimate, ...]
    status: int
    message: str
    nfev: int
    njev: int
    rounds: int
    bundle_wall_s: float
    total_wall_s: float

    def in_arena_frame(self, arena: ArenaFrame) -> CalibrationResult:
        """The same result with cameras and board poses in the arena frame."""
        rvecs, tvecs = arena.poses(self.view_rvecs, self.view_tvecs_mm)
        return dataclasses.replace(self, cameras=arena.cameras(self.cameras), frame="arena",
                                   view_rvecs=rvecs, view_tvecs_mm=tvecs)


def arena_frame_for_floor_view(result: CalibrationResult, view: int, *,
                               origin_board_mm: npt.ArrayLike = (0.0, 0.0, 0.0),
                               more_floor_views: Sequence[int] = ()) -> ArenaFrame:
    """The arena frame of a board view lying on the floor (z up towards the cameras seeing it).

    Parameters
    ----------
    result
        A solved calibration (any frame; the arena frame is relative to ``result``'s frame).
    view
        Index of the view in which the board lies flat on the arena floor; it gives the origin
        and the x axis.
    origin_board_mm
        Board-frame point (mm) that becomes the arena origin.
    more_floor_views
        Other views with the board flat on the floor: with them the floor plane is fitted to
        the corners of all these views (one board pose tilts by about 0.1-0.2 degrees, which
        moves cameras 1.5 m away by several mm).

    Raises
    ------
    InputDataError
        If a view does not exist, has no solved pose or no inlier corners.
    """
    views = [int(view), *(int(v) for v in more_floor_views)]
    observations = result.observations
    for v in views:
        if not 0 <= v < observations.view_count:
            raise InputDataError(f"floor view {v} does not exist (views 0.."
                                 f"{observations.view_count - 1})")
    seen = np.unique(observations.camera[result.inlier & (observations.view == view)])
    if not seen.size:
        raise InputDataError(f"floor view {view}: no camera has inlier corners in it; choose a "
                             f"view where the board on the floor was detected")
    return arena_frame_from_floor_views(
        observations.board_points_mm, result.view_rvecs[views], result.view_tvecs_mm[views],
        result.cameras.centres_mm[seen], origin_board_mm=np.asarray(origin_board_mm, dtype=float))


# --------------------------------------------------------------------------- the solve


@dataclass(frozen=True, eq=False)
class CalibrationOptions:
    """Settings of :func:`calibrate`.

    Attributes
    ----------
    min_corners, min_detections, min_shared_views, coverage_grid
        Pre-flight thresholds (:func:`preflight`); detections with fewer than ``min_corners``
        corners are not used at all.
    reference_camera
        Name of the gauge camera; default the best-connected one.
    max_intrinsic_views
        Views per camera given to ``cv2.calibrateCamera`` for the initial intrinsics.
    bundle
        Bundle-adjustment settings; its ``free_tangential`` / ``free_k3`` also apply to the
        initial intrinsics.
    max_rms_px
        A final inlier RMS reprojection error above this is refused (NumericalError).
    max_rejected_fraction
        Rejecting more than this fraction of the considered corners is refused.
    """

    min_corners: int = 6
    min_detections: int = 10
    min_shared_views: int = 3
    coverage_grid: tuple[int, int] = (8, 10)
    reference_camera: str | None = None
    max_intrinsic_views: int = 40
    bundle: BundleOptions = field(default_factory=BundleOptions)
    max_rms_px: float = 2.0
    max_rejected_fraction: float = 0.2

    def __post_init__(self) -> None:
        if min(self.min_corners, self.min_detections, self.min_shared_views,
               self.max_intrinsic_views) < 1 or self.min_corners < 4:
            raise InputDataError("calibration options: min_corners must be >= 4 and "
                                 "min_detections, min_shared_views, max_intrinsic_views >= 1")
        if not (self.max_rms_px > 0 and 0 <= self.max_rejected_fraction <= 1):
            raise InputDataError("calibration options: max_rms_px must be positive and "
                                 "max_rejected_fraction in [0, 1]")


def calibrate(observations: BoardObservations,
              options: CalibrationOptions | None = None) -> CalibrationResult:
    """Calibrate a multi-camera rig from synchronised board detections.

    Parameters
    ----------
    observations
        Detected board corners of every camera in every view.
    options
        :class:`CalibrationOptions`; the defaults if None.

    Returns
    -------
    CalibrationResult
        Cameras in the reference camera's frame (apply :func:`arena_frame_for_floor_view` and
        :meth:`CalibrationResult.in_arena_frame` for the arena frame).

    Raises
    ------
    InputDataError
        If the pre-flight check fails (too few detections, disconnected cameras, one camera).
    NumericalError
        If the bundle adjustment does not converge, its RMS exceeds ``max_rms_px``, or it
        rejects more than ``max_rejected_fraction`` of the corners.
    """
    options = options or CalibrationOptions()
    start = time.perf_counter()
    report = preflight(observations, min_corners=options.min_corners,
                       min_detections=options.min_detections,
                       min_shared_views=options.min_shared_views,
                       coverage_grid=options.coverage_grid)
    report.check()
    names = observations.camera_names
    reference = None
    if options.reference_camera is not None:
        if options.reference_camera not in names:
            raise InputDataError(f"reference camera {options.reference_camera!r} is not one of "
                                 f"{list(names)}")
        reference = names.index(options.reference_camera)
    considered = report.usable[observations.camera, observations.view]
    obs = (observations.camera[considered], observations.view[considered],
           observations.corner[considered], observations.uv_px[considered])
    estimates, board_rvecs, board_tvecs = initialise_cameras(
        names, observations.image_sizes, observations.board_points_mm, observations.view_count,
        *obs, free_tangential=options.bundle.free_tangential, free_k3=options.bundle.free_k3,
        max_views=options.max_intrinsic_views)
    poses = initialise_camera_poses(board_rvecs, board_tvecs, reference=reference,
                                    min_shared_views=options.min_shared_views, names=names)
    initial = CameraSet.create(
        Camera.create(names[c], fx=estimate.camera_matrix[0, 0], fy=estimate.camera_matrix[1, 1],
                      cx=estimate.camera_matrix[0, 2], cy=estimate.camera_matrix[1, 2],
                      image_size=observations.image_sizes[c], distortion=estimate.distortion,
                      rotation=poses.rotation[c], translation_mm=poses.translation_mm[c])
        for c, estimate in enumerate(estimates))
    view_rvecs, view_tvecs = initialise_view_poses(initial, observations.board_points_mm,
                                                   board_rvecs, board_tvecs, *obs)
    bundle = bundle_adjust(initial, poses.reference, observations.board_points_mm,
                           view_rvecs, view_tvecs, *obs, options=options.bundle)
    residuals = np.full_like(observations.uv_px, np.nan)
    residuals[considered] = bundle.residuals_px
    inlier = np.zeros(len(considered), dtype=bool)
    inlier[considered] = bundle.inlier
    errors = np.linalg.norm(residuals[inlier], axis=1)
    count = observations.camera_count
    used = np.bincount(observations.camera[inlier], minlength=count)
    rejected = np.bincount(observations.camera[considered & ~inlier], minlength=count)
    rms = float(np.sqrt(np.mean(errors ** 2)))
    result = CalibrationResult(
        cameras=bundle.cameras, frame="reference", reference_camera=names[poses.reference],
        view_rvecs=bundle.view_rvecs, view_tvecs_mm=bundle.view_tvecs_mm,
        observations=observations, residuals_px=residuals, inlier=inlier, considered=considered,
        per_camera=ReprojectionStats.of(errors, observations.camera[inlier], count),
        per_view=ReprojectionStats.of(errors, observations.view[inlier], observations.view_count),
        rms_px=rms, mean_px=float(np.mean(errors)), median_px=float(np.median(errors)),
        used_corners=used, rejected_corners=rejected, intrinsics_init=estimates,
        status=bundle.status, message=bundle.message, nfev=bundle.nfev, njev=bundle.njev,
        rounds=bundle.rounds, bundle_wall_s=bundle.wall_s,
        total_wall_s=time.perf_counter() - start)
    _refuse_if_untrustworthy(result, options)
    logger.info("calibration: RMS %.3f px, median %.3f px over %d corners (%d rejected), "
                "%d evaluations in %d rounds, %.1f s", rms, result.median_px, int(used.sum()),
                int(rejected.sum()), bundle.nfev, bundle.rounds, result.total_wall_s)
    return result


def _refuse_if_untrustworthy(result: CalibrationResult, options: CalibrationOptions) -> None:
    if not np.isfinite(result.rms_px) or result.rms_px > options.max_rms_px:
        worst = result.observations.camera_names[int(np.nanargmax(result.per_camera.rms_px))]
        raise NumericalError(
            f"calibration refused: final RMS reprojection error {result.rms_px:.2f} px exceeds "
            f"max_rms_px={options.max_rms_px} (worst camera {worst!r}, "
            f"{np.nanmax(result.per_camera.rms_px):.2f} px); check the board geometry (square "
            f"size), that the cameras are synchronised, and the detections of {worst!r}")
    considered = int(result.considered.sum())
    rejected = int(result.rejected_corners.sum())
    if considered and rejected > options.max_rejected_fraction * considered:
        raise NumericalError(
            f"calibration refused: {rejected} of {considered} corners "
            f"({100 * rejected / considered:.0f} %) were rejected as outliers (more than "
            f"max_rejected_fraction={options.max_rejected_fraction}); the detections or the "
            f"synchronisation are unreliable")
