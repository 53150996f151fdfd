"""The restricted .npy/.npz loader: plain data round-trips, anything executable is refused."""

from __future__ import annotations

import collections
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
from numpy.lib import format as npy_format

from lab.errors import InputDataError
from lab.safe_pickle import load_npy, load_npz

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "acm-rig-20210511"
realdata = pytest.mark.skipif(not DATA.exists(), reason=f"real ACM data not found at {DATA}")


class _Evil:
    """Unpickling this runs a shell command that creates a file."""

    def __init__(self, target: Path) -> None:
        self.target = target

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return os.system, (f"echo hacked > '{self.target}'",)


def _object_npy(path: Path, payload: bytes) -> None:
    """A .npy file with an object-dtype header followed by raw pickle bytes."""
    with open(path, "wb") as fh:
        npy_format.write_array_header_1_0(fh, {"descr": "|O", "fortran_order": False,
                                              "shape": ()})
        fh.write(payload)


def test_dict_of_plain_values_round_trips(tmp_path: Path) -> None:
    value = {
        "A_fit": np.arange(16, dtype=np.float64).reshape(4, 4),
        "ids": [np.array([[0], [3]], dtype=np.int64), np.zeros((0, 1), dtype=np.int64)],
        "nCameras": 4, "tolerance": np.float64(1e-9), "count": np.int64(7), "flag": True,
        "name": "calibration", "raw": b"\x00\x01", "z": 1 + 2j, "cut": slice(1, 5, 2),
        "pixeldata_dtype": np.uint8, "kind": np.dtype("<f4"), "sizes": (np.uint32(1280), 1024),
        "tags": {"a", "b"}, "frozen": frozenset({1}), "ordered": collections.OrderedDict(x=1.5),
        "nested": {7100: {"spot_knee_left": np.array([[1.0, np.nan], [2.0, 3.0]])}},
    }
    path = tmp_path / "calib.npy"
    np.save(path, np.array(value, dtype=object), allow_pickle=True)
    loaded = load_npy(path)
    assert isinstance(loaded, dict) and list(loaded) == list(value)
    np.testing.assert_array_equal(loaded["A_fit"], value["A_fit"])
    assert [a.shape for a in loaded["ids"]] == [(2, 1), (0, 1)]
    assert loaded["pixeldata_dtype"] is np.uint8 and loaded["kind"] == np.dtype("<f4")
    assert loaded["tolerance"] == 1e-9 and isinstance(loaded["tolerance"], np.float64)
    assert loaded["sizes"] == (1280, 1024) and isinstance(loaded["sizes"][0], np.uint32)
    for key in ("nCameras", "count", "flag", "name", "raw", "z", "cut", "tags", "frozen"):
        assert loaded[key] == value[key]
    assert isinstance(loaded["ordered"], collections.OrderedDict)
    np.testing.assert_array_equal(loaded["nested"][7100]["spot_knee_left"],
                                  value["nested"][7100]["spot_knee_left"])


def test_plain_and_object_arrays_keep_shape_and_order(tmp_path: Path) -> None:
    plain = np.asfortranarray(np.arange(12.0).reshape(3, 4))
    np.save(tmp_path / "plain.npy", plain)
    loaded = load_npy(tmp_path / "plain.npy")
    assert isinstance(loaded, np.ndarray) and loaded.dtype == np.float64
    np.testing.assert_array_equal(loaded, plain)
    objects = np.empty(2, dtype=object)
    objects[0], objects[1] = "a", [1, 2]
    np.save(tmp_path / "objects.npy", objects, allow_pickle=True)
    back = load_npy(tmp_path / "objects.npy")
    assert isinstance(back, np.ndarray) and back.shape == (2,) and back[1] == [1, 2]


def test_npz_members_load_by_name(tmp_path: Path) -> None:
    path = tmp_path / "labels.npz"
    np.savez(path, np.array({5: {"spot_head_001": np.ones((4, 2))}}, dtype=object),
             frames=np.array([1, 2, 3]))
    loaded = load_npz(path)
    assert sorted(loaded) == ["arr_0", "frames"]
    np.testing.assert_array_equal(loaded["frames"], [1, 2, 3])
    np.testing.assert_array_equal(loaded["arr_0"][5]["spot_head_001"], np.ones((4, 2)))


def test_a_malicious_pickle_is_refused_and_never_runs(tmp_path: Path) -> None:
    target = tmp_path / "hacked.txt"
    # The payload is live: unpickling it with the standard unpickler runs the command.
    pickle.loads(pickle.dumps(_Evil(target)))
    assert target.exists()
    target.unlink()
    path = tmp_path / "evil.npy"
    np.save(path, np.array({"A_fit": np.eye(4), "x": _Evil(target)}, dtype=object),
            allow_pickle=True)
    with pytest.raises(InputDataError, match=r"evil\.npy: refusing to unpickle "
                       r"(posix|nt)\.system: only numpy arrays, numbers, strings"):
        load_npy(path)
    assert not target.exists()
    archive = tmp_path / "evil.npz"
    np.savez(archive, np.array([_Evil(target)], dtype=object))
    with pytest.raises(InputDataError, match=r"evil\.npz:arr_0\.npy: refusing to unpickle"):
        load_npz(archive)
    assert not target.exists()


@pytest.mark.parametrize("payload, refused", [
    (b"cbuiltins\neval\n(S'1+1'\ntR.", "builtins.eval"),
    (b"cbuiltins\ngetattr\n(cbuiltins\nstr\nS'join'\ntR.", "builtins.getattr"),
    (b"cnumpy\nload\n(S'x.npy'\ntR.", "numpy.load"),
    (b"csubprocess\nPopen\n(S'ls'\ntR.", "subprocess.Popen"),
])
def test_only_allowed_globals_resolve(tmp_path: Path, payload: bytes, refused: str) -> None:
    path = tmp_path / "crafted.npy"
    _object_npy(path, payload)
    with pytest.raises(InputDataError, match=rf"crafted\.npy: refusing to unpickle {refused}:"):
        load_npy(path)


def test_truncated_files_give_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "dict.npy"
    np.save(path, np.array({"k": np.arange(1000.0)}, dtype=object), allow_pickle=True)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputDataError, match=r"dict\.npy: damaged or truncated pickled"):
        load_npy(path)
    plain = tmp_path / "plain.npy"
    np.save(plain, np.arange(1000.0))
    plain.write_bytes(plain.read_bytes()[:500])
    with pytest.raises(InputDataError, match=r"plain\.npy: damaged or truncated \.npy data"):
        load_npy(plain)
    header_only = tmp_path / "header.npy"
    header_only.write_bytes(data[:8])
    with pytest.raises(InputDataError, match=r"header\.npy: damaged \.npy header"):
        load_npy(header_only)


def test_files_that_are_not_numpy_name_the_file(tmp_path: Path) -> None:
    text = tmp_path / "notes.npy"
    text.write_text("not numpy at all\n")
    with pytest.raises(InputDataError, match=r"notes\.npy: not a numpy \.npy file"):
        load_npy(text)
    with pytest.raises(InputDataError, match=r"notes\.npy: not a numpy \.npz archive"):
        load_npz(text)
    with pytest.raises(InputDataError, match=r"missing\.npy: file not found"):
        load_npy(tmp_path / "missing.npy")
    with pytest.raises(InputDataError, match=r"missing\.npz: file not found"):
        load_npz(tmp_path / "missing.npz")
    with pytest.raises(InputDataError, match="got a directory"):
        load_npy(tmp_path)


@realdata
@pytest.mark.realdata
def test_the_real_acm_files_load() -> None:
    calibration = load_npy(DATA / "multicalibration.npy")
    assert isinstance(calibration, dict)
    assert np.shape(calibration["A_fit"]) == (4, 4)
    assert calibration["headers"][0]["pixeldata_dtype"] is np.uint8
    assert int(calibration["headers"][0]["w"]) == 1280
    origin = load_npy(DATA / "origin_coord.npy")
    assert isinstance(origin, dict) and np.shape(origin["coord"]) == (3, 3)
    labels = load_npz(DATA / "table_1" / "labels_manual.npz")
    assert len(labels["arr_0"]) == 188  # type: ignore[arg-type]
    for path in sorted((DATA / "table_2").glob("labels_dlc_*.npy")):
        detections = load_npy(path)
        assert isinstance(detections, dict)
        assert detections["labels_all"].shape[1:] == (4, 43, 3)  # type: ignore[index]
    fit = load_npy(DATA / "table_1" / "x_calib.npy")
    assert isinstance(fit, np.ndarray) and fit.shape == (16513,)
