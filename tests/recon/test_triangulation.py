"""Tests of recon.triangulation on a simulated four-camera arena rig."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lab.errors import InputDataError
from recon.camera import CameraSet, look_at
from recon.projection import project
from recon.triangulation import conditioning_transform, reprojection_errors, triangulate

ARENA_MM = (800.0, 1050.0)  # floor, centred on the world origin, z up
FOCAL_PX = 900.0  # the arena fills the image; corners stay inside the fold of DISTORTION
IMAGE_SIZE = (1280, 1024)
DISTORTION = (-0.35, 0.15, 8e-4, -6e-4, -0.03)


@pytest.fixture(scope="module")
def rig() -> CameraSet:
    """Four cameras above the arena's corners, 1 m high, looking at the arena centre."""
    half_x, half_y = ARENA_MM[0] / 2 + 150, ARENA_MM[1] / 2 + 150
    corners = [(half_x, half_y), (-half_x, half_y), (-half_x, -half_y), (half_x, -half_y)]
    return CameraSet.create(
        look_at(f"cam{index}", (x, y, 1000.0), (0.0, 0.0, 0.0), focal_px=FOCAL_PX,
                image_size=IMAGE_SIZE, distortion=DISTORTION)
        for index, (x, y) in enumerate(corners))


def arena_points(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Random points over the arena floor up to 150 mm high (a rodent's range), mm."""
    low = (-ARENA_MM[0] / 2, -ARENA_MM[1] / 2, 0.0)
    high = (ARENA_MM[0] / 2, ARENA_MM[1] / 2, 150.0)
    return rng.uniform(low, high, shape + (3,))


def test_rig_sees_the_whole_arena(rig: CameraSet) -> None:
    uv = project(arena_points(np.random.default_rng(0), (500,)), rig)
    for index, camera in enumerate(rig):
        assert np.all(camera.is_inside_image(uv[:, index]))


def test_exact_projections_triangulate_exactly(rig: CameraSet) -> None:
    points = arena_points(np.random.default_rng(1), (1000,))
    recovered = triangulate(project(points, rig), rig)
    assert np.max(np.abs(recovered - points)) < 1e-9
    np.testing.assert_allclose(reprojection_errors(recovered, project(points, rig), rig), 0,
                               atol=1e-9)


def test_a_missing_camera_does_not_change_the_answer(rig: CameraSet) -> None:
    points = arena_points(np.random.default_rng(2), (200,))
    uv = project(points, rig)
    uv[:100, 1] = np.nan  # cam1 missed the first half
    uv[100:150, 0, 0] = np.nan  # a half-NaN observation counts as missing too
    uv[150:, [0, 3]] = np.nan  # only two cameras left
    recovered = triangulate(uv, rig)
    assert np.max(np.abs(recovered - points)) < 1e-9


def test_points_seen_by_fewer_than_min_cameras_are_nan(rig: CameraSet) -> None:
    points = arena_points(np.random.default_rng(3), (4,))
    uv = project(points, rig)
    uv[0, 1:] = np.nan  # one camera
    uv[1] = np.nan  # none
    uv[2, 2:] = np.nan  # two cameras
    weights = np.ones((4, 4))
    weights[3, 1:] = 0.0  # one camera with positive weight
    recovered = triangulate(uv, rig, weights)
    assert np.all(np.isnan(recovered[[0, 1, 3]]))
    np.testing.assert_allclose(recovered[2], points[2], atol=1e-9)
    assert np.all(np.isnan(triangulate(uv, rig, min_cameras=3)[2]))
    with pytest.raises(InputDataError, match="min_cameras"):
        triangulate(uv, rig, min_cameras=1)


def test_weight_zero_removes_a_wild_observation(rig: CameraSet) -> None:
    points = arena_points(np.random.default_rng(4), (50,))
    uv = project(points, rig)
    uv[:, 2] += (300.0, -400.0)  # cam2 is wildly wrong (500 px)
    weights = np.array([0.9, 0.4, 0.0, 0.7])
    recovered = triangulate(uv, rig, weights)
    assert np.max(np.abs(recovered - points)) < 1e-9
    # The camera that was ignored is off by exactly the 500 px it was displaced.
    np.testing.assert_allclose(reprojection_errors(recovered, uv, rig),
                               np.broadcast_to([0, 0, 500, 0], (50, 4)), atol=1e-6)
    # With weight the wild camera does move the answer, so the check above means something.
    assert np.min(np.linalg.norm(triangulate(uv, rig) - points, axis=-1)) > 5.0
    # A NaN weight (no confidence) counts as 0.
    nan_weights = np.where(weights == 0, np.nan, weights)
    assert np.max(np.abs(triangulate(uv, rig, nan_weights) - points)) < 1e-9


def test_down_weighting_reduces_the_influence_of_a_bad_camera(rig: CameraSet) -> None:
    points = arena_points(np.random.default_rng(5), (50,))
    uv = project(points, rig)
    uv[:, 3] += 20.0
    errors = [np.linalg.norm(triangulate(uv, rig, [1, 1, 1, w]) - points, axis=-1).mean()
              for w in (1.0, 0.3, 0.05)]
    assert errors[0] > errors[1] > errors[2] > 0
    # Scaling all weights together changes nothing.
    np.testing.assert_allclose(triangulate(uv, rig, [2, 2, 2, 0.6]),
                               triangulate(uv, rig, [1, 1, 1, 0.3]), atol=1e-9)


def cramer_rao_mse_mm2(points: np.ndarray, rig: CameraSet, sigma_px: float) -> np.ndarray:
    """Lowest possible mean squared 3D error per point for isotropic pixel noise, mm^2.

    ``sigma^2 trace((J^T J)^-1)`` with J the stacked (camera, xy) x xyz Jacobian of the
    projections, taken from OpenCV: d uv / d X = (d uv / d tvec) R since X_c = R X + t.
    """
    blocks = []
    for camera in rig:
        opencv = camera.to_opencv()
        _, jacobian = cv2.projectPoints(points, opencv.rvec, opencv.tvec, opencv.camera_matrix,
                                        opencv.dist_coeffs)
        blocks.append(jacobian.reshape(-1, 2, 15)[:, :, 3:6] @ camera.rotation)
    stacked = np.concatenate(blocks, axis=1)  # (point, 2 * camera, xyz)
    information = np.swapaxes(stacked, 1, 2) @ stacked
    return sigma_px**2 * np.trace(np.linalg.inv(information), axis1=1, axis2=2)


def test_pixel_noise_error_is_near_the_cramer_rao_bound(rig: CameraSet) -> None:
    rng = np.random.default_rng(6)
    points = arena_points(rng, (2000,))
    sigma_px = 0.5
    uv = project(points, rig) + rng.normal(0, sigma_px, (2000, 4, 2))
    recovered = triangulate(uv, rig)
    mse_mm2 = np.mean(np.sum((recovered - points) ** 2, axis=-1))
    bound_mm2 = np.mean(cramer_rao_mse_mm2(points, rig, sigma_px))
    # About 0.8 mm RMS here. Linear DLT is not the ML estimator, but with similar depths in
    # all cameras it comes within a few percent of the bound (allow 2000-sample scatter).
    assert 0.9 < np.sqrt(mse_mm2 / bound_mm2) < 1.15
    # The fit absorbs noise: mean reprojection error is below that of the true points.
    residual = np.nanmean(reprojection_errors(recovered, uv, rig))
    assert residual < np.nanmean(reprojection_errors(points, uv, rig))


def test_batched_shapes(rig: CameraSet) -> None:
    rng = np.random.default_rng(7)
    points = arena_points(rng, (5, 3))  # (frame, marker, xyz)
    uv = project(points, rig)
    assert uv.shape == (5, 3, 4, 2)
    weights = rng.uniform(0.2, 1.0, (5, 3, 4))
    recovered = triangulate(uv, rig, weights)
    assert recovered.shape == (5, 3, 3)
    np.testing.assert_allclose(recovered, points, atol=1e-9)
    flat = triangulate(uv.reshape(15, 4, 2), rig, weights.reshape(15, 4))
    np.testing.assert_array_equal(flat.reshape(5, 3, 3), recovered)
    # Per-camera weights broadcast over frames and markers; a single point works too.
    assert triangulate(uv, rig, [1.0, 0.5, 0.5, 1.0]).shape == (5, 3, 3)
    np.testing.assert_allclose(triangulate(uv[0, 0], rig), points[0, 0], atol=1e-9)
    assert reprojection_errors(recovered, uv, rig).shape == (5, 3, 4)


def test_conditioning_uses_the_camera_centres(rig: CameraSet) -> None:
    centroid, scale = conditioning_transform(rig)
    np.testing.assert_allclose(centroid, [0, 0, 1000], atol=1e-9)
    np.testing.assert_allclose(scale, np.hypot(550, 675), rtol=1e-12)
    # Far from the origin (a shifted world frame) the conditioned DLT stays exact.
    shift = np.array([2.0e5, -3.0e5, 1.0e4])
    shifted = CameraSet.create(
        look_at(camera.name, camera.centre_mm + shift, shift, focal_px=FOCAL_PX,
                image_size=IMAGE_SIZE, distortion=DISTORTION) for camera in rig)
    points = arena_points(np.random.default_rng(8), (100,)) + shift
    assert np.max(np.abs(triangulate(project(points, shifted), shifted) - points)) < 1e-7


@pytest.mark.parametrize(("uv_shape", "weights", "match"), [
    ((10, 3, 2), None, "uv_px"),
    ((10, 4, 3), None, "uv_px"),
    ((10, 4, 2), -np.ones(4), "weights"),
    ((10, 4, 2), np.full(4, np.inf), "weights"),
    ((10, 4, 2), np.ones(3), "weights"),
])
def test_bad_input_raises(rig: CameraSet, uv_shape: tuple[int, ...],
                          weights: np.ndarray | None, match: str) -> None:
    with pytest.raises(InputDataError, match=match):
        triangulate(np.zeros(uv_shape), rig, weights)
