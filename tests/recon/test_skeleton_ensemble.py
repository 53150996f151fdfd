"""Bootstrap skeleton ensembles: resampling, mixture moments, pooled reconstructions, the CLI."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import h5py
import numpy as np
import pytest

from detect.session_io import read_detections
from lab.cli.main import run
from lab.session import Session
from lab.workflows.alignment import align_detections
from recon.camera import CameraSet
from recon.detection_stretches import InMemoryDetections
from recon.projection import project
from recon.reconstruct import ReconstructionOptions, SegmentResult, reconstruct
from recon.reconstruction_io import read_reconstruction
from recon.session_io import read_calibration
from recon.skeleton import load_skeleton
from recon.skeleton_ensemble import (
    SkeletonEnsemble,
    bootstrap_frame_counts,
    iter_pooled_segments,
    mixture_moments,
    pool_segments,
)

ROOT = Path(__file__).resolve().parents[2]
SIM_RIG = ROOT / "rigs" / "sim-4cam.toml"


def test_bootstrap_resamples_draw_every_frame_count_with_replacement() -> None:
    counts = bootstrap_frame_counts(50, 200, seed=3)
    assert counts.shape == (200, 50) and (counts.sum(axis=1) == 50).all() and counts.min() >= 0
    assert np.array_equal(counts, bootstrap_frame_counts(50, 200, seed=3))
    assert not np.array_equal(counts, bootstrap_frame_counts(50, 200, seed=4))
    # with replacement: a frame is left out of a resample with probability (1 - 1/50)^50 = 0.364
    assert (counts == 0).mean() == pytest.approx((1 - 1 / 50) ** 50, abs=0.02)
    with pytest.raises(ValueError, match="at least one usable frame"):
        bootstrap_frame_counts(0, 2, seed=0)


def test_mixture_moments_follow_the_law_of_total_variance() -> None:
    # N(0, 1) and N(2, 3^2) equally weighted: mean 1, variance (1 + 9) / 2 + 1 = 6
    mean, std = mixture_moments(np.array([[0.0], [2.0]]), np.array([[1.0], [3.0]]))
    assert mean == pytest.approx([1.0]) and std == pytest.approx([np.sqrt(6.0)])
    # against a large sample of the mixture
    rng = np.random.default_rng(0)
    sample = np.concatenate([rng.normal(0.0, 1.0, 200_000), rng.normal(2.0, 3.0, 200_000)])
    assert std[0] == pytest.approx(sample.std(), rel=0.01)


def test_an_ensemble_with_inconsistent_arrays_is_refused() -> None:
    lengths, offsets = np.ones((2, 19)), np.zeros((2, 43, 3))
    counts, rmse = np.ones((2, 5), np.int64), np.ones(2)
    assert SkeletonEnsemble.create(lengths, offsets, counts, 1, rmse).members == 2
    with pytest.raises(ValueError, match="marker_offsets"):
        SkeletonEnsemble.create(lengths, offsets[:1], counts, 1, rmse)
    uneven = counts.copy()
    uneven[1, 0] = 2
    with pytest.raises(ValueError, match="frame_counts"):
        SkeletonEnsemble.create(lengths, offsets, uneven, 1, rmse)
    with pytest.raises(ValueError, match="group_lengths: expected finite"):
        SkeletonEnsemble.create(lengths * np.nan, offsets, counts, 1, rmse)


def test_resamples_draw_only_labelled_frames() -> None:
    usable = np.zeros(30, dtype=bool)
    usable[[2, 7, 11]] = True
    counts = bootstrap_frame_counts(30, 50, seed=1, usable=usable)
    assert (counts.sum(axis=1) == 3).all() and (counts[:, ~usable] == 0).all()
    with pytest.raises(ValueError, match="usable frame"):
        bootstrap_frame_counts(30, 2, seed=1, usable=np.zeros(30, dtype=bool))


def _segment(start: int, stop: int, value: float, *, error: str | None = None) -> SegmentResult:
    """A synthetic segment of 2 joints, 1 bone, 3 markers, 2 cameras: every coordinate = ``value``."""
    k = stop - start
    full = np.full
    return SegmentResult(start, stop, full((k, 4), value), full((k, 4, 4), 0.1), full((k, 2, 3), value),
                         full((k, 2, 3), 1.0), full((k, 3, 3), value), full((k, 1, 3), value), full((k, 1, 3), 0.1),
                         full((k, 2, 3, 2), np.nan), None, np.zeros(12, bool), np.zeros(0), np.zeros(0), 3, True,
                         1.0, error)


def test_pool_segments_leaves_out_failed_members(simulated: Path) -> None:
    with Session.open(simulated) as s:
        cameras = CameraSet.create(list(read_calibration(s, "truth"))[:2])
    pooled = pool_segments([_segment(0, 4, 10.0), _segment(0, 4, 0.0, error="frames 0-3: boom"),
                            _segment(0, 4, 14.0)], cameras)
    assert pooled.skeletons == 2 and pooled.error is None and pooled.iterations == 3
    assert pooled.joints == pytest.approx(np.full((4, 2, 3), 12.0))
    assert pooled.joint_std == pytest.approx(np.full((4, 2, 3), np.sqrt(1.0 + 4.0)))   # within 1, between 4
    assert pooled.state_mean == pytest.approx(np.full((4, 4), 10.0))                    # the main skeleton's
    # a failed main skeleton is the segment's failure, whatever the members did
    failed = pool_segments([_segment(0, 4, np.nan, error="frames 0-3: main"), _segment(0, 4, 1.0)], cameras)
    assert failed.error == "frames 0-3: main" and failed.skeletons == 1


def test_a_member_that_raises_is_dropped_and_the_main_result_kept(monkeypatch, simulated: Path) -> None:
    import recon.reconstruct as reconstruct_module

    skeleton = load_skeleton("acm-rodent")
    with Session.open(simulated) as s:
        cameras = CameraSet.create(list(read_calibration(s, "truth"))[:2])
    uv = np.zeros((8, 2, skeleton.n_markers, 2))
    confidence = np.ones((8, 2, skeleton.n_markers))
    calls: list[tuple[str, int, int]] = []
    jobs: list[tuple[int, int]] = []

    def fake_reconstruct_segment(job, progress=None):
        jobs.append((job.index, job.member))
        if progress is not None:
            progress("EM", 1, 100)
        if job.member == 2 and job.index == 1:
            raise RuntimeError("member 3 broke")
        return _segment(job.start, job.stop, float(job.group_lengths[0]))

    monkeypatch.setattr(reconstruct_module, "reconstruct_segment", fake_reconstruct_segment)
    lengths = np.array([[1.0], [2.0], [3.0]])
    options = ReconstructionOptions(segment_frames=4, overlap_frames=0)
    detections = InMemoryDetections.create(uv, confidence)
    out = list(iter_pooled_segments(skeleton, cameras, np.arange(8), detections, lengths, np.zeros((3, 1, 3)),
                                    options=options, progress=lambda *call: calls.append(call)))
    assert [p.skeletons for p in out] == [3, 2]
    assert out[0].joints == pytest.approx(np.full((4, 2, 3), 2.0))     # mean of 1, 2, 3
    assert out[1].joints == pytest.approx(np.full((4, 2, 3), 1.5))     # mean of 1, 2
    assert jobs == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
    # the main skeleton's stages as they are, the others' as "skeleton s of S: EM", segments once each
    assert ("EM", 1, 100) in calls and ("skeleton 2 of 3: EM", 1, 100) in calls
    assert [c for c in calls if c[0] == "segment"] == [("segment", 0, 2), ("segment", 1, 2), ("segment", 2, 2)]
    with pytest.raises(ValueError, match="skeletons"):
        next(iter_pooled_segments(skeleton, cameras, np.arange(8), detections, np.ones(3), np.zeros((3, 1, 3))))

    # the main skeleton's exception is not swallowed: the segments before it are kept, then it propagates
    def main_breaks(job, progress=None):
        if job.member == 0 and job.index == 1:
            raise RuntimeError("main broke")
        return _segment(job.start, job.stop, float(job.group_lengths[0]))

    monkeypatch.setattr(reconstruct_module, "reconstruct_segment", main_breaks)
    stream = iter_pooled_segments(skeleton, cameras, np.arange(8), detections, lengths, np.zeros((3, 1, 3)),
                                  options=options)
    assert next(stream).skeletons == 3
    with pytest.raises(RuntimeError, match="main broke"):
        next(stream)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ensemble") / "session.h5"
    assert run(["-q", "simulate", "--rig", str(SIM_RIG), "-n", "400", "--labels", "24", "--seed", "5",
                "--out", str(path)]) == 0
    return path


def test_pooled_segments_are_the_mixture_of_the_members_reconstructions(simulated: Path) -> None:
    skeleton = load_skeleton("acm-rodent")
    with Session.open(simulated) as s:
        det = read_detections(s, "sim")
        cameras = read_calibration(s, "truth")
        lengths = s.read_array("/ground_truth/sim/group_lengths").data
        offsets = s.read_array("/ground_truth/sim/marker_offsets").data
    uv, conf, cameras, _ = align_detections(det, cameras, skeleton, "sim")
    frames, uv, conf = det.frames[:40], uv[:40], conf[:40]
    scales = np.array([1.0, 1.04, 0.96])
    options = ReconstructionOptions(variant="acm", segment_frames=20, overlap_frames=5)
    detections = InMemoryDetections.create(uv, conf)
    pooled = list(iter_pooled_segments(skeleton, cameras, frames, detections, lengths[None] * scales[:, None],
                                       np.stack([offsets] * 3), options=options))
    alone = [reconstruct(skeleton, cameras, frames, uv, conf, lengths * f, offsets, options=options) for f in scales]
    assert [(p.start, p.stop) for p in pooled] == [(0, 20), (20, 40)]
    joints = np.concatenate([p.joints for p in pooled])
    joint_std = np.concatenate([p.joint_std for p in pooled])
    members = np.stack([r.joints for r in alone])
    assert joints == pytest.approx(members.mean(axis=0), abs=1e-9)
    expected_var = np.stack([r.joint_std for r in alone]).__pow__(2).mean(axis=0) + members.var(axis=0)
    assert joint_std ** 2 == pytest.approx(expected_var, rel=1e-9, abs=1e-12)
    assert (joint_std > alone[0].joint_std).mean() > 0.9     # 4 % length changes move the joints
    markers = np.concatenate([p.markers for p in pooled])
    assert markers == pytest.approx(np.stack([r.markers for r in alone]).mean(axis=0), abs=1e-9)
    assert np.concatenate([p.reprojected_px for p in pooled]) == pytest.approx(
        project(markers, cameras).transpose(0, 2, 1, 3), abs=1e-9)
    # the latent state and the learned noise stay the main skeleton's
    assert np.concatenate([p.state_mean for p in pooled]) == pytest.approx(alone[0].state_mean, abs=1e-12)
    assert pooled[0].noise is not None and pooled[0].iterations == alone[0].segments[0].iterations
    # the same jobs in two worker processes: the same pooled numbers up to round-off
    side_by_side = list(iter_pooled_segments(skeleton, cameras, frames, detections, lengths[None] * scales[:, None],
                                             np.stack([offsets] * 3),
                                             options=dataclasses.replace(options, workers=2)))
    assert [(p.start, p.stop, p.skeletons) for p in side_by_side] == [(0, 20, 3), (20, 40, 3)]
    assert np.abs(np.concatenate([p.joints for p in side_by_side]) - joints).max() < 1e-6
    assert np.abs(np.concatenate([p.joint_std for p in side_by_side]) - joint_std).max() < 1e-6
    # one skeleton: exactly the plain reconstruction
    single = list(iter_pooled_segments(skeleton, cameras, frames, detections, lengths[None], offsets[None],
                                       options=options))
    assert np.array_equal(np.concatenate([p.joint_std for p in single]), alone[0].joint_std)


def test_learn_an_ensemble_and_reconstruct_with_it(simulated: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["-q", "learn-skeleton", str(simulated), "--labels", "sim", "--calibration", "truth",
                "--max-iterations", "150", "--ensemble", "2", "--ensemble-seed", "9", "--name", "boot"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "bootstrap ensemble: 2 more skeletons (seed 9)" in out
    with Session.open(simulated) as s:
        main = s.read_array("/skeleton/boot/group_lengths").data
        members = s.read_array("/skeleton/boot/ensemble/group_lengths")
        counts = s.read_array("/skeleton/boot/ensemble/frame_counts").data
        truth = s.read_array("/ground_truth/sim/group_lengths").data
        attrs = s.read_attrs("/skeleton/boot")
        assert s.provenance()[-1]["parameters"]["ensemble_members"] == 2
    assert members.units == "mm" and members.dims == ("member", "length_group") and members.data.shape == (2, 19)
    assert np.array_equal(counts, bootstrap_frame_counts(24, 2, seed=9))
    assert attrs["ensemble_members"] == 2 and attrs["ensemble_seed"] == 9
    assert not np.allclose(members.data, main)                    # resampled labels give other skeletons
    body = [not g.startswith("tail") for g in load_skeleton("acm-rodent").length_groups]
    assert np.median(np.abs(members.data - truth)[:, body]) < 3.0  # but still the simulated animal

    args = ["-q", "reconstruct", str(simulated), "--skeleton", "boot", "--stop", "40", "--max-iterations", "8"]
    assert run([*args, "--name", "pooled"]) == 0
    assert "pooled over 3 skeletons" in " ".join(capsys.readouterr().out.split())
    assert run([*args, "--name", "alone", "--no-skeleton-ensemble"]) == 0
    with Session.open(simulated) as s:
        pooled, alone = read_reconstruction(s, "pooled"), read_reconstruction(s, "alone")
        pooled_attrs, alone_attrs = s.read_attrs("/reconstruction/pooled"), s.read_attrs("/reconstruction/alone")
    assert pooled_attrs["skeleton_members"] == 3 and "mixture of 3 reconstructions" in pooled_attrs["uncertainty"]
    assert [segment.skeletons for segment in pooled.segments] == [3]
    assert alone_attrs["skeleton_members"] == 1 and "given the skeleton run" in alone_attrs["uncertainty"]
    assert np.median(pooled.joint_std) > np.median(alone.joint_std)
    assert np.array_equal(pooled.state_mean, alone.state_mean)     # the main skeleton's latent state


def test_a_damaged_ensemble_is_refused_before_anything_is_written(simulated: Path, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "session.h5"
    path.write_bytes(simulated.read_bytes())
    assert run(["-q", "learn-skeleton", str(path), "--labels", "sim", "--calibration", "truth",
                "--max-iterations", "20", "--ensemble", "1", "--name", "damaged"]) == 0
    with h5py.File(path, "r+") as f:                       # a file damaged outside kinelab
        f["/skeleton/damaged/ensemble/marker_offsets"][0, 0, 0] = np.nan
    before = hashlib.sha256(path.read_bytes()).hexdigest()
    assert run(["reconstruct", str(path), "--skeleton", "damaged", "--stop", "20", "--max-iterations", "1"]) == 5
    err = " ".join(capsys.readouterr().err.split())
    assert f"{path}:/skeleton/damaged/ensemble/marker_offsets: expected finite mm values" in err
    assert err.count(str(path)) == 1 and "Traceback" not in err
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before
    # without the ensemble the run's own skeleton still reconstructs
    assert run(["-q", "reconstruct", str(path), "--skeleton", "damaged", "--stop", "20", "--max-iterations", "1",
                "--no-skeleton-ensemble"]) == 0
    assert run(["learn-skeleton", str(path), "--ensemble", "-1", "--name", "x"]) == 2


def test_a_member_fit_that_fails_is_left_out(monkeypatch) -> None:
    import types

    import recon.skeleton_ensemble as ensemble_module
    from lab.errors import NumericalError
    from recon.skeleton_ensemble import learn_skeleton_ensemble

    fits = []

    def fake_learn(skeleton, cameras, frames, uv, *, species, weight_g, options, progress):
        fits.append(len(frames))
        if len(fits) == 2:
            raise NumericalError("member diverged")
        return types.SimpleNamespace(group_lengths=np.full(19, float(len(fits))), marker_offsets=np.zeros((43, 3)),
                                     overall=types.SimpleNamespace(rmse=1.0, count=10))

    monkeypatch.setattr(ensemble_module, "learn_skeleton", fake_learn)
    uv = np.full((6, 2, 43, 2), np.nan)
    uv[[0, 2, 3, 5], 0, 0] = 100.0                        # frames 1 and 4 have no label
    ensemble = learn_skeleton_ensemble(None, None, np.arange(6), uv, members=3, seed=2, species="rat",
                                       weight_g=300.0)
    assert ensemble.members == 2 and fits == [4, 4, 4]     # each resample draws the 4 labelled frames
    assert ensemble.group_lengths[:, 0].tolist() == [1.0, 3.0]
    expected = bootstrap_frame_counts(6, 3, seed=2, usable=np.isfinite(uv[..., 0]).any(axis=(1, 2)))
    assert np.array_equal(ensemble.frame_counts, expected[[0, 2]])
    monkeypatch.setattr(ensemble_module, "learn_skeleton", lambda *a, **k: (_ for _ in ()).throw(
        NumericalError("no")))
    with pytest.raises(NumericalError, match="every bootstrap skeleton failed: member 1: no; member 2: no"):
        learn_skeleton_ensemble(None, None, np.arange(6), uv, members=2, seed=2, species="rat", weight_g=300.0)
