"""Tests of lab.rig: the rig file models, loader and error messages, and the shipped rigs."""

from __future__ import annotations

import math
import uuid
from pathlib import Path

import numpy as np
import pydantic
import pytest

import lab.rig as rigmod
from lab.errors import ConfigError, RigFileError
from lab.rig import Camera, Rig, builtin_skeleton_names, load_rig, parse_rig

REPO = Path(__file__).resolve().parents[2]
SIM_RIG = REPO / "rigs" / "sim-4cam.toml"
ACM_RIG = REPO / "rigs" / "acm-table-2021.toml"

# A small valid rig: one real (pylon) camera and one simulated camera.
VALID = """\
[rig]
name = "test-rig"

[[cameras]]
name = "top"
backend = "pylon"
id = "12345678"
width = 1280
height = 1024
pixel_format = "Mono8"
exposure_us = 2500
trigger_line = "Line1"

[[cameras]]
name = "side"
backend = "sim"
width = 640
height = 480
pixel_format = "Mono16"
exposure_us = 2000
gain_db = 3
trigger_line = "Line0"

[cameras.sim]
position_mm = [500, 0, 300]
look_at_mm = [0, 0, 0]
focal_length_px = 800

[sync]
device = "teensy"
port = "/dev/ttyACM0"
frame_rate_hz = 100
pulse_width_us = 1000
board = "teensy36"

[[imus]]
name = "imu0"
placement = "tibia_L"
gyro_range_dps = 2000
accel_range_g = 16
rate_hz = 1000

[calibration_board]
type = "charuco"
squares_x = 4
squares_y = 6
square_mm = 65
marker_mm = 48.75
dictionary = "DICT_4X4_50"

[animal]
species = "rat"
weight_g = 300
skeleton = "skel/custom.toml"
"""


def write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def edit(old: str, new: str, text: str = VALID) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def error_for(tmp_path: Path, text: str) -> str:
    path = write(tmp_path, text)
    with pytest.raises(RigFileError) as info:
        load_rig(path)
    message = str(info.value)
    assert isinstance(info.value, ConfigError) and info.value.exit_code == 3
    assert "Traceback" not in message and "pydantic" not in message
    # every line names the file
    assert all(line.startswith(f"{path}: ") for line in message.splitlines()), message
    return message


@pytest.fixture
def skeleton_package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A temporary importable package standing in for recon.skeletons, holding acm-rodent.toml."""
    name = f"kinelab_test_skeletons_{uuid.uuid4().hex}"
    root = tmp_path / "pkgroot"
    pkg = root / name
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "acm-rodent.toml").write_text("# stand-in\n")
    (pkg / "mouse-lite.toml").write_text("# stand-in\n")
    (pkg / "notes.txt").write_text("not a skeleton\n")
    monkeypatch.syspath_prepend(str(root))
    monkeypatch.setattr(rigmod, "_SKELETON_PACKAGE", name)
    return pkg


# --- valid files ---------------------------------------------------------------------------


def test_valid_rig_loads_with_defaults_and_derived_values(tmp_path: Path) -> None:
    rig = load_rig(write(tmp_path, VALID, "good.toml"))
    assert isinstance(rig, Rig)
    assert rig.name == "test-rig" and rig.rig.description is None
    assert rig.camera_names == ("top", "side")
    top, side = rig.cameras
    assert top.gain_db == 0.0 and top.sim is None and top.model is None
    assert side.sim is not None and side.sim.distortion == (0.0,) * 5
    assert side.sim.clock_drift_ppm == 0.0 and side.sim.timestamp_jitter_ns == 0.0
    assert side.sim_principal_point_px() == (319.5, 239.5)
    with pytest.raises(ValueError):
        top.sim_principal_point_px()
    assert rig.frame_period_us == pytest.approx(10_000.0)
    expected = (1280 * 1024 * 1 + 640 * 480 * 2) * 100
    assert rig.data_rate_bytes_per_s() == pytest.approx(expected)
    assert rig.storage.directory == "." and rig.storage.video == "raw"
    assert rig.storage.queue_frames == 256 and rig.storage.flush_interval_s == 1.0
    assert rig.calibration_board.legacy_pattern is False
    assert rig.calibration_board.n_markers == 12
    assert rig.arena is None
    assert rig.source == str(tmp_path / "good.toml")
    assert rig.base_dir == tmp_path.resolve()


def test_bytes_per_pixel_table() -> None:
    assert rigmod.BYTES_PER_PIXEL == {"Mono8": 1, "Mono10": 2, "Mono12": 2, "Mono16": 2,
                                      "BayerRG8": 1, "RGB8": 3}


def test_rig_is_frozen(tmp_path: Path) -> None:
    rig = load_rig(write(tmp_path, VALID, "good.toml"))
    with pytest.raises(pydantic.ValidationError):
        rig.cameras[0].width = 10  # type: ignore[misc]
    with pytest.raises(pydantic.ValidationError):
        rig.sync = rig.sync  # type: ignore[misc]


def test_parse_rig_keeps_text_verbatim_and_reparses_identically(tmp_path: Path) -> None:
    rig = load_rig(write(tmp_path, VALID, "good.toml"))
    assert rig.toml_text == VALID
    again = parse_rig(rig.toml_text, source="session.h5:/rig/rig_toml")
    assert again.model_dump() == rig.model_dump()
    assert again.source == "session.h5:/rig/rig_toml"
    assert again.base_dir is None


def test_camera_and_imu_lookup(tmp_path: Path) -> None:
    rig = load_rig(write(tmp_path, VALID, "good.toml"))
    assert isinstance(rig.camera("side"), Camera) and rig.camera("side").backend == "sim"
    assert rig.imu("imu0").placement == "tibia_L"
    with pytest.raises(RigFileError) as info:
        rig.camera("sid")
    msg = str(info.value)
    assert "good.toml: cameras:" in msg and "'top', 'side'" in msg and "did you mean 'side'" in msg
    with pytest.raises(RigFileError, match="imus: expected one of 'imu0', got 'imu9'"):
        rig.imu("imu9")


# --- malformed input: every message names file, key path and expectation ---------------------


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(RigFileError, match="nope.toml: rig file not found"):
        load_rig(path)


def test_directory_instead_of_file(tmp_path: Path) -> None:
    with pytest.raises(RigFileError, match="expected a rig file"):
        load_rig(tmp_path)


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "bin.toml"
    path.write_bytes(b"[rig]\nname = \"\xff\"\n")
    with pytest.raises(RigFileError, match="bin.toml: expected UTF-8 text"):
        load_rig(path)


def test_malformed_toml_names_line_and_column(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit('name = "test-rig"', 'name = "test-rig'))
    assert "invalid TOML at line 2, column" in msg
    msg = error_for(tmp_path, edit("width = 1280", "width = = 1280"))
    assert "invalid TOML at line 8, column 9" in msg


def test_unknown_key_lists_allowed_keys_and_suggests(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit("exposure_us = 2000", "exposure = 2000"))
    assert "cameras[1].exposure: unknown key; allowed keys here: name, backend, id, model, " \
           "width, height, pixel_format, exposure_us, gain_db, trigger_line, sim" in msg
    assert "(did you mean 'exposure_us'?)" in msg


def test_unknown_key_in_nested_and_top_level_tables(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit("focal_length_px = 800", "focal_px = 800"))
    assert "cameras[1].sim.focal_px: unknown key; allowed keys here: position_mm," in msg
    assert "did you mean 'focal_length_px'" in msg
    assert "cameras[1].sim.focal_length_px: required key is missing" in msg
    msg = error_for(tmp_path, VALID + "\n[arenna]\nlength_mm = 5\n")
    assert "arenna: unknown key; allowed keys here: rig, cameras, sync, imus, storage, " \
           "calibration_board, animal, arena (did you mean 'arena'?)" in msg


def test_wrong_type(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit("height = 480", 'height = "480"'))
    assert "cameras[1].height: expected an integer, got '480'" in msg
    msg = error_for(tmp_path, edit("frame_rate_hz = 100", 'frame_rate_hz = "100"'))
    assert "sync.frame_rate_hz: expected a number, got '100'" in msg
    msg = error_for(tmp_path, edit("width = 640", "width = 640.0"))
    assert "cameras[1].width: expected an integer, got 640" in msg
    msg = error_for(tmp_path, edit('dictionary = "DICT_4X4_50"',
                                   'dictionary = "DICT_4X4_50"\nlegacy_pattern = "no"'))
    assert "calibration_board.legacy_pattern: expected true or false, got 'no'" in msg
    msg = error_for(tmp_path, edit('name = "test-rig"', "name = 5"))
    assert "rig.name: expected a string, got 5" in msg


def test_table_and_array_shapes(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit("position_mm = [500, 0, 300]", "position_mm = [500, 0]"))
    assert "cameras[1].sim.position_mm: expected an array of exactly 3 numbers, got [500, 0]" in msg
    msg = error_for(tmp_path, edit("look_at_mm = [0, 0, 0]", "look_at_mm = [0, 0, 0, 1]"))
    assert ("cameras[1].sim.look_at_mm: expected an array of exactly 3 numbers, "
            "got [0, 0, 0, 1]") in msg
    msg = error_for(tmp_path, edit("position_mm = [500, 0, 300]", "position_mm = 500"))
    assert "cameras[1].sim.position_mm: expected an array of exactly 3 numbers, got 500" in msg
    sync_table = VALID[VALID.index("[sync]"): VALID.index("[[imus]]")]
    msg = error_for(tmp_path, "sync = 5\n" + VALID.replace(sync_table, ""))
    assert "sync: expected a table, got 5" in msg
    single = VALID.split("[[cameras]]")
    text = single[0] + "[cameras]" + single[1] + VALID[VALID.index("[sync]"):]
    msg = error_for(tmp_path, text)
    assert "cameras: expected an array of tables (one [[cameras]] per entry), got a table" in msg


def test_out_of_range(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit("width = 640", "width = 0"))
    assert "cameras[1].width: expected a value greater than 0, got 0" in msg
    msg = error_for(tmp_path, edit("width = 640", "width = 20000"))
    assert "cameras[1].width: expected a value at most 16384, got 20000" in msg
    msg = error_for(tmp_path, edit("frame_rate_hz = 100", "frame_rate_hz = 5000"))
    assert "sync.frame_rate_hz: expected a value at most 2000, got 5000" in msg
    msg = error_for(tmp_path, edit("gain_db = 3", "gain_db = -1"))
    assert "cameras[1].gain_db: expected a value at least 0, got -1" in msg
    msg = error_for(tmp_path, edit("squares_x = 4", "squares_x = 1"))
    assert "calibration_board.squares_x: expected a value at least 2, got 1" in msg
    msg = error_for(tmp_path, edit("exposure_us = 2500", "exposure_us = nan"))
    assert "cameras[0].exposure_us: expected a finite number, got nan" in msg


def test_storage_limits(tmp_path: Path) -> None:
    text = VALID + "\n[storage]\nqueue_frames = 2\nflush_interval_s = 5\nmin_free_gb = -1\n"
    msg = error_for(tmp_path, text)
    assert "storage.queue_frames: expected a value at least 4, got 2" in msg
    assert "storage.flush_interval_s: expected a value at most 1, got 5" in msg
    assert "storage.min_free_gb: expected a value at least 0, got -1" in msg


def test_wrong_enum_value(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit('backend = "pylon"', 'backend = "usb"'))
    assert "cameras[0].backend: expected one of 'aravis', 'pylon', 'sim', got 'usb'" in msg
    msg = error_for(tmp_path, edit('pixel_format = "Mono16"', 'pixel_format = "mono16"'))
    assert ("cameras[1].pixel_format: expected one of 'Mono8', 'Mono10', 'Mono12', 'Mono16', "
            "'BayerRG8', 'RGB8', got 'mono16' (did you mean 'Mono16'?)") in msg
    msg = error_for(tmp_path, edit("gyro_range_dps = 2000", "gyro_range_dps = 3000"))
    assert "imus[0].gyro_range_dps: expected one of 250, 500, 1000, 2000, got 3000" in msg
    msg = error_for(tmp_path, edit("accel_range_g = 16", 'accel_range_g = "16"'))
    assert "imus[0].accel_range_g: expected one of 2, 4, 8, 16, got '16'" in msg
    msg = error_for(tmp_path, edit('trigger_line = "Line1"', 'trigger_line = "Line4"'))
    assert "cameras[0].trigger_line: expected one of 'Line0', 'Line1', 'Line2', 'Line3', " \
           "'Software', 'FreeRun', got 'Line4'" in msg
    msg = error_for(tmp_path, edit('board = "teensy36"', 'board = "teensy32"'))
    assert "sync.board: expected one of 'teensy36', 'teensy40', 'teensy41', got 'teensy32'" in msg
    msg = error_for(tmp_path, edit('species = "rat"', 'species = "hamster"'))
    assert "animal.species: expected one of 'rat', 'mouse', got 'hamster'" in msg


def test_dictionary_is_checked_against_opencv_names(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit('dictionary = "DICT_4X4_50"', 'dictionary = "DICT_4x4_50x"'))
    assert "calibration_board.dictionary: expected one of 'DICT_4X4_50', 'DICT_4X4_100'" in msg
    assert "'DICT_ARUCO_ORIGINAL'" in msg
    assert "got 'DICT_4x4_50x' (did you mean 'DICT_4X4_50'?)" in msg
    # an 11 x 11 board needs 60 markers: more than DICT_4X4_50 has
    text = edit("squares_x = 4", "squares_x = 11", edit("squares_y = 6", "squares_y = 11"))
    msg = error_for(tmp_path, text)
    assert ("calibration_board.dictionary: expected a dictionary with at least 60 markers for a "
            "11x11 board, got 'DICT_4X4_50' (50 markers)") in msg


def test_missing_required_keys_and_sections(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit("weight_g = 300\n", ""))
    assert "animal.weight_g: required key is missing" in msg
    msg = error_for(tmp_path, VALID[: VALID.index("[animal]")])
    assert "animal: required table [animal] is missing" in msg
    msg = error_for(tmp_path, VALID[VALID.index("[sync]"):])
    assert "rig: required table [rig] is missing" in msg
    assert "cameras: required array of tables [[cameras]] is missing" in msg


def test_every_problem_is_listed_one_per_line(tmp_path: Path) -> None:
    text = edit('backend = "pylon"', 'backend = "usb"',
                edit("height = 480", "height = -4", edit("rate_hz = 1000", "rate = 1000")))
    msg = error_for(tmp_path, text)
    lines = msg.splitlines()
    assert len(lines) == 4, msg
    assert any("cameras[0].backend: expected one of" in line for line in lines)
    assert any("cameras[1].height: expected a value greater than 0, got -4" in line
               for line in lines)
    assert any("imus[0].rate_hz: required key is missing" in line for line in lines)
    assert any("imus[0].rate: unknown key" in line and "did you mean 'rate_hz'" in line
               for line in lines)


def test_empty_names_and_strings(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit('name = "test-rig"', 'name = ""'))
    assert "rig.name: expected a non-empty string, got ''" in msg


# --- cross-field checks -------------------------------------------------------------------------


def test_exposure_must_be_shorter_than_frame_period(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit("exposure_us = 2000", "exposure_us = 10000"))
    assert ("cameras[1].exposure_us: expected less than the frame period 10000 us "
            "(1e6 / sync.frame_rate_hz = 100 Hz), got 10000") in msg
    msg = error_for(tmp_path, edit("frame_rate_hz = 100", "frame_rate_hz = 500"))
    assert "cameras[0].exposure_us: expected less than the frame period 2000 us" in msg
    assert "sync.frame_rate_hz = 500 Hz), got 2500" in msg
    assert "cameras[1].exposure_us: expected less than the frame period 2000 us" in msg


def test_pulse_width_must_be_shorter_than_frame_period(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit("pulse_width_us = 1000", "pulse_width_us = 12000"))
    assert ("sync.pulse_width_us: expected less than the frame period 10000 us "
            "(1e6 / sync.frame_rate_hz = 100 Hz), got 12000") in msg


def test_imu_rate_must_be_twice_the_frame_rate(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit("rate_hz = 1000", "rate_hz = 150"))
    assert "imus[0].rate_hz: expected at least 200 Hz, twice sync.frame_rate_hz = 100 Hz" in msg
    assert "FSYNC" in msg and "merge" in msg and msg.endswith("got 150")


def test_marker_must_be_smaller_than_square(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit("marker_mm = 48.75", "marker_mm = 65"))
    assert ("calibration_board.marker_mm: expected less than calibration_board.square_mm = 65 mm "
            "(the marker sits inside a square), got 65") in msg


def test_duplicate_camera_and_imu_names(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit('name = "side"', 'name = "top"'))
    assert ("cameras[1].name: expected a name unique among cameras, got 'top' "
            "(already used by cameras[0])") in msg
    imu = VALID[VALID.index("[[imus]]"): VALID.index("[calibration_board]")]
    msg = error_for(tmp_path, VALID + "\n" + imu)
    assert "imus[1].name: expected a name unique among imus, got 'imu0'" in msg


def test_sim_table_only_for_sim_backend(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit('backend = "sim"', 'backend = "pylon"\nid = "4"'))
    assert ("cameras[1].sim: expected no [cameras.sim] table for backend 'pylon' (it is only "
            "allowed for backend 'sim'), got a table") in msg
    sim_table = VALID[VALID.index("[cameras.sim]"): VALID.index("[sync]")]
    msg = error_for(tmp_path, VALID.replace(sim_table, ""))
    assert "cameras[1].sim: required key is missing for backend 'sim'" in msg


def test_real_cameras_need_an_id(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit('id = "12345678"\n', ""))
    assert "cameras[0].id: required key is missing for backend 'pylon'" in msg
    msg = error_for(tmp_path, edit('backend = "pylon"\nid = "12345678"',
                                   'backend = "aravis"\nid = " "'))
    assert "cameras[0].id: required key is missing for backend 'aravis'" in msg


def test_sim_geometry_checks(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit("look_at_mm = [0, 0, 0]", "look_at_mm = [500, 0, 300]"))
    assert "cameras[1].sim.look_at_mm: expected a point different from position_mm" in msg
    msg = error_for(tmp_path, edit("look_at_mm = [0, 0, 0]", "look_at_mm = [500, 0, 0]"))
    assert ("cameras[1].sim.look_at_mm: expected a look direction that is not exactly "
            "vertical") in msg
    msg = error_for(tmp_path, edit("focal_length_px = 800",
                                   "focal_length_px = 800\nprincipal_point_px = [700, 200]"))
    assert ("cameras[1].sim.principal_point_px: expected a point inside the 640x480 image "
            "(0..639, 0..479), got [700, 200]") in msg
    msg = error_for(tmp_path, edit("focal_length_px = 800", "focal_length_px = 800\n"
                                   "distortion = [0.1, 0.0, 0.0]"))
    assert "cameras[1].sim.distortion: expected an array of exactly 5 numbers" in msg


def test_port_format(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit('port = "/dev/ttyACM0"', 'port = "ttyACM0"'))
    assert ("sync.port: expected 'auto' or a serial device path such as '/dev/ttyACM0', "
            "got 'ttyACM0'") in msg


def test_species_weight_ranges(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit("weight_g = 300", "weight_g = 3000"))
    assert "animal.weight_g: expected a plausible rat weight between 20 and 1200 g, got 3000" in msg
    msg = error_for(tmp_path, edit('species = "rat"', 'species = "mouse"'))
    assert "animal.weight_g: expected a plausible mouse weight between 5 and 100 g, got 300" in msg
    text = edit('species = "rat"\nweight_g = 300', 'species = "mouse"\nweight_g = 30')
    assert load_rig(write(tmp_path, text, "mouse.toml")).animal.weight_g == 30


# --- skeleton resolution -----------------------------------------------------------------------


def test_relative_skeleton_path_resolves_against_rig_folder(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rig_dir = tmp_path / "rigs"
    (rig_dir / "skel").mkdir(parents=True)
    skel = rig_dir / "skel" / "custom.toml"
    skel.write_text("# skeleton\n")
    write(rig_dir, VALID, "lab.toml")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    relative = Path("..") / "rigs" / "lab.toml"
    rig = load_rig(relative)
    resolved = rig.skeleton_path()
    assert isinstance(resolved, Path) and resolved.is_absolute()
    assert resolved == skel.resolve()


def test_missing_skeleton_file_is_a_clear_error(tmp_path: Path) -> None:
    rig = load_rig(write(tmp_path, VALID, "lab.toml"))
    with pytest.raises(RigFileError) as info:
        rig.skeleton_path()
    msg = str(info.value)
    assert msg.startswith(f"{tmp_path / 'lab.toml'}: animal.skeleton: expected an existing "
                          "skeleton file")
    assert "'skel/custom.toml'" in msg and str(tmp_path.resolve() / "skel" / "custom.toml") in msg


def test_relative_skeleton_needs_base_dir_when_parsed_from_text() -> None:
    rig = parse_rig(VALID, source="session.h5:/rig")
    with pytest.raises(RigFileError, match="session.h5:/rig: animal.skeleton: cannot resolve"):
        rig.skeleton_path()


def test_builtin_skeleton_found_and_unknown_lists_available(
        tmp_path: Path, skeleton_package: Path) -> None:
    assert builtin_skeleton_names() == ["acm-rodent", "mouse-lite"]
    rig = load_rig(write(tmp_path, edit('"skel/custom.toml"', '"acm-rodent"'), "b.toml"))
    assert rig.skeleton_path() == ("builtin", "acm-rodent")
    rig = load_rig(write(tmp_path, edit('"skel/custom.toml"', '"acm-rodnet"'), "b.toml"))
    with pytest.raises(RigFileError) as info:
        rig.skeleton_path()
    msg = str(info.value)
    assert msg.startswith(f"{tmp_path / 'b.toml'}: animal.skeleton: expected a built-in skeleton "
                          "name (one of 'acm-rodent', 'mouse-lite') or a path ending in '.toml', "
                          "got 'acm-rodnet'")
    assert "did you mean 'acm-rodent'" in msg


def test_skeleton_name_syntax(tmp_path: Path) -> None:
    msg = error_for(tmp_path, edit('"skel/custom.toml"', '"skel/custom.json"'))
    assert ("animal.skeleton: expected a built-in skeleton name (letters, digits, '-', '_') or a "
            "path ending in '.toml', got 'skel/custom.json'") in msg


# --- shipped rigs ------------------------------------------------------------------------------


def test_shipped_sim_rig_loads() -> None:
    rig = load_rig(SIM_RIG)
    assert rig.name == "sim-4cam"
    assert len(rig.cameras) == 4 and all(c.backend == "sim" for c in rig.cameras)
    assert all((c.width, c.height, c.pixel_format) == (1280, 1024, "Mono8") for c in rig.cameras)
    assert rig.sync.device == "sim" and rig.sync.frame_rate_hz == 100
    assert rig.sync.pulse_width_us == 1000
    assert sorted(i.placement for i in rig.imus) == ["femur_L", "tibia_L"]
    assert all(i.rate_hz == 1000 and i.gyro_range_dps == 2000 and i.accel_range_g == 16
               for i in rig.imus)
    assert rig.animal.species == "rat" and rig.animal.weight_g == 300
    assert rig.animal.skeleton == "acm-rodent"
    assert rig.arena is not None
    assert (rig.arena.length_mm, rig.arena.width_mm, rig.arena.wall_height_mm) == (1050, 800, 500)
    assert rig.data_rate_bytes_per_s() == pytest.approx(4 * 1280 * 1024 * 100)


def test_shipped_acm_rig_loads_and_is_valid_at_200_hz() -> None:
    rig = load_rig(ACM_RIG)
    assert rig.name == "acm-table-2021"
    assert [c.backend for c in rig.cameras] == ["pylon"] * 4
    assert all(c.model == "acA1300-200um" and c.id for c in rig.cameras)
    assert rig.sync.device == "teensy" and rig.sync.board == "teensy36"
    assert rig.calibration_board.squares_x * rig.calibration_board.squares_y == 24
    assert rig.calibration_board.square_mm == 65
    assert rig.animal.weight_g == 72 and rig.animal.skeleton == "acm-rodent"
    text = ACM_RIG.read_text()
    fast = parse_rig(text.replace("frame_rate_hz = 100", "frame_rate_hz = 200"), source="fast")
    assert fast.frame_period_us == pytest.approx(5000)
    assert fast.data_rate_bytes_per_s() == pytest.approx(2 * rig.data_rate_bytes_per_s())


def _project(cam: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole + OpenCV distortion projection with the SimCamera pose convention; (uv, in_front)."""
    assert cam.sim is not None
    centre = np.asarray(cam.sim.position_mm, float)
    forward = np.asarray(cam.sim.look_at_mm, float) - centre
    forward /= np.linalg.norm(forward)
    x_axis = np.cross(forward, [0.0, 0.0, 1.0])
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(forward, x_axis)
    rotation = np.stack([x_axis, y_axis, forward])  # rows: camera axes in the arena frame
    pc = (points - centre) @ rotation.T
    z = pc[:, 2]
    a, b = pc[:, 0] / z, pc[:, 1] / z
    k1, k2, p1, p2, k3 = cam.sim.distortion
    r2 = a * a + b * b
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = a * radial + 2 * p1 * a * b + p2 * (r2 + 2 * a * a)
    yd = b * radial + p1 * (r2 + 2 * b * b) + 2 * p2 * a * b
    cx, cy = cam.sim_principal_point_px()
    f = cam.sim.focal_length_px
    return np.stack([f * xd + cx, f * yd + cy], axis=1), z > 0


def test_projection_convention_sanity() -> None:
    rig = load_rig(SIM_RIG)
    cam = rig.cameras[0]
    assert cam.sim is not None
    uv, front = _project(cam, np.asarray([cam.sim.look_at_mm], float))
    assert front[0]
    assert np.allclose(uv[0], cam.sim_principal_point_px())
    # a point straight up from the look-at point appears above it in the image (smaller v)
    up = np.asarray([cam.sim.look_at_mm], float) + [0.0, 0.0, 100.0]
    assert _project(cam, up)[0][0, 1] < uv[0, 1]


@pytest.mark.parametrize("height_mm", [0.0, 150.0])
def test_sim_rig_sees_every_arena_point_from_two_cameras(height_mm: float) -> None:
    rig = load_rig(SIM_RIG)
    assert rig.arena is not None
    xs = np.linspace(-rig.arena.length_mm / 2, rig.arena.length_mm / 2, 43)
    ys = np.linspace(-rig.arena.width_mm / 2, rig.arena.width_mm / 2, 33)
    gx, gy = np.meshgrid(xs, ys)
    points = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, height_mm)], axis=1)
    seen = np.zeros(len(points), dtype=int)
    for cam in rig.cameras:
        uv, front = _project(cam, points)
        inside = (front & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1)
                  & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1))
        seen += inside
    assert seen.min() >= 2, points[seen < 2][:5]


def test_sim_rig_cameras_are_overhead_at_the_corners() -> None:
    rig = load_rig(SIM_RIG)
    quadrants = set()
    for cam in rig.cameras:
        assert cam.sim is not None
        x, y, z = cam.sim.position_mm
        assert z > 1000 and math.hypot(x, y) > 500
        quadrants.add((x > 0, y > 0))
    assert len(quadrants) == 4


def test_dictionary_table_and_marker_count_match_opencv() -> None:
    cv2 = pytest.importorskip("cv2")
    for name, size in rigmod.ARUCO_DICTIONARIES.items():
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        assert dictionary.bytesList.shape[0] == size, name
    board = load_rig(ACM_RIG).calibration_board
    charuco = cv2.aruco.CharucoBoard((board.squares_x, board.squares_y), board.square_mm,
                                     board.marker_mm,
                                     cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    assert len(charuco.getIds()) == board.n_markers


@pytest.mark.parametrize("name", ["cam/0", ".hidden", "cam 0", ""])
def test_camera_names_must_be_safe_group_names(tmp_path: Path, name: str) -> None:
    text = (Path(__file__).resolve().parents[2] / "rigs" / "sim-4cam.toml").read_text()
    path = tmp_path / "names.toml"
    path.write_text(text.replace('name = "cam0"', f'name = "{name}"', 1))
    with pytest.raises(RigFileError) as info:
        load_rig(path)
    message = str(info.value)
    assert f"{path}: cameras[0].name: expected" in message
