"""Mapping labels and detections onto a calibration and a skeleton definition, by name."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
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


@dataclass(frozen=True, eq=False)
class DetectionAlignment:
    """How a detections run's cameras and markers map onto a calibration and a skeleton.

    Build it with :func:`plan_detection_alignment`; :meth:`apply` maps any stretch of the
    run's frames, so a long run need not be read whole.

    Attributes
    ----------
    cameras_used
        The C' calibrated cameras that have detections, in calibration order.
    camera_columns
        (C',) the position of each of them on the run's camera axis.
    marker_rows
        (M_run,) the skeleton marker of each of the run's markers.
    n_markers
        Markers of the skeleton.
    missing_markers
        Skeleton markers with no detections.
    """

    cameras_used: CameraSet
    camera_columns: tuple[int, ...]
    marker_rows: tuple[int, ...]
    n_markers: int
    missing_markers: tuple[str, ...]

    def apply(self, uv: np.ndarray, confidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(k, C', M, 2) px and (k, C', M) float64 in calibration and skeleton order, NaN / 0 for the
        missing markers, from the run's (k, C_run, M_run, 2) and (k, C_run, M_run)."""
        k = len(uv)
        out_uv = np.full((k, len(self.camera_columns), self.n_markers, 2), np.nan)
        out_confidence = np.zeros(out_uv.shape[:-1])
        columns, rows = list(self.camera_columns), list(self.marker_rows)
        out_uv[:, :, rows] = np.asarray(uv)[:, columns]
        out_confidence[:, :, rows] = np.asarray(confidence)[:, columns]
        return out_uv, out_confidence


def plan_detection_alignment(camera_names: Sequence[str], marker_names: Sequence[str], cameras: CameraSet,
                             skeleton: Skeleton, source: str) -> DetectionAlignment:
    """Map a detections run onto the calibration's cameras and the skeleton's markers, by NAME.

    Cameras of the calibration without detections are left out (at least two must remain);
    a detection camera missing from the calibration, or a marker the skeleton does not know,
    is an error (naming ``source``); skeleton markers without detections are reported.
    """
    from recon.camera import CameraSet

    unknown_cameras = [c for c in camera_names if c not in cameras.names]
    if unknown_cameras:
        raise InputDataError(f"{source}: camera_names: {', '.join(unknown_cameras)} are not in the calibration "
                             f"(its cameras: {', '.join(cameras.names)})")
    used = [c for c in cameras.names if c in camera_names]
    if len(used) < 2:
        raise InputDataError(f"{source}: camera_names: reconstruction needs detections from at least two "
                             f"calibrated cameras; the run has {len(used)} ({', '.join(used) or 'none'})")
    skipped = [c for c in cameras.names if c not in used]
    if skipped:
        log.info("%s: the calibration's cameras %s have no detections and are not used", source, ", ".join(skipped))
    unknown = [name for name in marker_names if skeleton.find_marker(name) is None]
    if unknown:
        raise InputDataError(f"{source}: marker_names: {', '.join(unknown)} are not markers of the skeleton "
                             f"'{skeleton.name}' (its markers: {', '.join(skeleton.marker_names)}); "
                             "use the skeleton run learned for these detections (--skeleton)")
    rows: list[int] = []
    for name in marker_names:
        m = skeleton.find_marker(name)
        if m in rows:
            raise InputDataError(f"{source}: marker_names: '{name}' and another name are the same marker "
                                 f"'{skeleton.marker_names[m]}' of skeleton '{skeleton.name}'")
        rows.append(m)
    missing = tuple(name for m, name in enumerate(skeleton.marker_names) if m not in rows)
    if missing:
        log.warning("%s: the detections have no %s; these markers are reconstructed from the model alone",
                    source, ", ".join(missing))
    return DetectionAlignment(CameraSet.create([cameras[c] for c in used]),
                              tuple(list(camera_names).index(c) for c in used), tuple(rows), skeleton.n_markers,
                              missing)


def align_detections(detections: MarkerDetections, cameras: CameraSet, skeleton: Skeleton, source: str
                     ) -> tuple[np.ndarray, np.ndarray, CameraSet, tuple[str, ...]]:
    """Detections in the calibration's camera order and the skeleton's marker order, by NAME
    (:func:`plan_detection_alignment` applied to the whole run).

    Returns
    -------
    uv, confidence
        (T, C', M, 2) px and (T, C', M), NaN / 0 where a marker has no detections.
    cameras_used
        The C' calibrated cameras that have detections, in calibration order.
    missing_markers
        Skeleton markers with no detections.
    """
    plan = plan_detection_alignment(detections.camera_names, detections.marker_names, cameras, skeleton, source)
    uv, confidence = plan.apply(detections.uv, detections.confidence)
    return uv, confidence, plan.cameras_used, plan.missing_markers
