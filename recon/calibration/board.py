"""ChArUco board geometry and true-scale rendering (raster PNG with DPI, vector PDF).

Board frame
-----------
The board frame is OpenCV's (>= 4.6) ChArUco object frame, in mm:

* origin at the outer corner of the chessboard pattern that is top-left on the printed board
  as ``cv2.aruco.CharucoBoard.generateImage`` (and :meth:`CharucoBoard.render`) draws it;
* x along a row of squares, to the right on the page (``squares_x`` squares);
* y down the page (``squares_y`` squares);
* z = x cross y, perpendicular to the board and pointing INTO the page, i.e. away from a
  camera that sees the printed side (such a camera has a negative board-frame z).

All board points lie in the plane z = 0. The inner chessboard corner with OpenCV's ChArUco id
``k = row * (squares_x - 1) + col`` (``row`` in ``0 .. squares_y - 2``, ``col`` in
``0 .. squares_x - 2``) is at ``((col + 1) * square_mm, (row + 1) * square_mm, 0)``, as
``getChessboardCorners()`` returns it. Marker geometry (which squares hold markers, with or
without ``legacy_pattern``) is taken from OpenCV's board object, never re-derived.

Raster images use the pixel-centre convention of the design: pixel ``(col, row)`` covers
``[col - 0.5, col + 0.5] x [row - 0.5, row + 0.5]`` in image coordinates, so a board point
``(x, y)`` mm is at image ``((x + margin_mm) * pixels_per_mm - 0.5, ...)``.
"""

from __future__ import annotations

import logging
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lab.errors import ConfigError, InputDataError
from lab.rig import CalibrationBoard

logger = logging.getLogger(__name__)

__all__ = ["MM_PER_INCH", "CharucoBoard", "aruco_dictionary"]

#: Millimetres per inch (DPI conversions).
MM_PER_INCH = 25.4
#: PDF user-space units (points) per mm.
_POINTS_PER_MM = 72.0 / MM_PER_INCH
#: Largest raster side accepted by :meth:`CharucoBoard.render` (px).
_MAX_RENDER_SIDE_PX = 32000


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """OpenCV's predefined ArUco dictionary called ``name`` (e.g. ``"DICT_4X4_50"``).

    Raises
    ------
    ConfigError
        If this OpenCV build has no such dictionary.
    """
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        raise ConfigError(f"calibration_board.dictionary: OpenCV {cv2.__version__} has no "
                          f"predefined ArUco dictionary {name!r}")
    return cv2.aruco.getPredefinedDictionary(code)


@dataclass(frozen=True)
class CharucoBoard:
    """A ChArUco board: the rig file's definition plus its geometry in the board frame.

    Build it with :meth:`from_definition`. It holds only the (picklable) definition; the
    OpenCV board object is made on demand by :meth:`opencv_board`. The board frame is
    described in the module docstring (origin at the top-left outer corner, x right, y down
    the page, z into the page, mm).

    Attributes
    ----------
    definition
        The ``[calibration_board]`` table of the rig file.
    """

    definition: CalibrationBoard

    @classmethod
    def from_definition(cls, definition: CalibrationBoard) -> CharucoBoard:
        """The board described by a rig file's ``[calibration_board]`` table.

        Raises
        ------
        ConfigError
            If ``definition`` is not a :class:`lab.rig.CalibrationBoard` or names a dictionary
            this OpenCV build does not have.
        """
        if not isinstance(definition, CalibrationBoard):
            raise ConfigError("calibration_board: expected a CalibrationBoard table, got "
                              f"{type(definition).__name__}")
        aruco_dictionary(definition.dictionary)
        return cls(definition)

    # ------------------------------------------------------------------ geometry

    @property
    def squares(self) -> tuple[int, int]:
        """``(squares_x, squares_y)``: squares along the board x and y axes."""
        return self.definition.squares_x, self.definition.squares_y

    @property
    def size_mm(self) -> tuple[float, float]:
        """Width (along x) and height (along y) of the chessboard pattern, mm."""
        side = self.definition.square_mm
        return self.definition.squares_x * side, self.definition.squares_y * side

    @property
    def corner_count(self) -> int:
        """Number of inner chessboard (ChArUco) corners, ``(squares_x-1) * (squares_y-1)``."""
        return (self.definition.squares_x - 1) * (self.definition.squares_y - 1)

    @property
    def corner_points_mm(self) -> np.ndarray:
        """Inner chessboard corners in the board frame, shape (corner, xyz) = (N, 3), mm.

        Row ``k`` is the corner with OpenCV's ChArUco id ``k``; z is 0. A new array.
        """
        columns = self.definition.squares_x - 1
        ids = np.arange(self.corner_count)
        points = np.zeros((self.corner_count, 3))
        points[:, 0] = (ids % columns + 1) * self.definition.square_mm
        points[:, 1] = (ids // columns + 1) * self.definition.square_mm
        return points

    @property
    def marker_ids(self) -> np.ndarray:
        """ArUco ids of the board's markers, shape (marker,), int, in OpenCV's board order."""
        return np.asarray(self.opencv_board().getIds(), dtype=np.int64).reshape(-1)

    @property
    def marker_corners_mm(self) -> np.ndarray:
        """Marker corners in the board frame, shape (marker, 4, xyz), mm.

        Marker order as :attr:`marker_ids`; corners in ArUco order (top-left, top-right,
        bottom-right, bottom-left on the page).
        """
        return np.asarray(self.opencv_board().getObjPoints(), dtype=np.float64).reshape(-1, 4, 3)

    def opencv_board(self) -> cv2.aruco.CharucoBoard:
        """A new ``cv2.aruco.CharucoBoard`` of this definition (legacy pattern flag set)."""
        definition = self.definition
        board = cv2.aruco.CharucoBoard(
            (definition.squares_x, definition.squares_y), float(definition.square_mm),
            float(definition.marker_mm), aruco_dictionary(definition.dictionary))
        board.setLegacyPattern(bool(definition.legacy_pattern))
        return board

    def describe(self) -> str:
        """One line for messages, e.g. ``'5x7 squares of 30 mm, 22 mm DICT_4X4_50 markers'``."""
        d = self.definition
        return (f"{d.squares_x}x{d.squares_y} squares of {d.square_mm:g} mm, {d.marker_mm:g} mm "
                f"{d.dictionary} markers, legacy_pattern = {str(d.legacy_pattern).lower()}")

    def _rectangles(self) -> list[tuple[float, float, float, float, float]]:
        """The printed pattern as filled axis-aligned rectangles in painting order.

        Each is ``(x0, y0, x1, y1, value)`` in board mm with ``value`` 0 (black) or 1 (white),
        painted over white paper: black squares, then each marker's black square, then its
        white bits (merged into horizontal runs).
        """
        side = self.definition.square_mm
        corners = self.marker_corners_mm
        lower, upper = corners[:, :, :2].min(axis=1), corners[:, :, :2].max(axis=1)
        rectangles: list[tuple[float, float, float, float, float]] = []
        for row in range(self.definition.squares_y):
            for col in range(self.definition.squares_x):
                centre = np.array([(col + 0.5) * side, (row + 0.5) * side])
                if not np.any(np.all((lower < centre) & (centre < upper), axis=1)):
                    rectangles.append((col * side, row * side, (col + 1) * side,
                                       (row + 1) * side, 0.0))
        dictionary = aruco_dictionary(self.definition.dictionary)
        cells = dictionary.markerSize + 2  # one black border bit on each side
        for marker_id, (x0, y0), (x1, _) in zip(self.marker_ids, lower, upper, strict=True):
            rectangles.append((x0, y0, x1, y0 + (x1 - x0), 0.0))
            cell = (x1 - x0) / cells
            bits = cv2.aruco.generateImageMarker(dictionary, int(marker_id), cells, borderBits=1)
            for bit_row in range(cells):
                white = np.flatnonzero(bits[bit_row] > 127)
                if white.size == 0:
                    continue
                breaks = np.flatnonzero(np.diff(white) > 1)
                for start, stop in zip(np.r_[white[0], white[breaks + 1]],
                                       np.r_[white[breaks], white[-1]], strict=True):
                    rectangles.append((x0 + start * cell, y0 + bit_row * cell,
                                       x0 + (stop + 1) * cell, y0 + (bit_row + 1) * cell, 1.0))
        return rectangles

    # ------------------------------------------------------------------ rendering

    def reflectance(self, pixels_per_mm: float, margin_mm: float = 0.0) -> np.ndarray:
        """The board at true scale as reflectance, 0 black .. 1 white, area anti-aliased.

        Each pixel holds the exact fraction of its area that is white (the pattern's
        rectangles are composited with exact pixel coverage), so edges are not quantised
        to the pixel grid.

        Parameters
        ----------
        pixels_per_mm
            Raster resolution, px per mm (> 0); a pixel is ``1 / pixels_per_mm`` mm wide.
        margin_mm
            White paper around the pattern on every side, mm (>= 0).

        Returns
        -------
        numpy.ndarray
            float32, shape (row, col) = ``(ceil((height + 2 margin) ppm), ceil((width + 2
            margin) ppm))``. Board point ``(x, y)`` mm is at image
            ``((x + margin_mm) * pixels_per_mm - 0.5, (y + margin_mm) * pixels_per_mm - 0.5)``
            (pixel-centre convention).

        Raises
        ------
        InputDataError
            If the resolution is not positive, the margin negative, or the raster too large.
        """
        if not np.isfinite(pixels_per_mm) or pixels_per_mm <= 0:
            raise InputDataError(f"pixels_per_mm must be a positive number, got {pixels_per_mm}")
        if not np.isfinite(margin_mm) or margin_mm < 0:
            raise InputDataError(f"margin_mm must be a number >= 0 mm, got {margin_mm}")
        width_mm, height_mm = self.size_mm
        shape = (int(np.ceil((height_mm + 2 * margin_mm) * pixels_per_mm - 1e-9)),
                 int(np.ceil((width_mm + 2 * margin_mm) * pixels_per_mm - 1e-9)))
        if max(shape) > _MAX_RENDER_SIDE_PX:
            raise InputDataError(
                f"rendering the board ({self.describe()}) at {pixels_per_mm:g} px/mm needs "
                f"{shape[1]}x{shape[0]} px, more than {_MAX_RENDER_SIDE_PX} px a side; lower "
                "pixels_per_mm (or the DPI)")
        image = np.ones(shape, dtype=np.float32)
        for x0, y0, x1, y1, value in self._rectangles():
            cols, col_cover = _coverage((x0 + margin_mm) * pixels_per_mm,
                                        (x1 + margin_mm) * pixels_per_mm, shape[1])
            rows, row_cover = _coverage((y0 + margin_mm) * pixels_per_mm,
                                        (y1 + margin_mm) * pixels_per_mm, shape[0])
            cover = np.outer(row_cover, col_cover).astype(np.float32)
            patch = image[rows, cols]
            patch += (np.float32(value) - patch) * cover
        return image

    def render(self, pixels_per_mm: float, margin_mm: float = 0.0) -> np.ndarray:
        """The board at true scale, uint8 (0 black, 255 white), shape (row, col).

        :meth:`reflectance` scaled to 0..255 and rounded; see it for the parameters, the
        image size and the pixel convention.
        """
        return np.rint(self.reflectance(pixels_per_mm, margin_mm) * 255).astype(np.uint8)

    def save_png(self, path: str | Path, dpi: float = 600.0, margin_mm: float = 10.0) -> Path:
        """Write the board as a greyscale PNG whose metadata (pHYs) states ``dpi``.

        Printed at 100 % ("actual size", no "fit to page") the squares are ``square_mm``
        wide; the pHYs chunk stores whole pixels per metre, so the scale error is below
        ``1e-4`` relative for any DPI above 10.

        Parameters
        ----------
        path
            Output file (``.png``).
        dpi
            Print resolution, dots per inch.
        margin_mm
            White margin around the pattern, mm.

        Returns
        -------
        pathlib.Path
            The written path.
        """
        image = self.render(dpi / MM_PER_INCH, margin_mm)
        ok, encoded = cv2.imencode(".png", image)
        if not ok:
            raise InputDataError(f"cannot encode the board image for {path}")
        data = encoded.tobytes()
        per_metre = round(dpi / MM_PER_INCH * 1000.0)
        payload = struct.pack(">IIB", per_metre, per_metre, 1)  # unit 1 = metre
        chunk = (struct.pack(">I", len(payload)) + b"pHYs" + payload
                 + struct.pack(">I", zlib.crc32(b"pHYs" + payload) & 0xFFFFFFFF))
        header_end = 8 + 25  # PNG signature, then the IHDR chunk (13 bytes of data + 12)
        path = Path(path)
        path.write_bytes(data[:header_end] + chunk + data[header_end:])
        logger.info("wrote ChArUco board %s (%dx%d px at %g dpi) to %s", self.describe(),
                    image.shape[1], image.shape[0], dpi, path)
        return path

    def save_pdf(self, path: str | Path, margin_mm: float = 10.0, *,
                 caption: bool = True) -> Path:
        """Write the board as a one-page vector PDF at true scale (page = board + margins).

        The squares and marker bits are filled rectangles in PDF points (1/72 inch), so a
        print at 100 % ("actual size") is exact at any printer resolution.

        Parameters
        ----------
        path
            Output file (``.pdf``).
        margin_mm
            White margin around the pattern, mm (the page is the pattern plus margins).
        caption
            Print the board definition in the bottom margin (when it is at least 5 mm).

        Returns
        -------
        pathlib.Path
            The written path.
        """
        if not np.isfinite(margin_mm) or margin_mm < 0:
            raise InputDataError(f"margin_mm must be a number >= 0 mm, got {margin_mm}")
        width_mm, height_mm = self.size_mm
        page_w, page_h = width_mm + 2 * margin_mm, height_mm + 2 * margin_mm
        commands = []
        for x0, y0, x1, y1, value in self._rectangles():
            commands.append(f"{value:g} g {(x0 + margin_mm) * _POINTS_PER_MM:.4f} "
                            f"{(page_h - margin_mm - y1) * _POINTS_PER_MM:.4f} "
                            f"{(x1 - x0) * _POINTS_PER_MM:.4f} {(y1 - y0) * _POINTS_PER_MM:.4f} re f")
        if caption and margin_mm >= 5.0:
            text = (f"ChArUco {self.describe()} - print at 100 % (actual size)")
            text = text.replace("\\", "\\\\").replace("(", "\\(").replace(")", "\\)")
            size = min(8.0, margin_mm * _POINTS_PER_MM * 0.5)
            commands.append(f"0 g BT /F1 {size:.2f} Tf {margin_mm * _POINTS_PER_MM:.4f} "
                            f"{margin_mm * 0.3 * _POINTS_PER_MM:.4f} Td ({text}) Tj ET")
        content = zlib.compress("\n".join(commands).encode("latin-1"))
        objects = [
            b"<< /Type /Catalog /Pages 2 0 R >>",
            b"<< /Type /Pages /Kids [3 0 R] /Count 1 >>",
            (f"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {page_w * _POINTS_PER_MM:.4f} "
             f"{page_h * _POINTS_PER_MM:.4f}] /Contents 4 0 R /Resources << /Font << /F1 5 0 R "
             ">> >> >>").encode("ascii"),
            f"<< /Length {len(content)} /Filter /FlateDecode >>\nstream\n".encode("ascii")
            + content + b"\nendstream",
            b"<< /Type /Font /Subtype /Type1 /BaseFont /Helvetica >>",
        ]
        out = bytearray(b"%PDF-1.4\n%\xe2\xe3\xcf\xd3\n")
        offsets = []
        for number, body in enumerate(objects, start=1):
            offsets.append(len(out))
            out += f"{number} 0 obj\n".encode("ascii") + body + b"\nendobj\n"
        xref = len(out)
        out += f"xref\n0 {len(objects) + 1}\n0000000000 65535 f \n".encode("ascii")
        out += b"".join(f"{offset:010d} 00000 n \n".encode("ascii") for offset in offsets)
        out += (f"trailer\n<< /Size {len(objects) + 1} /Root 1 0 R >>\nstartxref\n{xref}\n"
                "%%EOF\n").encode("ascii")
        path = Path(path)
        path.write_bytes(bytes(out))
        logger.info("wrote ChArUco board %s (%.1f x %.1f mm page) to %s", self.describe(),
                    page_w, page_h, path)
        return path


def _coverage(start: float, stop: float, length: int) -> tuple[slice, np.ndarray]:
    """Pixels overlapped by the interval ``[start, stop]`` (in pixel-edge units, pixel ``i``
    spanning ``[i, i + 1]``) and the overlapped fraction of each, clipped to ``0 .. length``."""
    first = max(int(np.floor(start)), 0)
    last = min(int(np.ceil(stop)), length)
    edges = np.arange(first, last + 1, dtype=np.float64)
    cover = np.clip(np.minimum(edges[1:], stop) - np.maximum(edges[:-1], start), 0.0, 1.0)
    return slice(first, max(last, first)), cover
