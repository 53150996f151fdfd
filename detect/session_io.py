"""Thin readers and writers between 2D observations and the session file.

``/labels/<run>``: ``frame`` (frame,), ``uv`` (frame, camera, marker, xy) px with NaN where
unlabelled, ``camera_names``, ``marker_names``.
``/detection/<run>``: the same plus ``confidence`` (frame, camera, marker); attrs ``model``
and ``model_sha256``.
"""

from __future__ import annotations

import numpy as np

from detect.observations import MarkerDetections, MarkerLabels, check_frames, check_names
from lab.errors import InputDataError, SessionError
from lab.session import Session

_PX_ATTRS = {"origin": "centre of the top-left pixel (OpenCV)"}


def _names(run, labels) -> None:
    run.write_array("camera_names", np.array(labels.camera_names), dims=("camera",), units="1")
    run.write_array("marker_names", np.array(labels.marker_names), dims=("marker",), units="1")


def write_labels(session: Session, name: str, labels: MarkerLabels, *, source: str,
                 overwrite: bool = False) -> str:
    """Store manual labels as the run ``/labels/<name>``; returns the run path."""
    with session.new_run("labels", name, overwrite=overwrite) as run:
        run.write_array("frame", labels.frames, dims=("frame",), units="1")
        run.write_array("uv", labels.uv, dims=("frame", "camera", "marker", "xy"), units="px",
                        attrs=_PX_ATTRS)
        _names(run, labels)
        run.write_attrs("", {"source": source})
    return run.path


def write_detections(session: Session, name: str, detections: MarkerDetections, *,
                     model_sha256: str = "", overwrite: bool = False) -> str:
    """Store detector output as the run ``/detection/<name>``; returns the run path."""
    with session.new_run("detection", name, overwrite=overwrite) as run:
        run.write_array("frame", detections.frames, dims=("frame",), units="1")
        run.write_array("uv", detections.uv, dims=("frame", "camera", "marker", "xy"), units="px",
                        attrs=_PX_ATTRS)
        run.write_array("confidence", detections.confidence, dims=("frame", "camera", "marker"),
                        units="1")
        _names(run, detections)
        run.write_attrs("", {"model": detections.model, "model_sha256": model_sha256})
    return run.path


def read_labels(session: Session, name: str | None = None) -> MarkerLabels:
    """The labels of ``/labels/<name>`` (the latest run when ``name`` is None)."""
    base = session.run_path("labels", name)
    return MarkerLabels.create(
        session.read_array(f"{base}/frame").data, session.read_array(f"{base}/uv").data,
        session.read_array(f"{base}/camera_names").data, session.read_array(f"{base}/marker_names").data,
        source=f"{session.path}:{base}")


def read_detections(session: Session, name: str | None = None) -> MarkerDetections:
    """The detections of ``/detection/<name>`` (the latest run when ``name`` is None)."""
    base = session.run_path("detection", name)
    return MarkerDetections.create(
        session.read_array(f"{base}/frame").data, session.read_array(f"{base}/uv").data,
        session.read_array(f"{base}/confidence").data, session.read_array(f"{base}/camera_names").data,
        session.read_array(f"{base}/marker_names").data, str(session.read_attrs(base).get("model", "")),
        source=f"{session.path}:{base}")


def read_detection_names(session: Session, name: str | None = None) -> tuple[np.ndarray, tuple[str, ...],
                                                                             tuple[str, ...]]:
    """The frames and names of ``/detection/<name>``, its ``uv`` and ``confidence`` checked without
    reading them (for runs read a stretch at a time with :func:`read_detection_rows`).

    Returns
    -------
    frames
        (T,) int64 frame indices.
    camera_names, marker_names
        (C,) and (M,) names.

    Raises
    ------
    InputDataError
        If the frames are not increasing integers, a name list is empty or repeats a name, or
        ``uv`` is not (T, C, M, 2) and ``confidence`` not (T, C, M).
    SessionError
        If ``uv`` or ``confidence`` lacks its ``dims`` or ``units``.
    """
    base = session.run_path("detection", name)
    source = f"{session.path}:{base}"
    frames = check_frames(session.read_array(f"{base}/frame").data, source)
    cameras = check_names(session.read_array(f"{base}/camera_names").data, "camera names", source)
    markers = check_names(session.read_array(f"{base}/marker_names").data, "marker names", source)
    for key, axes in (("uv", ("frame", "camera", "marker", "xy")), ("confidence", ("frame", "camera", "marker"))):
        info = session.describe(f"{base}/{key}")
        expected = (len(frames), len(cameras), len(markers), 2)[:len(axes)]
        if info.shape != expected:
            raise InputDataError(f"{source}: {key}: expected shape ({', '.join(axes)}) = {expected} from its "
                                 f"{len(frames)} frames, {len(cameras)} cameras and {len(markers)} markers; "
                                 f"got {info.shape}")
        if len(info.dims) != len(axes) or info.units is None:
            raise SessionError(f"dataset '{base}/{key}' in '{session.path}' lacks its 'dims' or 'units' attribute "
                               f"(expected {len(axes)} axis names and a units string)")
    return frames, cameras, markers


def read_detection_rows(session: Session, name: str, start: int, stop: int, step: int = 1) -> MarkerDetections:
    """Rows ``start, start + step, ... < stop`` (positions along the frame axis) of
    ``/detection/<name>``, checked like :func:`read_detections`; the other rows are not read.

    Raises
    ------
    InputDataError
        For values :meth:`MarkerDetections.create` refuses; the message names the frames read.
    """
    base = session.run_path("detection", name)
    frames = session.read_rows(f"{base}/frame", start, stop, step)
    where = (f"frames {frames[0]} to {frames[-1]}" if len(frames) and np.issubdtype(frames.dtype, np.integer)
             else f"rows {start} to {stop - 1}")
    return MarkerDetections.create(
        frames, session.read_rows(f"{base}/uv", start, stop, step),
        session.read_rows(f"{base}/confidence", start, stop, step), session.read_array(f"{base}/camera_names").data,
        session.read_array(f"{base}/marker_names").data, str(session.read_attrs(base).get("model", "")),
        source=f"{session.path}:{base} ({where})")
