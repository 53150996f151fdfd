"""Skeletons learned on resampled labels, and reconstructions that carry their spread.

The ACM's posterior standard deviations are those GIVEN the learned skeleton: the error of
the bone lengths and marker offsets is not in them. On simulated animals that leaves 79 % of
the true joint coordinates inside +-2 SD instead of 95 % (``benchmarks/RESULTS.md``), most
in the tail and the spine, whose lengths the labels determine least.

This module estimates that part by a bootstrap over the labelled frames: the skeleton is
learned again on ``K`` resamples (frames drawn with replacement, as many as there are), each
with the same pipeline as the main fit (:func:`recon.learn.learn_skeleton`). A recording is
then reconstructed with the main skeleton and with every member, and the ``K + 1``
reconstructions are pooled as an equally weighted mixture: joint, marker and angle means are
the members' mean, and each coordinate's variance is the mean of the members' posterior
variances plus the variance between the members' means (the law of total variance).

The latent state, its covariance and the learned noise of a pooled reconstruction stay those
of the main skeleton: a latent state belongs to one skeleton and is not averaged.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from lab.errors import LabError, NumericalError
from recon.camera import CameraSet
from recon.detection_stretches import DetectionStretches
from recon.learn import LearningOptions, Progress, learn_skeleton
from recon.projection import project
from recon.reconstruct import ReconstructionOptions, ReconstructionProgress, SegmentResult, iter_segment_groups
from recon.skeleton import Skeleton

log = logging.getLogger(__name__)

#: ``progress(member, members)`` before each member's fit (member counts from 1).
MemberProgress = Callable[[int, int], None]


@dataclass(frozen=True, eq=False)
class SkeletonEnsemble:
    """Skeletons learned on bootstrap resamples of the labelled frames.

    Attributes
    ----------
    group_lengths
        (K, G) mm: each member's length of every length group.
    marker_offsets
        (K, M, 3) mm: each member's marker offsets, in the frame of the bone ending at the
        marker's joint.
    frame_counts
        (K, F): how often each of the labels run's F frames was drawn for each member (frames
        without any label are never drawn; each row sums to the number of frames with labels).
    seed
        Seed of the resampling (``numpy.random.default_rng``).
    rmse_px
        (K,) each member's RMS reprojection error over the labels it was fitted to.
    """

    group_lengths: np.ndarray
    marker_offsets: np.ndarray
    frame_counts: np.ndarray
    seed: int
    rmse_px: np.ndarray

    @classmethod
    def create(cls, group_lengths: np.ndarray, marker_offsets: np.ndarray, frame_counts: np.ndarray,
               seed: int, rmse_px: np.ndarray) -> SkeletonEnsemble:
        """Check the shapes and values; raises ``ValueError`` naming the array at fault."""
        lengths = np.asarray(group_lengths, dtype=float)
        offsets = np.asarray(marker_offsets, dtype=float)
        counts = np.asarray(frame_counts, dtype=np.int64)
        rmse = np.asarray(rmse_px, dtype=float)
        if lengths.ndim != 2 or len(lengths) < 1:
            raise ValueError(f"group_lengths: expected (member, length_group) mm; got shape {lengths.shape}")
        k = len(lengths)
        if offsets.ndim != 3 or offsets.shape[0] != k or offsets.shape[2] != 3:
            raise ValueError(f"marker_offsets: expected ({k}, marker, 3) mm; got shape {offsets.shape}")
        sums = counts.sum(axis=1) if counts.ndim == 2 else np.zeros(0)
        if counts.ndim != 2 or counts.shape[0] != k or (counts < 0).any() or (sums != sums[0]).any() \
                or sums[0] < 1:
            raise ValueError(f"frame_counts: expected ({k}, frame) non-negative counts whose rows all sum to the "
                             f"number of labelled frames; got shape {counts.shape}")
        if rmse.shape != (k,):
            raise ValueError(f"rmse_px: expected ({k},) px; got shape {rmse.shape}")
        for key, data in (("group_lengths", lengths), ("marker_offsets", offsets)):
            if not np.isfinite(data).all():
                raise ValueError(f"{key}: expected finite mm values; found {int((~np.isfinite(data)).sum())} "
                                 "non-finite ones")
        return cls(lengths, offsets, counts, int(seed), rmse)

    @property
    def members(self) -> int:
        return len(self.group_lengths)


def bootstrap_frame_counts(n_frames: int, members: int, seed: int, usable: np.ndarray | None = None) -> np.ndarray:
    """(members, n_frames) int: how often each frame is drawn in each bootstrap resample.

    Each resample draws as many frames as there are usable ones (``usable``, (n_frames,) bool;
    default all), uniformly with replacement among them, so each row sums to that number and
    unusable frames are never drawn; the same seed gives the same resamples.
    """
    pool = np.arange(n_frames) if usable is None else np.flatnonzero(np.asarray(usable, dtype=bool))
    if len(pool) < 1 or members < 1:
        raise ValueError(f"need at least one usable frame and one member; got {len(pool)} of {n_frames} frames, "
                         f"{members} members")
    rng = np.random.default_rng(seed)
    return np.stack([np.bincount(pool[rng.integers(0, len(pool), len(pool))], minlength=n_frames)
                     for _ in range(members)])


def learn_skeleton_ensemble(skeleton: Skeleton, cameras: CameraSet, frames: np.ndarray, uv: np.ndarray, *,
                            members: int, seed: int = 0, species: str, weight_g: float,
                            options: LearningOptions = LearningOptions(), progress: Progress | None = None,
                            member_progress: MemberProgress | None = None) -> SkeletonEnsemble:
    """Learn the skeleton on ``members`` bootstrap resamples of the labelled frames.

    Parameters
    ----------
    skeleton, cameras, frames, uv, species, weight_g, options, progress
        As for :func:`recon.learn.learn_skeleton` (``uv`` (F, C, M, 2) px).
    members
        Number of resamples ``K`` (each costs one skeleton fit).
    seed
        Seed of the resampling.
    member_progress
        Called as ``member_progress(k, members)`` before member ``k`` (from 1).

    Returns
    -------
    SkeletonEnsemble
        Of the members whose fit succeeded (a failed one is logged and left out).

    Raises
    ------
    NumericalError
        If every member's fit failed (each one's reason in the message).
    """
    uv = np.asarray(uv, dtype=float)
    labelled = np.isfinite(uv[..., 0]).any(axis=(1, 2))
    if labelled.sum() == 1:
        log.warning("only one labelled frame: every bootstrap resample repeats it, the members equal the "
                    "skeleton learned from it and their spread says nothing about its uncertainty")
    counts = bootstrap_frame_counts(len(uv), members, seed, usable=labelled)
    lengths, offsets, rmse, kept, failures = [], [], [], [], []
    for k, row in enumerate(counts):
        if member_progress is not None:
            member_progress(k + 1, members)
        pick = np.repeat(np.arange(len(uv)), row)
        # a frame drawn twice is fitted as two frames with the same labels: positions, not frame numbers
        try:
            learned = learn_skeleton(skeleton, cameras, np.arange(len(pick)), uv[pick], species=species,
                                     weight_g=weight_g, options=options, progress=progress)
        except LabError as error:
            log.warning("ensemble member %d of %d failed and is left out: %s", k + 1, members, error)
            failures.append(f"member {k + 1}: {error}")
            continue
        log.info("ensemble member %d of %d: RMS %.3f px over %d labels", k + 1, members, learned.overall.rmse,
                 learned.overall.count)
        lengths.append(learned.group_lengths)
        offsets.append(learned.marker_offsets)
        rmse.append(learned.overall.rmse)
        kept.append(k)
    if not kept:
        raise NumericalError("every bootstrap skeleton failed: " + "; ".join(failures))
    return SkeletonEnsemble.create(np.stack(lengths), np.stack(offsets), counts[kept], seed, np.array(rmse))


def mixture_moments(means: np.ndarray, stds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of an equally weighted mixture.

    Parameters
    ----------
    means, stds
        (K, ...) each component's mean and standard deviation.

    Returns
    -------
    mean, std
        (...): ``mean(means)`` and ``sqrt(mean(stds**2) + var(means))`` (population variance).
    """
    means, stds = np.asarray(means, float), np.asarray(stds, float)
    mean = means.mean(axis=0)
    variance = (stds ** 2).mean(axis=0) + ((means - mean) ** 2).mean(axis=0)
    return mean, np.sqrt(variance)


def pool_segments(parts: list[SegmentResult], cameras: CameraSet) -> SegmentResult:
    """One segment from the same segment reconstructed with several skeletons (the main first).

    Members whose segment failed are left out (and logged); if the main skeleton's failed,
    the pooled segment is that failure, and a single part is returned as it is. The state, covariance, noise and EM traces are the
    main skeleton's; joints, markers and angles are the mixture of the members that
    succeeded (``skeletons`` says how many), and the markers' reprojection is that of the
    mixture's mean markers. The angles are pooled as Rodrigues vectors, component by
    component: sound for the small spreads between skeletons fitted to the same animal, not
    for members whose rotations straddle +-pi.
    """
    main = parts[0]
    if main.error is not None or len(parts) == 1:      # a failure, or one skeleton: nothing to pool
        return main
    good = [p for p in parts if p.error is None]
    if len(good) < len(parts):
        log.warning("frames %d-%d: %d of %d ensemble skeletons failed and are left out of the pooled "
                    "uncertainty", main.start, main.stop - 1, len(parts) - len(good), len(parts))
    joints, joint_std = mixture_moments(np.stack([p.joints for p in good]), np.stack([p.joint_std for p in good]))
    rotations, rotation_std = mixture_moments(np.stack([p.rotations for p in good]),
                                              np.stack([p.rotation_std for p in good]))
    markers = np.stack([p.markers for p in good]).mean(axis=0)
    reprojected = project(markers, cameras).transpose(0, 2, 1, 3)
    wall = float(sum(p.wall_time_s for p in parts))
    return dataclasses.replace(main, joints=joints, joint_std=joint_std, markers=markers, rotations=rotations,
                               rotation_std=rotation_std, reprojected_px=reprojected, wall_time_s=wall,
                               skeletons=len(good))


def iter_pooled_segments(skeleton: Skeleton, cameras: CameraSet, frames: np.ndarray,
                         detections: DetectionStretches, group_lengths: np.ndarray, marker_offsets: np.ndarray, *,
                         options: ReconstructionOptions = ReconstructionOptions(),
                         progress: ReconstructionProgress | None = None,
                         checked: bool = False) -> Iterator[SegmentResult]:
    """:func:`recon.reconstruct.iter_segments` with several skeletons, pooled segment by segment.

    Parameters
    ----------
    detections
        :class:`recon.detection_stretches.DetectionStretches` (``InMemoryDetections.create(uv,
        confidence)`` for arrays), read a segment at a time.
    group_lengths, marker_offsets
        (S, G) and (S, M, 3) mm: the main skeleton first, then the ensemble's members.
    Other parameters
        As for :func:`recon.reconstruct.iter_segment_groups` (``options.workers`` runs the
        segments and skeletons side by side in worker processes).

    Yields
    ------
    SegmentResult
        Pooled by :func:`pool_segments` (with ``S = 1`` exactly ``iter_segments``' own); only
        the segments of the jobs in flight are held at a time. A member that raises is logged
        and left out of the remaining segments; only the main skeleton's errors propagate.
    """
    for parts in iter_segment_groups(skeleton, cameras, frames, detections, group_lengths, marker_offsets,
                                     options=options, progress=progress, checked=checked):
        yield pool_segments(parts, cameras)
