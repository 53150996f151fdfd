"""Detections handed to the reconstruction a stretch of frames at a time.

A long recording is reconstructed segment by segment (:func:`recon.reconstruct.iter_segment_groups`);
its detections need not be in memory together either. Anything with the two members of
:class:`DetectionStretches` can feed it: :class:`InMemoryDetections` wraps arrays, and
``lab.workflows.reconstruction`` reads a session file's rows as they are needed, so that the
memory of a reconstruction does not grow with the length of the recording.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from lab.errors import InputDataError

__all__ = ["SCAN_FRAMES", "DetectionStretches", "InMemoryDetections", "confident", "count_confident"]

#: Frames per read when a whole recording is scanned (bounds the memory of the scan).
SCAN_FRAMES = 10_000


class DetectionStretches(Protocol):
    """Detections aligned to a calibration's cameras and a skeleton's markers, read by frame range."""

    @property
    def shape(self) -> tuple[int, int, int]:
        """(T, C, M): frames, cameras, markers."""
        ...

    def read(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """Frames ``start <= t < stop`` (positions, 0 .. T): (k, C, M, 2) px and (k, C, M)
        confidence, float64; NaN px and confidence 0 where a marker has no detection."""
        ...


@dataclass(frozen=True, eq=False)
class InMemoryDetections:
    """:class:`DetectionStretches` over arrays already in memory (build with :meth:`create`).

    Attributes
    ----------
    uv
        (T, C, M, 2) px.
    confidence
        (T, C, M) in [0, 1].
    """

    uv: np.ndarray
    confidence: np.ndarray

    @classmethod
    def create(cls, uv: object, confidence: object) -> InMemoryDetections:
        """Check that the shapes agree and hold float64 arrays (no copy when they already are).

        Raises
        ------
        InputDataError
            If ``uv`` is not (T, C, M, 2) or ``confidence`` not (T, C, M).
        """
        uv_ = np.asarray(uv, dtype=float)
        confidence_ = np.asarray(confidence, dtype=float)
        if uv_.ndim != 4 or uv_.shape[-1] != 2 or confidence_.shape != uv_.shape[:-1]:
            raise InputDataError(f"detections: expected uv (frame, camera, marker, 2) and confidence (frame, "
                                 f"camera, marker) of the same sizes; got {uv_.shape} and {confidence_.shape}")
        return cls(uv_, confidence_)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(T, C, M)."""
        t, c, m = self.confidence.shape
        return int(t), int(c), int(m)

    def read(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """Views of frames ``start <= t < stop``."""
        return self.uv[start:stop], self.confidence[start:stop]


def confident(uv: np.ndarray, confidence: np.ndarray, threshold: float) -> np.ndarray:
    """(k, C, M) bool: the detections that count, finite and more confident than ``threshold``,
    of (k, C, M, 2) px and (k, C, M)."""
    return np.isfinite(uv).all(-1) & (np.asarray(confidence) > threshold)


def count_confident(detections: DetectionStretches, threshold: float) -> tuple[int, int]:
    """(finite detections, finite detections more confident than ``threshold``), read
    :data:`SCAN_FRAMES` frames at a time."""
    finite = counted = 0
    total = detections.shape[0]
    for start in range(0, total, SCAN_FRAMES):
        uv, confidence = detections.read(start, min(total, start + SCAN_FRAMES))
        finite += int(np.isfinite(uv).all(-1).sum())
        counted += int(confident(uv, confidence, threshold).sum())
    return finite, counted
