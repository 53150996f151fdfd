"""Exit codes: defined once (lab.errors) and documented identically in the README."""

from __future__ import annotations

import re
from pathlib import Path

from lab import errors

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_table_matches_the_exit_codes() -> None:
    text = README.read_text()
    section = text.split("## Exit codes", 1)[1].split("\n## ", 1)[0]
    rows = dict(re.findall(r"^\| (\d+) \| (.+?) \|$", section, flags=re.MULTILINE))
    assert {int(k): v for k, v in rows.items()} == errors.EXIT_CODES


def test_every_error_class_has_a_documented_code() -> None:
    classes = [obj for obj in vars(errors).values()
               if isinstance(obj, type) and issubclass(obj, errors.LabError)]
    assert len(classes) >= 10
    for cls in classes:
        assert cls.exit_code in errors.EXIT_CODES, cls
    assert errors.RigFileError.exit_code == errors.ConfigError.exit_code == 3
    assert errors.SchemaVersionError.exit_code == 4


def test_exit_code_for() -> None:
    assert errors.exit_code_for(errors.InputDataError("x")) == 5
    assert errors.exit_code_for(KeyboardInterrupt()) == 130
    assert errors.exit_code_for(RuntimeError("bug")) == errors.INTERNAL_ERROR_EXIT_CODE == 70
    assert str(errors.HardwareError("camera 'cam0' not found")) == "camera 'cam0' not found"
