"""Tests of ``lab rig check``: the report on stdout; exit code 3 and a clean error on stderr."""

from __future__ import annotations

from pathlib import Path

import pytest

from lab.cli.main import run

REPO = Path(__file__).resolve().parents[2]
SIM_RIG = REPO / "rigs" / "sim-4cam.toml"
Capsys = pytest.CaptureFixture[str]


def _flat(text: str) -> str:
    return " ".join(text.split())  # rich may wrap long lines


def test_check_sim_rig_prints_report(capsys: Capsys) -> None:
    code = run(["rig", "check", str(SIM_RIG)])
    out, err = capsys.readouterr()
    assert code == 0, err
    flat = _flat(out)
    assert "rig 'sim-4cam'" in flat and "valid" in flat
    for cam in ("cam0", "cam1", "cam2", "cam3"):
        assert cam in out
    assert "1280x1024" in out and "Mono8" in out and "2500" in out and "Line0" in out
    assert "sync: sim, port auto, 100 Hz (period 10000 us), pulse 1000 us" in flat
    assert "imu_tibia_L: tibia_L, 1000 Hz, +-2000 dps, +-16 g" in flat
    assert "storage: ., video blosc, queue 256 frames" in flat
    assert "devices" in out and "simulated camera (built in)" in out
    assert "calibration board: charuco 5x7 squares of 40 mm, markers 30 mm, DICT_4X4_50" in flat
    assert "animal: rat, 300 g, skeleton built-in 'acm-rodent'" in flat
    assert ("skeleton 'acm-rodent': 29 joints, 28 bones, 43 markers, 50 pose components; "
            "rat bone length boxes from the allometry") in flat
    assert "arena: 1050 x 800 mm, walls 500 mm" in flat
    assert "data rate: 524.3 MB/s (4 cameras at 100 Hz)" in flat
    assert "error" not in err


def test_check_acm_rig(capsys: Capsys) -> None:
    code = run(["rig", "check", "--no-devices", str(REPO / "rigs" / "acm-table-2021.toml")])
    out, err = capsys.readouterr()
    assert code == 0, err
    flat = _flat(out)
    assert "rig 'acm-table-2021'" in flat and "pylon" in out and "acA1300-200um-cam1" in out
    assert "sync: teensy teensy36, port auto, 100 Hz" in flat
    assert "animal: rat, 72 g" in flat


def test_check_lists_missing_devices(capsys: Capsys) -> None:
    """Without the rig's Teensy (and cameras) attached, the device table says so and exits 6."""
    code = run(["rig", "check", str(REPO / "rigs" / "acm-table-2021.toml")])
    out, err = capsys.readouterr()
    assert code == 6
    assert "device(s) not found" in err and "sync" in err
    assert "no Teensy found" in _flat(out) and "16C0:0483" in out


def test_check_shows_resolved_skeleton_file(tmp_path: Path, capsys: Capsys) -> None:
    text = SIM_RIG.read_text().replace(
        'skeleton = "acm-rodent"', 'skeleton = "my-skeleton.toml"')
    builtin = REPO / "recon" / "skeletons" / "acm-rodent.toml"
    (tmp_path / "my-skeleton.toml").write_text(builtin.read_text().replace('"acm-rodent"', '"my-rat"'))
    rig_path = tmp_path / "rig.toml"
    rig_path.write_text(text)
    assert run(["rig", "check", str(rig_path)]) == 0
    out = _flat(capsys.readouterr().out)
    assert f"skeleton {(tmp_path / 'my-skeleton.toml').resolve()}" in out
    assert "skeleton 'my-rat': 29 joints" in out


def test_check_validates_the_skeleton_file_too(tmp_path: Path, capsys: Capsys) -> None:
    text = SIM_RIG.read_text().replace('skeleton = "acm-rodent"', 'skeleton = "broken.toml"')
    (tmp_path / "broken.toml").write_text("[skeleton]\nname = 'x'\nroot = 'a'\n")
    rig_path = tmp_path / "rig.toml"
    rig_path.write_text(text)
    assert run(["rig", "check", str(rig_path)]) == 3
    out, err = capsys.readouterr()
    assert out == ""
    assert f"{(tmp_path / 'broken.toml').resolve()}: bones: required array of tables [[bones]] is missing" in _flat(err)


def test_check_species_the_skeleton_does_not_cover(tmp_path: Path, capsys: Capsys) -> None:
    builtin = REPO / "recon" / "skeletons" / "acm-rodent.toml"
    ratless = builtin.read_text().replace('species = ["rat", "mouse"]', 'species = ["mouse"]')
    ratless = ratless[:ratless.index("# Rat: linear")] + ratless[ratless.index("# Mouse: adult"):]
    (tmp_path / "mouse-only.toml").write_text(ratless)
    rig_path = tmp_path / "rig.toml"
    rig_path.write_text(SIM_RIG.read_text().replace('skeleton = "acm-rodent"', 'skeleton = "mouse-only.toml"'))
    assert run(["rig", "check", str(rig_path)]) == 3
    assert "no data for species 'rat'" in _flat(capsys.readouterr().err)


def test_check_bad_file_exits_3_without_traceback(tmp_path: Path, capsys: Capsys) -> None:
    text = SIM_RIG.read_text()
    text = text.replace('backend = "sim"', 'backend = "usb"', 1)
    text = text.replace("exposure_us = 2500", "exposure = 2500", 1)
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    code = run(["rig", "check", str(bad)])
    out, err = capsys.readouterr()
    assert code == 3
    assert out == ""
    assert err.startswith("error: ")
    assert "Traceback" not in err and "ValidationError" not in err
    flat = _flat(err)
    assert f"{bad}: cameras[0].backend: expected one of 'aravis', 'pylon', 'sim', got 'usb'" in flat
    assert f"{bad}: cameras[0].exposure: unknown key" in flat
    assert "did you mean 'exposure_us'" in flat
    assert f"{bad}: cameras[0].exposure_us: required key is missing" in flat


def test_check_cross_field_error_exits_3(tmp_path: Path, capsys: Capsys) -> None:
    text = SIM_RIG.read_text().replace("rate_hz = 1000", "rate_hz = 150", 1)
    bad = tmp_path / "slow-imu.toml"
    bad.write_text(text)
    assert run(["rig", "check", str(bad)]) == 3
    err = _flat(capsys.readouterr().err)
    assert f"error: {bad}: imus[0].rate_hz: expected at least 200 Hz" in err


def test_check_missing_file_and_malformed_toml(tmp_path: Path, capsys: Capsys) -> None:
    missing = tmp_path / "missing.toml"
    assert run(["rig", "check", str(missing)]) == 3
    assert f"error: {missing}: rig file not found" in _flat(capsys.readouterr().err)
    broken = tmp_path / "broken.toml"
    broken.write_text("[rig]\nname = \n")
    assert run(["rig", "check", str(broken)]) == 3
    err = _flat(capsys.readouterr().err)
    assert f"error: {broken}: invalid TOML at line 2, column 8" in err
    assert "Traceback" not in err


def test_check_unknown_builtin_skeleton_exits_3(tmp_path: Path, capsys: Capsys) -> None:
    text = SIM_RIG.read_text().replace('"acm-rodent"', '"acm-rat"')
    bad = tmp_path / "skel.toml"
    bad.write_text(text)
    assert run(["rig", "check", str(bad)]) == 3
    err = _flat(capsys.readouterr().err)
    assert f"{bad}: animal.skeleton: expected a built-in skeleton name (one of 'acm-rodent')" in err


def test_rig_without_command_shows_help(capsys: Capsys) -> None:
    code = run(["rig", "--help"])
    assert code == 0
    assert "check" in capsys.readouterr().out
