"""Report images of a calibration (drawn with OpenCV, no plotting library): where each camera
saw board corners (the pre-flight coverage heat map) and the reprojection residuals as
vectors over the image. Pure functions from arrays to BGR uint8 images; the caller writes them.
"""

from __future__ import annotations

import cv2
import numpy as np

#: Output images are the camera image scaled by this factor (a 1280x1024 camera -> 640x512).
PLOT_SCALE = 0.5


def coverage_image(histogram: np.ndarray, image_size: tuple[int, int], title: str) -> np.ndarray:
    """The coverage heat map of one camera.

    Parameters
    ----------
    histogram
        (row, col) corners per image cell, row 0 at the image top (as
        :attr:`recon.calibration.solve.PreflightReport.coverage_histogram`).
    image_size
        (width, height) px of the camera.
    title
        Text drawn in the top-left corner.

    Returns
    -------
    np.ndarray
        (h, w, 3) BGR uint8; empty cells are dark red, covered cells from dim to bright green by
        their count (log scale), each labelled with its count.
    """
    width, height = (max(1, int(round(v * PLOT_SCALE))) for v in image_size)
    rows, cols = histogram.shape
    image = np.zeros((height, width, 3), np.uint8)
    top = max(float(np.log1p(histogram.max())), 1e-9)
    for r in range(rows):
        for c in range(cols):
            y0, y1 = r * height // rows, (r + 1) * height // rows
            x0, x1 = c * width // cols, (c + 1) * width // cols
            count = int(histogram[r, c])
            colour = (0, 0, 90) if count == 0 else (0, int(80 + 175 * np.log1p(count) / top), 0)
            image[y0:y1, x0:x1] = colour
            cv2.rectangle(image, (x0, y0), (x1 - 1, y1 - 1), (40, 40, 40), 1)
            cv2.putText(image, str(count), (x0 + 3, y1 - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (230, 230, 230), 1,
                        cv2.LINE_AA)
    cv2.putText(image, title, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def residual_image(uv_px: np.ndarray, residuals_px: np.ndarray, inlier: np.ndarray,
                   image_size: tuple[int, int], title: str, gain: float = 20.0) -> np.ndarray:
    """Reprojection residuals of one camera drawn as vectors at the detected corners.

    Parameters
    ----------
    uv_px
        (n, xy) detected corners, px.
    residuals_px
        (n, xy) projected minus detected, px (NaN: not solved, not drawn).
    inlier
        (n,) bool: inliers in grey-green, rejected outliers in red.
    image_size
        (width, height) px.
    title
        Text drawn in the top-left corner (the gain is appended).
    gain
        Drawing scale of the vectors (a 1 px residual is drawn ``gain`` px long before the
        image scaling).

    Returns
    -------
    np.ndarray
        (h, w, 3) BGR uint8 on a white background.
    """
    width, height = (max(1, int(round(v * PLOT_SCALE))) for v in image_size)
    image = np.full((height, width, 3), 255, np.uint8)
    finite = np.isfinite(residuals_px).all(axis=1) & np.isfinite(uv_px).all(axis=1)
    for good, colour in ((True, (60, 140, 60)), (False, (0, 0, 220))):
        chosen = finite & (inlier == good)
        start = (uv_px[chosen] + 0.5) * PLOT_SCALE - 0.5
        end = start + residuals_px[chosen] * gain * PLOT_SCALE
        for a, b in zip(start, end, strict=True):
            cv2.line(image, tuple(int(round(v)) for v in a), tuple(int(round(v)) for v in b), colour, 1,
                     cv2.LINE_AA)
            cv2.circle(image, tuple(int(round(v)) for v in a), 1, colour, -1)
    cv2.putText(image, f"{title}  (vectors x{gain:g})", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    return image
