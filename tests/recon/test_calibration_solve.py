"""Tests of the multi-camera calibration solver (recon.calibration.solve, intrinsics,
extrinsics, bundle) on a synthetic four-camera rig with known answers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lab.errors import InputDataError, NumericalError
from recon.calibration.bundle import BundleOptions, BundleProblem, left_jacobian
from recon.calibration.extrinsics import (
    ArenaFrame,
    arena_frame_from_board_pose,
    arena_frame_from_points,
)
from recon.calibration.solve import (
    BoardObservations,
    CalibrationOptions,
    CalibrationResult,
    arena_frame_for_floor_view,
    calibrate,
    preflight,
)
from recon.camera import CameraSet, look_at
from recon.projection import project
from recon.rotations import rotation_matrix_from_rvec, rvec_from_rotation_matrix

IMAGE_SIZE = (1280, 1024)
DISTORTION = (-0.2, 0.1, 0.0, 0.0, 0.0)
SQUARE_MM = 40.0
NOISE_PX = 0.3  # per image axis
#: Board frame as OpenCV draws it: x, y along the printed grid, z into the board, so a board
#: lying face up on the floor has board z = -world z (and board y = -world y).
FACE_UP = np.diag([1.0, -1.0, -1.0])
#: Board origins of the views in which the board lies flat on the floor (view 0 first).
FLOOR_ORIGINS_MM = ((-100.0, 80.0), (150.0, 300.0), (-450.0, -200.0), (300.0, -350.0))


def board_points(squares_x: int = 7, squares_y: int = 5, square_mm: float = SQUARE_MM
                 ) -> np.ndarray:
    """Inner chessboard corners of a squares_x x squares_y board, board frame, (corner, 3) mm."""
    i, j = np.meshgrid(np.arange(1, squares_x), np.arange(1, squares_y), indexing="xy")
    return np.stack([i.ravel() * square_mm, j.ravel() * square_mm, np.zeros(i.size)], axis=1)


def make_rig(count: int = 4) -> CameraSet:
    """Cameras above the corners of the arena, 1.25 m high, like the paper's four-camera rig;
    each with slightly different intrinsics."""
    corners = ((1, 1), (-1, 1), (-1, -1), (1, -1))[:count]
    return CameraSet.create(
        look_at(f"cam{i}", (sx * 800.0, sy * 560.0, 1250.0), (sx * 100.0, sy * 70.0, 0.0),
                focal_px=(1300.0 + 10 * i, 1302.0 + 10 * i), image_size=IMAGE_SIZE,
                distortion=DISTORTION, principal_point_px=(639.5 + 6 * i, 511.5 - 5 * i))
        for i, (sx, sy) in enumerate(corners))


def random_board_poses(rng: np.random.Generator, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Board-to-world poses: face up, tilted up to 50 degrees, any yaw, over and beyond the
    arena (some boards leave the images)."""
    poses = []
    centre_in_board = board_points().mean(axis=0)
    for _ in range(count):
        axis = np.array([*rng.normal(size=2), 0.0])
        tilt = rotation_matrix_from_rvec(axis / np.linalg.norm(axis)
                                         * rng.uniform(0, np.deg2rad(50)))
        yaw = rotation_matrix_from_rvec(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]))
        rotation = tilt @ yaw @ FACE_UP
        centre = rng.uniform((-600, -500, 0), (600, 500, 400))
        poses.append((rotation, centre - rotation @ centre_in_board))
    return poses


def floor_poses() -> list[tuple[np.ndarray, np.ndarray]]:
    yaws = (0.0, 0.7, -1.2, 2.5)
    return [(rotation_matrix_from_rvec(np.array([0.0, 0.0, yaw])) @ FACE_UP,
             np.array([x, y, 0.0])) for (x, y), yaw in zip(FLOOR_ORIGINS_MM, yaws, strict=True)]


@dataclasses.dataclass
class Synthetic:
    cameras: CameraSet
    poses: list[tuple[np.ndarray, np.ndarray]]
    clean_uv: np.ndarray  # (camera, view, corner, 2), NaN = not detected
    observations: BoardObservations
    outliers: np.ndarray  # (k, 3) camera, view, corner of the gross outliers


def synthesize(seed: int, cameras: CameraSet, views: int, *, outliers: int = 25,
               noise_px: float = NOISE_PX) -> Synthetic:
    """Project the board in every view; keep corners inside the image of cameras that face
    the printed side; add Gaussian noise and a few gross outliers (8-30 px)."""
    rng = np.random.default_rng(seed)
    board = board_points()
    poses = floor_poses() + random_board_poses(rng, views - len(FLOOR_ORIGINS_MM))
    clean = np.full((len(cameras), views, len(board), 2), np.nan)
    for v, (rotation, translation) in enumerate(poses):
        world = board @ rotation.T + translation
        uv, depth = project(world, cameras, return_depth=True)
        face = -rotation[:, 2]  # the printed side's normal
        for c, camera in enumerate(cameras):
            towards = camera.centre_mm - world.mean(axis=0)
            if towards @ face <= 0.3 * np.linalg.norm(towards):  # seen too obliquely / behind
                continue
            inside = camera.is_inside_image(uv[:, c]) & (depth[:, c] > 0)
            if inside.sum() >= 4:
                clean[c, v, inside] = uv[inside, c]
    noisy = clean + rng.normal(0.0, noise_px, clean.shape)
    seen = np.argwhere(np.all(np.isfinite(clean), axis=-1))
    picked = seen[rng.choice(len(seen), outliers, replace=False)]
    angle = rng.uniform(0, 2 * np.pi, outliers)
    shift = rng.uniform(8.0, 30.0, outliers)[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1)
    noisy[tuple(picked.T)] += shift
    noisy[~cameras[0].is_inside_image(noisy)] = np.nan  # an outlier pushed off the sensor
    observations = BoardObservations.from_dense(cameras.names, [IMAGE_SIZE] * len(cameras),
                                                board, noisy)
    return Synthetic(cameras, poses, clean, observations, picked)


def in_frame_of(cameras: CameraSet, name: str) -> ArenaFrame:
    """The frame change world -> the named camera's frame (the calibration's gauge)."""
    return ArenaFrame(rotation=cameras[name].rotation, translation_mm=cameras[name].translation_mm)


def true_arena(cameras: CameraSet) -> CameraSet:
    """The truth in the arena frame of floor view 0 (origin at its board origin, x along
    world x, z up)."""
    x0, y0 = FLOOR_ORIGINS_MM[0]
    return ArenaFrame(rotation=np.eye(3), translation_mm=np.array([-x0, -y0, 0.0])).cameras(cameras)


@pytest.fixture(scope="module")
def rig() -> CameraSet:
    return make_rig()


@pytest.fixture(scope="module")
def scene(rig: CameraSet) -> Synthetic:
    return synthesize(1, rig, 150)


@pytest.fixture(scope="module")
def solved(scene: Synthetic) -> CalibrationResult:
    return calibrate(scene.observations)


# --------------------------------------------------------------------------- observations


def test_dense_and_ragged_constructors_agree(scene: Synthetic) -> None:
    dense = scene.observations
    detections = [[None if not np.any(dense.corner_counts()[c, v]) else dense.detection(c, v)
                   for v in range(dense.view_count)] for c in range(dense.camera_count)]
    ragged = BoardObservations.create(dense.camera_names, dense.image_sizes,
                                      dense.board_points_mm, detections)
    for name in ("camera", "view", "corner", "uv_px"):
        np.testing.assert_array_equal(getattr(ragged, name), getattr(dense, name))
    assert ragged.view_count == dense.view_count


@pytest.mark.parametrize("change, message", [
    (lambda d: d[0].__setitem__(0, (np.array([0, 0]), np.zeros((2, 2)) + 10)), "detected twice"),
    (lambda d: d[0].__setitem__(0, (np.array([99]), np.array([[10.0, 10.0]]))), "'corner'"),
    (lambda d: d[1].__setitem__(0, (np.array([3]), np.array([[5000.0, 10.0]]))), "outside"),
    (lambda d: d[1].__setitem__(1, (np.array([3]), np.array([[np.nan, 10.0]]))), "non-finite"),
    (lambda d: d[1].__setitem__(1, (np.array([3, 4]), np.array([[1.0, 10.0]]))), "shapes"),
    (lambda d: d[1].pop(), "same number of synchronised views"),
])
def test_bad_observations_are_refused(change, message: str) -> None:
    detections: list[list] = [[None, None], [None, None]]
    change(detections)
    with pytest.raises(InputDataError, match=message):
        BoardObservations.create(["a", "b"], [IMAGE_SIZE] * 2, board_points(), detections)


def test_non_planar_board_and_repeated_names_are_refused() -> None:
    board = board_points()
    board[0, 2] = 1.0
    with pytest.raises(InputDataError, match="z = 0"):
        BoardObservations.create(["a", "b"], [IMAGE_SIZE] * 2, board, [[None], [None]])
    with pytest.raises(InputDataError, match="repeat"):
        BoardObservations.create(["a", "a"], [IMAGE_SIZE] * 2, board_points(), [[None], [None]])


# --------------------------------------------------------------------------- pre-flight


def test_preflight_statistics(scene: Synthetic) -> None:
    report = preflight(scene.observations, min_corners=6)
    counts = np.all(np.isfinite(scene.clean_uv), axis=-1).sum(axis=-1)  # (camera, view)
    np.testing.assert_array_equal(report.detections_per_camera, (report.corner_counts >= 6).sum(1))
    # Only outliers pushed off the sensor can lower a count.
    assert np.all(report.corner_counts <= counts) and np.sum(counts - report.corner_counts) <= 25
    assert report.coverage_histogram.shape == (4, 8, 10)
    np.testing.assert_array_equal(report.coverage_histogram.sum(axis=(1, 2)),
                                  np.where(report.usable, report.corner_counts, 0).sum(axis=1))
    assert np.all((report.coverage_fraction > 0.5) & (report.coverage_fraction <= 1.0))
    np.testing.assert_array_equal(report.shared_views, report.shared_views.T)
    np.testing.assert_array_equal(np.diag(report.shared_views), report.detections_per_camera)
    assert report.groups == (("cam0", "cam1", "cam2", "cam3"),)
    assert np.all(report.corners_per_detection("cam2") >= 6)
    x_edges, y_edges = report.cell_edges_px("cam0")
    assert x_edges[0] == -0.5 and x_edges[-1] == IMAGE_SIZE[0] - 0.5 and len(y_edges) == 9
    report.check()


def test_one_camera_is_refused(scene: Synthetic) -> None:
    obs = scene.observations
    keep = obs.camera == 0
    single = BoardObservations(("cam0",), obs.image_sizes[:1], obs.board_points_mm,
                               obs.view_count, obs.camera[keep], obs.view[keep],
                               obs.corner[keep], obs.uv_px[keep])
    with pytest.raises(InputDataError, match="at least 2 cameras"):
        calibrate(single)


def test_disconnected_groups_are_named(scene: Synthetic) -> None:
    obs = scene.observations
    first_half = obs.view < obs.view_count // 2
    keep = np.where(obs.camera < 2, first_half, ~first_half)  # cam0, cam1 | cam2, cam3
    split = dataclasses.replace(obs, camera=obs.camera[keep], view=obs.view[keep],
                                corner=obs.corner[keep], uv_px=obs.uv_px[keep])
    with pytest.raises(InputDataError) as error:
        calibrate(split)
    assert "2 groups" in str(error.value)
    assert "['cam0', 'cam1'] and ['cam2', 'cam3']" in str(error.value)
    assert "record the board where cameras of different groups see it" in str(error.value)


def test_camera_with_too_few_detections_is_named(scene: Synthetic) -> None:
    obs = scene.observations
    cam3_views = np.unique(obs.view[obs.camera == 3])
    keep = (obs.camera != 3) | np.isin(obs.view, cam3_views[:5])
    sparse = dataclasses.replace(obs, camera=obs.camera[keep], view=obs.view[keep],
                                 corner=obs.corner[keep], uv_px=obs.uv_px[keep])
    with pytest.raises(InputDataError, match=r"camera 'cam3' has [1-5] board detections") as error:
        calibrate(sparse)
    assert "record more views of the board in front of camera 'cam3'" in str(error.value)
    assert "cam0" not in str(error.value)


# --------------------------------------------------------------------------- bundle pieces


def test_left_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(5)
    for rvec in (rng.normal(size=3), np.array([1e-9, -2e-9, 0.0]), np.array([0.0, 3.0, 0.1])):
        point = rng.normal(size=3)
        # -[R p]_x J_l; np.cross(I, q).T is -[q]_x
        analytic = np.cross(np.eye(3), rotation_matrix_from_rvec(rvec) @ point).T \
            @ left_jacobian(rvec[None])[0]
        numeric = np.stack([(rotation_matrix_from_rvec(rvec + h) @ point
                             - rotation_matrix_from_rvec(rvec - h) @ point) / 2e-6
                            for h in np.eye(3) * 1e-6], axis=1)
        np.testing.assert_allclose(analytic, numeric, atol=1e-8)


@pytest.mark.parametrize("free", [False, True])
def test_bundle_jacobian_matches_finite_differences(rig: CameraSet, free: bool) -> None:
    data = synthesize(2, rig, 8, outliers=0)
    gauge = in_frame_of(rig, "cam1")
    cameras = CameraSet.create(dataclasses.replace(camera, distortion=(-0.2, 0.1, 1e-3, -2e-3, 0.02))
                               for camera in gauge.cameras(rig))
    rotations = np.stack([p[0] for p in data.poses])
    view_r, view_t = gauge.poses(rvec_from_rotation_matrix(rotations),
                                 np.stack([p[1] for p in data.poses]))
    obs = data.observations
    problem = BundleProblem(cameras, 1, obs.board_points_mm, view_r, view_t, obs.camera,
                            obs.view, obs.corner, obs.uv_px, free_tangential=free, free_k3=free)
    x = problem.x0 + np.random.default_rng(3).normal(0.0, 1e-3, problem.size)
    analytic = problem.jacobian(x).toarray()
    numeric = np.empty_like(analytic)
    for k in range(problem.size):
        step = np.zeros(problem.size)
        step[k] = 1e-6 * max(1.0, abs(x[k]))
        numeric[:, k] = (problem.residuals(x + step) - problem.residuals(x - step)) / (2 * step[k])
    assert np.abs(analytic - numeric).max() < 1e-5 * np.abs(numeric).max()
    # At the truth (noise-free pixels) the residuals are the noise.
    assert np.sqrt(np.mean(problem.residuals(problem.x0) ** 2)) < 3 * NOISE_PX


# --------------------------------------------------------------------------- the whole solve


def test_solver_report(solved: CalibrationResult, scene: Synthetic) -> None:
    assert solved.status > 0 and solved.rounds >= 2 and solved.nfev >= 2
    assert solved.frame == "reference" and solved.reference_camera in scene.cameras.names
    assert solved.bundle_wall_s > 0 and solved.total_wall_s >= solved.bundle_wall_s
    np.testing.assert_array_equal(solved.used_corners + solved.rejected_corners,
                                  np.bincount(solved.observations.camera[solved.considered],
                                              minlength=4))
    assert solved.per_camera.rms_px.shape == (4,) and np.all(np.isfinite(solved.per_camera.rms_px))
    assert solved.per_view.median_px.shape == (150,)
    np.testing.assert_array_equal(solved.per_camera.count, solved.used_corners)


def test_recovers_intrinsics(solved: CalibrationResult, scene: Synthetic) -> None:
    for camera, truth in zip(solved.cameras, scene.cameras, strict=True):
        np.testing.assert_allclose(camera.focal_px, truth.focal_px, rtol=0.005)
        np.testing.assert_allclose(camera.principal_point_px, truth.principal_point_px, atol=2.0)
        np.testing.assert_allclose(camera.distortion[:2], DISTORTION[:2], atol=0.01)
        np.testing.assert_array_equal(camera.distortion[2:], 0.0)  # fixed by default


def test_recovers_camera_centres_in_the_gauge_frame(solved: CalibrationResult,
                                                    scene: Synthetic) -> None:
    truth = in_frame_of(scene.cameras, solved.reference_camera).cameras(scene.cameras)
    np.testing.assert_allclose(solved.cameras.centres_mm, truth.centres_mm, atol=2.0)
    reference = solved.cameras[solved.reference_camera]
    np.testing.assert_array_equal(reference.rotation, np.eye(3))


def test_recovers_camera_centres_in_the_arena_frame(solved: CalibrationResult,
                                                    scene: Synthetic) -> None:
    arena = arena_frame_for_floor_view(solved, 0, more_floor_views=(1, 2, 3))
    result = solved.in_arena_frame(arena)
    truth = true_arena(scene.cameras)
    assert result.frame == "arena"
    np.testing.assert_allclose(result.cameras.centres_mm, truth.centres_mm, atol=2.0)
    assert np.all(result.cameras.centres_mm[:, 2] > 1000)  # z up: cameras 1.25 m above
    # The floor views lie in z = 0 of the arena; floor view 0's origin is the arena origin.
    np.testing.assert_allclose(result.view_tvecs_mm[0], 0.0, atol=2.0)
    floor = [rotation_matrix_from_rvec(result.view_rvecs[v]) @ board_points().T
             + result.view_tvecs_mm[v][:, None] for v in range(4)]
    assert np.abs(np.concatenate(floor, axis=1)[2]).max() < 1.5
    # One floor view alone fixes the same frame up to its own pose error (~0.2 deg).
    single = solved.in_arena_frame(arena_frame_for_floor_view(solved, 0))
    np.testing.assert_allclose(single.cameras.centres_mm, truth.centres_mm, atol=12.0)


def test_arena_frame_keeps_projections(solved: CalibrationResult) -> None:
    arena = arena_frame_for_floor_view(solved, 0)
    moved = arena.cameras(solved.cameras)
    # In front of the reference camera (the world of ``solved``); NaN where behind another.
    points = np.random.default_rng(4).uniform(-300, 300, (50, 3)) + [0, 0, 1500]
    np.testing.assert_allclose(project(arena.points(points), moved), project(points, solved.cameras),
                               atol=1e-6)


def test_reprojection_errors_reach_the_noise_floor(solved: CalibrationResult,
                                                   scene: Synthetic) -> None:
    # Euclidean errors of 2-D Gaussian noise with 0.3 px per axis are Rayleigh distributed:
    # median 0.3 * sqrt(2 ln 2) = 0.353 px, RMS 0.3 * sqrt(2) = 0.424 px; the fit absorbs a
    # little (about 1 - parameters / residuals).
    floor_median = NOISE_PX * np.sqrt(2 * np.log(2))
    assert 0.9 * floor_median < solved.median_px < floor_median
    assert solved.rms_px < NOISE_PX * np.sqrt(2)
    assert np.median(np.abs(solved.residuals_px[solved.inlier])) < NOISE_PX  # per axis
    # The solved model against the noise-free projections: far below the noise.
    obs = solved.observations
    rotations = rotation_matrix_from_rvec(solved.view_rvecs)
    world = np.einsum("oij,oj->oi", rotations[obs.view], obs.board_points_mm[obs.corner]) \
        + solved.view_tvecs_mm[obs.view]
    model = project(world, solved.cameras)[np.arange(len(world)), obs.camera]
    clean = scene.clean_uv[obs.camera, obs.view, obs.corner]
    assert np.median(np.linalg.norm(model - clean, axis=1)) < 0.1


def test_outliers_are_rejected(solved: CalibrationResult, scene: Synthetic) -> None:
    obs = solved.observations
    index = {(c, v, k): i for i, (c, v, k) in enumerate(zip(obs.camera, obs.view, obs.corner))}
    placed = [index[tuple(o)] for o in scene.outliers.tolist() if tuple(o) in index]
    assert len(placed) >= 20
    considered = [i for i in placed if solved.considered[i]]
    assert not solved.inlier[considered].any()
    wrongly_rejected = int(solved.rejected_corners.sum()) - len(considered)
    assert 0 <= wrongly_rejected <= 0.002 * solved.considered.sum()
    assert np.all(np.linalg.norm(solved.residuals_px[considered], axis=1) > 5.0)


# --------------------------------------------------------------------------- refusals


@pytest.fixture(scope="module")
def small_scene() -> Synthetic:
    return synthesize(7, make_rig(2), 40, outliers=3)


def test_small_rig_solves(small_scene: Synthetic) -> None:
    result = calibrate(small_scene.observations, CalibrationOptions(reference_camera="cam1"))
    assert result.reference_camera == "cam1"
    truth = in_frame_of(small_scene.cameras, "cam1").cameras(small_scene.cameras)
    np.testing.assert_allclose(result.cameras.centres_mm, truth.centres_mm, atol=5.0)


def test_non_converging_solve_is_refused(small_scene: Synthetic) -> None:
    options = CalibrationOptions(bundle=BundleOptions(max_nfev=2))
    with pytest.raises(NumericalError, match="did not converge.*max_nfev=2"):
        calibrate(small_scene.observations, options)


def test_unreasonable_rms_is_refused(small_scene: Synthetic) -> None:
    with pytest.raises(NumericalError, match="exceeds max_rms_px=0.1"):
        calibrate(small_scene.observations, CalibrationOptions(max_rms_px=0.1))


# --------------------------------------------------------------------------- arena frame


@pytest.mark.parametrize("board_z_up", [False, True])
def test_floor_board_gives_z_up_whatever_the_board_normal(rig: CameraSet, board_z_up: bool) -> None:
    # A board frame with z into the board (OpenCV) or out of it: cameras end up above.
    yaw = rotation_matrix_from_rvec(np.array([0.0, 0.0, 0.4]))
    rotation = yaw if board_z_up else yaw @ FACE_UP
    origin = np.array([30.0, -20.0, 5.0])
    frame = arena_frame_from_board_pose(rvec_from_rotation_matrix(rotation), origin,
                                        rig.centres_mm)
    arena = frame.cameras(rig)
    assert np.all(arena.centres_mm[:, 2] > 1000)
    np.testing.assert_allclose(arena.centres_mm[:, 2], rig.centres_mm[:, 2] - 5.0, atol=1e-9)
    np.testing.assert_allclose(frame.points(origin), 0.0, atol=1e-9)
    np.testing.assert_allclose(frame.rotation[0], yaw[:, 0], atol=1e-12)  # x = board x
    np.testing.assert_allclose(np.linalg.det(frame.rotation), 1.0)


def test_arena_frame_from_three_points(rig: CameraSet) -> None:
    origin, x_point, plane_point = np.array([10.0, 20, 3]), np.array([510.0, 20, 3]), \
        np.array([-40.0, 400, 3])
    frame = arena_frame_from_points(origin, x_point, plane_point, rig.centres_mm)
    np.testing.assert_allclose(frame.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(frame.points(origin), 0.0, atol=1e-12)
    with pytest.raises(InputDataError, match="below the floor"):
        arena_frame_from_points(origin, x_point, 2 * origin - plane_point, rig.centres_mm)
    with pytest.raises(InputDataError, match="collinear"):
        arena_frame_from_points(origin, x_point, 2 * x_point - origin)


def test_options_are_validated() -> None:
    with pytest.raises(InputDataError, match="min_corners"):
        CalibrationOptions(min_corners=2)
    with pytest.raises(InputDataError, match="loss"):
        BundleOptions(loss="l1")
