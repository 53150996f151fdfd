"""``lab calibrate``: ChArUco recordings -> board detections -> pre-flight -> bundle adjustment
-> arena frame -> a calibration run, with report images.

The steps are the algorithms of :mod:`recon.calibration` (which never touch files); this
module reads the recordings (one video file or image folder per camera), stores the board
detections as soon as they exist (``/board_detection/<name>``, so a failed solve never costs
the detection again), and the result as ``/calibration/<name>``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lab.errors import InputDataError, MissingDataError, RunExistsError
from lab.hdf5_filters import require_filters
from lab.rig import Rig, parse_rig
from lab.session import Session, check_run_name
from recon.calibration.solve import (
    BoardObservations,
    CalibrationOptions,
    CalibrationResult,
    PreflightReport,
    arena_frame_for_floor_view,
    calibrate,
    preflight,
)

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm")
#: progress(stage, done, total)
CalibrationProgress = Callable[[str, int, int], None]


# ------------------------------------------------------------------------------ recordings
@dataclass(frozen=True)
class FrameSource:
    """One camera's calibration recording: a video file, a folder of images (sorted by name),
    or the raw frames a ``lab capture --board`` session stored.

    Attributes
    ----------
    path
        The file or folder.
    frame_count
        Number of frames.
    images
        The image files of a folder (empty otherwise).
    dataset
        For a recorded session: the frames dataset (``/acquisition/cameras/<cam>/frames``).
    rows
        For a recorded session: the rows of ``dataset`` that make the recording, in order.
    """

    path: Path
    frame_count: int
    images: tuple[Path, ...] = ()
    dataset: str = ""
    rows: tuple[int, ...] = ()

    @classmethod
    def from_recording(cls, path: str | os.PathLike[str], cameras: Sequence[str]) -> dict[str, FrameSource]:
        """Every camera's frames stored in the recorded session ``path``, aligned by trigger.

        Only triggers that every camera stored a frame for are used (a frame one camera
        dropped removes that view from all), so view k is the same instant in every camera.
        """
        import h5py

        path = Path(path)
        positions: dict[str, np.ndarray] = {}
        try:
            with h5py.File(path, "r") as file:
                for camera in cameras:
                    base = f"/acquisition/cameras/{camera}"
                    if f"{base}/frames" not in file or f"{base}/trigger_index" not in file:
                        raise InputDataError(f"camera {camera!r}: recording '{path}' has no {base}/frames with "
                                             "trigger_index (record it with `lab capture --board`)")
                    index = file[f"{base}/trigger_index"][:]
                    positions[camera] = index
        except OSError as exc:
            raise InputDataError(f"cannot read recording '{path}': {exc}") from exc
        common = None
        for index in positions.values():
            valid = index[index >= 0]
            common = valid if common is None else np.intersect1d(common, valid)
        if common is None or common.size == 0:
            raise InputDataError(f"recording '{path}' has no trigger that every camera stored a frame for")
        out = {}
        for camera, index in positions.items():
            where = {int(t): k for k, t in enumerate(index) if t >= 0}
            rows = tuple(where[int(t)] for t in common)
            out[camera] = cls(path, len(rows), dataset=f"/acquisition/cameras/{camera}/frames", rows=rows)
        return out

    @classmethod
    def open(cls, path: str | os.PathLike[str], camera: str) -> FrameSource:
        """Check that ``path`` is a readable recording and count its frames."""
        path = Path(path)
        if path.is_dir():
            images = tuple(sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES))
            if not images:
                raise InputDataError(f"camera {camera!r}: folder '{path}' holds no images "
                                     f"({', '.join(IMAGE_SUFFIXES)})")
            return cls(path, len(images), images)
        if not path.is_file():
            raise InputDataError(f"camera {camera!r}: recording '{path}' does not exist")
        capture = cv2.VideoCapture(str(path))
        try:
            ok, _ = capture.read() if capture.isOpened() else (False, None)
            if not ok:
                raise InputDataError(f"camera {camera!r}: '{path}' is not a video OpenCV can read "
                                     "(give a video file or a folder of images)")
            count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        finally:
            capture.release()
        if count <= 0:
            count = sum(1 for _ in cls(path, 0).frames(1))
        return cls(path, count)

    def frames(self, step: int) -> Iterator[np.ndarray]:
        """Every ``step``-th frame as a greyscale uint8 image."""
        if self.dataset:
            import h5py

            with h5py.File(self.path, "r") as file:
                frames = file[self.dataset]
                require_filters(frames, str(self.path))
                for row in self.rows[::step]:
                    yield frames[row]
            return
        if self.images:
            for image_path in self.images[::step]:
                image = cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE)
                if image is None:
                    raise InputDataError(f"image '{image_path}' cannot be read")
                yield image
            return
        capture = cv2.VideoCapture(str(self.path))
        try:
            index = 0
            while True:
                ok, frame = capture.read()
                if not ok:
                    break
                if index % step == 0:
                    yield cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
                index += 1
        finally:
            capture.release()


def _rig_of(session: Session, path: Path) -> Rig:
    text = session.rig_toml
    if text is None:
        raise MissingDataError(f"session '{path}' stores no rig (/rig/rig_toml); create it with "
                               "`lab simulate` or an import with --rig")
    return parse_rig(text, source=f"{path}:/rig")


def open_sources(rig: Rig, sources: Mapping[str, str | os.PathLike[str] | FrameSource]) -> dict[str, FrameSource]:
    """One checked recording per rig camera, all of the same length (sources already opened are kept)."""
    names = [c.name for c in rig.cameras]
    unknown = sorted(set(sources) - set(names))
    if unknown:
        raise InputDataError(f"recordings given for {unknown}, which the rig does not have; its cameras: {names}")
    missing = [n for n in names if n not in sources]
    if missing:
        raise InputDataError(f"no calibration recording for camera(s) {missing}; give one per camera "
                             f"(e.g. --video {missing[0]}=FILE)")
    opened = {n: sources[n] if isinstance(sources[n], FrameSource) else FrameSource.open(sources[n], n)
              for n in names}
    lengths = {n: s.frame_count for n, s in opened.items()}
    if len(set(lengths.values())) > 1:
        raise InputDataError(f"the calibration recordings have different lengths {lengths}; they must be "
                             "synchronised (frame k of every camera at the same instant)")
    return opened


# ------------------------------------------------------------------------------ the steps
@dataclass(frozen=True)
class CalibrationSummary:
    """What ``calibrate_session`` did."""

    run: str
    detection_run: str
    report: PreflightReport
    result: CalibrationResult
    images: tuple[Path, ...]


def detect_board(session_path: str | os.PathLike[str],
                 sources: Mapping[str, str | os.PathLike[str] | FrameSource], *,
                 step: int = 1, name: str = "board", overwrite: bool = False, processes: int | None = None,
                 progress: CalibrationProgress | None = None) -> tuple[str, BoardObservations]:
    """Detect the rig's ChArUco board in every camera's recording; store ``/board_detection/<name>``."""
    from recon.calibration.board import CharucoBoard
    from recon.calibration.detection import BoardMismatchError, detect_many
    from recon.calibration.session_io import write_board_detections

    path = Path(session_path)
    if step < 1:
        raise InputDataError(f"the frame step must be >= 1; got {step}")
    check_run_name(name, kind="board_detection", file=path)
    with Session.open(path) as session:
        rig = _rig_of(session, path)
        if name in session.runs("board_detection") and not overwrite:
            raise RunExistsError(f"session '{path}' already has a board_detection run '{name}' (the corners "
                                 f"of an earlier run); reuse them with --detections {name}, or pass "
                                 "--overwrite to detect again, or --name for another")
    opened = open_sources(rig, sources)
    board = CharucoBoard.from_definition(rig.calibration_board)
    count = len(range(0, next(iter(opened.values())).frame_count, step))
    detections = []
    for camera in rig.cameras:
        log.info("detecting the board (%s) in %s: %d frames", board.describe(), opened[camera.name].path, count)
        report = None if progress is None else (lambda done, total, c=camera.name: progress(c, done, total))
        # Once a camera has found corners the definition matches the board; a later camera that
        # never sees it is then the pre-flight's to name, not a board mismatch.
        confirmed = any(d is not None for found in detections for d in found)
        try:
            found = detect_many(opened[camera.name].frames(step), board, processes=processes, progress=report,
                                total=count, check_definition=not confirmed)
        except BoardMismatchError as error:
            raise BoardMismatchError(f"camera {camera.name!r} ('{opened[camera.name].path}'): "
                                     f"{error.message}") from error
        detections.append([None if d.corner_count == 0 else (d.ids, d.corners_px) for d in found])
    sizes = [(c.width, c.height) for c in rig.cameras]
    observations = BoardObservations.create([c.name for c in rig.cameras], sizes, board.corner_points_mm,
                                            detections)
    with Session.open(path, "r+") as session:
        with session.step("calibrate detect", {"sources": {k: str(v.path) for k, v in opened.items()},
                                               "step": step, "name": name}) as logged:
            run = write_board_detections(session, name, observations, board=rig.calibration_board,
                                         frames=np.arange(count) * step,
                                         sources=[str(opened[c.name].path) for c in rig.cameras],
                                         frame_step=step, overwrite=overwrite)
            logged.add_output(run)
    return run, observations


def calibrate_session(session_path: str | os.PathLike[str], *,
                      sources: Mapping[str, str | os.PathLike[str]] | None = None,
                      detection_run: str | None = None, step: int = 1,
                      floor_view: int | Sequence[int] | None = None,
                      recording: str | os.PathLike[str] | None = None,
                      name: str = "board", overwrite: bool = False, report_dir: str | os.PathLike[str] | None = None,
                      processes: int | None = None, options: CalibrationOptions | None = None,
                      progress: CalibrationProgress | None = None,
                      on_preflight: Callable[[PreflightReport], None] | None = None) -> CalibrationSummary:
    """Calibrate the session's rig from ChArUco recordings (or stored board detections).

    Parameters
    ----------
    session_path
        The session; its rig gives the cameras and the board.
    sources
        Camera name -> video file or image folder; detected and stored first. Without it,
        ``detection_run`` (default: the latest board-detection run) is used.
    step
        Use every ``step``-th frame.
    recording
        A session recorded with ``lab capture --board``: every camera's stored frames are the
        recordings (instead of ``sources``).
    floor_view
        Index of the view (after ``step``) in which the board lies flat on the arena floor: its
        centre becomes the arena origin, its x axis the arena x, z points up; or several such
        views, the first giving origin and x axis and all of them the floor plane (one board
        pose tilts by 0.1-0.2 degrees, several average that out). Without it the cameras stay
        in the reference camera's frame (a warning says so).
    name
        Name of both runs written.
    report_dir
        Where the coverage and residual images go (default: ``<session stem>-calibration/``
        beside the session).
    on_preflight
        Called with the pre-flight report before the check (to show it even when it fails).
    """
    from recon.calibration.board import CharucoBoard
    from recon.calibration.session_io import read_board_detections, write_calibration_result

    path = Path(session_path)
    check_run_name(name, kind="calibration", file=path)
    with Session.open(path) as session:
        rig = _rig_of(session, path)
        if name in session.runs("calibration") and not overwrite:
            raise RunExistsError(f"session '{path}' already has a calibration run '{name}'; pass --overwrite "
                                 "to replace it or --name for another")
    floor_views = [] if floor_view is None else [floor_view] if isinstance(floor_view, int) else list(floor_view)
    if recording is not None:
        if sources:
            raise InputDataError("give recordings per camera or a recorded session, not both")
        sources = FrameSource.from_recording(recording, [c.name for c in rig.cameras])
    if sources:
        opened = open_sources(rig, sources)
        _check_floor_views(floor_views, len(range(0, opened[rig.cameras[0].name].frame_count, max(step, 1))))
        detection_path, observations = detect_board(path, opened, step=step, name=name, overwrite=overwrite,
                                                    processes=processes, progress=progress)
        board_definition = rig.calibration_board
    else:
        with Session.open(path) as session:
            if not session.runs("board_detection"):
                raise MissingDataError(f"session '{path}' has no board detections; give the calibration "
                                       "recordings (--video CAMERA=FILE or --images CAMERA=FOLDER)")
            observations, board_definition, _, stored = read_board_detections(session, detection_run)
            detection_path = session.run_path("board_detection", stored)
    _check_floor_views(floor_views, observations.view_count)
    options = options or CalibrationOptions()
    report = preflight(observations, min_corners=options.min_corners, min_detections=options.min_detections,
                       min_shared_views=options.min_shared_views, coverage_grid=options.coverage_grid)
    out_dir = Path(report_dir) if report_dir is not None else path.with_name(f"{path.stem}-calibration")
    images = list(_write_coverage_images(report, out_dir))
    if on_preflight is not None:
        on_preflight(report)
    report.check()
    result = calibrate(observations, options)
    if floor_views:
        width_mm, height_mm = CharucoBoard.from_definition(board_definition).size_mm
        result = result.in_arena_frame(arena_frame_for_floor_view(
            result, floor_views[0], origin_board_mm=(width_mm / 2, height_mm / 2, 0.0),
            more_floor_views=floor_views[1:]))
    else:
        log.warning("no --floor-view: the cameras are in the frame of camera %r, not an arena frame (z up)",
                    result.reference_camera)
    images += _write_residual_images(result, out_dir)
    parameters = {"detections": detection_path, "floor_views": floor_views, "name": name,
                  "max_rms_px": options.max_rms_px}
    with Session.open(path, "r+") as session, session.step("calibrate", parameters) as logged:
        run = write_calibration_result(session, name, result, board=board_definition,
                                       detection_run=detection_path, floor_views=floor_views,
                                       overwrite=overwrite)
        logged.add_output(run)
    return CalibrationSummary(run, detection_path, report, result, tuple(images))


def _check_floor_views(floor_views: list[int], views: int) -> None:
    bad = [v for v in floor_views if not 0 <= v < views]
    if bad:
        raise InputDataError(f"--floor-view {bad[0]}: the recording has views 0..{views - 1} (after the frame "
                             "step); give the index of a view with the board flat on the floor")


def _write_coverage_images(report: PreflightReport, out_dir: Path) -> Iterator[Path]:
    from recon.calibration.plots import coverage_image

    out_dir.mkdir(parents=True, exist_ok=True)
    for c, camera in enumerate(report.camera_names):
        target = out_dir / f"coverage-{camera}.png"
        title = f"{camera}: {int(report.detections_per_camera[c])} views, {report.coverage_fraction[c]:.0%} covered"
        cv2.imwrite(str(target), coverage_image(report.coverage_histogram[c], report.image_sizes[c], title))
        yield target


def _write_residual_images(result: CalibrationResult, out_dir: Path) -> list[Path]:
    from recon.calibration.plots import residual_image

    written = []
    observations = result.observations
    for c, camera in enumerate(observations.camera_names):
        rows = observations.camera == c
        target = out_dir / f"residuals-{camera}.png"
        title = f"{camera}: median {result.per_camera.median_px[c]:.2f} px, RMS {result.per_camera.rms_px[c]:.2f} px"
        cv2.imwrite(str(target), residual_image(observations.uv_px[rows], result.residuals_px[rows],
                                                result.inlier[rows], observations.image_sizes[c], title))
        written.append(target)
    return written
