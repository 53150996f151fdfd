"""2D marker observations: manual labels and detector output, as typed in-memory objects.

Both hold pixel coordinates of surface markers in every camera, with NaN where a marker was
not labelled or not detected. Image coordinates are px with the origin at the centre of the
top-left pixel (OpenCV). Build them through :meth:`MarkerLabels.create` and
:meth:`MarkerDetections.create`, which validate shapes, names and values.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lab.errors import InputDataError


def check_names(values: object, what: str, source: str) -> tuple[str, ...]:
    """Names as str, checked: at least one, no duplicates (``what`` and ``source`` name them in errors)."""
    names = tuple(str(v) for v in values)  # type: ignore[union-attr]
    if not names:
        raise InputDataError(f"{source}: {what}: expected at least one name, got none")
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise InputDataError(f"{source}: {what}: expected unique names, got duplicates {duplicates}")
    return names


def _check_uv(uv: np.ndarray, frames: np.ndarray, cameras: tuple[str, ...], markers: tuple[str, ...],
              source: str) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    expected = (len(frames), len(cameras), len(markers), 2)
    if uv.shape != expected:
        raise InputDataError(f"{source}: uv: expected shape (frame, camera, marker, xy) = {expected}, "
                             f"got {uv.shape}")
    if np.isinf(uv).any():
        raise InputDataError(f"{source}: uv: expected finite pixel coordinates or NaN, got infinities")
    partial = np.isnan(uv[..., 0]) != np.isnan(uv[..., 1])
    if partial.any():
        raise InputDataError(f"{source}: uv: {int(partial.sum())} points have one coordinate NaN and "
                             "the other not; expected both or neither")
    return uv


def check_frames(frames: object, source: str) -> np.ndarray:
    """(T,) int64 frame indices, checked: 1-D integers >= 0, strictly increasing."""
    frames = np.asarray(frames)
    if frames.ndim != 1 or not np.issubdtype(frames.dtype, np.integer):
        raise InputDataError(f"{source}: frame: expected a 1-D array of integer frame indices, got "
                             f"dtype {frames.dtype} and shape {frames.shape}")
    frames = frames.astype(np.int64)
    if np.any(frames < 0):
        raise InputDataError(f"{source}: frame: expected frame indices >= 0")
    if np.any(np.diff(frames) <= 0):
        raise InputDataError(f"{source}: frame: expected strictly increasing frame indices")
    return frames


@dataclass(frozen=True, eq=False)
class MarkerLabels:
    """Manually labelled 2D marker positions.

    Attributes
    ----------
    frames
        (F,) int64 frame indices of the labelled frames, increasing.
    uv
        (F, C, M, 2) px, NaN where unlabelled.
    camera_names, marker_names
        (C,) and (M,) names; markers use the skeleton's names.
    """

    frames: np.ndarray
    uv: np.ndarray
    camera_names: tuple[str, ...]
    marker_names: tuple[str, ...]

    @classmethod
    def create(cls, frames: object, uv: object, camera_names: object, marker_names: object,
               source: str = "labels") -> MarkerLabels:
        """Validated constructor (``source`` names the origin in error messages)."""
        frames_ = check_frames(frames, source)
        cams = check_names(camera_names, "camera names", source)
        marks = check_names(marker_names, "marker names", source)
        uv_ = _check_uv(np.asarray(uv), frames_, cams, marks, source)
        for arr in (frames_, uv_):
            arr.setflags(write=False)
        return cls(frames_, uv_, cams, marks)

    @property
    def n_labels(self) -> int:
        """Number of labelled (frame, camera, marker) points."""
        return int(np.isfinite(self.uv[..., 0]).sum())


@dataclass(frozen=True, eq=False)
class MarkerDetections:
    """Detector output: a position and a confidence for every marker in every camera and frame.

    Attributes
    ----------
    frames
        (T,) int64 frame indices, increasing.
    uv
        (T, C, M, 2) px, NaN where the detector gave nothing (e.g. outside the image).
    confidence
        (T, C, M) in [0, 1]; set to 0 where ``uv`` is NaN (a missing point is never valid).
    camera_names, marker_names
        (C,) and (M,) names.
    model
        Which detector produced them (e.g. an ONNX model name, or "simulated").
    """

    frames: np.ndarray
    uv: np.ndarray
    confidence: np.ndarray
    camera_names: tuple[str, ...]
    marker_names: tuple[str, ...]
    model: str

    @classmethod
    def create(cls, frames: object, uv: object, confidence: object, camera_names: object,
               marker_names: object, model: str, source: str = "detections") -> MarkerDetections:
        """Validated constructor (``source`` names the origin in error messages)."""
        frames_ = check_frames(frames, source)
        cams = check_names(camera_names, "camera names", source)
        marks = check_names(marker_names, "marker names", source)
        uv_ = _check_uv(np.asarray(uv), frames_, cams, marks, source)
        conf = np.asarray(confidence, dtype=np.float64)
        if conf.shape != uv_.shape[:-1]:
            raise InputDataError(f"{source}: confidence: expected shape (frame, camera, marker) = "
                                 f"{uv_.shape[:-1]}, got {conf.shape}")
        missing = np.isnan(uv_[..., 0])
        conf = np.where(missing, 0.0, conf)  # e.g. DeepLabCut writes NaN confidence for NaN points
        if not np.all(np.isfinite(conf)) or conf.min(initial=0.0) < 0 or conf.max(initial=0.0) > 1:
            raise InputDataError(f"{source}: confidence: expected finite values in [0, 1] where uv is "
                                 "given")
        for arr in (frames_, uv_, conf):
            arr.setflags(write=False)
        return cls(frames_, uv_, conf, cams, marks, str(model))

    def valid(self, threshold: float = 0.9) -> np.ndarray:
        """(T, C, M) bool: finite and confidence above ``threshold`` (0.9 by the ACM's rule)."""
        return np.isfinite(self.uv[..., 0]) & (self.confidence > threshold)
