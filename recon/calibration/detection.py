"""ChArUco corner detection in images, one at a time or over many frames in parallel.

Detection uses OpenCV's >= 4.8 API, ``cv2.aruco.CharucoDetector(board).detectBoard``, whose
output shapes differ between OpenCV versions (``(k, 1, 2)`` in 4.x, ``(k, 2)`` in 5.x,
``None`` when nothing is found); :class:`CharucoDetection` normalises them. Corner
coordinates are px with the origin at the centre of the top-left pixel, which is OpenCV's
own convention, so no shift is applied.

:func:`detect_many` also diagnoses a board definition that does not match the printed
board, the classic silent failure of ChArUco calibration, and raises
:class:`BoardMismatchError` saying what to change in the rig file's ``[calibration_board]``:

* markers are found but no corner interpolates, while the opposite ``legacy_pattern`` flag
  finds corners: set ``legacy_pattern = true`` (or ``false``);
* no marker of the board's dictionary is found in any image: the message names the
  dictionary, the board and, when a few sampled images show markers of another predefined
  dictionary, that one;
* markers are found but never any corner, for any flag: the squares (or sizes) do not
  match; marker ids beyond the board's are named.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from lab.errors import ConfigError, InputDataError
from lab.rig import ARUCO_DICTIONARIES, CalibrationBoard
from recon.calibration.board import CharucoBoard, aruco_dictionary

logger = logging.getLogger(__name__)

__all__ = ["BoardMismatchError", "CharucoDetection", "detect_charuco", "detect_many"]

#: Frames with at least this many of the board's markers and no corner count as evidence of
#: a wrong ``legacy_pattern`` flag (fewer markers can legitimately give no corner).
MIN_MARKERS_FOR_DIAGNOSIS = 3
#: Frames with markers needed before :func:`detect_many` stops early on a wrong flag.
DIAGNOSIS_FRAMES = 5
#: Frames kept (uniformly sampled) to look for markers of another dictionary.
_SAMPLED_FRAMES = 3


class BoardMismatchError(ConfigError):
    """The rig file's ``[calibration_board]`` does not describe the board in the images."""


@dataclass(frozen=True)
class CharucoDetection:
    """ChArUco corners found in one image.

    Attributes
    ----------
    ids
        Corner ids, shape (k,), int64, ascending; row ``i`` of
        :attr:`recon.calibration.board.CharucoBoard.corner_points_mm` is corner ``i``.
    corners_px
        Corner positions, shape (k, xy), float64, px (origin at the centre of the top-left
        pixel), in the order of ``ids``.
    marker_count
        Number of detected ArUco markers that belong to the board.
    marker_ids
        Ids of every detected marker of the board's dictionary (board or not), shape (m,),
        int64, ascending.
    """

    ids: np.ndarray
    corners_px: np.ndarray
    marker_count: int
    marker_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def corner_count(self) -> int:
        """Number of detected corners, k."""
        return int(self.ids.size)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CharucoDetection):
            return NotImplemented
        return (self.marker_count == other.marker_count
                and np.array_equal(self.ids, other.ids)
                and np.array_equal(self.corners_px, other.corners_px)
                and np.array_equal(self.marker_ids, other.marker_ids))

    __hash__ = None  # type: ignore[assignment]


def _grey(image: np.ndarray) -> np.ndarray:
    """A uint8 single-channel view or copy of an image (uint8/uint16, grey/BGR/BGRA)."""
    array = np.asarray(image)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim == 3 and array.shape[2] in (3, 4) and array.dtype in (np.uint8, np.uint16):
        array = cv2.cvtColor(array, cv2.COLOR_BGR2GRAY if array.shape[2] == 3
                             else cv2.COLOR_BGRA2GRAY)
    if array.ndim != 2 or array.dtype not in (np.uint8, np.uint16) or 0 in array.shape:
        raise InputDataError(
            "ChArUco detection: expected a non-empty uint8 or uint16 image of shape (row, col) "
            f"or (row, col, 3|4) (BGR), got dtype {array.dtype} shape {array.shape}")
    if array.dtype == np.uint16:
        peak = max(int(array.max()), 1)
        array = np.clip(np.rint(array.astype(np.float64) * (255.0 / peak)), 0,
                        255).astype(np.uint8)
    return np.ascontiguousarray(array)


def make_detector(board: CharucoBoard) -> cv2.aruco.CharucoDetector:
    """An OpenCV ChArUco detector for ``board`` with default detector parameters."""
    return cv2.aruco.CharucoDetector(board.opencv_board())


def detect_charuco(image: np.ndarray, board: CharucoBoard, *,
                   detector: cv2.aruco.CharucoDetector | None = None) -> CharucoDetection:
    """Detect the ChArUco corners of ``board`` in one image.

    Parameters
    ----------
    image
        Shape (row, col) grey or (row, col, 3|4) BGR(A), uint8 or uint16 (scaled to 8 bits).
    board
        The board.
    detector
        A detector from :func:`make_detector` for this board, to reuse over many images.

    Returns
    -------
    CharucoDetection
        Empty (k = 0) when no corner is found; see :func:`detect_many` for diagnostics.

    Raises
    ------
    InputDataError
        If ``image`` is not an image of a supported type.
    """
    grey = _grey(image)
    detector = make_detector(board) if detector is None else detector
    corners, ids, _, marker_ids = detector.detectBoard(grey)
    found = np.zeros(0, np.int64) if marker_ids is None \
        else np.sort(np.asarray(marker_ids, dtype=np.int64).reshape(-1))
    marker_count = int(np.count_nonzero(found < board.definition.n_markers))
    if ids is None or corners is None or np.size(ids) == 0:
        return CharucoDetection(np.zeros(0, np.int64), np.zeros((0, 2)), marker_count, found)
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    order = np.argsort(ids, kind="stable")
    return CharucoDetection(ids[order], corners[order], marker_count, found)


def _opposite_legacy(board: CharucoBoard) -> CharucoBoard:
    return CharucoBoard(board.definition.model_copy(
        update={"legacy_pattern": not board.definition.legacy_pattern}))


class _Detector:
    """Detection of one board plus the opposite-legacy-flag check, as run in a worker."""

    def __init__(self, board: CharucoBoard) -> None:
        self.board = board
        self.detector = make_detector(board)
        # The legacy flag only changes boards with an even number of rows.
        self.opposite = _opposite_legacy(board) if board.definition.squares_y % 2 == 0 else None
        self.opposite_detector = None if self.opposite is None else make_detector(self.opposite)

    def __call__(self, image: np.ndarray) -> tuple[CharucoDetection, int]:
        """The detection and, for a frame with markers but no corner, the number of corners
        found with the opposite legacy flag (else 0)."""
        detection = detect_charuco(image, self.board, detector=self.detector)
        if (self.opposite is None or detection.corner_count
                or detection.marker_count < MIN_MARKERS_FOR_DIAGNOSIS):
            return detection, 0
        return detection, detect_charuco(image, self.opposite,
                                         detector=self.opposite_detector).corner_count


_WORKER: dict[str, _Detector] = {}


def _worker_init(board: CharucoBoard) -> None:
    cv2.setNumThreads(1)  # one detection per process; the pool supplies the parallelism
    _WORKER["detector"] = _Detector(board)


def _worker_detect(image: np.ndarray) -> tuple[CharucoDetection, int]:
    return _WORKER["detector"](image)


def _flag(value: bool) -> str:
    return "true" if value else "false"


class _Diagnosis:
    """Running evidence that the board definition does not match the images."""

    def __init__(self, board: CharucoBoard) -> None:
        self.board = board
        self.frames = 0
        self.frames_with_markers = 0
        self.frames_with_any_marker = 0
        self.frames_with_corners = 0
        self.frames_fixed_by_flip = 0
        self.largest_marker_id = -1
        self.samples: list[np.ndarray] = []
        self._rng = np.random.default_rng(0)

    def add(self, image: np.ndarray, detection: CharucoDetection, flipped_corners: int) -> None:
        self.frames += 1
        if len(self.samples) < _SAMPLED_FRAMES:  # reservoir sample of the frames
            self.samples.append(image)
        elif (slot := int(self._rng.integers(self.frames))) < _SAMPLED_FRAMES:
            self.samples[slot] = image
        self.frames_with_markers += detection.marker_count > 0
        self.frames_with_any_marker += detection.marker_ids.size > 0
        self.frames_with_corners += detection.corner_count > 0
        self.frames_fixed_by_flip += flipped_corners > 0
        if detection.marker_ids.size:
            self.largest_marker_id = max(self.largest_marker_id, int(detection.marker_ids[-1]))
        if self.frames_with_markers >= DIAGNOSIS_FRAMES:
            self._check_legacy()

    def _check_legacy(self) -> None:
        if self.frames_with_corners or not self.frames_fixed_by_flip:
            return
        wanted = not self.board.definition.legacy_pattern
        raise BoardMismatchError(
            f"calibration_board: ArUco markers were found in {self.frames_with_markers} of "
            f"{self.frames} images but no ChArUco corner could be interpolated with "
            f"legacy_pattern = {_flag(not wanted)}, while legacy_pattern = {_flag(wanted)} "
            f"finds corners in {self.frames_fixed_by_flip} of them: set "
            f"legacy_pattern = {_flag(wanted)} in the rig file's [calibration_board] table "
            f"(boards from OpenCV < 4.6 with an even number of rows use the legacy pattern)")

    def finish(self) -> None:
        if self.frames == 0 or self.frames_with_corners:
            return
        self._check_legacy()
        definition = self.board.definition
        if self.frames_with_any_marker == 0:
            found = _other_dictionary(self.samples, definition.dictionary)
            hint = (f"; the sampled images show markers of {found[0]} ({found[1]} markers): set "
                    f"dictionary = \"{found[0]}\" if that is the board" if found else
                    "; is the board in view, lit and in focus?")
            raise BoardMismatchError(
                f"calibration_board: no ArUco marker of dictionary {definition.dictionary!r} "
                f"was found in any of {self.frames} images, so the board "
                f"({self.board.describe()}) was never seen{hint} (check squares_x, "
                "squares_y and dictionary in the rig file's [calibration_board] table)")
        beyond = (f"; marker ids up to {self.largest_marker_id} were seen but this board has "
                  f"ids 0..{definition.n_markers - 1}"
                  if self.largest_marker_id >= definition.n_markers else "")
        raise BoardMismatchError(
            f"calibration_board: markers of {definition.dictionary!r} were found in "
            f"{self.frames_with_any_marker} of {self.frames} images but no ChArUco corner "
            f"was ever interpolated{beyond}: the rig file's [calibration_board] table "
            f"({self.board.describe()}) does not match the printed board, or the board was "
            "never well in view; check squares_x, squares_y, legacy_pattern and the ratio "
            "marker_mm / square_mm")


def _other_dictionary(images: list[np.ndarray], exclude: str) -> tuple[str, int] | None:
    """The predefined dictionary with the most markers in ``images`` (smallest such), if any."""
    best: tuple[int, int, str] | None = None
    greys = [_grey(image) for image in images]
    for name, size in ARUCO_DICTIONARIES.items():
        if name == exclude:
            continue
        detector = cv2.aruco.ArucoDetector(aruco_dictionary(name))
        count = 0
        for grey in greys:
            _, ids, _ = detector.detectMarkers(grey)
            count += 0 if ids is None else int(np.size(ids))
        if count and (best is None or (count, -size) > (best[0], -best[1])):
            best = (count, size, name)
    return None if best is None else (best[2], best[0])


def detect_many(frames: Iterable[np.ndarray], board: CharucoBoard | CalibrationBoard, *,
                processes: int | None = None,
                progress: Callable[[int, int | None], None] | None = None,
                total: int | None = None, check_definition: bool = True
                ) -> list[CharucoDetection]:
    """Detect ChArUco corners in many frames, in parallel, keeping the frame order.

    Frames are consumed lazily (at most a few per process are in flight), so a video
    reader's iterator can be passed directly. The pool uses the ``spawn`` start method with
    a top-level worker, so it is safe from any thread and on every platform.

    Parameters
    ----------
    frames
        Images as :func:`detect_charuco` takes them, or an iterator of them.
    board
        The board, or the rig file's ``[calibration_board]`` table.
    processes
        Worker processes; 1 detects in this process (no pool); None uses every CPU.
    progress
        Called as ``progress(done, total)`` after each frame; ``total`` is ``len(frames)``
        when it has one, else the ``total`` argument (possibly None).
    total
        Number of frames, for ``progress`` when ``frames`` has no length.
    check_definition
        Diagnose a board definition that does not match the images (see the module
        docstring) and raise :class:`BoardMismatchError`; a wrong ``legacy_pattern`` is
        reported as soon as :data:`DIAGNOSIS_FRAMES` frames with markers have been seen.

    Returns
    -------
    list of CharucoDetection
        One per frame, in order.

    Raises
    ------
    BoardMismatchError
        If ``check_definition`` and the definition does not match (see above).
    InputDataError
        If a frame is not an image of a supported type or ``processes`` is not positive.
    """
    board = board if isinstance(board, CharucoBoard) else CharucoBoard.from_definition(board)
    if processes is None:
        processes = os.cpu_count() or 1
    if int(processes) != processes or processes < 1:
        raise InputDataError(f"detect_many: processes must be an integer >= 1, got {processes}")
    if total is None and hasattr(frames, "__len__"):
        total = len(frames)  # type: ignore[arg-type]
    diagnosis = _Diagnosis(board) if check_definition else None
    results: list[CharucoDetection] = []

    def record(image: np.ndarray, outcome: tuple[CharucoDetection, int]) -> None:
        results.append(outcome[0])
        if diagnosis is not None:
            diagnosis.add(image, *outcome)
        if progress is not None:
            progress(len(results), total)

    if processes == 1:
        detector = _Detector(board)
        for image in frames:
            record(image, detector(image))
    else:
        context = multiprocessing.get_context("spawn")
        pending: deque[tuple[np.ndarray, Any]] = deque()
        with context.Pool(int(processes), initializer=_worker_init, initargs=(board,)) as pool:
            for image in frames:
                pending.append((image, pool.apply_async(_worker_detect, (image,))))
                if len(pending) >= 4 * processes:
                    done_image, handle = pending.popleft()
                    record(done_image, handle.get())
            while pending:
                done_image, handle = pending.popleft()
                record(done_image, handle.get())
    if diagnosis is not None:
        diagnosis.finish()
    found = sum(result.corner_count for result in results)
    logger.info("ChArUco detection: %d corners in %d of %d frames (%s)", found,
                sum(result.corner_count > 0 for result in results), len(results),
                board.describe())
    return results
