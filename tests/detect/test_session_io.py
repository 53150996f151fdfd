"""Labels and detections runs: exact round trips, names kept, clear errors for missing runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from detect.observations import MarkerDetections, MarkerLabels
from detect.session_io import read_detections, read_labels, write_detections, write_labels
from lab.errors import MissingDataError
from lab.session import Session


def test_labels_and_detections_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, 1000, (5, 3, 4, 2))
    uv[1, 2, 3] = np.nan
    labels = MarkerLabels.create([3, 10, 11, 40, 41], uv, ["c0", "c1", "c2"], ["knee_L", "knee_R", "hip_L", "tail_001"])
    confidence = rng.uniform(0, 1, (5, 3, 4))
    detections = MarkerDetections.create(np.arange(5), uv, confidence, ["c0", "c1", "c2"],
                                         ["knee_L", "knee_R", "hip_L", "tail_001"], model="net-v1")
    with Session.create(tmp_path / "s.h5") as session:
        write_labels(session, "manual", labels, source="test")
        write_detections(session, "net", detections, model_sha256="ab" * 32)
    with Session.open(tmp_path / "s.h5") as session:
        back = read_labels(session, "manual")
        got = read_detections(session)
        assert session.read_array("/labels/manual/uv").units == "px"
        assert session.read_attrs("/detection/net")["model_sha256"] == "ab" * 32
    np.testing.assert_array_equal(back.frames, labels.frames)
    np.testing.assert_array_equal(back.uv, labels.uv)  # NaN where unlabelled survives
    assert back.marker_names == labels.marker_names and back.camera_names == labels.camera_names
    np.testing.assert_array_equal(got.confidence, np.where(np.isnan(uv[..., 0]), 0.0, confidence))
    assert got.model == "net-v1"


def test_missing_runs(tmp_path: Path) -> None:
    with Session.create(tmp_path / "s.h5") as session:
        with pytest.raises(MissingDataError, match="no labels run"):
            read_labels(session)
        with pytest.raises(MissingDataError, match="no detection run 'dlc'"):
            read_detections(session, "dlc")


def test_the_golden_schema_file_reads_as_labels() -> None:
    """The documented layout of a labels run (written with raw h5py) is what read_labels reads."""
    golden = Path(__file__).resolve().parents[1] / "fixtures" / "session-schema-1.0.0.h5"
    with Session.open(golden) as session:
        labels = read_labels(session)
    assert labels.camera_names == ("cam0", "cam1")
    assert labels.marker_names == ("snout", "ear_L", "ear_R", "tail_base")
    assert labels.frames.tolist() == [0, 5, 10]
    np.testing.assert_array_equal(labels.uv[1, 1, 3], [111.75, 211.75])  # u = 100 + 10 f + c + m / 4
    assert labels.n_labels == 3 * 2 * 4 - 1 - 4
