"""Thin writers from acquisition records to the session file (raw data: written once).

``/sync``: ``trigger_ns`` (trigger,) on the Teensy master clock, ``clock_map`` (sample,
clock_pair) pairs (teensy_ns, host_ns).
``/acquisition/cameras/<cam>``: ``frame_id``, ``timestamp_ns`` (camera clock),
``trigger_index`` (-1 = unmatched), all (frame,); attrs serial, model, width, height,
pixel_format, exposure_us, video_file, video_sha256, codec, dropped_frames.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from acq.camera import FrameRecord
from lab.session import Session


def write_sync(session: Session, trigger_ns: np.ndarray, clock_map: np.ndarray, *,
               attrs: Mapping[str, object]) -> None:
    """Store the trigger times and the Teensy <-> host clock pairs under ``/sync``."""
    session.write_array("/sync/trigger_ns", np.asarray(trigger_ns, dtype=np.int64), dims=("trigger",),
                        units="ns")
    session.write_array("/sync/clock_map", np.asarray(clock_map, dtype=np.int64),
                        dims=("sample", "clock_pair"), units="ns", attrs={"columns": ["teensy_ns", "host_ns"]})
    session.write_attrs("/sync", dict(attrs))


def write_camera_frames(session: Session, camera: str, record: FrameRecord, *,
                        attrs: Mapping[str, object]) -> None:
    """Store one camera's per-frame metadata under ``/acquisition/cameras/<camera>``."""
    base = f"/acquisition/cameras/{camera}"
    session.write_array(f"{base}/frame_id", record.frame_id, dims=("frame",), units="1")
    session.write_array(f"{base}/timestamp_ns", record.timestamp_ns, dims=("frame",), units="ns",
                        attrs={"clock": "camera"})
    session.write_array(f"{base}/trigger_index", record.trigger_index, dims=("frame",), units="1")
    session.write_attrs(base, dict(attrs))
