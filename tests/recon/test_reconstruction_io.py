"""Storing a reconstruction segment by segment into preallocated datasets, and reading it back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from lab.errors import SessionError
from lab.session import Session
from recon.reconstruct import SegmentResult
from recon.reconstruction_io import ReconstructionShape, ReconstructionWriter, read_reconstruction
from recon.unscented import NoiseParameters

RIG = "[rig]\nname = 'test'\n"
N, J, B, M, C, I = 5, 3, 2, 4, 2, 3


def _segment(start: int, stop: int, value: float, *, error: str | None = None) -> SegmentResult:
    k = stop - start
    full = np.full
    noise = None if error else NoiseParameters.create(
        torch.full((N,), value, dtype=torch.float64), torch.eye(N, dtype=torch.float64) * value,
        torch.eye(N, dtype=torch.float64) * 2 * value, torch.full((C * M * 2,), value, dtype=torch.float64))
    fill = np.nan if error else value
    observed = np.zeros(C * M * 2, dtype=bool)
    observed[:3] = not error
    return SegmentResult(start, stop, full((k, N), fill), full((k, N, N), fill), full((k, J, 3), fill),
                         full((k, J, 3), fill), full((k, M, 3), fill), full((k, B, 3), fill), full((k, B, 3), fill),
                         full((k, C, M, 2), fill), noise, observed,
                         np.array([] if error else [1.0, 2.0, 2.5]), np.array([] if error else [0.5, 0.1]),
                         0 if error else 2, not error, 0.25, error)


def test_segments_written_one_by_one_read_back(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    frames = np.arange(100, 110)
    shape = ReconstructionShape(frames, ((0, 4), (4, 7), (7, 10)), N, J, B, M, C, I)
    with Session.create(path, rig_toml=RIG) as s:
        with s.new_run("reconstruction", "test") as run:
            writer = ReconstructionWriter(run, shape)
            for segment in (_segment(7, 10, 3.0), _segment(0, 4, 1.0), _segment(4, 7, 2.0, error="diverged")):
                k = segment.stop - segment.start
                writer.write_segment(segment, np.full(k, 0.5), np.full(k, 7))
            writer.finish({"variant": "acm", "state_names": [f"s{i}" for i in range(N)]})
    with Session.open(path) as s:
        stored = read_reconstruction(s, "test", state=True)
        chunks = s._h5()["/reconstruction/test/joints"].chunks
    assert chunks is not None and chunks[1:] == (J, 3)
    np.testing.assert_array_equal(stored.frames, frames)
    np.testing.assert_array_equal(stored.joints[:4], 1.0)
    assert np.isnan(stored.joints[4:7]).all() and np.isnan(stored.state_covariance[4:7]).all()
    np.testing.assert_array_equal(stored.joints[7:], 3.0)
    np.testing.assert_array_equal(stored.root_position, stored.joints[:, 0])
    np.testing.assert_array_equal(stored.observations, 7)
    assert [(g.start_frame, g.stop_frame) for g in stored.segments] == [(100, 104), (104, 107), (107, 110)]
    first, failed, last = stored.segments
    assert (first.error, failed.error, last.error) == ("", "diverged", "")
    np.testing.assert_array_equal(first.log_likelihood, [1.0, 2.0, 2.5])
    np.testing.assert_array_equal(first.parameter_change, [0.5, 0.1])
    assert first.iterations == 2 and first.converged and not failed.converged
    assert np.isnan(failed.mu0).all() and np.isnan(failed.R).all() and not failed.observed_dimensions.any()
    np.testing.assert_array_equal(last.Q, np.eye(N) * 6.0)
    assert last.R.shape == (C, M, 2) and last.observed_dimensions.reshape(-1)[:3].all()
    assert stored.attrs["variant"] == "acm" and stored.attrs["state_names"][0] == "s0"


def test_a_missing_segment_or_a_wrong_one_is_refused(tmp_path: Path) -> None:
    shape = ReconstructionShape(np.arange(6), ((0, 3), (3, 6)), N, J, B, M, C, I)
    with Session.create(tmp_path / "s.h5", rig_toml=RIG) as s:
        with pytest.raises(SessionError, match=r"segments \[\(3, 6\)\] were never written"):
            with s.new_run("reconstruction", "test") as run:
                writer = ReconstructionWriter(run, shape)
                writer.write_segment(_segment(0, 3, 1.0), np.zeros(3), np.zeros(3, int))
                with pytest.raises(ValueError, match="not one of the planned segments"):
                    writer.write_segment(_segment(1, 3, 1.0), np.zeros(2), np.zeros(2, int))
                writer.finish({})
        assert s.runs("reconstruction") == []


def test_run_arrays_are_preallocated_and_filled_in_blocks(tmp_path: Path) -> None:
    with Session.create(tmp_path / "s.h5", rig_toml=RIG) as s:
        with s.new_run("reconstruction", "r") as run:
            joints = run.create_array("joints", (10, 3, 3), dims=("frame", "joint", "xyz"), units="mm",
                                      chunk_rows=4)
            count = run.create_array("observations", (10,), dtype="int64", dims=("frame",), units="1")
            assert joints.write(0, np.ones((4, 3, 3))) == 4
            assert joints.write(6, np.full((2, 3, 3), 2.0)) == 8
            count.write(2, np.array([5, 6]))
            with pytest.raises(ValueError, match="do not fit"):
                joints.write(8, np.ones((3, 3, 3)))
            with pytest.raises(ValueError, match="rows must have shape"):
                joints.write(0, np.ones((2, 3)))
            with pytest.raises(SessionError, match="already written"):
                run.create_array("joints", (1,), dims=("frame",), units="mm")
            with pytest.raises(ValueError, match="unknown axis"):
                run.create_array("bad", (2,), dims=("nonsense",), units="mm")
        with pytest.raises(SessionError, match="committed"):
            joints.write(0, np.ones((1, 3, 3)))
        data = s.read_array("/reconstruction/r/joints")
        assert data.units == "mm" and data.dims == ("frame", "joint", "xyz")
        assert s.describe("/reconstruction/r/joints").shape == (10, 3, 3)
        np.testing.assert_array_equal(data.data[:4], 1.0)
        assert np.isnan(data.data[4:6]).all() and np.isnan(data.data[8:]).all()
        np.testing.assert_array_equal(s.read_array("/reconstruction/r/observations").data,
                                      [0, 0, 5, 6, 0, 0, 0, 0, 0, 0])
        assert s._h5()["/reconstruction/r/joints"].chunks == (4, 3, 3)


def test_an_aborted_run_leaves_no_array(tmp_path: Path) -> None:
    with Session.create(tmp_path / "s.h5", rig_toml=RIG) as s:
        with pytest.raises(RuntimeError):
            with s.new_run("reconstruction", "r") as run:
                run.create_array("joints", (1000, 3), dims=("frame", "xyz"), units="mm").write(0, np.ones((10, 3)))
                raise RuntimeError("interrupted")
        assert s.runs("reconstruction") == [] and not s.has("/reconstruction")
