"""The camera protocol every backend implements, and the frame record it delivers.

Lifecycle: ``open()`` -> ``configure(settings)`` -> ``start()`` -> ``grab()`` repeatedly ->
``stop()`` -> ``close()``. ``grab`` returns the next frame or ``None`` on timeout; frame ids
are the camera's own 16-bit counters (wrapping 65535 -> 1, never 0), timestamps are the
camera's clock, and the host's monotonic time is taken when the frame is handed over.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

#: Hardware frame ids are 16-bit and skip 0 (GigE Vision block ids): 65535 is followed by 1.
FRAME_ID_MODULUS = 65535


def next_frame_id(frame_id: int) -> int:
    """The id that follows ``frame_id`` on a 16-bit counter that skips 0."""
    return frame_id % FRAME_ID_MODULUS + 1


def frame_ids(first: int, count: int) -> np.ndarray:
    """``count`` consecutive hardware ids starting at ``first`` (1..65535, skipping 0).

    Returns
    -------
    numpy.ndarray
        (count,) int64.
    """
    return (first - 1 + np.arange(count, dtype=np.int64)) % FRAME_ID_MODULUS + 1


@dataclass(frozen=True)
class CameraSettings:
    """What ``configure`` applies: size (px), pixel format, exposure (us), gain (dB), trigger."""

    width: int
    height: int
    pixel_format: str
    exposure_us: float
    gain_db: float
    trigger_line: str


@dataclass(frozen=True)
class Frame:
    """One frame as delivered by a camera.

    Attributes
    ----------
    frame_id
        Hardware frame counter (1..65535, wraps, skips 0).
    camera_timestamp_ns
        Camera clock at exposure start, ns.
    host_monotonic_ns
        ``time.monotonic_ns()`` on the host when the frame was received.
    image
        (height, width) pixels, or ``None`` for metadata-only simulation.
    """

    frame_id: int
    camera_timestamp_ns: int
    host_monotonic_ns: int
    image: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """Per-frame metadata of one camera over a recording (what ``/acquisition/cameras/<cam>`` holds).

    Attributes
    ----------
    frame_id
        (K,) int64 hardware frame ids (1..65535, wrapping).
    timestamp_ns
        (K,) int64 camera-clock timestamps, ns.
    trigger_index
        (K,) int64 index of the trigger that exposed each frame, -1 where unmatched.
    """

    frame_id: np.ndarray
    timestamp_ns: np.ndarray
    trigger_index: np.ndarray

    @classmethod
    def create(cls, frame_id: object, timestamp_ns: object, trigger_index: object) -> FrameRecord:
        """Validated constructor: three 1-D integer arrays of one length, ids in 1..65535."""
        arrays = [np.asarray(a) for a in (frame_id, timestamp_ns, trigger_index)]
        for name, arr in zip(("frame_id", "timestamp_ns", "trigger_index"), arrays):
            if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
                raise ValueError(f"{name} must be a 1-D integer array, got {arr.dtype} {arr.shape}")
        if len({len(a) for a in arrays}) != 1:
            raise ValueError("frame_id, timestamp_ns and trigger_index must have one length")
        ids = arrays[0]
        if ids.size and (ids.min() < 1 or ids.max() > FRAME_ID_MODULUS):
            raise ValueError(f"frame ids must lie in 1..{FRAME_ID_MODULUS}")
        out = [a.astype(np.int64) for a in arrays]
        for a in out:
            a.setflags(write=False)
        return cls(*out)

    def __len__(self) -> int:
        return len(self.frame_id)


@runtime_checkable
class Camera(Protocol):
    """A triggered camera (Aravis, pylon and the simulated twin implement this)."""

    name: str

    def open(self) -> None:
        """Connect to the device (by id, never by broadcast discovery)."""

    def configure(self, settings: CameraSettings) -> None:
        """Apply size, format, exposure, gain and trigger mode."""

    def start(self) -> None:
        """Start acquisition; frames arrive on triggers."""

    def grab(self, timeout_s: float) -> Frame | None:
        """The next frame, or None when none arrived within ``timeout_s``."""

    def stop(self) -> None:
        """Stop acquisition."""

    def close(self) -> None:
        """Release the device."""
