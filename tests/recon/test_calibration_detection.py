"""Tests of ChArUco detection on synthetic views rendered through known cameras."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lab.errors import InputDataError
from recon.calibration.board import CharucoBoard
from recon.calibration.detection import (
    BoardMismatchError,
    CharucoDetection,
    detect_charuco,
    detect_many,
)
from recon.calibration.render import BoardPose, random_board_poses, render_board_view
from recon.camera import Camera, look_at
from recon.projection import project

DISTORTION = (-0.2, 0.1, 1e-3, -2e-3, 0.0)




def facing_pose(board: CharucoBoard, centre_mm: tuple[float, float, float],
                tilt_deg: tuple[float, float, float]) -> BoardPose:
    """The board upright in the world xz plane, printed side towards -y (board x = world x,
    board y = world -z), rotated by ``tilt_deg`` (x, y, z Euler angles) about its centre."""
    upright = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    rotation = Rotation.from_euler("xyz", tilt_deg, degrees=True).as_matrix() @ upright
    middle = np.array([board.size_mm[0] / 2, board.size_mm[1] / 2, 0.0])
    return BoardPose(rotation, np.asarray(centre_mm) - rotation @ middle)


@pytest.fixture(scope="module")
def board(make_board) -> CharucoBoard:
    return make_board()


@pytest.fixture(scope="module")
def camera() -> Camera:
    return look_at("cam", (120.0, -520.0, 230.0), (0.0, 0.0, 0.0), focal_px=1200,
                   image_size=(1280, 1024), distortion=DISTORTION)


def corner_errors(detection: CharucoDetection, board: CharucoBoard, camera: Camera,
                  pose: BoardPose, shift_px: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Distances (px) between detected corners and the true projections (+ ``shift_px``)."""
    truth = project(pose.to_world(board.corner_points_mm), camera) + np.asarray(shift_px)
    return np.linalg.norm(detection.corners_px - truth[detection.ids], axis=1)


def test_detected_corners_match_projection_without_blur(board: CharucoBoard,
                                                        camera: Camera) -> None:
    pose = facing_pose(board, (40.0, 30.0, 60.0), (25.0, -15.0, 20.0))
    image = render_board_view(board, camera, *pose)
    assert image.shape == (1024, 1280) and image.dtype == np.uint8
    detection = detect_charuco(image, board)
    assert detection.corner_count == board.corner_count == 24
    np.testing.assert_array_equal(detection.ids, np.arange(24))
    assert detection.marker_count == board.definition.n_markers == 17
    errors = corner_errors(detection, board, camera, pose)
    assert np.median(errors) < 0.15 and errors.max() < 0.35
    # The pixel-centre convention: the same corners half a pixel off are clearly wrong.
    for shift in [(0.5, 0.0), (0.0, 0.5), (-0.5, -0.5)]:
        assert np.median(corner_errors(detection, board, camera, pose, shift)) > 0.35


def test_detected_corners_match_projection_with_blur_and_noise(board: CharucoBoard,
                                                               camera: Camera) -> None:
    pose = facing_pose(board, (-60.0, 50.0, -40.0), (-35.0, 30.0, -70.0))
    image = render_board_view(board, camera, *pose, blur_sigma_px=1.2, noise_sd=4.0,
                              rng=np.random.default_rng(7))
    detection = detect_charuco(image, board)
    assert detection.corner_count >= 20
    errors = corner_errors(detection, board, camera, pose)
    assert np.median(errors) < 0.5 and np.percentile(errors, 90) < 0.8
    assert np.median(corner_errors(detection, board, camera, pose, (0.5, 0.5))) > 0.5


def test_board_partly_out_of_view_gives_correct_subset(board: CharucoBoard,
                                                       camera: Camera) -> None:
    # Centre the board on the image's left edge: part of it lies outside the view.
    pose = facing_pose(board, (-330.0, 0.0, 140.0), (10.0, 20.0, 5.0))
    truth = project(pose.to_world(board.corner_points_mm), camera)
    assert 0 < camera.is_inside_image(truth).sum() < board.corner_count
    detection = detect_charuco(render_board_view(board, camera, *pose), board)
    assert 0 < detection.corner_count < board.corner_count
    assert np.all(camera.is_inside_image(truth[detection.ids]))
    assert np.median(corner_errors(detection, board, camera, pose)) < 0.2


def test_render_off_board_and_back_side_is_background(board: CharucoBoard,
                                                      camera: Camera) -> None:
    pose = facing_pose(board, (0.0, 0.0, 0.0), (0.0, 180.0, 0.0))  # upside down
    flipped = BoardPose(pose.rotation @ np.diag([1.0, -1.0, -1.0]), pose.translation_mm)
    back = render_board_view(board, camera, *flipped, background=77)  # its back: unprinted
    assert np.all(back == 77)
    front = render_board_view(board, camera, *pose, background=77, black=0, white=255)
    assert front[0, 0] == 77 and front.min() == 0 and front.max() == 255


def test_detection_output_shapes_and_image_types(board: CharucoBoard) -> None:
    empty = detect_charuco(np.full((120, 160), 200, np.uint8), board)
    assert empty.ids.shape == (0,) and empty.ids.dtype == np.int64
    assert empty.corners_px.shape == (0, 2) and empty.marker_count == 0
    image = board.render(2.0, 15.0)
    grey = detect_charuco(image, board)
    assert grey.corner_count == 24 and grey.corners_px.dtype == np.float64
    # Rendered flat at 2 px/mm: corner (x, y) mm is at ((x + 15) * 2 - 0.5, ...) px.
    expected = (board.corner_points_mm[grey.ids, :2] + 15.0) * 2.0 - 0.5
    assert np.abs(grey.corners_px - expected).max() < 0.1
    colour = detect_charuco(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), board)
    wide = detect_charuco(image.astype(np.uint16) * 16, board)
    assert colour == grey and wide == grey
    with pytest.raises(InputDataError, match="uint8"):
        detect_charuco(image.astype(np.float32), board)


def test_legacy_pattern_mismatch_names_the_fix(make_board) -> None:
    printed = make_board(squares_x=5, squares_y=6, legacy_pattern=True)
    defined = make_board(squares_x=5, squares_y=6, legacy_pattern=False)
    image = printed.render(2.5, 15.0)
    assert detect_charuco(image, defined).corner_count == 0  # the classic silent failure
    assert detect_charuco(image, defined).marker_count == 15
    fix = r"set legacy_pattern = true in the rig file's \[calibration_board\] table"
    with pytest.raises(BoardMismatchError, match=fix):
        detect_many([image], defined, processes=1)
    with pytest.raises(BoardMismatchError, match="set legacy_pattern = false"):
        detect_many([make_board(squares_x=5, squares_y=6).render(2.5, 15.0)] * 6, printed,
                    processes=1)
    assert detect_many([image], printed, processes=1)[0].corner_count == 20


def test_wrong_dictionary_and_wrong_squares_are_diagnosed(board: CharucoBoard, make_board) -> None:
    image = make_board(dictionary="DICT_5X5_100").render(2.5, 15.0)
    with pytest.raises(BoardMismatchError) as error:
        detect_many([image, image], board, processes=1)
    message = str(error.value)
    assert "no ArUco marker of dictionary 'DICT_4X4_50'" in message
    assert "7x5 squares" in message and 'dictionary = "DICT_5X5_50"' in message
    with pytest.raises(BoardMismatchError, match="is the board in view"):
        detect_many([np.full((100, 100), 128, np.uint8)], board, processes=1)
    with pytest.raises(BoardMismatchError, match=r"ids up to 16 .* ids 0\.\.9.*squares_x"):
        detect_many([board.render(2.5, 15.0)], make_board(squares_x=5, squares_y=4),
                    processes=1)
    unchecked = detect_many([image], board, processes=1, check_definition=False)
    assert unchecked[0].corner_count == 0


def test_detect_many_in_parallel_equals_sequential(board: CharucoBoard) -> None:
    camera = look_at("small", (0.0, -650.0, 200.0), (0.0, 0.0, 0.0), focal_px=700,
                     image_size=(640, 512), distortion=DISTORTION)
    poses = random_board_poses(board, camera, 6, seed=11, centre_mm=(0.0, 0.0, 0.0),
                               spread_mm=(80.0, 40.0, 60.0), max_tilt_deg=50.0)
    images = [render_board_view(board, camera, *pose, pixels_per_mm=6.0, supersampling=2,
                                blur_sigma_px=0.7, noise_sd=2.0, rng=np.random.default_rng(i))
              for i, pose in enumerate(poses)]
    sequential = [detect_charuco(image, board) for image in images]
    assert sum(d.corner_count > 0 for d in sequential) >= 5
    calls: list[tuple[int, int | None]] = []
    parallel = detect_many(iter(images), board.definition, processes=2, total=len(images),
                           progress=lambda done, total: calls.append((done, total)))
    assert parallel == sequential
    assert calls == [(i, 6) for i in range(1, 7)]
    for detection, pose in zip(sequential, poses, strict=True):
        if detection.corner_count:
            assert np.median(corner_errors(detection, board, camera, pose)) < 0.5
