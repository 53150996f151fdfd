"""Calibration interchange: Anipose TOML, OpenCV FileStorage (YAML/XML/JSON) and ACM export.

Round trips must return the same cameras (exactly, or to 1e-12 where a rotation passes through
a rotation vector; ACM export -> import to 1e-9 mm), and bad files must fail with an
InputDataError naming the file and the field.
"""

from __future__ import annotations

import logging
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from lab.errors import InputDataError
from lab.safe_pickle import load_npy
from recon.camera import CameraSet, look_at
from recon.formats.acm import read_acm_calibration
from recon.formats.acm_export import acm_calibration_dicts, write_acm_calibration
from recon.formats.anipose import (
    format_anipose_calibration,
    read_anipose_calibration,
    read_anipose_metadata,
    write_anipose_calibration,
)
from recon.formats.opencv_yaml import (
    read_opencv_calibration,
    read_opencv_intrinsics,
    write_opencv_calibration,
)
from recon.projection import project
from recon.rotations import rotation_matrix_from_rvec

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data" / "acm-rig-20210511"
realdata = pytest.mark.skipif(not DATA.exists(), reason=f"real ACM data not found at {DATA}")


def _rig(names: tuple[str, ...] = ("cam1", "cam2", "cam3", "cam4")) -> CameraSet:
    """Four cameras around an arena: fx != fy, principal point off-centre, all 5 terms."""
    positions = [(900.0, 50.0, 800.0), (-20.0, 950.0, 850.0), (-900.0, -60.0, 780.0),
                 (30.0, -880.0, 900.0)]
    return CameraSet.create(
        look_at(name, p, (15.0, -10.0, 20.0), focal_px=(1750.3 + 7 * i, 1762.9 - 3 * i),
                image_size=(1280, 1024), principal_point_px=(600.7 + 11 * i, 470.2 - 5 * i),
                distortion=(-0.31 + 0.02 * i, 0.17, 1.3e-3, -8.1e-4, -0.049 * (i + 1)))
        for i, (name, p) in enumerate(zip(names, positions)))


def _assert_same(read: CameraSet, truth: CameraSet, *, rotation_atol: float = 0.0,
                 translation_atol: float = 0.0, intrinsics_atol: float = 0.0) -> None:
    assert read.names == truth.names
    for a, b in zip(read, truth):
        assert a.image_size == b.image_size
        np.testing.assert_allclose(a.camera_matrix, b.camera_matrix, rtol=0, atol=intrinsics_atol)
        np.testing.assert_allclose(a.distortion, b.distortion, rtol=0, atol=intrinsics_atol)
        np.testing.assert_allclose(a.rotation, b.rotation, rtol=0, atol=rotation_atol)
        np.testing.assert_allclose(a.translation_mm, b.translation_mm, rtol=0,
                                   atol=translation_atol)
    points = np.array([[0.0, 0.0, 0.0], [80.0, -45.0, 30.0]])
    np.testing.assert_allclose(project(points, read), project(points, truth), atol=1e-7)


# ---------------------------------------------------------------------------- Anipose


def test_anipose_round_trip_is_lossless(tmp_path: Path) -> None:
    truth = _rig()
    path = tmp_path / "calibration.toml"
    write_anipose_calibration(path, truth, metadata={"adjusted": False, "error": 0.318})
    document = tomllib.loads(path.read_text())
    assert list(document) == ["cam_0", "cam_1", "cam_2", "cam_3", "metadata"]
    assert set(document["cam_2"]) == {"name", "size", "matrix", "distortions", "rotation",
                                      "translation"}
    assert document["cam_2"]["size"] == [1280, 1024]
    assert document["cam_1"]["translation"] == truth[1].translation_mm.tolist()  # exact
    assert read_anipose_metadata(path) == {"adjusted": False, "error": 0.318}
    read = read_anipose_calibration(path)
    _assert_same(read, truth, rotation_atol=1e-12)
    assert document["cam_3"]["rotation"] == truth[3].rvec.tolist()  # floats read back exactly
    assert format_anipose_calibration(truth, metadata={"adjusted": False, "error": 0.318}) \
        == path.read_text()


def test_anipose_units_odd_names_and_lenient_reading(tmp_path: Path,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    truth = _rig(('left "top"', "back\\slash", "tab\tand é", "cam_4"))
    path = tmp_path / "metres.toml"
    write_anipose_calibration(path, truth, units_mm_per_unit=1000.0)
    assert tomllib.loads(path.read_text())["cam_0"]["translation"] \
        == (truth[0].translation_mm / 1000).tolist()
    read = read_anipose_calibration(path, units_mm_per_unit=1000.0)
    _assert_same(read, truth, rotation_atol=1e-12, translation_atol=1e-9)
    # Pose2Sim-style: float sizes, other table names, 4 coefficients, fisheye = false
    path.write_text('[int_cam01_img]\nname = "A"\nsize = [640.0, 480.0]\n'
                    "matrix = [[900, 0, 320.5], [0, 905, 240.25], [0, 0, 1]]\n"
                    "distortions = [-0.1, 0.01, 0.0, 0.0]\nrotation = [0.1, 0.2, 0.3]\n"
                    "translation = [1, 2, 3]\nfisheye = false\n")
    (camera,) = read_anipose_calibration(path)
    assert (camera.name, camera.image_size, camera.fy) == ("A", (640, 480), 905.0)
    np.testing.assert_array_equal(camera.distortion, [-0.1, 0.01, 0.0, 0.0, 0.0])
    assert read_anipose_metadata(path) == {}
    # aniposelib's own (toml package) style, with extra tables and keys other tools add
    path.write_text("version = 2\n" + _anipose_text().replace("[640, 480]", "[ 640, 480,]")
                    .replace("[metadata]", '[alignment]\norigin = [1.0, 2.0, 3.0]\n\n[metadata]')
                    + 'charuco_square_size = 52.0\n')
    with caplog.at_level(logging.WARNING, logger="recon.formats.anipose"):
        (camera,) = read_anipose_calibration(path)
    assert "ignoring 'version', 'alignment'" in caplog.text
    assert camera.image_size == (640, 480)
    assert read_anipose_metadata(path) == {"adjusted": False, "charuco_square_size": 52.0}


def _anipose_text(**changes: str | None) -> str:
    """One valid camera table, with keys replaced (a string) or removed (None)."""
    keys = {"name": '"A"', "size": "[640, 480]",
            "matrix": "[[900.0, 0.0, 320.0], [0.0, 905.0, 240.0], [0.0, 0.0, 1.0]]",
            "distortions": "[0.0, 0.0, 0.0, 0.0, 0.0]", "rotation": "[0.1, 0.2, 0.3]",
            "translation": "[1.0, 2.0, 3.0]"}
    keys.update(changes)
    body = "".join(f"{k} = {v}\n" for k, v in keys.items() if v is not None)
    return f"[cam_0]\n{body}\n[metadata]\nadjusted = false\n"


@pytest.mark.parametrize("text, message", [
    (_anipose_text(matrix=None), r"table \[cam_0\]: missing key 'matrix'; keys present: 'name'"),
    (_anipose_text(matrix="[[900.0, 0.0], [0.0, 905.0], [0.0, 0.0]]"),
     r"table \[cam_0\]: key 'matrix': expected shape \(3, 3\), got shape \(3, 2\)"),
    (_anipose_text(matrix="[[900.0, 0.0, 1.0], [0.0, 905.0], [0.0, 0.0, 1.0]]"),
     r"table \[cam_0\]: key 'matrix': expected an array of numbers.*rows of different lengths"),
    (_anipose_text(translation="[nan, 2.0, 3.0]"),
     r"table \[cam_0\]: key 'translation': expected finite values, got \[nan, 2.0, 3.0\]"),
    (_anipose_text(rotation='["a", 0.0, 0.0]'), r"table \[cam_0\]: key 'rotation': expected an array of numbers"),
    (_anipose_text(size="[640.5, 480]"), r"table \[cam_0\]: key 'size': expected two positive integers"),
    (_anipose_text(distortions="[0.0, 0.0, 0.0, 0.0, 0.0, 0.3]"),
     r"table \[cam_0\]: camera 'A': field 'dist_coeffs' must hold"),
    (_anipose_text(matrix="[[900.0, 2.0, 320.0], [0.0, 905.0, 240.0], [0.0, 0.0, 1.0]]"),
     r"table \[cam_0\]: camera 'A': field 'camera_matrix' must be .* \(no skew\)"),
    (_anipose_text(fisheye="true"), r"table \[cam_0\]: key 'fisheye': fisheye cameras are not supported"),
    (_anipose_text() + _anipose_text().replace("cam_0", "cam_1").split("[metadata]")[0],
     r"calibration\.toml: camera set: field 'name' must be unique"),
    ('[project]\nname = "kinelab"\nversion = "0.1"\n',
     r"not an Anipose calibration: expected tables \[cam_0\].*; found \[project\]"),
    ("metadata = 1\n" + _anipose_text().split("[metadata]")[0],
     r"key 'metadata': expected a table, got 1"),
    ("[cam_0\nname = 1\n", r"calibration\.toml: invalid TOML at line 1"),
])
def test_bad_anipose_files_name_the_file_and_field(tmp_path: Path, text: str,
                                                   message: str) -> None:
    path = tmp_path / "calibration.toml"
    path.write_text(text)
    with pytest.raises(InputDataError, match=r"calibration\.toml: " + message.removeprefix(
            r"calibration\.toml: ")):
        read_anipose_calibration(path)


def test_anipose_arguments_and_missing_files(tmp_path: Path) -> None:
    with pytest.raises(InputDataError, match=r"nothere\.toml: file not found"):
        read_anipose_calibration(tmp_path / "nothere.toml")
    with pytest.raises(InputDataError, match="units_mm_per_unit: expected a positive"):
        write_anipose_calibration(tmp_path / "x.toml", _rig(), units_mm_per_unit=0.0)
    with pytest.raises(TypeError, match=r"metadata\['when'\]"):
        write_anipose_calibration(tmp_path / "x.toml", _rig(), metadata={"when": object()})


# ---------------------------------------------------------------------------- OpenCV


@pytest.mark.parametrize("suffix", [".yml", ".xml", ".json", ".yaml.gz"])
def test_opencv_round_trip_is_exact(tmp_path: Path, suffix: str) -> None:
    truth = _rig(("cam1", "1", "left <&> \"q\"", "é"))
    path = tmp_path / f"rig{suffix}"
    write_opencv_calibration(path, truth)
    read = read_opencv_calibration(path)
    _assert_same(read, truth)  # bit for bit: FileStorage writes 17 significant digits
    intrinsics = read_opencv_intrinsics(path, "1")
    np.testing.assert_array_equal(intrinsics.camera_matrix, truth[1].camera_matrix)
    assert intrinsics.image_size == (1280, 1024)
    assert read_opencv_intrinsics(path, 3).dist_coeffs.tolist() == truth[3].distortion.tolist()


def test_opencv_single_camera_files(tmp_path: Path) -> None:
    truth = _rig()[2]
    path = tmp_path / "intrinsics.yml"  # as OpenCV's calibration sample writes it
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", 1280)
    storage.write("image_height", 1024)
    storage.write("camera_matrix", truth.camera_matrix)
    storage.write("distortion_coefficients", np.array(truth.distortion)[:, None])  # 5 x 1
    storage.write("avg_reprojection_error", 0.21)
    storage.release()
    intrinsics = read_opencv_intrinsics(path)
    np.testing.assert_array_equal(intrinsics.camera_matrix, truth.camera_matrix)
    np.testing.assert_array_equal(intrinsics.dist_coeffs, truth.distortion)
    with pytest.raises(InputDataError, match=r"intrinsics\.yml: holds one camera's intrinsics.*"
                       "read it with read_opencv_intrinsics"):
        read_opencv_calibration(path)
    # a hand-written file: no !!opencv-matrix tags, plain sequences, with a pose
    posed = tmp_path / "posed.yaml"
    posed.write_text(
        '%YAML:1.0\n---\ncamera_name: "side"\nimage_width: 640\nimage_height: 480\n'
        "camera_matrix:\n   rows: 3\n   cols: 3\n   data: [900, 0, 320, 0, 905, 240, 0, 0, 1]\n"
        "distortion_coefficients: [-0.1, 0.01, 0.0, 0.0, 0.002]\n"
        "rvec: [0.1, -0.2, 0.3]\ntvec: [10.0, 20.0, 900.0]\n")
    (camera,) = read_opencv_calibration(posed)
    assert (camera.name, camera.fx, camera.cy, camera.image_size) == ("side", 900, 240, (640, 480))
    np.testing.assert_allclose(camera.rvec, [0.1, -0.2, 0.3], atol=1e-15)


def _opencv_rig(path: Path, camera: int, **changes: object) -> Path:
    """A written rig file with keys of one camera replaced (a value) or removed (None)."""
    cameras = _rig()
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.startWriteStruct("cameras", cv2.FileNode_SEQ)
    for i, c in enumerate(cameras):
        keys: dict[str, object] = {"name": c.name, "image_width": 1280, "image_height": 1024,
                                   "camera_matrix": c.camera_matrix,
                                   "distortion_coefficients": np.array(c.distortion)[None],
                                   "R": np.array(c.rotation), "rvec": c.rvec[:, None],
                                   "tvec": np.array(c.translation_mm)[:, None]}
        if i == camera:
            keys.update(changes)
        storage.startWriteStruct("", cv2.FileNode_MAP)
        for key, value in keys.items():
            if value is not None:
                storage.write(key, value)
        storage.endWriteStruct()
    storage.endWriteStruct()
    storage.release()
    return path


@pytest.mark.parametrize("changes, message", [
    ({"tvec": None}, r"cameras\[1\] \(cam2\): missing key 'tvec'; keys present: 'name'"),
    ({"R": None, "rvec": None}, r"cameras\[1\] \(cam2\): missing key 'R' \(3 x 3\) or 'rvec'"),
    ({"camera_matrix": np.eye(3, 4)},
     r"cameras\[1\] \(cam2\): key 'camera_matrix': expected shape \(3, 3\), got \(3, 4\)"),
    ({"tvec": np.array([[1.0], [np.nan], [2.0]])},
     r"cameras\[1\] \(cam2\): key 'tvec': expected finite values"),
    ({"rvec": np.array([[0.1], [0.2], [0.3]])}, r"keys 'R' and 'rvec' describe different"),
    ({"R": np.diag([1.0, 1.0, -1.0]), "rvec": None}, r"field 'rotation' must be a proper"),
    ({"image_width": "wide"}, r"key 'image_width': expected a number, got a string"),
    ({"name": "cam1"}, r"field 'name' must be unique among cameras"),
    ({"distortion_coefficients": np.zeros((2, 5))},
     r"key 'distortion_coefficients': expected 4 to 14 values in one row or column"),
    ({"tvec": np.zeros(4)}, r"key 'tvec': expected 3 values in one row or column"),
])
def test_bad_opencv_files_name_the_file_and_field(tmp_path: Path, changes: dict[str, object],
                                                  message: str) -> None:
    path = _opencv_rig(tmp_path / "rig.yml", 1, **changes)
    with pytest.raises(InputDataError, match=r"rig\.yml: .*" + message):
        read_opencv_calibration(path)


def test_opencv_files_that_are_not_calibrations(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.yml"
    garbage.write_text("cameras: [\n")
    with pytest.raises(InputDataError, match=r"garbage\.yml: not a readable OpenCV FileStorage"):
        read_opencv_calibration(garbage)
    other = tmp_path / "other.yml"
    storage = cv2.FileStorage(str(other), cv2.FILE_STORAGE_WRITE)
    storage.write("frame_rate", 200.0)
    storage.release()
    with pytest.raises(InputDataError, match=r"other\.yml: not an OpenCV camera calibration.*"
                       r"keys present: 'frame_rate'"):
        read_opencv_calibration(other)
    with pytest.raises(InputDataError, match=r"missing\.xml: file not found"):
        read_opencv_calibration(tmp_path / "missing.xml")
    with pytest.raises(InputDataError, match=r"rig\.txt: expected an OpenCV FileStorage file"):
        write_opencv_calibration(tmp_path / "rig.txt", _rig())
    path = tmp_path / "rig.yml"
    write_opencv_calibration(path, _rig())
    with pytest.raises(InputDataError, match=r"rig\.yml: holds 4 cameras .*say which one"):
        read_opencv_intrinsics(path)
    path.write_text(path.read_text().replace("units: mm", "units: m"))
    with pytest.raises(InputDataError, match=r"rig\.yml: key 'units': expected \"mm\""):
        read_opencv_calibration(path)


# ---------------------------------------------------------------------------- ACM export


@pytest.mark.parametrize("reference", [None, "cam3", 0])
def test_acm_export_then_import_returns_the_cameras(tmp_path: Path, reference) -> None:
    truth = _rig()
    multi, origin = tmp_path / "multicalibration.npy", tmp_path / "origin_coord.npy"
    write_acm_calibration(multi, origin, truth, square_mm=65.0, reference_camera=reference)
    read = read_acm_calibration(multi, origin, square_mm=65.0)  # restricted unpickler
    _assert_same(read, truth, rotation_atol=1e-12, translation_atol=1e-9)
    content = load_npy(multi)
    assert isinstance(content, dict) and content["nCameras"] == 4
    np.testing.assert_allclose(rotation_matrix_from_rvec(content["rX1_fit"]), content["RX1_fit"],
                               rtol=0, atol=1e-12)  # the two rotation keys agree
    if reference is not None:
        index = truth.index(reference) if isinstance(reference, str) else reference
        assert content["indexRefCam"] == index
        np.testing.assert_array_equal(content["RX1_fit"][index], np.eye(3))
        np.testing.assert_array_equal(content["tX1_fit"][index], np.zeros(3))


def test_acm_export_arguments() -> None:
    with pytest.raises(InputDataError, match="square_mm: expected a positive"):
        acm_calibration_dicts(_rig(), square_mm=-1.0)
    with pytest.raises(InputDataError, match="no camera named 'cam9'"):
        acm_calibration_dicts(_rig(), square_mm=65.0, reference_camera="cam9")
    with pytest.raises(InputDataError, match="reference_camera: expected a camera name"):
        acm_calibration_dicts(_rig(), square_mm=65.0, reference_camera=4)
    with pytest.raises(InputDataError, match="rec_file_names: expected 4 file names"):
        acm_calibration_dicts(_rig(), square_mm=65.0, rec_file_names=["a.ccv"])


@realdata
def test_real_acm_calibration_survives_export_and_import(tmp_path: Path) -> None:
    multi_in, origin_in = DATA / "multicalibration.npy", DATA / "origin_coord.npy"
    original = read_acm_calibration(multi_in, origin_in, square_mm=65.0)
    multi, origin = tmp_path / "multicalibration.npy", tmp_path / "origin_coord.npy"
    for reference in (None, 2):
        write_acm_calibration(multi, origin, original, square_mm=65.0,
                              reference_camera=reference)
        again = read_acm_calibration(multi, origin, square_mm=65.0)
        _assert_same(again, original, rotation_atol=1e-12, translation_atol=1e-9)
    # with calibcam's own reference camera, the export reproduces the source file's numbers
    source, written = load_npy(multi_in), load_npy(multi)
    for key in ("A_fit", "k_fit", "RX1_fit", "tX1_fit"):
        np.testing.assert_allclose(written[key], source[key], rtol=0, atol=1e-12, err_msg=key)
    np.testing.assert_allclose(written["rX1_fit"], source["rX1_fit"], rtol=0, atol=1e-9)
    assert [h["w"] for h in written["headers"]] == [int(h["w"]) for h in source["headers"]]
    source_arena, written_arena = load_npy(origin_in), load_npy(origin)
    for key in ("origin", "coord"):
        np.testing.assert_allclose(written_arena[key], source_arena[key], rtol=0, atol=1e-12)
    # and the other formats carry the real rig losslessly too
    write_anipose_calibration(tmp_path / "calibration.toml", original)
    _assert_same(read_anipose_calibration(tmp_path / "calibration.toml"), original,
                 rotation_atol=1e-12)
    write_opencv_calibration(tmp_path / "rig.xml", original)
    _assert_same(read_opencv_calibration(tmp_path / "rig.xml"), original)
