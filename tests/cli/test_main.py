"""The entry point: version, info, usage errors, and the mapping of failures to exit codes."""

from __future__ import annotations

import subprocess
import sys

import numpy
import pytest
import torch

from lab import __version__
from lab.cli import main as cli_main
from lab.errors import InputDataError


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main.run(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"kinelab {__version__}"


def test_info_lists_the_stack(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main.run(["info"]) == 0
    out = capsys.readouterr().out
    for name, version in (("numpy", numpy.__version__), ("torch", torch.__version__)):
        line = next(line for line in out.splitlines() if f" {name} " in line)
        assert version in line
    for name in ("opencv", "onnxruntime", "h5py", "pypylon", "Aravis (gi)", "ffmpeg"):
        assert name in out
    assert "kinelab[basler]" in out  # how to get a missing extra


def test_usage_error_exit_code(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main.run(["--no-such-option"]) == 2
    assert "No such option" in capsys.readouterr().err
    assert cli_main.run(["inspect"]) == 2  # missing argument


def test_lab_errors_print_one_line_without_traceback(monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    from lab.cli import info

    def broken() -> None:
        raise InputDataError("labels.csv: column 'bodyparts': expected marker names, got none")

    monkeypatch.setattr(info, "collect_environment", broken)
    assert cli_main.run(["info"]) == 5
    err = capsys.readouterr().err
    assert "error: labels.csv: column 'bodyparts'" in err
    assert "Traceback" not in err


def test_bugs_exit_70_with_traceback_and_ctrl_c_130(monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from lab.cli import info

    def bug() -> None:
        raise ZeroDivisionError("oops")

    monkeypatch.setattr(info, "collect_environment", bug)
    assert cli_main.run(["info"]) == 70
    err = capsys.readouterr().err
    assert "internal error" in err and "Traceback" in err and "ZeroDivisionError" in err

    def interrupted() -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(info, "collect_environment", interrupted)
    assert cli_main.run(["info"]) == 130


def test_console_script_runs_in_a_fresh_process() -> None:
    done = subprocess.run([sys.executable, "-m", "lab.cli.main", "--version"], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0
    assert done.stdout.strip() == f"kinelab {__version__}"


def test_importing_kinelab_configures_no_logging() -> None:
    code = ("import logging, lab, lab.session, lab.rig, recon.kinematics, recon.camera, "
            "detect.simulated, acq.sim, lab.cli.main; "
            "print(len(logging.getLogger().handlers))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "0"


def test_the_cli_starts_without_importing_torch() -> None:
    code = "import sys, lab.cli.main; print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"  # `lab --version`, `lab rig check` start fast
