"""ACM's 2D files: labels_manual.npz and labels_dlc_*.npy, mapped by name, frames sorted."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from detect.formats import MarkerNaming
from detect.formats.acm import ACM_DETECTION_MODEL, read_acm_detections, read_acm_labels
from lab.errors import InputDataError

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "acm-rig-20210511"
realdata = pytest.mark.skipif(not DATA.exists(), reason=f"real ACM data not found at {DATA}")

NAMING = MarkerNaming(("head_001", "knee_L", "knee_R", "ankle_L"),
                      {"spot_head_001": "head_001", "spot_knee_left": "knee_L",
                       "spot_knee_right": "knee_R", "spot_ankle_left": "ankle_L"})
CAMS = ("cam1", "cam2")


def _save_labels(path: Path, table: object) -> Path:
    np.savez(path, np.array(table, dtype=object))
    return path


def _labels_table() -> dict[int, dict[str, np.ndarray]]:
    # insertion order is NOT frame order, and the marker keys are shuffled between frames
    return {
        300: {"spot_knee_right": np.array([[30.0, 31.0], [32.0, 33.0]]),
              "spot_head_001": np.array([[np.nan, np.nan], [34.0, 35.0]])},
        100: {"spot_head_001": np.array([[10.0, 11.0], [12.0, 13.0]]),
              "spot_tail_999": np.array([[1.0, 1.0], [1.0, 1.0]]),
              "spot_knee_left": np.array([[14.0, 15.0], [np.nan, np.nan]])},
        200: {"spot_knee_left": np.array([[20.0, 21.0], [22.0, 23.0]])},
    }


def test_labels_are_sorted_by_frame_and_mapped_by_name(tmp_path: Path) -> None:
    result = read_acm_labels(_save_labels(tmp_path / "labels_manual.npz", _labels_table()),
                             NAMING, CAMS)
    labels = result.observations
    np.testing.assert_array_equal(labels.frames, [100, 200, 300])
    assert labels.marker_names == NAMING.marker_names and labels.camera_names == CAMS
    assert labels.uv.shape == (3, 2, 4, 2)
    head, knee_l, knee_r, ankle = range(4)
    np.testing.assert_array_equal(labels.uv[0, :, head], [[10, 11], [12, 13]])
    np.testing.assert_array_equal(labels.uv[0, 0, knee_l], [14, 15])
    assert np.isnan(labels.uv[0, 1, knee_l]).all()  # NaN in the file stays NaN
    np.testing.assert_array_equal(labels.uv[1, :, knee_l], [[20, 21], [22, 23]])
    assert np.isnan(labels.uv[1, :, head]).all()  # marker absent from that frame
    np.testing.assert_array_equal(labels.uv[2, :, knee_r], [[30, 31], [32, 33]])
    np.testing.assert_array_equal(labels.uv[2, 1, head], [34, 35])
    assert np.isnan(labels.uv[:, :, ankle]).all()
    assert labels.n_labels == 8
    assert result.unknown_names == ("spot_tail_999",)
    assert result.missing_markers == ("ankle_L",)
    assert result.mapping == {"spot_knee_right": "knee_R", "spot_head_001": "head_001",
                              "spot_knee_left": "knee_L"}


def test_exact_marker_names_map_too(tmp_path: Path) -> None:
    table = {5: {"knee_L": np.array([[1.0, 2.0], [3.0, 4.0]])}}
    labels = read_acm_labels(_save_labels(tmp_path / "l.npz", table), NAMING, CAMS).observations
    np.testing.assert_array_equal(labels.uv[0, :, 1], [[1, 2], [3, 4]])


@pytest.mark.parametrize("table, message", [
    ("not a dict", r"key 'arr_0': expected a dict"),
    ({}, r"key 'arr_0': expected at least one labelled frame"),
    ({1: [1, 2]}, r"frame 1: expected a dict"),
    ({"abc": {}}, r"key 'arr_0': expected integer frame indices as keys, got 'abc'"),
    ({1: {"spot_knee_left": np.zeros(2)}},
     r"frame 1, marker 'spot_knee_left': expected shape \(C, 2\), got \(2,\)"),
    ({1: {"spot_knee_left": np.zeros((3, 2))}}, r"the file holds 3 cameras but 2 camera names"),
    ({1: {"spot_knee_left": np.zeros((2, 2)), "knee_L": np.zeros((2, 2))}},
     r"'spot_knee_left' and 'knee_L' both mean the skeleton's marker 'knee_L'"),
    ({1: {"spot_knee_left": np.array([[1.0, np.nan], [1.0, 2.0]])}}, r"one coordinate NaN"),
])
def test_bad_labels_name_the_file(tmp_path: Path, table: object, message: str) -> None:
    path = _save_labels(tmp_path / "bad_labels.npz", table)
    with pytest.raises(InputDataError, match=r"bad_labels\.npz.*" + message):
        read_acm_labels(path, NAMING, CAMS)


def test_labels_without_arr_0_list_the_keys(tmp_path: Path) -> None:
    path = tmp_path / "other.npz"
    np.savez(path, frames=np.arange(3))
    with pytest.raises(InputDataError, match=r"other\.npz: expected the key 'arr_0'.*'frames'"):
        read_acm_labels(path, NAMING, CAMS)


class _Evil:
    def __init__(self, target: Path) -> None:
        self.target = target

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return os.system, (f"touch '{self.target}'",)


def test_labels_with_a_malicious_pickle_are_refused(tmp_path: Path) -> None:
    target = tmp_path / "ran"
    path = _save_labels(tmp_path / "labels_manual.npz", {1: {"spot_knee_left": _Evil(target)}})
    with pytest.raises(InputDataError, match="refusing to unpickle"):
        read_acm_labels(path, NAMING, CAMS)
    assert not target.exists()


def _save_detections(path: Path, content: object) -> Path:
    np.save(path, np.array(content, dtype=object), allow_pickle=True)
    return path


def _detections() -> dict[str, np.ndarray]:
    # markers in alphabetical spot_ order: ankle_left, head_001, knee_left, knee_right
    values = np.zeros((3, 2, 4, 3))
    for t in range(3):
        for c in range(2):
            for k in range(4):
                values[t, c, k] = [100 * t + 10 * c + k, 1000 + 100 * t + 10 * c + k,
                                   0.1 * (k + 1) + 0.01 * t]
    values[1, 1, 2] = np.nan  # not processed
    return {"frame_list": np.array([12, 10, 11]), "labels_all": values}


def test_detections_follow_the_alphabetical_spot_order(tmp_path: Path) -> None:
    content = _detections()
    result = read_acm_detections(_save_detections(tmp_path / "labels_dlc_10_12.npy", content),
                                 NAMING, CAMS)
    det = result.observations
    np.testing.assert_array_equal(det.frames, [10, 11, 12])
    assert det.model == ACM_DETECTION_MODEL
    assert det.uv.shape == (3, 2, 4, 2) and det.confidence.shape == (3, 2, 4)
    values = content["labels_all"]
    file_row = {10: 1, 11: 2, 12: 0}  # frame -> row in the file
    alphabetical = {"ankle_L": 0, "head_001": 1, "knee_L": 2, "knee_R": 3}
    for f, frame in enumerate(det.frames):
        for m, marker in enumerate(NAMING.marker_names):
            source = values[file_row[int(frame)], :, alphabetical[marker]]
            for c in range(2):
                if np.isnan(source[c, 0]):
                    assert np.isnan(det.uv[f, c, m]).all() and det.confidence[f, c, m] == 0
                else:
                    np.testing.assert_array_equal(det.uv[f, c, m], source[c, :2])
                    assert det.confidence[f, c, m] == source[c, 2]
    assert np.isnan(det.uv[0, 1, 1]).all()  # frame 10 is file row 1; knee_L is file column 2
    assert result.unknown_names == () and result.missing_markers == ()


def test_detection_names_can_be_given(tmp_path: Path) -> None:
    content = _detections()
    names = ["spot_knee_right", "spot_knee_left", "spot_head_001", "spot_unknown"]
    result = read_acm_detections(_save_detections(tmp_path / "d.npy", content), NAMING, CAMS,
                                 spot_names=names)
    det = result.observations
    np.testing.assert_array_equal(det.uv[0, 0, 2], content["labels_all"][1, 0, 0, :2])  # knee_R
    assert result.unknown_names == ("spot_unknown",) and result.missing_markers == ("ankle_L",)
    assert np.isnan(det.uv[..., 3, :]).all() and not det.confidence[..., 3].any()


@pytest.mark.parametrize("change, message", [
    (lambda d: d.pop("labels_all"), r"expected the key 'labels_all', found keys: 'frame_list'"),
    (lambda d: d.update(labels_all=np.zeros((3, 2, 5, 3))),
     r"the file has 5 markers \(axis 2\) but 4 ACM marker names"),
    (lambda d: d.update(labels_all=np.zeros((3, 2, 4))), r"expected shape \(N, C, K, 3\)"),
    (lambda d: d.update(labels_all=np.zeros((3, 3, 4, 3))), r"holds 3 cameras but 2 camera"),
    (lambda d: d.update(frame_list=np.array([1, 1, 2])), r"frames repeat: \[1\]"),
    (lambda d: d.update(frame_list=np.array([1.5, 2, 3])), r"expected integer frame indices"),
    (lambda d: d["labels_all"].__setitem__((0, 0, 0, 2), 1.5),
     r"confidence: expected finite values in \[0, 1\]"),
])
def test_bad_detections_name_the_file(tmp_path: Path, change, message: str) -> None:
    content = _detections()
    change(content)
    path = _save_detections(tmp_path / "labels_dlc_bad.npy", content)
    with pytest.raises(InputDataError, match=r"labels_dlc_bad\.npy.*" + message):
        read_acm_detections(path, NAMING, CAMS)


def test_detections_that_are_not_a_dict(tmp_path: Path) -> None:
    path = tmp_path / "plain.npy"
    np.save(path, np.zeros(3))
    with pytest.raises(InputDataError, match=r"plain\.npy: expected a dict with keys"):
        read_acm_detections(path, NAMING, CAMS)


# ------------------------------------------------------------------------------ real data


@pytest.fixture(scope="module")
def rodent() -> MarkerNaming:
    from recon.skeleton import load_skeleton

    return MarkerNaming.of(load_skeleton("acm-rodent"))


@realdata
@pytest.mark.realdata
def test_real_table_1_labels(rodent: MarkerNaming) -> None:
    cams = ("cam1", "cam2", "cam3", "cam4")
    result = read_acm_labels(DATA / "table_1" / "labels_manual.npz", rodent, cams)
    labels = result.observations
    assert len(labels.frames) == 188
    assert labels.frames[0] == 6900 and labels.frames[-1] == 44300
    assert np.all(np.diff(labels.frames) > 0)
    assert labels.n_labels == 17_248
    assert result.unknown_names == () and result.missing_markers == ()
    assert len(result.mapping) == 43 and result.mapping["spot_knee_left"] == "knee_L"


@realdata
@pytest.mark.realdata
def test_real_detections_and_their_marker_order(rodent: MarkerNaming) -> None:
    cams = ("cam1", "cam2", "cam3", "cam4")
    det = read_acm_detections(DATA / "table_2" / "labels_dlc_081600_082400.npy", rodent,
                              cams).observations
    assert det.uv.shape[1:] == (4, 43, 2) and det.confidence.shape == det.uv.shape[:-1]
    assert det.frames[0] == 81600 and det.frames[-1] == 82400
    assert det.confidence.min() >= 0 and det.confidence.max() <= 1
    assert 0.3 < det.valid(0.9).mean() < 0.9
    # The marker order is right if the detections' typical 2D distances between markers
    # look like those of the manual labels of the same animal (different frames).
    labels = read_acm_labels(DATA / "table_2" / "labels_manual.npz", rodent, cams).observations

    def typical_distances(uv: np.ndarray, valid: np.ndarray) -> np.ndarray:
        points = np.where(valid[..., None], uv, np.nan)
        d = np.linalg.norm(points[:, :, :, None] - points[:, :, None, :], axis=-1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN marker pairs
            return np.nanmedian(d.reshape(-1, 43, 43), axis=0)

    a = typical_distances(labels.uv, np.isfinite(labels.uv[..., 0]))
    b = typical_distances(det.uv, det.valid(0.9))
    upper = np.triu_indices(43, 1)
    ok = np.isfinite(a[upper]) & np.isfinite(b[upper])
    assert ok.sum() > 500
    assert np.corrcoef(a[upper][ok], b[upper][ok])[0, 1] > 0.95
    shuffled = np.random.default_rng(0).permutation(43)
    b_shuffled = b[np.ix_(shuffled, shuffled)][upper]
    ok = np.isfinite(a[upper]) & np.isfinite(b_shuffled)
    assert np.corrcoef(a[upper][ok], b_shuffled[ok])[0, 1] < 0.5

