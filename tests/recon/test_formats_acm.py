"""ACM's calibration (multicalibration + origin_coord) and skeleton fit (x_calib), and the
parity check: the reference's skeleton and poses reproject onto the manual labels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from lab.errors import InputDataError
from recon.camera import CameraSet, look_at
from recon.formats.acm import read_acm_calibration, read_acm_skeleton_fit
from recon.kinematics import KinematicTree
from recon.projection import project
from recon.rotations import rotation_matrix_from_rvec, rvec_from_rotation_matrix
from recon.skeleton import Skeleton, load_skeleton

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data" / "acm-rig-20210511"
realdata = pytest.mark.skipif(not DATA.exists(), reason=f"real ACM data not found at {DATA}")

SQUARE_MM = 65.0
COORD = rotation_matrix_from_rvec(np.array([0.3, -0.2, 1.0]))
ORIGIN = np.array([0.5, 1.0, 15.0])  # board squares


def _arena_cameras() -> CameraSet:
    positions = [(800.0, 0.0, 900.0), (0.0, 800.0, 950.0), (-800.0, -100.0, 900.0)]
    return CameraSet.create(
        look_at(f"cam{i + 1}", p, (10.0, 20.0, 0.0), focal_px=(1700.0 + i, 1705.0 + i),
                image_size=(640, 480), principal_point_px=(300.0 + i, 250.0 - i),
                distortion=(-0.1 * i, 0.05, 0.001, -0.002, 0.01))
        for i, p in enumerate(positions))


def _calibration_dict(cameras: CameraSet) -> dict[str, object]:
    """What calibcam would have written for these arena cameras (squares, calibration frame)."""
    rotations = np.stack([c.rotation @ COORD.T for c in cameras])
    translations = np.stack([c.translation_mm / SQUARE_MM - r @ ORIGIN
                             for c, r in zip(cameras, rotations)])
    return {
        "recFileNames": [f"/media/rig/calib/cam{i + 1}_20210511_calibration.ccv"
                         for i in range(len(cameras))],
        "headers": [{"w": np.uint32(640), "h": np.uint32(480), "pixeldata_dtype": np.uint8}
                    for _ in cameras],
        "nCameras": len(cameras),
        "A_fit": np.array([[c.fx, c.cx, c.fy, c.cy] for c in cameras]),
        "k_fit": np.stack([c.distortion for c in cameras]),
        "rX1_fit": np.stack([rvec_from_rotation_matrix(r) for r in rotations]),
        "RX1_fit": rotations,
        "tX1_fit": translations,
    }


def _save(path: Path, value: object) -> Path:
    np.save(path, np.array(value, dtype=object), allow_pickle=True)
    return path


@pytest.fixture
def calibration_files(tmp_path: Path) -> tuple[Path, Path, CameraSet]:
    cameras = _arena_cameras()
    multi = _save(tmp_path / "multicalibration.npy", _calibration_dict(cameras))
    origin = _save(tmp_path / "origin_coord.npy", {"origin": ORIGIN, "coord": COORD})
    return multi, origin, cameras


def _assert_same_cameras(read: CameraSet, truth: CameraSet) -> None:
    assert read.names == truth.names
    for a, b in zip(read, truth):
        np.testing.assert_allclose(a.rotation, b.rotation, atol=1e-12)
        np.testing.assert_allclose(a.translation_mm, b.translation_mm, atol=1e-9)
        assert (a.fx, a.fy, a.cx, a.cy) == pytest.approx((b.fx, b.fy, b.cx, b.cy), abs=1e-12)
        np.testing.assert_array_equal(a.distortion, b.distortion)
        assert a.image_size == b.image_size
    points = np.array([[0.0, 0.0, 0.0], [120.0, -40.0, 30.0]])
    np.testing.assert_allclose(project(points, read), project(points, truth), atol=1e-8)


def test_calibration_folds_the_arena_frame_and_scales_squares_to_mm(calibration_files) -> None:
    multi, origin, truth = calibration_files
    cameras = read_acm_calibration(multi, origin, square_mm=SQUARE_MM)
    _assert_same_cameras(cameras, truth)
    assert cameras.names == ("cam1", "cam2", "cam3")  # from the recFileNames
    half = read_acm_calibration(multi, origin, square_mm=SQUARE_MM / 2)
    np.testing.assert_allclose(half.translation_mm, cameras.translation_mm / 2)


def test_calibration_without_matrices_headers_or_file_names(tmp_path: Path) -> None:
    truth = _arena_cameras()
    content = _calibration_dict(truth)
    for key in ("RX1_fit", "headers", "nCameras"):
        del content[key]
    content["recFileNames"] = ["a.ccv", "b.ccv", "c.ccv"]
    multi = _save(tmp_path / "multicalibration.npy", content)
    origin = _save(tmp_path / "origin_coord.npy", {"origin": ORIGIN, "coord": COORD})
    with pytest.raises(InputDataError, match=r"multicalibration\.npy: the file has no 'headers'.*"
                       r"give image_size"):
        read_acm_calibration(multi, origin, square_mm=SQUARE_MM)
    cameras = read_acm_calibration(multi, origin, square_mm=SQUARE_MM, image_size=(640, 480))
    assert cameras.names == ("cam0", "cam1", "cam2")
    named = read_acm_calibration(multi, origin, square_mm=SQUARE_MM, image_size=(640, 480),
                                 camera_names=truth.names)
    _assert_same_cameras(named, truth)


def _broken(content: dict[str, object], key: str, value: object) -> dict[str, object]:
    if value is None:
        del content[key]
    else:
        content[key] = value
    return content


@pytest.mark.parametrize("key, value, message", [
    ("A_fit", np.zeros((2, 4)), r"key 'A_fit': expected shape \(3, 4\), got \(2, 4\)"),
    ("k_fit", np.zeros((3, 4)), r"key 'k_fit': expected shape \(3, 5\), got \(3, 4\)"),
    ("tX1_fit", np.full((3, 3), np.nan), r"key 'tX1_fit': expected finite values"),
    ("RX1_fit", np.tile(np.diag([1.0, 1.0, -1.0]), (3, 1, 1)),
     r"key 'RX1_fit\[0\]': expected a rotation matrix"),
    ("tX1_fit", None, r"missing key 'tX1_fit'; keys present: 'recFileNames', 'headers'"),
    ("A_fit", "text", r"key 'A_fit': expected a numeric array of shape \(3, 4\)"),
    ("nCameras", 0, r"key 'nCameras': expected a positive integer"),
    ("headers", [{"w": 640}] * 3, r"key 'headers'\[0\]: expected a dict with the image width"),
    ("A_fit", np.array([[-1.0, 300, 1700, 250]] * 3),
     r"camera 0 \(cam1\).*'fx' must be a positive"),
])
def test_bad_calibrations_name_the_file_and_key(tmp_path: Path, key: str, value: object,
                                                 message: str) -> None:
    content = _broken(_calibration_dict(_arena_cameras()), key, value)
    multi = _save(tmp_path / "multicalibration.npy", content)
    origin = _save(tmp_path / "origin_coord.npy", {"origin": ORIGIN, "coord": COORD})
    with pytest.raises(InputDataError, match=r"multicalibration\.npy: " + message):
        read_acm_calibration(multi, origin, square_mm=SQUARE_MM)


def test_bad_arena_frames_and_arguments(calibration_files, tmp_path: Path) -> None:
    multi, origin, _truth = calibration_files
    skewed = _save(tmp_path / "origin_skewed.npy", {"origin": ORIGIN, "coord": COORD * 2})
    with pytest.raises(InputDataError, match=r"origin_skewed\.npy: key 'coord': expected a "
                       "rotation matrix"):
        read_acm_calibration(multi, skewed, square_mm=SQUARE_MM)
    lacking = _save(tmp_path / "origin_lacking.npy", {"coord": COORD})
    with pytest.raises(InputDataError, match=r"origin_lacking\.npy: missing key 'origin'; keys "
                       "present: 'coord'"):
        read_acm_calibration(multi, lacking, square_mm=SQUARE_MM)
    with pytest.raises(InputDataError, match=r"holds 3 cameras but 4 camera names were given"):
        read_acm_calibration(multi, origin, square_mm=SQUARE_MM,
                             camera_names=["a", "b", "c", "d"])
    with pytest.raises(InputDataError, match=r"image sizes \[\(640, 480\).* differ from the "
                       r"expected \[\(1280, 1024\)"):
        read_acm_calibration(multi, origin, square_mm=SQUARE_MM, image_size=(1280, 1024))
    with pytest.raises(InputDataError, match="square_mm: expected a positive"):
        read_acm_calibration(multi, origin, square_mm=0.0)
    not_dict = tmp_path / "plain.npy"
    np.save(not_dict, np.eye(3))
    with pytest.raises(InputDataError, match=r"plain\.npy: expected a pickled dict"):
        read_acm_calibration(not_dict, origin, square_mm=SQUARE_MM)


# ------------------------------------------------------------------------------ skeleton fit

# The x_calib layout as the README states it, in kinelab's names, typed out independently of
# the module under test.
README_BONES = [
    "head", "cervical", "clavicle_L", "clavicle_R", "thoracic", "humerus_L", "radius_L",
    "humerus_R", "radius_R", "lumbar", "pelvis_L", "pelvis_R", "sacrum", "femur_L", "femur_R",
    "tibia_L", "metatarsus_L", "tibia_R", "metatarsus_R", "toe_L", "toe_R", "tail_1", "tail_2",
    "tail_3", "tail_4", "tail_5", "metacarpal_L", "metacarpal_R"]
README_LENGTHS = {"head": 0, "cervical": 1, "clavicle": 2, "thoracic": 3, "humerus": 4,
                  "radius": 5, "lumbar": 6, "pelvis": 7, "sacrum": 8, "femur": 9, "tibia": 10,
                  "metatarsus": 11, "toe": 12, "tail_1": 13, "tail_2": 14, "tail_3": 15,
                  "tail_4": 16, "tail_5": 17, "metacarpal": 18}
README_ROWS = (["ankle_L", "elbow_L", "finger_L_001", "finger_L_002", "finger_L_003",
                "head_001", "head_002", "head_003", "hip_L", "knee_L", "paw_front_L",
                "paw_hind_L", "shoulder_L", "side_L"]
               + [f"spine_{i:03d}" for i in range(1, 7)] + [f"tail_{i:03d}" for i in range(1, 7)]
               + [f"toe_L_{i:03d}" for i in range(1, 4)])


def _x_calib(frames: int) -> np.ndarray:
    lengths = np.zeros(28)
    lengths[:19] = 1.0 + 0.1 * np.arange(19)  # cm
    offsets = np.full((43, 3), 99.0)  # rows 29-42 are unused
    offsets[:29] = np.arange(29)[:, None] * 0.01 + np.array([0.001, 0.002, 0.003])
    poses = np.zeros((frames, 87))
    for f in range(frames):
        poses[f, :3] = [1.0 + f, 2.0, 3.0]
        poses[f, 3:] = (np.arange(84) * 1e-3 + 0.1 * f)
    return np.concatenate([lengths, offsets.ravel(), poses.ravel()])


def _reordered_rodent() -> Skeleton:
    """acm-rodent with its bones and markers defined in reverse order."""
    text = (ROOT / "recon" / "skeletons" / "acm-rodent.toml").read_text()
    head, rest = text.split("\n[[bones]]\n", 1)
    bones_text, tail = rest.split("\n[lengths]\n", 1)
    middle, markers_text = tail.split("\n[[markers]]\n", 1)
    bones = ["[[bones]]\n" + b.rstrip() + "\n" for b in bones_text.split("\n[[bones]]\n")]
    markers = ["[[markers]]\n" + m.rstrip() + "\n" for m in markers_text.split("\n[[markers]]\n")]
    return Skeleton.from_toml("\n".join([head, *bones[::-1], "[lengths]", middle, *markers[::-1]]),
                              source="reordered acm-rodent")


@pytest.mark.parametrize("skeleton", [load_skeleton("acm-rodent"), _reordered_rodent()],
                         ids=["acm-rodent", "reordered"])
def test_skeleton_fit_maps_by_name_and_converts_cm_to_mm(tmp_path: Path,
                                                         skeleton: Skeleton) -> None:
    values = _x_calib(2)
    path = tmp_path / "x_calib.npy"
    np.save(path, values)
    fit = read_acm_skeleton_fit(path, skeleton)
    assert fit.n_frames == 2 and fit.bone_names == skeleton.bone_names
    assert fit.length_group_names == skeleton.length_groups
    for g, group in enumerate(skeleton.length_groups):
        assert fit.group_lengths_mm[g] == pytest.approx(values[README_LENGTHS[group]] * 10)
    offsets = values[28:28 + 129].reshape(43, 3)
    for m, marker in enumerate(skeleton.marker_names):
        if marker in README_ROWS:
            expected = offsets[README_ROWS.index(marker)] * 10
        else:  # a right marker: the left row with x negated
            left = marker.replace("_R", "_L")
            expected = offsets[README_ROWS.index(left)] * [-10, 10, 10]
        np.testing.assert_allclose(fit.marker_offsets_mm[m], expected)
    assert not np.any(np.abs(fit.marker_offsets_mm) > 100)  # unused rows never used
    poses = values[157:].reshape(2, 87)
    np.testing.assert_allclose(fit.root_position_mm, poses[:, :3] * 10)
    for b, bone in enumerate(skeleton.bone_names):
        slot = README_BONES.index(bone)
        np.testing.assert_array_equal(fit.rotations[:, b], poses[:, 3 + 3 * slot:6 + 3 * slot])
    assert "ascending frame order" in fit.frames_order_note.lower()


def test_bad_skeleton_fits(tmp_path: Path) -> None:
    skeleton = load_skeleton("acm-rodent")
    cases = {
        "short.npy": (_x_calib(1)[:-1], (r"expected 28 bone lengths \+ 43 x 3 marker offsets \+ "
                                         r"F x 87 pose values = 157 \+ 87 F values, got 243")),
        "nan.npy": (np.where(np.arange(244) == 200, np.nan, _x_calib(1)), "expected finite"),
        "zero.npy": (np.where(np.arange(244) == 4, 0.0, _x_calib(1)),
                     (r"bone lengths \(entries 0-18\): expected positive lengths in cm, got <= 0 "
                      r"for humerus")),
        "matrix.npy": (np.zeros((2, 87)),
                       r"expected a 1-D float array \(x_calib\), got ndarray of shape \(2, 87\)"),
    }
    for name, (values, message) in cases.items():
        np.save(tmp_path / name, values)
        with pytest.raises(InputDataError, match=rf"{name.replace('.', '[.]')}: {message}"):
            read_acm_skeleton_fit(tmp_path / name, skeleton)
    renamed = skeleton.definition_toml.replace('name = "cervical"', 'name = "neck"')
    np.save(tmp_path / "ok.npy", _x_calib(1))
    with pytest.raises(InputDataError, match=r"ok\.npy: skeleton 'acm-rodent' has bones the ACM "
                       r"layout does not hold: neck"):
        read_acm_skeleton_fit(tmp_path / "ok.npy", Skeleton.from_toml(renamed))


# ------------------------------------------------------------------------------ real data


@pytest.fixture(scope="module")
def real_cameras() -> CameraSet:
    return read_acm_calibration(DATA / "multicalibration.npy", DATA / "origin_coord.npy",
                                square_mm=65.0)


@realdata
@pytest.mark.realdata
def test_real_calibration(real_cameras: CameraSet) -> None:
    assert real_cameras.names == ("cam1", "cam2", "cam3", "cam4")
    assert all(c.image_size == (1280, 1024) for c in real_cameras)
    distances = np.linalg.norm(real_cameras.centres_mm, axis=1)
    assert np.all((distances > 900) & (distances < 1400))
    assert np.all(real_cameras.centres_mm[:, 2] > 500)  # above the arena floor
    assert all(c.optical_axis[2] < -0.5 for c in real_cameras)  # looking down


@realdata
@pytest.mark.realdata
def test_real_skeleton_fit() -> None:
    skeleton = load_skeleton("acm-rodent")
    fit = read_acm_skeleton_fit(DATA / "table_1" / "x_calib.npy", skeleton)
    assert fit.n_frames == 188 and fit.rotations.shape == (188, 28, 3)
    lengths = dict(zip(fit.length_group_names, fit.group_lengths_mm))
    assert lengths["humerus"] == pytest.approx(9.0)
    assert lengths["thoracic"] == pytest.approx(45.0, abs=0.1)


@realdata
@pytest.mark.realdata
def test_parity_with_the_reference_reprojection(real_cameras: CameraSet) -> None:
    """The reference's skeleton and poses, pushed through our forward kinematics and camera
    model, land on the manual labels as well as they did in the reference."""
    from detect.formats import MarkerNaming
    from detect.formats.acm import read_acm_labels

    skeleton = load_skeleton("acm-rodent")
    fit = read_acm_skeleton_fit(DATA / "table_1" / "x_calib.npy", skeleton)
    labels = read_acm_labels(DATA / "table_1" / "labels_manual.npz", MarkerNaming.of(skeleton),
                             real_cameras.names).observations
    assert len(labels.frames) == fit.n_frames
    tree = KinematicTree(skeleton)
    geometry = tree.forward(torch.from_numpy(np.array(fit.root_position_mm)),
                            torch.from_numpy(np.array(fit.rotations)),
                            tree.bone_lengths(torch.from_numpy(np.array(fit.group_lengths_mm))))
    markers = tree.markers(geometry, torch.from_numpy(np.array(fit.marker_offsets_mm))).numpy()
    uv = np.swapaxes(project(markers, real_cameras), 1, 2)  # (F, C, M, 2)
    errors = np.linalg.norm(uv - labels.uv, axis=-1)
    errors = errors[np.isfinite(errors)]
    assert errors.size == 17_248
    assert errors.mean() == pytest.approx(2.3016, abs=0.03)
    assert np.median(errors) == pytest.approx(1.6542, abs=0.03)
    assert np.sqrt(np.mean(errors ** 2)) == pytest.approx(3.2522, abs=0.03)
