"""MCU compile check of the portable core (Cortex-M7), where the cross compiler exists."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"


@pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None,
                    reason="arm-none-eabi-gcc not installed (Debian: gcc-arm-none-eabi)")
@pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")
def test_arm_build() -> None:
    # -B: always compile (an up-to-date library would prove nothing about this checkout)
    proc = subprocess.run(["make", "-B", "-C", str(FIRMWARE), "arm"], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "ARM OK" in proc.stdout
    assert (FIRMWARE / "build" / "arm" / "libklcore.a").is_file()
