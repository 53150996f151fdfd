"""Calibration and ground-truth runs: exact round trips and clear errors for missing runs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from lab.errors import MissingDataError
from lab.session import Session
from recon.camera import CameraSet, look_at
from recon.projection import project
from recon.session_io import read_calibration, write_calibration


def _cameras() -> CameraSet:
    return CameraSet.create([
        look_at("left", (-900.0, 300.0, 1200.0), (0.0, 0.0, 0.0), focal_px=(1290.0, 1302.0),
                image_size=(1280, 1024), principal_point_px=(641.0, 510.5),
                distortion=(-0.21, 0.11, 4e-4, -3e-4, -0.02)),
        look_at("right", (900.0, -300.0, 1100.0), (50.0, 20.0, 0.0), focal_px=1310.0,
                image_size=(1440, 1080), distortion=(-0.18, 0.07, 0.0, 0.0, 0.0)),
    ])


def test_calibration_round_trip_is_exact_and_opencv_compatible(tmp_path: Path) -> None:
    cameras = _cameras()
    with Session.create(tmp_path / "s.h5") as session:
        path = write_calibration(session, "truth", cameras, source="test")
        assert path == "/calibration/truth"
    with Session.open(tmp_path / "s.h5") as session:
        back = read_calibration(session)  # the latest run
        K = session.read_array("/calibration/truth/K")
        assert K.units == "px" and K.dims == ("camera", "row", "col")
        assert session.read_array("/calibration/truth/tvec").units == "mm"
        stored = {key: session.read_array(f"/calibration/truth/{key}").data
                  for key in ("rvec", "tvec", "distortion", "K")}
    assert back.names == ("left", "right")
    for i, (a, b) in enumerate(zip(cameras, back)):
        np.testing.assert_allclose(b.camera_matrix, a.camera_matrix, rtol=0, atol=0)
        np.testing.assert_allclose(b.distortion, a.distortion, rtol=0, atol=0)
        np.testing.assert_allclose(b.rotation, a.rotation, atol=1e-14)
        np.testing.assert_allclose(b.translation_mm, a.translation_mm, atol=1e-12)
        assert b.image_size == a.image_size
        # the stored rvec/tvec/K/dist are OpenCV's: projectPoints with them sees the same point
        point = np.array([[30.0, -40.0, 20.0]])
        uv, _ = cv2.projectPoints(point, stored["rvec"][i], stored["tvec"][i], stored["K"][i],
                                  stored["distortion"][i])
        np.testing.assert_allclose(uv.reshape(2), project(point, a)[0], atol=1e-9)


def test_missing_calibration_run_is_a_clear_error(tmp_path: Path) -> None:
    with Session.create(tmp_path / "s.h5") as session:
        with pytest.raises(MissingDataError, match="no calibration run"):
            read_calibration(session)
        write_calibration(session, "truth", _cameras(), source="test")
        with pytest.raises(MissingDataError) as info:
            read_calibration(session, "charuco")
    assert "'charuco'" in str(info.value) and "truth" in str(info.value)
