"""The Basler pypylon backend, against pylon's camera emulator (``PYLON_CAMEMU``).

``PYLON_CAMEMU`` must be set before pypylon is imported, so everything that touches pylon runs
once in a fresh interpreter (this file run as a script) that prints its results as JSON; the
pytest process never imports pypylon. Only the emulator transport layer is used: no network.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
import traceback
from itertools import pairwise
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from acq.camera import Camera, CameraSettings
from acq.pylon_camera import EMULATOR_DEVICE_CLASS, PylonCamera, probe_pylon
from lab.errors import DependencyError, HardwareError

REPO = Path(__file__).resolve().parents[2]
SERIAL = "0815-0000"  # the emulator's first camera; PYLON_CAMEMU=2 also gives 0815-0001
TRIGGERS = 5
FILE_SHAPE = (32, 40)  # (height, width) of the ImageFileMode fixtures

needs_pypylon = pytest.mark.skipif(importlib.util.find_spec("pypylon") is None,
                                   reason="pypylon is not installed (pip install kinelab[basler])")


def pattern(k: int) -> np.ndarray:
    """Fixture image k: (32, 40) uint8, distinct for each k."""
    y, x = np.mgrid[:FILE_SHAPE[0], :FILE_SHAPE[1]]
    return ((x * (k + 1) + y * 7 + 31 * k) % 256).astype(np.uint8)


# -- the emulator part (runs in a child interpreter) -----------------------------------------

def _camera(settings: CameraSettings, **kwargs: object) -> PylonCamera:
    camera = PylonCamera("cam1", SERIAL, device_class=EMULATOR_DEVICE_CLASS, **kwargs)
    camera.open()
    camera.configure(settings)
    camera.start()
    return camera


def _frames(frames: list) -> dict:
    return {"ids": [f.frame_id for f in frames], "host": [f.host_monotonic_ns for f in frames],
            "cam": [f.camera_timestamp_ns for f in frames],
            "shapes": [list(f.image.shape) for f in frames],
            "dtypes": sorted({str(f.image.dtype) for f in frames})}


def scenario_software() -> dict:
    camera = _camera(CameraSettings(64, 48, "Mono8", 1000.0, 2.0, "Software"), max_buffers=8)
    frames = []
    for _ in range(TRIGGERS):
        camera.software_trigger()
        frames.append(camera.grab(1.0))
    extra = camera.grab(0.2)
    out = {**_frames(frames), "extra": extra is not None, "stats": camera.statistics(),
           "info": camera.info(), "is_camera": isinstance(camera, Camera)}
    camera.stop()
    camera.close()
    camera.close()
    return out


def scenario_freerun() -> dict:
    camera = _camera(CameraSettings(64, 48, "Mono8", 1000.0, 0.0, "FreeRun"))
    frames = [f for f in (camera.grab(1.0) for _ in range(10)) if f is not None]
    out = {**_frames(frames), "stats": camera.statistics()}
    camera.close()
    return out


def scenario_image_files(folder: str) -> dict:
    import cv2

    files = sorted(Path(folder).glob("*.png"))
    images = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in files]
    height, width = FILE_SHAPE
    camera = _camera(CameraSettings(width, height, "Mono8", 1000.0, 0.0, "Software"),
                     image_folder=folder)
    matches = []
    for _ in range(2 * len(files)):
        camera.software_trigger()
        image = camera.grab(1.0).image
        matches.append(next((k for k, im in enumerate(images) if np.array_equal(im, image)), -1))
    camera.close()
    return {"matches": matches, "files": len(files)}


def scenario_slow(strategy: str) -> dict:
    camera = _camera(CameraSettings(64, 48, "Mono8", 1000.0, 0.0, "FreeRun"), max_buffers=2,
                     grab_strategy=strategy)
    frames = []
    for _ in range(6):
        time.sleep(0.05)  # the emulator runs at 100 fps: ~5 frames per sleep
        frames.append(camera.grab(1.0))
    out = {**_frames(frames), "stats": camera.statistics()}
    camera.close()
    return out


def _error(call) -> str:
    try:
        call()
    except HardwareError as exc:
        return str(exc)
    return "no error"


def scenario_errors() -> dict:
    def bad_format() -> None:
        _camera(CameraSettings(64, 48, "Mono14", 1000.0, 0.0, "Software"))

    def line0() -> None:
        _camera(CameraSettings(64, 48, "Mono8", 1000.0, 0.0, "Line0"))

    def absent() -> None:
        PylonCamera("cam9", "1234-5678", device_class=EMULATOR_DEVICE_CLASS).open()

    return {"absent": _error(absent), "format": _error(bad_format), "line0": _error(line0),
            "probe_absent": _error(lambda: probe_pylon("1234-5678",
                                                       device_class=EMULATOR_DEVICE_CLASS)),
            "probe": probe_pylon("0815-0001", device_class=EMULATOR_DEVICE_CLASS)}


def run_scenarios(folder: str) -> dict:
    scenarios = {"software": scenario_software, "freerun": scenario_freerun,
                 "files": lambda: scenario_image_files(folder),
                 "slow_one_by_one": lambda: scenario_slow("OneByOne"),
                 "slow_latest": lambda: scenario_slow("LatestImageOnly"),
                 "errors": scenario_errors}
    results = {}
    for name, scenario in scenarios.items():
        try:
            results[name] = scenario()
        except Exception:  # noqa: BLE001 (reported to the test that reads this scenario)
            results[name] = {"crash": traceback.format_exc()}
    return results


@pytest.fixture(scope="module")
def emu(tmp_path_factory: pytest.TempPathFactory) -> dict:
    import cv2

    folder = tmp_path_factory.mktemp("camemu_images")
    for k in range(3):
        assert cv2.imwrite(str(folder / f"frame_{k:03d}.png"), pattern(k))
    env = {**os.environ, "PYLON_CAMEMU": "2",
           "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, __file__, str(folder)], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def result(emu: dict, name: str) -> dict:
    out = emu[name]
    assert "crash" not in out, out.get("crash")
    return out


def consecutive(ids: list[int]) -> bool:
    return all(b == a % 65535 + 1 for a, b in pairwise(ids))


# -- tests -----------------------------------------------------------------------------------

@needs_pypylon
def test_software_triggers_give_one_frame_each(emu: dict) -> None:
    out = result(emu, "software")
    assert out["is_camera"]
    assert out["ids"] == list(range(1, TRIGGERS + 1))  # emulator block ids 0.. -> 1..
    assert out["shapes"] == [[48, 64]] * TRIGGERS and out["dtypes"] == ["uint8"]
    assert all(b > a for a, b in pairwise(out["host"]))
    assert not out["extra"]  # no trigger, no frame
    assert out["stats"] == {"grabbed": TRIGGERS, "failed": 0, "skipped": 0, "missing_ids": 0}
    assert out["info"] == {"vendor": "Basler", "model": "Emulation", "serial": SERIAL,
                           "device_class": "BaslerCamEmu", "timestamp_source": "host"}
    assert out["cam"] == out["host"]  # emulator timestamps are 0: host time stands in


@needs_pypylon
def test_free_run_frames_arrive_with_consecutive_ids(emu: dict) -> None:
    out = result(emu, "freerun")
    assert len(out["ids"]) == 10 and consecutive(out["ids"])
    assert out["stats"]["grabbed"] == 10 and out["stats"]["missing_ids"] == 0


@needs_pypylon
def test_image_file_mode_serves_the_files_pixel_exact_in_order(emu: dict) -> None:
    out = result(emu, "files")
    assert out["files"] == 3
    assert out["matches"] == [0, 1, 2, 0, 1, 2]


@needs_pypylon
def test_one_by_one_emulator_throttles_instead_of_dropping(emu: dict) -> None:
    # With every buffer full the emulator waits, so OneByOne loses nothing even when slow.
    out = result(emu, "slow_one_by_one")
    assert consecutive(out["ids"]) and out["stats"]["skipped"] == 0


@needs_pypylon
def test_skipped_images_match_the_id_gaps(emu: dict) -> None:
    out = result(emu, "slow_latest")
    ids, stats = out["ids"], out["stats"]
    gaps = sum((b - a - 1) % 65535 for a, b in pairwise(ids))
    assert stats["skipped"] > 0
    # Skipped before the first frame show as its id minus 1 (ids start at 1 per start()).
    assert stats["skipped"] == gaps + ids[0] - 1
    assert stats["missing_ids"] == gaps


@needs_pypylon
def test_errors_name_camera_feature_value_and_alternatives(emu: dict) -> None:
    out = result(emu, "errors")
    assert "'cam9'" in out["absent"] and "'1234-5678'" in out["absent"]
    assert "available serials: 0815-0000, 0815-0001" in out["absent"]
    assert "available serials: 0815-0000, 0815-0001" in out["probe_absent"]
    assert "'cam1'" in out["format"] and "PixelFormat cannot be 'Mono14'" in out["format"]
    assert "Mono8, Mono10, Mono12" in out["format"]
    assert "TriggerSource cannot be 'Line0'" in out["line0"] and "Line1, Line2" in out["line0"]
    assert out["probe"] == {"vendor": "Basler", "model": "Emulation", "serial": "0815-0001",
                            "firmware": "1.1", "device_class": "BaslerCamEmu"}


def test_missing_pypylon_is_a_dependency_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pypylon", None)
    with pytest.raises(DependencyError, match=r"kinelab\[basler\].*pip install pypylon"):
        PylonCamera("cam1", SERIAL).open()
    with pytest.raises(DependencyError, match="pypylon"):
        probe_pylon(SERIAL)


def fake_result(block: int, *, ok: bool = True, skipped: int = 0, ticks: int = 0) -> object:
    return SimpleNamespace(
        GetNumberOfSkippedImages=lambda: skipped, GrabSucceeded=lambda: ok,
        GetErrorCode=lambda: 0xE1000014, GetErrorDescription=lambda: "buffer incomplete",
        GetBlockID=lambda: block, GetTimeStamp=lambda: ticks,
        GetArray=lambda: np.zeros((2, 3), np.uint16))


def test_result_mapping_ids_wrap_failures_and_tick_clock() -> None:
    camera = PylonCamera("cam1", SERIAL)
    camera._tick_hz = 125_000_000  # a GigE camera's 8 ns ticks
    frames = [camera._frame_from_result(fake_result(b, ticks=1000 + b), host_ns=b)
              for b in (65533, 65534)]
    assert camera._frame_from_result(fake_result(65535, ok=False), host_ns=0) is None
    frames.append(camera._frame_from_result(fake_result(65536, skipped=0, ticks=8), 7))
    assert [f.frame_id for f in frames] == [65534, 65535, 2]  # 65535 -> 1 was the failed grab
    assert frames[0].camera_timestamp_ns == (1000 + 65533) * 8
    assert frames[0].image.dtype == np.uint16 and frames[0].image.shape == (2, 3)
    assert camera.statistics() == {"grabbed": 3, "failed": 1, "skipped": 0, "missing_ids": 1}
    assert camera.info()["timestamp_source"] == "camera"
    zero = camera._frame_from_result(fake_result(65537, ticks=0), host_ns=123)
    assert zero.camera_timestamp_ns == 123 and camera.info()["timestamp_source"] == "host"


def test_bad_constructor_arguments() -> None:
    with pytest.raises(ValueError, match="grab_strategy"):
        PylonCamera("cam1", SERIAL, grab_strategy="Latest")
    with pytest.raises(ValueError, match="max_buffers"):
        PylonCamera("cam1", SERIAL, max_buffers=0)
    with pytest.raises(HardwareError, match="'cam1' .* is not open"):
        PylonCamera("cam1", SERIAL).grab(0.1)


if __name__ == "__main__":  # the child interpreter: PYLON_CAMEMU is set by the fixture
    print(json.dumps(run_scenarios(sys.argv[1])))
