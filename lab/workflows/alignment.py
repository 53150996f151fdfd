"""Mapping labels and detections onto a calibration and a skeleton definition, by name."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from lab.errors import InputDataError

if TYPE_CHECKING:
    from detect.observations import MarkerDetections, MarkerLabels
    from recon.camera import CameraSet
    from recon.skeleton import Skeleton

log = logging.getLogger(__name__)


def align_labels(labels: MarkerLabels, cameras: CameraSet, skeleton: Skeleton, source: str) -> np.ndarray:
    """Labels as (F, C, M, 2) in the calibration's camera order and the skeleton's marker order."""
    missing = [c for c in cameras.names if c not in labels.camera_names]
    if missing:
        raise InputDataError(f"{source}: camera_names: the calibration's cameras {', '.join(missing)} have "
                             f"no labels; labels have cameras {', '.join(labels.camera_names)}")
    camera_order = [labels.camera_names.index(c) for c in cameras.names]
    uv = np.full((len(labels.frames), len(cameras), skeleton.n_markers, 2), np.nan)
    unknown = []
    for j, name in enumerate(labels.marker_names):
        m = skeleton.find_marker(name)
        if m is None:
            unknown.append(name)
            continue
        uv[:, :, m] = labels.uv[:, camera_order, j]
    if unknown:
        raise InputDataError(f"{source}: marker_names: {', '.join(unknown)} are not markers of skeleton "
                             f"'{skeleton.name}'")
    return uv


def align_detections(detections: MarkerDetections, cameras: CameraSet, skeleton: Skeleton, source: str
                      ) -> tuple[np.ndarray, np.ndarray, CameraSet, tuple[str, ...]]:
    """Detections in the calibration's camera order and the skeleton's marker order, by NAME.

    Cameras of the calibration without detections are left out (at least two must remain);
    a detection camera missing from the calibration, or a marker the skeleton does not know,
    is an error; skeleton markers without detections are reported.

    Returns
    -------
    uv, confidence
        (T, C', M, 2) px and (T, C', M), NaN / 0 where a marker has no detections.
    cameras_used
        The C' calibrated cameras that have detections, in calibration order.
    missing_markers
        Skeleton markers with no detections.
    """
    from recon.camera import CameraSet

    unknown_cameras = [c for c in detections.camera_names if c not in cameras.names]
    if unknown_cameras:
        raise InputDataError(f"{source}: camera_names: {', '.join(unknown_cameras)} are not in the calibration "
                             f"(its cameras: {', '.join(cameras.names)})")
    used = [c for c in cameras.names if c in detections.camera_names]
    if len(used) < 2:
        raise InputDataError(f"{source}: camera_names: reconstruction needs detections from at least two "
                             f"calibrated cameras; the run has {len(used)} ({', '.join(used) or 'none'})")
    skipped = [c for c in cameras.names if c not in used]
    if skipped:
        log.info("%s: the calibration's cameras %s have no detections and are not used", source, ", ".join(skipped))
    order = [detections.camera_names.index(c) for c in used]
    unknown = [name for name in detections.marker_names if skeleton.find_marker(name) is None]
    if unknown:
        raise InputDataError(f"{source}: marker_names: {', '.join(unknown)} are not markers of the skeleton "
                             f"'{skeleton.name}' (its markers: {', '.join(skeleton.marker_names)}); "
                             "use the skeleton run learned for these detections (--skeleton)")
    uv = np.full((len(detections.frames), len(used), skeleton.n_markers, 2), np.nan)
    confidence = np.zeros(uv.shape[:-1])
    seen = np.zeros(skeleton.n_markers, dtype=bool)
    for j, name in enumerate(detections.marker_names):
        m = skeleton.find_marker(name)
        if seen[m]:
            raise InputDataError(f"{source}: marker_names: '{name}' and another name are the same marker "
                                 f"'{skeleton.marker_names[m]}' of skeleton '{skeleton.name}'")
        seen[m] = True
        uv[:, :, m] = detections.uv[:, order, j]
        confidence[:, :, m] = detections.confidence[:, order, j]
    missing = tuple(skeleton.marker_names[m] for m in np.flatnonzero(~seen))
    if missing:
        log.warning("%s: the detections have no %s; these markers are reconstructed from the model alone",
                    source, ", ".join(missing))
    return uv, confidence, CameraSet.create([cameras[c] for c in used]), missing
