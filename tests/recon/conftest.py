"""Shared fixtures of the recon tests."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from lab.rig import CalibrationBoard
from recon.calibration.board import CharucoBoard


def _make_board(**changes: object) -> CharucoBoard:
    """A 7 x 5 ChArUco board of 30 mm squares (22 mm markers, DICT_4X4_50), with ``changes``."""
    fields: dict[str, object] = {"type": "charuco", "squares_x": 7, "squares_y": 5,
                                 "square_mm": 30.0, "marker_mm": 22.0,
                                 "dictionary": "DICT_4X4_50"}
    fields.update(changes)
    return CharucoBoard.from_definition(CalibrationBoard(**fields))


@pytest.fixture(scope="session")
def make_board() -> Callable[..., CharucoBoard]:
    """Factory of test boards: ``make_board(squares_x=5, legacy_pattern=True)``."""
    return _make_board
