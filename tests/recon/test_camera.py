"""Tests of recon.camera and recon.projection against OpenCV and analytic camera layouts."""

from __future__ import annotations

import dataclasses
import logging

import cv2
import numpy as np
import pytest
import torch

from lab.errors import InputDataError
from recon.camera import Camera, CameraSet, look_at
from recon.projection import (
    project,
    project_torch,
    radial_fold_radius_squared,
    undistort_points,
    undistort_points_px,
)
from recon.rotations import (
    rotation_matrix_from_rvec,
    rotation_matrix_from_rvec_torch,
    rvec_from_rotation_matrix,
)

IMAGE_SIZE = (1280, 1024)
# Realistic machine-vision lens: strong barrel distortion, small decentring.
REALISTIC_DISTORTION = (-0.4, 0.2, 1.2e-3, -8e-4, -0.05)
TIGHT_CV2_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)


def random_intrinsics(rng: np.random.Generator) -> dict[str, object]:
    """Focal lengths, principal point and all five distortion coefficients non-zero.

    The focal lengths keep the whole image inside the radius where this distortion folds
    back (beyond it the lens model has no inverse).
    """
    return dict(fx=rng.uniform(1100, 1500), fy=rng.uniform(1100, 1500),
                cx=rng.uniform(600, 680), cy=rng.uniform(480, 540), image_size=IMAGE_SIZE,
                distortion=np.array(REALISTIC_DISTORTION) * rng.uniform(0.9, 1.1, 5))


def random_camera(rng: np.random.Generator, name: str) -> Camera:
    """A camera with a random pose (any orientation) and realistic distortion."""
    return Camera.create(name, rvec=rng.normal(size=3), translation_mm=rng.uniform(-500, 500, 3),
                         **random_intrinsics(rng))  # type: ignore[arg-type]


def random_rig(rng: np.random.Generator, count: int) -> CameraSet:
    """Cameras about 1.5 m from the origin, looking at it with a random roll."""
    cameras = []
    for index in range(count):
        intrinsics = random_intrinsics(rng)
        direction = rng.normal(size=3)
        position = 1500 * direction / np.linalg.norm(direction)
        fx, fy = intrinsics.pop("fx"), intrinsics.pop("fy")
        cx, cy = intrinsics.pop("cx"), intrinsics.pop("cy")
        cameras.append(look_at(f"cam{index}", position, rng.uniform(-50, 50, 3),
                               up=rng.normal(size=3), focal_px=(fx, fy),  # type: ignore[arg-type]
                               principal_point_px=(cx, cy), **intrinsics))  # type: ignore[arg-type]
    return CameraSet.create(cameras)


def points_in_front(rng: np.random.Generator, camera: Camera, count: int,
                    half_width: float = 0.55) -> tuple[np.ndarray, np.ndarray]:
    """World points in the camera's field of view and their camera-frame coordinates."""
    normalised = rng.uniform(-half_width, half_width, (count, 2))
    depth = rng.uniform(300, 2500, (count, 1))
    camera_frame = np.concatenate([normalised, np.ones((count, 1))], axis=1) * depth
    world = (camera_frame - camera.translation_mm) @ camera.rotation  # R^T (X_c - t)
    return world, camera_frame


def cv2_project(points: np.ndarray, camera: Camera) -> np.ndarray:
    opencv = camera.to_opencv()
    uv, _ = cv2.projectPoints(points, opencv.rvec, opencv.tvec, opencv.camera_matrix,
                              opencv.dist_coeffs)
    return uv[:, 0, :]


def test_project_matches_cv2_project_points() -> None:
    rng = np.random.default_rng(11)
    worst = 0.0
    for index in range(6):
        camera = random_camera(rng, f"cam{index}")
        assert np.all(camera.distortion != 0)
        world, _ = points_in_front(rng, camera, 500)
        difference = np.abs(project(world, camera) - cv2_project(world, camera))
        worst = max(worst, float(difference.max()))
    assert worst < 1e-9, worst


def test_camera_set_projects_all_cameras_at_once_in_order() -> None:
    rng = np.random.default_rng(12)
    cameras = random_rig(rng, 3)
    world = rng.uniform(-300, 300, (4, 10, 3))
    world[0, 0] = cameras[1].centre_mm - 100 * cameras[1].optical_axis  # behind cam1
    uv, depth = project(world, cameras, return_depth=True)
    assert uv.shape == (4, 10, 3, 2) and depth.shape == (4, 10, 3)
    for index, camera in enumerate(cameras):
        expected_depth = (world @ camera.rotation.T + camera.translation_mm)[..., 2]
        np.testing.assert_allclose(depth[..., index], expected_depth, rtol=1e-12)
        in_front = expected_depth > 0
        assert np.all(in_front) == (index != 1)
        reference = cv2_project(world.reshape(-1, 3), camera).reshape(4, 10, 2)
        np.testing.assert_allclose(uv[..., index, :][in_front], reference[in_front],
                                   rtol=0, atol=1e-9)
        assert np.all(np.isnan(uv[..., index, :][~in_front]))


def test_points_behind_the_camera_are_nan_and_flagged_by_depth() -> None:
    camera = look_at("top", (0, 0, 1000), (0, 0, 0), up=(0, 1, 0), focal_px=1000,
                     image_size=IMAGE_SIZE)
    points = np.array([[0.0, 0.0, 0.0], [10.0, 20.0, 1500.0], [0.0, 0.0, 1000.0]])
    uv, depth = project(points, camera, return_depth=True)
    np.testing.assert_allclose(depth, [1000.0, -500.0, 0.0])
    assert np.all(np.isfinite(uv[0])) and np.all(np.isnan(uv[1:]))
    # Masked-out points must not poison the gradient of the valid ones.
    tensor = torch.tensor(points, requires_grad=True)
    result = project_torch(tensor, camera)
    valid = result.depth_mm > 0
    loss = torch.where(valid[:, None], result.uv_px, torch.zeros_like(result.uv_px)).sum()
    loss.backward()
    assert torch.all(torch.isfinite(tensor.grad))
    assert torch.all(tensor.grad[1:] == 0) and torch.any(tensor.grad[0] != 0)


def test_look_at_straight_down_matches_the_pinhole_formula() -> None:
    focal, cx, cy = 1100.0, 630.5, 515.25
    camera = look_at("top", (0, 0, 1000), (0, 0, 0), up=(0, 1, 0), focal_px=focal,
                     principal_point_px=(cx, cy), image_size=IMAGE_SIZE)
    np.testing.assert_allclose(camera.centre_mm, [0, 0, 1000], atol=1e-12)
    np.testing.assert_allclose(camera.optical_axis, [0, 0, -1], atol=1e-15)
    np.testing.assert_allclose(project(np.zeros(3), camera), [cx, cy], atol=1e-12)
    # Camera x = world +x (image right), camera y = world -y (world +y is up in the image).
    a, b = 123.0, -45.0
    np.testing.assert_allclose(project([a, b, 0.0], camera),
                               [cx + focal * a / 1000, cy - focal * b / 1000], atol=1e-9)
    # A point 200 mm above the floor is 800 mm from the camera.
    np.testing.assert_allclose(project([a, b, 200.0], camera),
                               [cx + focal * a / 800, cy - focal * b / 800], atol=1e-9)


def test_look_at_horizontal_camera_sees_world_up_as_image_up() -> None:
    camera = look_at("side", (0, -1000, 0), (0, 0, 0), focal_px=(1000, 900),
                     image_size=(641, 481))
    assert (camera.cx, camera.cy) == (320.0, 240.0)  # pixel-centre origin: (w-1)/2, (h-1)/2
    np.testing.assert_allclose(project([50.0, 0.0, 30.0], camera),
                               [320 + 1000 * 50 / 1000, 240 - 900 * 30 / 1000], atol=1e-9)
    with pytest.raises(InputDataError, match="'up'"):
        look_at("bad", (0, 0, 1000), (0, 0, 0), focal_px=1000, image_size=IMAGE_SIZE)


def test_project_torch_gradients_match_opencv_jacobian() -> None:
    rng = np.random.default_rng(13)
    camera = random_camera(rng, "cam")
    world, _ = points_in_front(rng, camera, 7)
    opencv = camera.to_opencv()
    _, jacobian = cv2.projectPoints(world, opencv.rvec, opencv.tvec, opencv.camera_matrix,
                                    opencv.dist_coeffs)
    jacobian = jacobian.reshape(7, 2, -1)  # columns: rvec 3, tvec 3, f 2, c 2, dist 5
    base = CameraSet.create([camera]).to_torch()

    def uv_of(rvec: torch.Tensor, distortion: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        rotation = rotation_matrix_from_rvec_torch(rvec)[None]
        tensors = dataclasses.replace(base, rotation=rotation, distortion=distortion[None])
        return project_torch(points, tensors).uv_px[:, 0, :]

    d_rvec, d_distortion, d_points = torch.autograd.functional.jacobian(
        uv_of, (torch.tensor(camera.rvec), torch.tensor(camera.distortion), torch.tensor(world)))
    np.testing.assert_allclose(d_rvec.numpy(), jacobian[:, :, 0:3], rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(d_distortion.numpy(), jacobian[:, :, 10:15], rtol=1e-10, atol=1e-9)
    # d uv / d X = (d uv / d t) R, since X_c = R X + t.
    d_points_diagonal = np.stack([d_points[i, :, i, :].numpy() for i in range(7)])
    np.testing.assert_allclose(d_points_diagonal, jacobian[:, :, 3:6] @ camera.rotation,
                               rtol=1e-10, atol=1e-12)


def test_project_torch_passes_gradcheck_for_points_and_distortion() -> None:
    rng = np.random.default_rng(14)
    cameras = random_rig(rng, 2)
    points = torch.tensor(rng.uniform(-300, 300, (4, 3)), requires_grad=True)
    tensors = cameras.to_torch()
    distortion = tensors.distortion.clone().requires_grad_(True)

    def uv(points_: torch.Tensor, distortion_: torch.Tensor) -> torch.Tensor:
        return project_torch(points_, dataclasses.replace(tensors, distortion=distortion_)).uv_px

    assert torch.autograd.gradcheck(uv, (points, distortion), eps=1e-6, atol=1e-5)


def test_undistort_matches_cv2_with_tight_criteria() -> None:
    rng = np.random.default_rng(15)
    camera = random_camera(rng, "cam")
    opencv = camera.to_opencv()
    pixels = np.column_stack([rng.uniform(-0.5, IMAGE_SIZE[0] - 0.5, 2000),
                              rng.uniform(-0.5, IMAGE_SIZE[1] - 0.5, 2000)])
    reference = cv2.undistortPoints(pixels[:, None, :], opencv.camera_matrix, opencv.dist_coeffs,
                                    criteria=TIGHT_CV2_CRITERIA)[:, 0, :]
    normalised = undistort_points(pixels, camera)
    assert np.max(np.abs(normalised - reference)) < 1e-12
    reference_px = cv2.undistortPoints(pixels[:, None, :], opencv.camera_matrix,
                                       opencv.dist_coeffs, P=opencv.camera_matrix,
                                       criteria=TIGHT_CV2_CRITERIA)[:, 0, :]
    assert np.max(np.abs(undistort_points_px(pixels, camera) - reference_px)) < 1e-9
    # OpenCV's default (5 fixed-point iterations) is visibly worse: the reason we iterate.
    default = cv2.undistortPoints(pixels[:, None, :], opencv.camera_matrix, opencv.dist_coeffs)
    assert np.max(np.abs(default[:, 0, :] - normalised)) * camera.fx > 1e-3


def test_undistort_then_project_is_identity_over_the_whole_image() -> None:
    rng = np.random.default_rng(16)
    cameras = CameraSet.create(random_camera(rng, f"cam{index}") for index in range(3))
    corner_radius = np.hypot(IMAGE_SIZE[0] / 1100, IMAGE_SIZE[1] / 1100) / 2
    assert corner_radius**2 > 0.35  # the corners are strongly distorted
    u, v = np.meshgrid(np.linspace(-0.5, IMAGE_SIZE[0] - 0.5, 65),
                       np.linspace(-0.5, IMAGE_SIZE[1] - 0.5, 53))
    pixels = np.stack([u, v], -1).reshape(-1, 1, 2).repeat(3, axis=1)  # (point, camera, xy)
    normalised = undistort_points(pixels, cameras)
    assert not np.any(np.isnan(normalised))
    for index, camera in enumerate(cameras):
        camera_frame = np.concatenate([normalised[:, index], np.ones((len(pixels), 1))], 1) * 900
        world = (camera_frame - camera.translation_mm) @ camera.rotation
        round_trip = project(world, camera)
        assert np.max(np.abs(round_trip - pixels[:, index])) < 1e-6


def test_project_then_undistort_recovers_normalised_coordinates() -> None:
    rng = np.random.default_rng(17)
    camera = random_camera(rng, "cam")
    world, camera_frame = points_in_front(rng, camera, 1000, half_width=0.7)
    normalised = undistort_points(project(world, camera), camera)
    expected = camera_frame[:, :2] / camera_frame[:, 2:]
    assert np.max(np.abs(normalised - expected)) < 1e-12


def test_undistort_flags_pixels_beyond_the_distortion_fold(caplog: pytest.LogCaptureFixture
                                                           ) -> None:
    # Pure barrel k1 = -0.4: r_d = r (1 - 0.4 r^2) peaks at r^2 = 1/1.2 with r_d = 0.6086, so a
    # distorted radius of 0.8 has no physical preimage (r = -2 solves the cubic, outside).
    camera = Camera.create("barrel", fx=1000, fy=1000, cx=640, cy=512, image_size=IMAGE_SIZE,
                           rvec=(0, 0, 0), translation_mm=(0, 0, 0),
                           distortion=(-0.4, 0, 0, 0, 0))
    assert radial_fold_radius_squared(camera.distortion) == pytest.approx(1 / 1.2, rel=1e-12)
    pixels = np.array([[640 + 800.0, 512], [640 + 500.0, 512], [np.nan, np.nan]])
    with caplog.at_level(logging.WARNING, logger="recon.projection"):
        result = undistort_points(pixels, camera)
    assert np.all(np.isnan(result[0])) and np.all(np.isnan(result[2]))
    x = result[1, 0]
    assert x * (1 - 0.4 * x**2) == pytest.approx(0.5, abs=1e-14) and result[1, 1] == 0
    failures = [r for r in caplog.records if "barrel" in r.getMessage()]
    assert len(failures) == 1 and "1 of 3" in failures[0].getMessage()


def test_undistort_rejects_solutions_past_the_fold_even_where_the_map_rises_again(
        caplog: pytest.LogCaptureFixture) -> None:
    # k1 = -0.6, k3 = 0.1: r_d(r) = r - 0.6 r^3 + 0.1 r^7 rises to 0.514 at the fold, falls,
    # then rises again for r > 1.07. r_d = 0.7 is only reached on that outer branch, where
    # Newton converges with a positive-definite Jacobian: the radius check must reject it.
    camera = Camera.create("wavy", fx=1000, fy=1000, cx=640, cy=512, image_size=IMAGE_SIZE,
                           rvec=(0, 0, 0), translation_mm=(0, 0, 0),
                           distortion=(-0.6, 0, 0, 0, 0.1))
    with caplog.at_level(logging.WARNING, logger="recon.projection"):
        result = undistort_points([[640 + 700.0, 512], [640 + 400.0, 512]], camera)
    assert np.all(np.isnan(result[0])) and "wavy" in caplog.text
    x = result[1, 0]
    assert x - 0.6 * x**3 + 0.1 * x**7 == pytest.approx(0.4, abs=1e-14)
    assert x**2 < radial_fold_radius_squared(camera.distortion)


def test_analytic_distortion_jacobian_matches_autograd() -> None:
    from recon.projection import _distortion_jacobian, distort_normalised_torch

    distortion = torch.tensor([-0.4, 0.2, 3e-2, -2e-2, -0.05], dtype=torch.float64)
    points = torch.tensor(np.random.default_rng(21).uniform(-0.8, 0.8, (20, 2)))
    expected = torch.stack([torch.autograd.functional.jacobian(
        lambda xy: distort_normalised_torch(xy, distortion), point) for point in points])
    dxd_dx, mixed, dyd_dy = _distortion_jacobian(points, distortion)
    torch.testing.assert_close(dxd_dx, expected[:, 0, 0], rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(mixed, expected[:, 0, 1], rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(mixed, expected[:, 1, 0], rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(dyd_dy, expected[:, 1, 1], rtol=1e-13, atol=1e-13)


def test_undistort_flags_non_convergence(caplog: pytest.LogCaptureFixture) -> None:
    camera = random_camera(np.random.default_rng(18), "cam")
    pixels = np.array([[100.0, 100.0]])
    with caplog.at_level(logging.WARNING, logger="recon.projection"):
        result = undistort_points(pixels, camera, max_iterations=1)
    assert np.all(np.isnan(result)) and "cam" in caplog.text


def test_rodrigues_matches_cv2() -> None:
    rng = np.random.default_rng(19)
    for rvec in list(rng.normal(size=(200, 3))) + [np.array([1e-3, 0, 0])]:
        rotation, _ = cv2.Rodrigues(rvec)
        np.testing.assert_allclose(rotation_matrix_from_rvec(rvec), rotation, atol=1e-14)
        np.testing.assert_allclose(rvec_from_rotation_matrix(rotation),
                                   cv2.Rodrigues(rotation)[0][:, 0], atol=1e-12)
    # Just below pi cv2's inverse loses about 1e-7 rad; the exact answer is the input.
    for rvec in [np.array([0, np.pi - 1e-7, 0]),
                 np.array([1.0, -1.0, 1.0]) / np.sqrt(3) * (np.pi - 1e-4)]:
        rotation, _ = cv2.Rodrigues(rvec)
        np.testing.assert_allclose(rvec_from_rotation_matrix(rotation), rvec, atol=1e-12)
    # Exactly pi (sign of the axis is arbitrary) and the identity.
    half_turn, _ = cv2.Rodrigues(np.array([0.0, 0.0, np.pi]))
    np.testing.assert_allclose(rotation_matrix_from_rvec(rvec_from_rotation_matrix(half_turn)),
                               half_turn, atol=1e-14)
    np.testing.assert_array_equal(rvec_from_rotation_matrix(np.eye(3)), np.zeros(3))
    tiny = np.array([1e-10, -2e-10, 3e-10])
    np.testing.assert_allclose(rvec_from_rotation_matrix(rotation_matrix_from_rvec(tiny)), tiny,
                               rtol=1e-6)


def test_opencv_round_trip_and_centre() -> None:
    rng = np.random.default_rng(20)
    camera = random_camera(rng, "cam")
    opencv = camera.to_opencv()
    again = Camera.from_opencv("cam", opencv.camera_matrix, opencv.dist_coeffs.reshape(1, 5),
                               opencv.rvec.reshape(3, 1), opencv.tvec.reshape(3, 1), IMAGE_SIZE)
    np.testing.assert_allclose(again.rotation, camera.rotation, atol=1e-15)
    np.testing.assert_array_equal(again.translation_mm, camera.translation_mm)
    np.testing.assert_array_equal(again.distortion, camera.distortion)
    np.testing.assert_array_equal(again.camera_matrix, camera.K)
    np.testing.assert_allclose(opencv.rvec, cv2.Rodrigues(camera.rotation)[0][:, 0], atol=1e-12)
    projection = camera.K @ np.column_stack([camera.rotation, camera.translation_mm])
    centre_h = cv2.decomposeProjectionMatrix(projection)[2][:, 0]
    np.testing.assert_allclose(camera.centre_mm, centre_h[:3] / centre_h[3], rtol=1e-9)
    # Four coefficients mean k3 = 0; eight are accepted when the rational terms are zero.
    four = Camera.from_opencv("c4", opencv.camera_matrix, [0.1, 0.01, 0.001, 0.002],
                              opencv.rvec, opencv.tvec, IMAGE_SIZE)
    np.testing.assert_array_equal(four.distortion, [0.1, 0.01, 0.001, 0.002, 0.0])
    Camera.from_opencv("c8", opencv.camera_matrix, [0.1, 0, 0, 0, 0.2, 0, 0, 0], opencv.rvec,
                       opencv.tvec, IMAGE_SIZE)
    with pytest.raises(InputDataError, match="dist_coeffs"):
        Camera.from_opencv("c8", opencv.camera_matrix, [0.1, 0, 0, 0, 0.2, 0.3, 0, 0],
                           opencv.rvec, opencv.tvec, IMAGE_SIZE)
    skewed = opencv.camera_matrix.copy()
    skewed[0, 1] = 2.0
    with pytest.raises(InputDataError, match="camera_matrix"):
        Camera.from_opencv("skew", skewed, opencv.dist_coeffs, opencv.rvec, opencv.tvec,
                           IMAGE_SIZE)


def valid_fields() -> dict[str, object]:
    return dict(fx=1000.0, fy=1000.0, cx=640.0, cy=512.0, image_size=IMAGE_SIZE,
                rotation=np.eye(3), translation_mm=(0.0, 0.0, 1000.0),
                distortion=REALISTIC_DISTORTION)


@pytest.mark.parametrize(("change", "field"), [
    ({"rotation": 1.1 * np.eye(3)}, "rotation"),
    ({"rotation": np.diag([1.0, 1.0, -1.0])}, "rotation"),  # a reflection
    ({"rotation": np.eye(3)[:, :2]}, "rotation"),
    ({"fx": -1000.0}, "fx"),
    ({"fy": 0.0}, "fy"),
    ({"cx": float("nan")}, "cx"),
    ({"distortion": (0.1, 0.0, 0.0, 0.0)}, "distortion"),
    ({"distortion": (0.1, 0.0, float("inf"), 0.0, 0.0)}, "distortion"),
    ({"translation_mm": (0.0, 1.0)}, "translation_mm"),
    ({"translation_mm": "far"}, "translation_mm"),
    ({"image_size": (1280, 0)}, "image_size"),
    ({"image_size": (1280.5, 1024)}, "image_size"),
    ({"rvec": (0.0, 0.0, 0.1)}, "rvec"),  # both rotation and rvec
])
def test_invalid_camera_fields_raise_input_data_error(change: dict[str, object],
                                                      field: str) -> None:
    fields = valid_fields() | change
    with pytest.raises(InputDataError, match=f"'left'.*'{field}'"):
        Camera.create("left", **fields)  # type: ignore[arg-type]


def test_every_construction_path_is_validated() -> None:
    camera = Camera.create("left", **valid_fields())  # type: ignore[arg-type]
    with pytest.raises(InputDataError, match="'fx'"):
        dataclasses.replace(camera, fx=-1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        camera.fx = 2.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        camera.rotation[0, 0] = 2.0


def test_camera_set_validation_and_stacking() -> None:
    left = Camera.create("left", **valid_fields())  # type: ignore[arg-type]
    right = look_at("right", (500, 0, 1000), (0, 0, 0), focal_px=1200, image_size=IMAGE_SIZE)
    with pytest.raises(InputDataError, match="'name'.*left"):
        CameraSet.create([left, right, left])
    with pytest.raises(InputDataError, match="'cameras'"):
        CameraSet.create([])
    cameras = CameraSet.create([right, left])
    assert cameras.names == ("right", "left") and cameras["left"] is left and cameras[0] is right
    np.testing.assert_array_equal(cameras.focal_px, [[1200, 1200], [1000, 1000]])
    np.testing.assert_allclose(cameras.centres_mm, [[500, 0, 1000], [0, 0, -1000]], atol=1e-12)
    assert cameras.rotation.shape == (2, 3, 3) and cameras.distortion.shape == (2, 5)
    with pytest.raises(InputDataError, match="uv_px"):
        undistort_points(np.zeros((4, 3, 2)), cameras)
    with pytest.raises(InputDataError, match="points_mm"):
        project(np.zeros((4, 2)), cameras)


def test_is_inside_image_uses_pixel_centre_origin() -> None:
    camera = Camera.create("left", **valid_fields())  # type: ignore[arg-type]
    width, height = IMAGE_SIZE
    inside = camera.is_inside_image([[-0.5, -0.5], [width - 0.5, height - 0.5], [-0.51, 3.0],
                                     [3.0, height - 0.49], [np.nan, 1.0]])
    np.testing.assert_array_equal(inside, [True, True, False, False, False])
