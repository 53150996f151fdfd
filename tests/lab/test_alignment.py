"""Detections mapped onto a calibration's cameras and a skeleton's markers, by name."""

from __future__ import annotations

import numpy as np
import pytest

from detect.observations import MarkerDetections
from lab.errors import InputDataError
from lab.workflows.alignment import align_detections, plan_detection_alignment
from recon.camera import CameraSet, look_at
from recon.skeleton import load_skeleton


def _cameras(names: list[str]) -> CameraSet:
    return CameraSet.create([look_at(n, (800.0 * (i + 1), 300.0, 1000.0), (0.0, 0.0, 0.0), focal_px=900.0,
                                     image_size=(640, 480)) for i, n in enumerate(names)])


def test_the_alignment_maps_cameras_and_markers_by_name() -> None:
    skeleton = load_skeleton("acm-rodent")
    cameras = _cameras(["camA", "camB", "camC"])                 # camC has no detections
    alias = next(a for m in ("ankle_R", "ankle_L") for a, target in skeleton.marker_aliases.items()
                 if target == m)
    markers = ["spine_002", alias, "head_001"]                   # an alias, and most markers missing
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, 640, (5, 2, 3, 2))
    confidence = rng.uniform(0, 1, (5, 2, 3))
    det = MarkerDetections.create(np.arange(5), uv, confidence, ["camB", "camA"], markers, "test")
    plan = plan_detection_alignment(det.camera_names, det.marker_names, cameras, skeleton, "test")
    assert plan.cameras_used.names == ("camA", "camB")
    got_uv, got_confidence = plan.apply(det.uv, det.confidence)
    want_uv = np.full((5, 2, skeleton.n_markers, 2), np.nan)
    want_confidence = np.zeros((5, 2, skeleton.n_markers))
    for c, cam in enumerate(("camA", "camB")):                   # the explicit loop
        for j, name in enumerate(markers):
            m = skeleton.find_marker(name)
            want_uv[:, c, m] = uv[:, det.camera_names.index(cam), j]
            want_confidence[:, c, m] = confidence[:, det.camera_names.index(cam), j]
    np.testing.assert_array_equal(got_uv, want_uv)
    np.testing.assert_array_equal(got_confidence, want_confidence)
    assert len(plan.missing_markers) == skeleton.n_markers - 3 and "spine_002" not in plan.missing_markers
    whole_uv, whole_confidence, used, missing = align_detections(det, cameras, skeleton, "test")
    np.testing.assert_array_equal(whole_uv, want_uv)
    assert used.names == ("camA", "camB") and missing == plan.missing_markers


def test_the_alignment_refuses_what_it_cannot_map() -> None:
    skeleton = load_skeleton("acm-rodent")
    cameras = _cameras(["camA", "camB"])
    with pytest.raises(InputDataError, match="camX are not in the calibration"):
        plan_detection_alignment(["camA", "camX"], ["spine_002"], cameras, skeleton, "src")
    with pytest.raises(InputDataError, match="at least two calibrated cameras"):
        plan_detection_alignment(["camA"], ["spine_002"], cameras, skeleton, "src")
    with pytest.raises(InputDataError, match="heel are not markers"):
        plan_detection_alignment(["camA", "camB"], ["heel"], cameras, skeleton, "src")
    alias = next(a for a, target in skeleton.marker_aliases.items())
    with pytest.raises(InputDataError, match="the same marker"):
        plan_detection_alignment(["camA", "camB"], [alias, skeleton.marker_aliases[alias]], cameras, skeleton, "src")
