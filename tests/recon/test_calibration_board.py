"""Tests of recon.calibration.board (geometry, true-scale rendering) and board poses."""

from __future__ import annotations

import re
import struct
import zlib

import cv2
import numpy as np
import pytest

from lab.errors import ConfigError, InputDataError
from recon.calibration.board import MM_PER_INCH, CharucoBoard
from recon.calibration.render import random_board_poses
from recon.camera import look_at


@pytest.mark.parametrize("squares_x, squares_y, legacy", [(7, 5, False), (5, 6, False),
                                                          (5, 6, True), (4, 4, True)])
def test_corner_points_match_opencv(squares_x: int, squares_y: int, legacy: bool,
                                    make_board) -> None:
    board = make_board(squares_x=squares_x, squares_y=squares_y, square_mm=25.0,
                       marker_mm=18.0, legacy_pattern=legacy)
    expected = board.opencv_board().getChessboardCorners()
    assert board.corner_points_mm.shape == ((squares_x - 1) * (squares_y - 1), 3)
    np.testing.assert_allclose(board.corner_points_mm, expected, atol=1e-9)
    # id 1 is one square to the right of id 0 (x along a row), id squares_x - 1 one below.
    np.testing.assert_allclose(board.corner_points_mm[[0, 1, squares_x - 1]],
                               [[25, 25, 0], [50, 25, 0], [25, 50, 0]])


@pytest.mark.parametrize("legacy", [False, True])
def test_render_equals_opencv_generate_image_at_whole_pixels(legacy: bool, make_board) -> None:
    """At 4 px per mm a 30 mm square is 120 px: no partial pixels, so OpenCV's drawing
    is the exact answer (legacy and modern layouts, both marker placements)."""
    board = make_board(squares_x=5, squares_y=6, square_mm=30.0, marker_mm=22.5,
                       legacy_pattern=legacy)
    image = board.render(4.0)
    assert image.shape == (720, 600) and image.dtype == np.uint8
    expected = board.opencv_board().generateImage((600, 720), marginSize=0, borderBits=1)
    np.testing.assert_array_equal(image, expected)


def _edges(profile: np.ndarray) -> np.ndarray:
    """Sub-pixel positions (px, pixel-centre convention) of the steps of a 0..1 profile.

    Exact for area-anti-aliased steps more than 6 px apart: within 3 px of a step, the
    dark (or light) area of the pixels is the distance from the window start to the edge.
    """
    above = profile > 0.5
    edges = []
    for index in np.flatnonzero(above[1:] != above[:-1]):
        window = profile[index - 2:index + 4]
        dark_after = window[0] > 0.5
        edges.append(index - 2.5 + float(np.sum(window if dark_after else 1.0 - window)))
    return np.array(edges)


def test_render_is_true_scale_at_fractional_resolution(make_board) -> None:
    board = make_board(square_mm=30.0, marker_mm=22.0)
    pixels_per_mm, margin_mm = 5.3, 7.0
    reflectance = board.reflectance(pixels_per_mm, margin_mm)
    width_mm, height_mm = board.size_mm
    assert reflectance.shape == (int(np.ceil((height_mm + 14) * 5.3)),
                                 int(np.ceil((width_mm + 14) * 5.3)))
    # A row through the white rim above the markers of the top row of squares: black
    # squares alternate with white ones, edges exactly at multiples of square_mm.
    row = round((margin_mm + 2.0) * pixels_per_mm - 0.5)
    edges = _edges(reflectance[row].astype(np.float64))
    expected = (margin_mm + 30.0 * np.arange(8)) * pixels_per_mm - 0.5
    # The first edge is paper -> the top-left black square; the board has 7 squares.
    np.testing.assert_allclose(edges, expected, atol=1e-4)
    square_px = np.diff(edges)
    assert np.all(np.abs(square_px - 30.0 * pixels_per_mm) < 1.0)
    rendered = board.render(pixels_per_mm, margin_mm)
    np.testing.assert_array_equal(rendered, np.rint(reflectance * 255).astype(np.uint8))


def test_save_png_round_trips_with_dpi(tmp_path, make_board) -> None:
    board = make_board()
    path = board.save_png(tmp_path / "board.png", dpi=150, margin_mm=10.0)
    data = path.read_bytes()
    read = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(read, board.render(150 / MM_PER_INCH, 10.0))
    position = data.index(b"pHYs")
    assert position < data.index(b"IDAT")
    x_per_m, y_per_m, unit = struct.unpack(">IIB", data[position + 4:position + 13])
    assert (x_per_m, y_per_m, unit) == (5906, 5906, 1)  # 150 dpi = 5905.5 px/m
    (crc,) = struct.unpack(">I", data[position + 13:position + 17])
    assert crc == zlib.crc32(data[position:position + 13]) & 0xFFFFFFFF
    # Printed at 150 dpi, a square is 30 mm: 177.2 px.
    assert read.shape[1] == int(np.ceil((210 + 20) * 150 / MM_PER_INCH))


def test_save_pdf_is_true_scale_vector(tmp_path, make_board) -> None:
    board = make_board()
    data = board.save_pdf(tmp_path / "board.pdf", margin_mm=10.0).read_bytes()
    assert data.startswith(b"%PDF-1.4") and data.rstrip().endswith(b"%%EOF")
    points_per_mm = 72 / 25.4
    media = re.search(rb"/MediaBox \[0 0 ([0-9.]+) ([0-9.]+)\]", data)
    assert media is not None
    np.testing.assert_allclose([float(media[1]), float(media[2])],
                               [230 * points_per_mm, 170 * points_per_mm], atol=1e-3)
    # The cross-reference table points at every object.
    xref = int(data.rsplit(b"startxref", 1)[1].split()[0])
    offsets = [int(line.split()[0]) for line in data[xref:].split(b"\n")[3:8]]
    for number, offset in enumerate(offsets, start=1):
        assert data[offset:].startswith(f"{number} 0 obj".encode())
    stream = data.split(b"stream\n", 1)[1].rsplit(b"\nendstream", 1)[0]
    content = zlib.decompress(stream).decode("latin-1")
    rects = re.findall(r"([01]) g ([-0-9.]+) ([-0-9.]+) ([0-9.]+) ([0-9.]+) re f", content)
    black_squares = [r for r in rects if r[0] == "0" and abs(float(r[3]) - 30 * points_per_mm)
                     < 1e-3]
    assert len(black_squares) == 7 * 5 - board.definition.n_markers
    # The top-left square is black (modern layout, odd rows): x = margin, top at margin.
    x, y, _, h = map(float, black_squares[0][1:])
    np.testing.assert_allclose([x, y + h], [10 * points_per_mm, 160 * points_per_mm], atol=1e-3)
    assert "print at 100 %" in content


def test_invalid_inputs_are_reported(make_board) -> None:
    with pytest.raises(ConfigError, match="CalibrationBoard"):
        CharucoBoard.from_definition({"type": "charuco"})  # type: ignore[arg-type]
    board = make_board()
    with pytest.raises(InputDataError, match="pixels_per_mm"):
        board.render(0.0)
    with pytest.raises(InputDataError, match="margin_mm"):
        board.render(1.0, -1.0)
    with pytest.raises(InputDataError, match="lower pixels_per_mm"):
        board.render(1000.0)


def test_random_board_poses_are_deterministic_and_face_a_camera(make_board) -> None:
    board = make_board()
    cameras = [look_at(name, position, (0, 0, 100), focal_px=1000, image_size=(640, 512))
               for name, position in [("a", (800, 0, 500)), ("b", (-800, 0, 500)),
                                      ("c", (0, 900, 400))]]
    poses = random_board_poses(board, cameras, 40, seed=3)
    again = random_board_poses(board, cameras, 40, seed=3)
    other = random_board_poses(board, cameras, 40, seed=4)
    assert len(poses) == 40
    for pose, same in zip(poses, again, strict=True):
        np.testing.assert_array_equal(pose.rotation, same.rotation)
        np.testing.assert_array_equal(pose.translation_mm, same.translation_mm)
    assert not np.allclose(poses[0].translation_mm, other[0].translation_mm)
    centres = np.array([camera.centre_mm for camera in cameras])
    tilts = []
    for pose in poses:
        np.testing.assert_allclose(pose.rotation.T @ pose.rotation, np.eye(3), atol=1e-12)
        assert np.linalg.det(pose.rotation) == pytest.approx(1.0)
        middle = pose.to_world([105.0, 75.0, 0.0])
        # Centred in the default box around the axes' meeting point (0, 0, 100).
        assert np.all(np.abs(middle - [0, 0, 100]) <= [224, 224, 112])
        front = -pose.rotation[:, 2]  # the printed side faces board -z
        to_cameras = (centres - middle) / np.linalg.norm(centres - middle, axis=1)[:, None]
        tilts.append(np.degrees(np.arccos(np.clip(to_cameras @ front, -1, 1))).min())
    assert max(tilts) <= 60.0 + 1e-9 and max(tilts) > 30.0  # varied, never beyond 60 deg
    with pytest.raises(InputDataError, match="centre_mm"):
        random_board_poses(board, cameras[0], 2)
