"""DeepLabCut's labelled frames and video analyses (.csv and .h5), one file per camera."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from detect.formats import MarkerNaming
from detect.formats.dlc import read_dlc_detections, read_dlc_labels, read_dlc_table
from lab.errors import DependencyError, InputDataError

NAMING = MarkerNaming(("head_001", "knee_L", "knee_R", "ankle_L"),
                      {"spot_head_001": "head_001", "spot_knee_left": "knee_L",
                       "spot_knee_right": "knee_R", "spot_ankle_left": "ankle_L"})

# DeepLabCut >= 2.2: three index columns; body parts in an order unlike the skeleton's, one
# exact name (knee_L), one alias (spot_head_001), one name the skeleton does not know.
NEW_CSV = """scorer,,,me,me,me,me,me,me
bodyparts,,,knee_L,knee_L,tailbase,tailbase,spot_head_001,spot_head_001
coords,,,x,y,x,y,x,y
labeled-data,cam1_video,img0020.png,1.5,2.5,9,9,,
labeled-data,cam1_video,img0005.png,3.0,4.0,9,9,5.25,6.75
"""
# DeepLabCut < 2.2: one index column with the image path (here with Windows separators).
OLD_CSV = """scorer,me,me,me,me
bodyparts,spot_head_001,spot_head_001,knee_R,knee_R
coords,x,y,x,y
labeled-data\\cam2_video\\img0010.png,7,8,,
labeled-data\\cam2_video\\img0005.png,11,12,13,14
"""
MULTI_CSV = """scorer,,,me,me
individuals,,,rat1,rat1
bodyparts,,,knee_L,knee_L
coords,,,x,y
labeled-data,v,img0001.png,1,2
"""


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_labels_of_two_cameras_merge_over_the_union_of_frames(tmp_path: Path) -> None:
    files = {"cam1": _write(tmp_path / "CollectedData_me.csv", NEW_CSV),
             "cam2": _write(tmp_path / "CollectedData_old.csv", OLD_CSV)}
    result = read_dlc_labels(files, NAMING)
    labels = result.observations
    np.testing.assert_array_equal(labels.frames, [5, 10, 20])
    assert labels.camera_names == ("cam1", "cam2") and labels.marker_names == NAMING.marker_names
    head, knee_l, knee_r, ankle = range(4)
    np.testing.assert_array_equal(labels.uv[0, 0, knee_l], [3.0, 4.0])
    np.testing.assert_array_equal(labels.uv[0, 0, head], [5.25, 6.75])
    np.testing.assert_array_equal(labels.uv[2, 0, knee_l], [1.5, 2.5])
    assert np.isnan(labels.uv[2, 0, head]).all()  # empty cells
    assert np.isnan(labels.uv[1, 0]).all()  # cam1 has no image of frame 10
    np.testing.assert_array_equal(labels.uv[0, 1, head], [11, 12])
    np.testing.assert_array_equal(labels.uv[0, 1, knee_r], [13, 14])
    np.testing.assert_array_equal(labels.uv[1, 1, head], [7, 8])
    assert np.isnan(labels.uv[1, 1, knee_r]).all() and np.isnan(labels.uv[2, 1]).all()
    assert np.isnan(labels.uv[:, :, ankle]).all()
    assert labels.n_labels == 6
    assert result.unknown_names == ("tailbase",)
    assert result.missing_markers == ("ankle_L",)
    assert result.mapping == {"knee_L": "knee_L", "spot_head_001": "head_001",
                              "knee_R": "knee_R"}


def test_cameras_without_a_file_are_nan_and_reported(tmp_path: Path) -> None:
    files = {"cam2": _write(tmp_path / "c.csv", NEW_CSV)}
    result = read_dlc_labels(files, NAMING, camera_names=("cam1", "cam2", "cam3"))
    labels = result.observations
    assert labels.camera_names == ("cam1", "cam2", "cam3")
    assert result.missing_cameras == ("cam1", "cam3")
    assert np.isnan(labels.uv[:, [0, 2]]).all()
    np.testing.assert_array_equal(labels.uv[0, 1, 1], [3.0, 4.0])
    with pytest.raises(InputDataError, match=r"camera\(s\) 'cam9' of the files are not among"):
        read_dlc_labels({"cam9": tmp_path / "c.csv"}, NAMING, camera_names=("cam1",))


def test_h5_labels_read_like_the_csv(tmp_path: Path) -> None:
    pd = pytest.importorskip("pandas")
    pytest.importorskip("tables")
    columns = pd.MultiIndex.from_product([["me"], ["spot_knee_right", "head_001"], ["x", "y"]],
                                         names=["scorer", "bodyparts", "coords"])
    index = pd.MultiIndex.from_tuples([("labeled-data", "v", "img0042.png"),
                                       ("labeled-data", "v", "img0007.png")])
    frame = pd.DataFrame([[1.0, 2.0, np.nan, np.nan], [3.0, 4.0, 5.0, 6.0]], index=index,
                         columns=columns)
    new = tmp_path / "CollectedData_me.h5"
    frame.to_hdf(new, key="df_with_missing", mode="w")
    old = tmp_path / "CollectedData_old.h5"
    frame.set_axis(["labeled-data/v/img0042.png", "labeled-data/v/img0007.png"]).to_hdf(
        old, key="df_with_missing", mode="w", format="table")
    for path in (new, old):
        labels = read_dlc_labels({"cam1": path}, NAMING).observations
        np.testing.assert_array_equal(labels.frames, [7, 42])
        np.testing.assert_array_equal(labels.uv[:, 0, 2], [[3, 4], [1, 2]])
        np.testing.assert_array_equal(labels.uv[0, 0, 0], [5, 6])
        assert np.isnan(labels.uv[1, 0, 0]).all()


SCORER = "DLC_resnet50_ratJan1shuffle1_1000"
DET_CSV_1 = f"""scorer,{",".join([SCORER] * 6)}
bodyparts,knee_R,knee_R,knee_R,spot_ankle_left,spot_ankle_left,spot_ankle_left
coords,x,y,likelihood,x,y,likelihood
0,10.5,20.5,0.95,30,40,0.2
1,11.5,21.5,0.5,31,41,1.0
2,12.5,22.5,0.0,,,
"""


def _detection_frame(pd, values: np.ndarray, frames: list[int], scorer: str = "DLC_x"):
    columns = pd.MultiIndex.from_product([[scorer], ["knee_R", "spot_ankle_left"],
                                          ["x", "y", "likelihood"]],
                                         names=["scorer", "bodyparts", "coords"])
    return pd.DataFrame(values, index=frames, columns=columns)


def test_detections_csv_and_h5_merge_camera_by_camera(tmp_path: Path) -> None:
    pd = pytest.importorskip("pandas")
    pytest.importorskip("tables")
    cam1 = _write(tmp_path / "cam1_videoDLC_resnet50.csv", DET_CSV_1)
    values = np.arange(18, dtype=float).reshape(3, 6) + 100
    values[:, 2] = [0.9, 0.8, 0.7]
    values[:, 5] = [0.1, 0.2, 0.3]
    cam2 = tmp_path / "cam2_videoDLC_resnet50.h5"
    _detection_frame(pd, values[::-1], [2, 1, 0]).to_hdf(cam2, key="df_with_missing", mode="w")
    result = read_dlc_detections({"cam1": cam1, "cam2": cam2}, NAMING)
    det = result.observations
    np.testing.assert_array_equal(det.frames, [0, 1, 2])
    knee_r, ankle = 2, 3
    np.testing.assert_array_equal(det.uv[:, 0, knee_r], [[10.5, 20.5], [11.5, 21.5],
                                                         [12.5, 22.5]])
    np.testing.assert_array_equal(det.confidence[:, 0, knee_r], [0.95, 0.5, 0.0])
    np.testing.assert_array_equal(det.uv[:2, 0, ankle], [[30, 40], [31, 41]])
    assert np.isnan(det.uv[2, 0, ankle]).all() and det.confidence[2, 0, ankle] == 0
    np.testing.assert_array_equal(det.uv[:, 1, knee_r], values[:, 0:2])
    np.testing.assert_array_equal(det.confidence[:, 1, ankle], [0.1, 0.2, 0.3])
    assert np.isnan(det.uv[:, :, :2]).all() and not det.confidence[:, :, :2].any()
    assert det.model == "DeepLabCut (DLC_resnet50_ratJan1shuffle1_1000, DLC_x)"
    assert result.missing_markers == ("head_001", "knee_L") and result.unknown_names == ()


def test_detections_with_different_frames_are_refused(tmp_path: Path) -> None:
    cam1 = _write(tmp_path / "a.csv", DET_CSV_1)
    shorter = "\n".join(DET_CSV_1.splitlines()[:-1]) + "\n"
    cam2 = _write(tmp_path / "b.csv", shorter)
    with pytest.raises(InputDataError, match=r"expected the same frames in every camera's file, "
                       r"got cam1 \(.*a\.csv\): 3 frames 0\.\.2; "
                       r"cam2 \(.*b\.csv\): 2 frames 0\.\.1"):
        read_dlc_detections({"cam1": cam1, "cam2": cam2}, NAMING)


def test_detections_need_a_likelihood(tmp_path: Path) -> None:
    path = _write(tmp_path / "videoDLC.csv", "scorer,me,me\nbodyparts,knee_L,knee_L\n"
                                             "coords,x,y\n0,1,2\n1,3,4\n")
    with pytest.raises(InputDataError, match=r"videoDLC\.csv: body part 'knee_L': expected the "
                       r"coordinates x, y, likelihood.*missing likelihood"):
        read_dlc_detections({"cam1": path}, NAMING)


def test_multi_animal_projects_are_refused(tmp_path: Path) -> None:
    with pytest.raises(InputDataError, match=r"ma\.csv: multi-animal DeepLabCut projects are not "
                       "supported yet"):
        read_dlc_labels({"cam1": _write(tmp_path / "ma.csv", MULTI_CSV)}, NAMING)
    pd = pytest.importorskip("pandas")
    pytest.importorskip("tables")
    columns = pd.MultiIndex.from_product([["me"], ["rat1"], ["knee_L"], ["x", "y"]],
                                         names=["scorer", "individuals", "bodyparts", "coords"])
    path = tmp_path / "ma.h5"
    pd.DataFrame([[1.0, 2.0]], index=["labeled-data/v/img1.png"], columns=columns).to_hdf(
        path, key="df_with_missing", mode="w")
    with pytest.raises(InputDataError, match=r"ma\.h5: multi-animal DeepLabCut projects"):
        read_dlc_labels({"cam1": path}, NAMING)


@pytest.mark.parametrize("text, message", [
    ("frame,x\n1,2\n", r"expected a DeepLabCut table whose first row starts with 'scorer'"),
    ("", r"got an empty file"),
    ("scorer,me,me\nbodyparts,knee_L,knee_L\n", r"missing 'coords'"),
    (NEW_CSV.replace("3.0,4.0", "3.0,abc"),
     r"line 5, column knee_L/y: expected a number or an empty cell, got 'abc'"),
    (NEW_CSV.replace("img0020.png", "img0005.png"), r"frames appear more than once: \[5\]"),
    (NEW_CSV.replace("img0020.png", "frame.png"),
     r"image 'labeled-data/cam1_video/frame\.png': expected a frame number"),
    (NEW_CSV.replace("tailbase,tailbase", "knee_L,knee_L"),
     r"body part 'knee_L', coordinate 'x' appears in more than one"),
    (NEW_CSV.replace("tailbase,tailbase", "spot_knee_left,spot_knee_left"),
     r"'knee_L' and 'spot_knee_left' both mean the skeleton's marker 'knee_L'"),
    (NEW_CSV + "labeled-data,v,img0030.png,1,2,3,4,5,6,7\n", r"line 6: expected 9 columns"),
    (NEW_CSV.replace("1.5,2.5", "1.5,"), r"one coordinate NaN"),
])
def test_bad_label_files_name_the_file(tmp_path: Path, text: str, message: str) -> None:
    path = _write(tmp_path / "CollectedData_bad.csv", text)
    with pytest.raises(InputDataError, match=r"CollectedData_bad\.csv.*" + message):
        read_dlc_labels({"cam1": path}, NAMING)


def test_bad_paths_and_suffixes(tmp_path: Path) -> None:
    with pytest.raises(InputDataError, match=r"nothing\.csv: file not found"):
        read_dlc_table(tmp_path / "nothing.csv")
    with pytest.raises(InputDataError, match=r"labels\.json: expected a DeepLabCut \.csv or \.h5"):
        read_dlc_table(_write(tmp_path / "labels.json", "{}"))
    with pytest.raises(InputDataError, match=r"row 'x': expected an integer frame index"):
        read_dlc_detections({"cam1": _write(tmp_path / "d.csv",
                                            DET_CSV_1.replace("\n1,", "\nx,"))}, NAMING)
    with pytest.raises(InputDataError, match="expected at least one camera=file"):
        read_dlc_labels({}, NAMING)


def test_h5_that_is_not_a_dataframe(tmp_path: Path) -> None:
    pytest.importorskip("pandas")
    pytest.importorskip("tables")
    path = _write(tmp_path / "broken.h5", "not hdf5")
    with pytest.raises(InputDataError, match=r"broken\.h5: cannot read a DeepLabCut table"):
        read_dlc_table(path)


def test_h5_without_pandas_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pandas", None)  # makes `import pandas` fail
    path = _write(tmp_path / "CollectedData_me.h5", "")
    with pytest.raises(DependencyError, match=r"needs pandas and PyTables: pip install "
                       r"'kinelab\[dlc\]' \(or use the \.csv files\)"):
        read_dlc_labels({"cam1": path}, NAMING)
