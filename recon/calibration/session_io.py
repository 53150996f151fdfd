"""Readers and writers between the calibration objects and the session file.

Layouts (px, mm, rad; OpenCV's pixel convention):

``/board_detection/<run>``
    ChArUco corners found in a calibration recording, one row per (camera, view, corner):
    ``camera``, ``view``, ``corner`` (observation,) int, ``uv`` (observation, xy) px;
    ``frame`` (view,) the source frame index of each view; attrs ``camera_names``,
    ``image_sizes``, ``board`` (the rig file's [calibration_board] as JSON), ``sources``
    (per camera, the video or folder read), ``frame_step``.
``/calibration/<run>``
    The layout of :func:`recon.session_io.write_calibration` (``camera_names``, ``K``,
    ``distortion``, ``rvec``, ``tvec``, ``image_size``), and from ``lab calibrate``:
    ``view_rvec``, ``view_tvec`` (view, xyz) board-to-world poses (NaN = unsolved);
    ``per_camera`` (camera, statistic) and ``per_view`` (view, statistic) reprojection statistics with
    stats count, mean, median, rms (px); ``used_corners`` and ``rejected_corners`` (camera,);
    ``residuals`` (observation, xy) px and ``inlier`` (observation,) for the observations of
    the board-detection run (same rows); attrs ``rms_px``, ``mean_px``, ``median_px``,
    ``frame`` ("arena" or "reference"), ``reference_camera``, ``floor_views`` (first: the origin), ``board``,
    ``board_detection_run``, and the solver's ``status``, ``message``, ``nfev``, ``rounds``,
    ``bundle_wall_s``, ``total_wall_s``.
"""

from __future__ import annotations

import json

import numpy as np

from lab.errors import InputDataError
from lab.rig import CalibrationBoard
from lab.session import Session
from recon.calibration.solve import BoardObservations, CalibrationResult, ReprojectionStats
from recon.session_io import write_calibration

STAT_NAMES = ("count", "mean", "median", "rms")


def board_json(board: CalibrationBoard) -> str:
    """The board definition as JSON text (stored with detections and calibrations)."""
    return json.dumps(board.model_dump(), sort_keys=True)


def write_board_detections(session: Session, name: str, observations: BoardObservations, *,
                           board: CalibrationBoard, frames: np.ndarray, sources: list[str],
                           frame_step: int, overwrite: bool = False) -> str:
    """Store the detected corners of a calibration recording as ``/board_detection/<name>``."""
    if len(frames) != observations.view_count:
        raise ValueError(f"frames has {len(frames)} entries for {observations.view_count} views")
    with session.new_run("board_detection", name, overwrite=overwrite) as run:
        run.write_array("camera", observations.camera.astype(np.int64), dims=("observation",), units="1")
        run.write_array("view", observations.view.astype(np.int64), dims=("observation",), units="1")
        run.write_array("corner", observations.corner.astype(np.int64), dims=("observation",), units="1")
        run.write_array("uv", observations.uv_px, dims=("observation", "xy"), units="px")
        run.write_array("frame", np.asarray(frames, dtype=np.int64), dims=("view",), units="1")
        run.write_attrs("", {"camera_names": list(observations.camera_names),
                             "image_sizes": json.dumps([list(s) for s in observations.image_sizes]),
                             "board": board_json(board), "sources": list(sources),
                             "frame_step": int(frame_step)})
    return run.path


def read_board_detections(session: Session, name: str | None = None
                          ) -> tuple[BoardObservations, CalibrationBoard, np.ndarray, str]:
    """The observations, the board, the source frame of each view and the run's name."""
    from recon.calibration.board import CharucoBoard

    base = session.run_path("board_detection", name)
    attrs = session.read_attrs(base)
    try:
        board = CalibrationBoard.model_validate(json.loads(attrs["board"]))
        sizes = [tuple(int(v) for v in s) for s in json.loads(attrs["image_sizes"])]
        names = [str(n) for n in attrs["camera_names"]]
    except (KeyError, ValueError, TypeError) as error:
        raise InputDataError(f"{session.path}:{base}: attributes 'board', 'image_sizes' and 'camera_names' "
                             f"must describe the board and cameras ({error})") from error
    frames = session.read_array(f"{base}/frame").data
    observations = BoardObservations(
        camera_names=tuple(names), image_sizes=tuple(sizes),
        board_points_mm=CharucoBoard.from_definition(board).corner_points_mm, view_count=len(frames),
        camera=session.read_array(f"{base}/camera").data, view=session.read_array(f"{base}/view").data,
        corner=session.read_array(f"{base}/corner").data, uv_px=session.read_array(f"{base}/uv").data)
    return observations, board, frames, base.rsplit("/", 1)[-1]


def _stats_rows(stats: ReprojectionStats) -> np.ndarray:
    return np.stack([stats.count.astype(float), stats.mean_px, stats.median_px, stats.rms_px], axis=1)


def write_calibration_result(session: Session, name: str, result: CalibrationResult, *,
                             board: CalibrationBoard, detection_run: str, floor_views: list[int],
                             overwrite: bool = False) -> str:
    """Store a solved calibration as ``/calibration/<name>`` (atomically, see the module)."""
    path = write_calibration(session, name, result.cameras, source="lab calibrate", rms_px=result.rms_px,
                             overwrite=overwrite, extra=_extra_writer(result, board, detection_run, floor_views))
    return path


def _extra_writer(result: CalibrationResult, board: CalibrationBoard, detection_run: str,
                  floor_views: list[int]):
    def write(run) -> None:
        run.write_array("view_rvec", result.view_rvecs, dims=("view", "xyz"), units="rad")
        run.write_array("view_tvec", result.view_tvecs_mm, dims=("view", "xyz"), units="mm")
        run.write_array("per_camera", _stats_rows(result.per_camera), dims=("camera", "statistic"), units="px",
                        attrs={"stat_names": list(STAT_NAMES)})
        run.write_array("per_view", _stats_rows(result.per_view), dims=("view", "statistic"), units="px",
                        attrs={"stat_names": list(STAT_NAMES)})
        run.write_array("used_corners", result.used_corners.astype(np.int64), dims=("camera",), units="1")
        run.write_array("rejected_corners", result.rejected_corners.astype(np.int64), dims=("camera",),
                        units="1")
        run.write_array("residuals", result.residuals_px, dims=("observation", "xy"), units="px")
        run.write_array("inlier", result.inlier, dims=("observation",), units="1")
        run.write_attrs("", {"mean_px": float(result.mean_px), "median_px": float(result.median_px),
                             "frame": result.frame, "reference_camera": result.reference_camera,
                             "floor_views": [int(v) for v in floor_views],
                             "board": board_json(board), "board_detection_run": detection_run,
                             "status": int(result.status), "message": str(result.message),
                             "nfev": int(result.nfev), "rounds": int(result.rounds),
                             "bundle_wall_s": float(result.bundle_wall_s),
                             "total_wall_s": float(result.total_wall_s)})
    return write
