"""3D pose reconstruction of a detections run: the ACM and the paper's ablations, one code path.

Variants (acm-model.md section 6):

``acm``
    Joint angle limits (erf-mapped latent state) + temporal model: the unscented RTS smoother
    with EM-learned noise (:mod:`recon.unscented`, :mod:`recon.em`); by default the reported
    posterior is one more smoothing pass with EM's noise that linearises the measurement
    about the unscented pass's posterior (:mod:`recon.posterior_linearisation`).
``temporal``
    The smoother with every joint limit relaxed to +-180 degrees.
``joint-angle``
    Limits, no temporal model: each frame fitted alone, starting from the previous frame
    (:func:`recon.posefit.fit_poses`).
``naive``
    Neither: the per-frame fit with limits relaxed to +-180 degrees.
``surface``
    No skeleton: every marker triangulated from its confident detections (linear DLT).

The floor: the temporal variants also keep the skeleton's floor markers (the feet) above the
arena's floor, ``z = 0`` (:mod:`recon.floor`): one pseudo-observation per floor marker and
frame, its penetration below the floor observed as 0 with a fixed variance. With one camera
seeing a foot, the depth along its ray is otherwise free within the joint limits and the
smoother can put the foot under the table (``ReconstructionOptions.floor_sd_mm``; None turns
it off, acm-model.md section 6 as written).

Recordings are processed in segments (``segment_frames`` each, overlapping by
``overlap_frames`` on both sides; each segment keeps the frames it owns, away from its
edges), so memory stays bounded and a segment that fails is reported without losing the
others. The temporal variants learn their noise per segment. Segments are independent, so
``workers > 1`` reconstructs several at a time in worker processes (:mod:`recon.segment_workers`).

Uncertainty: the per-joint and per-angle standard deviations of the smoothing posterior are
computed with the 2n cubature points of ``N(m^s_t, P^s_t)`` pushed through forward
kinematics (exact for the mean and covariance of a linear map, third-order accurate
otherwise); the per-frame variants have none (NaN). They are the posterior GIVEN the bone
lengths and marker offsets passed in; :mod:`recon.skeleton_ensemble` pools reconstructions
with bootstrap skeletons to add the skeleton's own uncertainty.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator
from contextlib import closing
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from lab.errors import InputDataError, LabError
from recon.camera import CameraSet
from recon.detection_stretches import DetectionStretches, InMemoryDetections, confident, count_confident
from recon.em import EMOptions, expectation_maximisation
from recon.floor import FLOOR_HEIGHT_MM, FLOOR_SD_MM, FloorConstraint
from recon.latent import PoseSpace
from recon.measurement import MarkerObservationModel
from recon.posefit import PoseFitOptions, fit_poses
from recon.posterior_linearisation import posterior_linearised_smooth
from recon.projection import project
from recon.skeleton import Skeleton
from recon.triangulation import triangulate
from recon.unscented import NoiseParameters, cubature_points, robust_cholesky, symmetrise

log = logging.getLogger(__name__)

Variant = Literal["acm", "temporal", "joint-angle", "naive", "surface"]
VARIANTS: tuple[str, ...] = ("acm", "temporal", "joint-angle", "naive", "surface")
TEMPORAL_VARIANTS = ("acm", "temporal")
FinalPass = Literal["linearised", "unscented"]
FINAL_PASSES: tuple[str, ...] = ("linearised", "unscented")
#: progress(stage, done, total)
ReconstructionProgress = Callable[[str, int, int], None]
F64 = torch.float64


@dataclass(frozen=True)
class ReconstructionOptions:
    """Settings of :func:`reconstruct`.

    Attributes
    ----------
    variant
        One of :data:`VARIANTS`.
    confidence_threshold
        Detections count when finite and more confident than this (0.9, the ACM's rule).
    em
        EM settings (stop rule, tolerances, iteration cap).
    initial_variance
        ``V0 = Q = R = initial_variance * I`` at the start of EM (1e-4, normalised units).
    segment_frames, overlap_frames
        Frames each segment owns, and the extra frames it is given on each side.
    chain_frames, chain_overlap
        Within a segment, the temporal variants may smooth several chains of
        ``chain_frames`` frames side by side in one batch (each given ``chain_overlap``
        extra frames on both sides, sharing Q and R, each with its own prior state); 0
        smooths the segment as one chain. Batching amortises the per-step cost.
    uncertainty_chunk
        Frames per batch when pushing sigma points through forward kinematics.
    workers
        Segments (and the skeletons of an ensemble) reconstructed side by side in this many
        worker processes (:mod:`recon.segment_workers`); 1 runs them one after another in
        this process. Results are the same up to round-off; each worker holds its own
        libraries and segment (about 1.5-2 GB for 5,000-frame segments); progress then
        reports the segments only. The workers are spawned: a script using them needs an
        ``if __name__ == "__main__":`` guard.
    final_pass
        The temporal variants' last smoothing pass with EM's parameters:
        ``"linearised"`` (default) linearises the measurement about the unscented pass's
        smoothed posterior (:mod:`recon.posterior_linearisation`), which removes the
        unscented update's bias where the prediction is wide; ``"unscented"`` reports the
        unscented pass itself (acm-model.md section 6 as written).
    floor_sd_mm, floor_height_mm
        The temporal variants keep the skeleton's floor markers (the feet) above the floor
        ``z = floor_height_mm`` (arena frame, mm) with one pseudo-observation per floor
        marker and frame, ``min(0, z - floor_height_mm) / floor_sd_mm`` observed as 0 with
        unit variance (:mod:`recon.floor`; not learned by EM, left out of the stopping rule's
        parameter change; the recorded log-likelihood includes them). A frame without
        detections is then a pure prediction unless its prediction reaches below the floor.
        None: no floor (acm-model.md section 6 as written; also when the skeleton names no
        floor markers).
    """

    variant: Variant = "acm"
    confidence_threshold: float = 0.9
    em: EMOptions = field(default_factory=EMOptions)
    initial_variance: float = 1e-4
    segment_frames: int = 5000
    overlap_frames: int = 100
    chain_frames: int = 0
    chain_overlap: int = 30
    uncertainty_chunk: int = 250
    final_pass: FinalPass = "linearised"
    workers: int = 1
    floor_sd_mm: float | None = FLOOR_SD_MM
    floor_height_mm: float = FLOOR_HEIGHT_MM

    def __post_init__(self) -> None:
        if self.final_pass not in FINAL_PASSES:
            raise ValueError(f"final_pass must be one of {', '.join(FINAL_PASSES)}; got {self.final_pass!r}")
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {', '.join(VARIANTS)}; got {self.variant!r}")
        if self.segment_frames < 2 or self.overlap_frames < 0:
            raise ValueError("segment_frames must be >= 2 and overlap_frames >= 0")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1; got {self.workers!r}")
        if self.floor_sd_mm is not None and not (math.isfinite(self.floor_sd_mm) and self.floor_sd_mm > 0):
            raise ValueError(f"floor_sd_mm must be a positive number of mm or None; got {self.floor_sd_mm!r}")
        if not math.isfinite(self.floor_height_mm):
            raise ValueError(f"floor_height_mm must be finite; got {self.floor_height_mm!r}")


@dataclass(frozen=True, eq=False)
class SegmentResult:
    """The reconstruction of the frames one segment owns (``k = stop - start`` frames).

    Attributes
    ----------
    start, stop
        Frame positions (into the input arrays) this segment owns.
    state_mean, state_covariance
        (k, n) and (k, n, n) smoothed latent state (normalised units); NaN for the
        per-frame variants' covariance and for the surface model.
    joints, joint_std
        (k, J, 3) mm, arena frame: forward kinematics of the state mean, and the posterior
        standard deviation of each coordinate (NaN where not available). The posterior is
        the one GIVEN the bone lengths and marker offsets passed in: the skeleton's own error
        is not in it (``benchmarks/RESULTS.md`` measures what that leaves out).
    markers
        (k, M, 3) mm.
    rotations, rotation_std
        (k, B, 3) rad: the Rodrigues joint angles of the mean and their standard deviation.
    reprojected_px
        (k, C, M, 2) px, the markers projected into each camera.
    noise
        The EM-learned parameters (temporal variants), else None: Q and R (d = 2 C M
        entries, (camera, marker, xy) order) of the segment, mu0 and V0 of its first chain.
    observed_dimensions
        (d,) bool: which observation entries were ever observed in the segment (R's entries
        for the others keep their initial value).
    log_likelihood, parameter_change
        EM traces (empty for the per-frame variants).
    iterations, converged
        EM's.
    wall_time_s
        Time of this segment.
    error
        None, or why this segment failed (its arrays are then NaN).
    skeletons
        How many skeletons the joints, markers, angles and SDs pool
        (:mod:`recon.skeleton_ensemble`; 1: the skeleton passed in alone).
    """

    start: int
    stop: int
    state_mean: np.ndarray
    state_covariance: np.ndarray
    joints: np.ndarray
    joint_std: np.ndarray
    markers: np.ndarray
    rotations: np.ndarray
    rotation_std: np.ndarray
    reprojected_px: np.ndarray
    noise: NoiseParameters | None
    observed_dimensions: np.ndarray
    log_likelihood: np.ndarray
    parameter_change: np.ndarray
    iterations: int
    converged: bool
    wall_time_s: float
    error: str | None = None
    skeletons: int = 1


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """A whole reconstruction held in memory (:func:`reconstruct`); arrays as in
    :class:`SegmentResult`, over all ``T`` frames.

    Attributes
    ----------
    variant
        The variant used.
    frames
        (T,) frame indices.
    segments
        The per-segment results (their arrays are the slices of the arrays here).
    """

    variant: str
    frames: np.ndarray
    state_mean: np.ndarray
    state_covariance: np.ndarray
    joints: np.ndarray
    joint_std: np.ndarray
    markers: np.ndarray
    rotations: np.ndarray
    rotation_std: np.ndarray
    reprojected_px: np.ndarray
    segments: tuple[SegmentResult, ...]

    @property
    def wall_time_s(self) -> float:
        return float(sum(s.wall_time_s for s in self.segments))


def variant_limits(skeleton: Skeleton, variant: str) -> np.ndarray:
    """(B, 3, 2) rad: the skeleton's limits, or every bounded one relaxed to +-pi."""
    limits = np.array(skeleton.limits, dtype=float)
    if variant in ("temporal", "naive"):
        bounded = np.isfinite(limits[..., 0]) & np.isfinite(limits[..., 1])
        limits[bounded] = [-math.pi, math.pi]
    return limits


def plan_segments(n_frames: int, segment_frames: int, overlap_frames: int) -> list[tuple[int, int, int, int]]:
    """Segments as (owned start, owned stop, processed start, processed stop) positions."""
    plan = []
    for start in range(0, n_frames, segment_frames):
        stop = min(n_frames, start + segment_frames)
        if plan and stop - start < max(2, segment_frames // 4):      # a short tail joins the last one
            s0, _, p0, _ = plan.pop()
            plan.append((s0, stop, p0, stop))
            continue
        plan.append((start, stop, max(0, start - overlap_frames), min(n_frames, stop + overlap_frames)))
    return plan


def _check_inputs(skeleton: Skeleton, cameras: CameraSet, frames: np.ndarray, detections: DetectionStretches
                  ) -> None:
    shape = (len(frames), len(cameras), skeleton.n_markers)
    if tuple(detections.shape) != shape:
        raise InputDataError(f"detections: expected uv {shape + (2,)} and confidence {shape} (frame, camera, "
                             f"marker); got (frame, camera, marker) = {tuple(detections.shape)}")
    if len(cameras) < 2:
        raise InputDataError(f"detections: reconstruction needs at least two cameras; got {len(cameras)}")
    if len(frames) < 2:
        raise InputDataError(f"detections: reconstruction needs at least two frames; got {len(frames)}")


def _sigma_point_statistics(model: MarkerObservationModel, mean: torch.Tensor, covariance: torch.Tensor,
                            chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame standard deviations of joint coordinates and of rotations, by the cubature rule."""
    k = mean.shape[0]
    joint_std = np.empty((k, model.space.skeleton.n_joints, 3))
    rotation_std = np.empty((k, model.space.skeleton.n_bones, 3))
    compiled = model.compiled()
    with torch.no_grad():
        for a in range(0, k, chunk):
            b = min(k, a + chunk)
            factor, _ = robust_cholesky(symmetrise(covariance[a:b]), "posterior sigma points")
            points = cubature_points(mean[a:b], factor)                 # (c, 2n, n)
            if compiled is not None:
                joint_std[a:b], rotation_std[a:b] = compiled.joint_and_rotation_spread(points)
                continue
            geometry, _ = model.geometry(points)
            _, rotations = model.space.to_pose(points)
            joint_std[a:b] = geometry.joints.std(dim=1, correction=0).numpy()
            rotation_std[a:b] = rotations.std(dim=1, correction=0).numpy()
    return joint_std, rotation_std


def _nan_segment(skeleton: Skeleton, n_cameras: int, n_state: int, start: int, stop: int, d: int,
                 wall: float, error: str) -> SegmentResult:
    k = stop - start
    nan = np.full
    return SegmentResult(start, stop, nan((k, n_state), np.nan), nan((k, n_state, n_state), np.nan),
                         nan((k, skeleton.n_joints, 3), np.nan), nan((k, skeleton.n_joints, 3), np.nan),
                         nan((k, skeleton.n_markers, 3), np.nan), nan((k, skeleton.n_bones, 3), np.nan),
                         nan((k, skeleton.n_bones, 3), np.nan), nan((k, n_cameras, skeleton.n_markers, 2), np.nan),
                         None, np.zeros(d, dtype=bool), np.zeros(0), np.zeros(0), 0, False, wall, error)


class _SegmentProblem:
    """The data of one segment and the model of the variant."""

    def __init__(self, skeleton: Skeleton, cameras: CameraSet, uv: np.ndarray, valid: np.ndarray,
                 group_lengths: np.ndarray, marker_offsets: np.ndarray, variant: str,
                 floor: FloorConstraint | None = None) -> None:
        self.skeleton, self.cameras, self.variant = skeleton, cameras, variant
        self.limits = variant_limits(skeleton, variant)
        self.space = PoseSpace.create(skeleton, self.limits)
        self.model = MarkerObservationModel.create(self.space, cameras, group_lengths, marker_offsets, floor)
        self.uv, self.valid = uv, valid
        self.group_lengths, self.marker_offsets = group_lengths, marker_offsets

    def per_frame_fit(self):
        confidence = self.valid.astype(float)          # validity already decided by the threshold
        return fit_poses(self.skeleton, self.cameras, np.arange(len(self.uv)), self.uv, confidence,
                         self.group_lengths, self.marker_offsets,
                         options=PoseFitOptions(confidence_threshold=0.5), limits=self.limits)


def _finish(problem: _SegmentProblem, owned: slice, mean: torch.Tensor, covariance: torch.Tensor | None,
            options: ReconstructionOptions) -> dict[str, np.ndarray]:
    model = problem.model
    m = mean[owned]
    with torch.no_grad():
        geometry, markers = model.geometry(m)
        _, rotations = model.space.to_pose(m)
    markers_np = markers.numpy()
    out = {"state_mean": m.numpy(), "joints": geometry.joints.numpy(), "markers": markers_np,
           "rotations": rotations.numpy(),
           "reprojected_px": project(markers_np, problem.cameras).transpose(0, 2, 1, 3)}
    if covariance is None:
        k, n = m.shape
        out["state_covariance"] = np.full((k, n, n), np.nan)
        out["joint_std"] = np.full(out["joints"].shape, np.nan)
        out["rotation_std"] = np.full(out["rotations"].shape, np.nan)
    else:
        c = covariance[owned]
        out["state_covariance"] = c.numpy()
        out["joint_std"], out["rotation_std"] = _sigma_point_statistics(model, m, c, options.uncertainty_chunk)
    return out


def _initial_state(problem: _SegmentProblem, frames: slice) -> torch.Tensor:
    """(n,) latent state of the per-frame fit of the first well-observed frame in ``frames``."""
    counts = problem.valid[frames].sum(axis=(1, 2))
    enough = counts >= PoseFitOptions().min_observations
    first = (frames.start or 0) + (int(np.argmax(enough)) if enough.any() else int(np.argmax(counts)))
    fit = fit_poses(problem.skeleton, problem.cameras, np.arange(1), problem.uv[first:first + 1],
                    problem.valid[first:first + 1].astype(float), problem.group_lengths, problem.marker_offsets,
                    options=PoseFitOptions(confidence_threshold=0.5, max_iterations=50), limits=problem.limits)
    return problem.space.from_pose(torch.tensor(fit.root_position[0]), torch.tensor(fit.rotations[0]))


def plan_chains(n_frames: int, chain_frames: int, overlap: int) -> list[tuple[int, int, int, int]]:
    """Chains of one segment as (owned start, owned stop, processed start, processed stop)."""
    if chain_frames <= 0 or n_frames <= chain_frames + overlap:
        return [(0, n_frames, 0, n_frames)]
    return plan_segments(n_frames, chain_frames, overlap)


def _temporal_segment(problem: _SegmentProblem, owned: slice, options: ReconstructionOptions,
                      progress: ReconstructionProgress | None) -> dict:
    model = problem.model
    T = len(problem.uv)
    y_frames = model.normalise(problem.uv).reshape(T, -1)
    observed_frames = torch.as_tensor(np.repeat(problem.valid[..., None], 2, axis=-1).reshape(T, -1))
    keep = observed_frames.any(0)
    if not bool(keep.any()):
        raise InputDataError("no confident detection in these frames")
    keep_index = model.in_native_order(torch.nonzero(keep)[:, 0])     # the projection's own layout
    y_frames, observed_frames = y_frames[:, keep_index], observed_frames[:, keep_index]
    d = len(keep_index)
    # the floor's pseudo-observations (0, unit variance, not learned) after the detections
    n_floor = model.n_floor
    y_frames = torch.cat([y_frames, torch.zeros(T, n_floor, dtype=F64)], 1)
    observed_frames = torch.cat([observed_frames, torch.ones(T, n_floor, dtype=torch.bool)], 1)
    width = d + n_floor
    fixed = torch.arange(width) >= d

    measure = model.selected(torch.cat([keep_index, model.floor_entries]))

    # chains smoothed side by side (shared Q and R, each its own prior), padded to one length
    chains = plan_chains(T, options.chain_frames, options.chain_overlap)
    length = max(p1 - p0 for _, _, p0, p1 in chains)
    K = len(chains)
    y = torch.full((K, length, width), float("nan"), dtype=F64)
    observed = torch.zeros((K, length, width), dtype=torch.bool)
    real = torch.zeros((K, length), dtype=torch.bool)
    for k, (_, _, p0, p1) in enumerate(chains):
        y[k, :p1 - p0], observed[k, :p1 - p0], real[k, :p1 - p0] = y_frames[p0:p1], observed_frames[p0:p1], True
    mu0 = torch.stack([_initial_state(problem, slice(p0, p1)) for _, _, p0, p1 in chains])
    initial = NoiseParameters.isotropic(mu0, width, options.initial_variance)
    initial = NoiseParameters.create(initial.initial_mean, initial.initial_covariance,
                                     initial.transition_covariance,
                                     torch.where(fixed, 1.0, initial.observation_variance))

    def em_progress(iteration: int, ll: float, change: float) -> None:
        if progress is not None:
            progress("EM", iteration, options.em.max_iterations)

    with torch.no_grad():
        result = expectation_maximisation(measure, y, observed, initial, options.em, em_progress, real, fixed)
        smoothed = result.smoothed
        if options.final_pass == "linearised":
            if progress is not None:
                progress("final pass", 0, 1)
            smoothed = posterior_linearised_smooth(measure, y, observed, result.parameters, smoothed)
    n = model.n_state
    mean = torch.empty(T, n, dtype=F64)
    covariance = torch.empty(T, n, n, dtype=F64)
    for k, (s0, s1, p0, _) in enumerate(chains):
        mean[s0:s1] = smoothed.mean[k, 1 + s0 - p0:1 + s1 - p0]
        covariance[s0:s1] = smoothed.covariance[k, 1 + s0 - p0:1 + s1 - p0]
    out = _finish(problem, owned, mean, covariance, options)
    full_r = torch.full((model.n_observations,), options.initial_variance, dtype=F64)
    full_r[keep_index] = result.parameters.observation_variance[:d]
    noise = NoiseParameters.create(result.parameters.initial_mean[0], result.parameters.initial_covariance[0],
                                   result.parameters.transition_covariance, full_r)
    out.update(noise=noise, observed_dimensions=keep.numpy(), log_likelihood=result.log_likelihood,
               parameter_change=result.parameter_change, iterations=result.iterations,
               converged=result.converged)
    return out


def _per_frame_segment(problem: _SegmentProblem, owned: slice, options: ReconstructionOptions) -> dict:
    track = problem.per_frame_fit()
    # the state of each fitted pose; a component exactly on its limit maps to a large finite value
    z = problem.space.from_pose(torch.tensor(track.root_position), torch.tensor(track.rotations), clamp=1.0 - 1e-12)
    out = _finish(problem, owned, z, None, options)
    # keep the fitted pose itself (from_pose's erfinv saturates exactly at a limit)
    out["joints"] = track.joints[owned]
    out["markers"] = track.markers[owned]
    out["rotations"] = track.rotations[owned]
    out["reprojected_px"] = project(track.markers[owned], problem.cameras).transpose(0, 2, 1, 3)
    return out


def _surface_segment(problem: _SegmentProblem, owned: slice) -> dict:
    uv = np.where(problem.valid[..., None], problem.uv, np.nan)[owned]          # (k, C, M, 2)
    markers = triangulate(uv.transpose(0, 2, 1, 3), problem.cameras)            # (k, M, 3)
    k = markers.shape[0]
    sk = problem.skeleton
    n = problem.space.n_state
    return {"state_mean": np.full((k, n), np.nan), "state_covariance": np.full((k, n, n), np.nan),
            "joints": np.full((k, sk.n_joints, 3), np.nan), "joint_std": np.full((k, sk.n_joints, 3), np.nan),
            "markers": markers, "rotations": np.full((k, sk.n_bones, 3), np.nan),
            "rotation_std": np.full((k, sk.n_bones, 3), np.nan),
            "reprojected_px": project(markers, problem.cameras).transpose(0, 2, 1, 3)}


@dataclass(frozen=True, eq=False)
class SegmentJob:
    """One segment of a recording with one skeleton: everything :func:`reconstruct_segment`
    needs (picklable, so that a worker process can run it).

    Attributes
    ----------
    skeleton, cameras, options
        As for :func:`reconstruct`.
    uv, valid
        (p, C, M, 2) px and (p, C, M) bool: the frames the segment processes (its own and
        its overlaps), ``valid`` the confident detections.
    group_lengths, marker_offsets
        (G,) and (M, 3) mm: the skeleton's.
    start, stop, processed_start
        Positions into the whole recording: the frames the segment owns, and where its
        processed frames begin.
    label
        The segment's frames as a user reads them (for error messages).
    index
        The segment's position in the plan of the recording.
    member
        Which skeleton of an ensemble (0: the main one).
    """

    skeleton: Skeleton
    cameras: CameraSet
    options: ReconstructionOptions
    uv: np.ndarray
    valid: np.ndarray
    group_lengths: np.ndarray
    marker_offsets: np.ndarray
    start: int
    stop: int
    processed_start: int
    label: str
    index: int = 0
    member: int = 0


def reconstruct_segment(job: SegmentJob, progress: ReconstructionProgress | None = None) -> SegmentResult:
    """Reconstruct one segment with one skeleton.

    Parameters
    ----------
    job
        The segment, its data and the skeleton.
    progress
        Called as ``progress(stage, done, total)`` for EM's iterations and the final pass.

    Returns
    -------
    SegmentResult
        The frames the segment owns; after a numerical failure, or without a confident
        detection in the segment, NaN arrays with ``error`` saying why (other exceptions
        propagate).
    """
    began = time.perf_counter()
    options = job.options
    owned = slice(job.start - job.processed_start, job.stop - job.processed_start)
    d = 2 * len(job.cameras) * job.skeleton.n_markers
    try:
        floor = None
        if options.variant in TEMPORAL_VARIANTS and options.floor_sd_mm is not None:
            floor = FloorConstraint.create(job.skeleton, options.floor_height_mm, options.floor_sd_mm)
        problem = _SegmentProblem(job.skeleton, job.cameras, job.uv, job.valid, job.group_lengths,
                                  job.marker_offsets, options.variant, floor)
        if options.variant in TEMPORAL_VARIANTS:
            parts = _temporal_segment(problem, owned, options, progress)
        elif options.variant == "surface":
            parts = _surface_segment(problem, owned)
        else:
            parts = _per_frame_segment(problem, owned, options)
    except (LabError, torch.linalg.LinAlgError) as error:
        n_state = PoseSpace.create(job.skeleton).n_state
        return _nan_segment(job.skeleton, len(job.cameras), n_state, job.start, job.stop, d,
                            time.perf_counter() - began, f"frames {job.label}: {error}")
    defaults = {"noise": None, "observed_dimensions": np.zeros(d, dtype=bool), "log_likelihood": np.zeros(0),
                "parameter_change": np.zeros(0), "iterations": 0, "converged": False}
    defaults.update(parts)
    return SegmentResult(start=job.start, stop=job.stop, wall_time_s=time.perf_counter() - began, **defaults)


def iter_segment_groups(skeleton: Skeleton, cameras: CameraSet, frames: np.ndarray,
                        detections: DetectionStretches, group_lengths: np.ndarray, marker_offsets: np.ndarray, *,
                        options: ReconstructionOptions = ReconstructionOptions(),
                        progress: ReconstructionProgress | None = None,
                        checked: bool = False) -> Iterator[list[SegmentResult]]:
    """Reconstruct segment by segment with one or more skeletons (bounded memory).

    Parameters
    ----------
    detections
        (T, C, M) detections of ``frames``, read a segment at a time (and once beforehand, a
        stretch at a time, to check that some are confident): :class:`InMemoryDetections`
        for arrays, or a reader of a file (:mod:`recon.detection_stretches`).
    group_lengths, marker_offsets
        (S, G) and (S, M, 3) mm: S >= 1 skeletons, the main one first.
    checked
        True when the caller has already found a confident detection (skips that scan).
    Other parameters
        As for :func:`reconstruct`. With ``options.workers > 1`` the (segment, skeleton)
        jobs run in worker processes (:mod:`recon.segment_workers`) and ``progress`` sees the
        ``"segment"`` stage only; otherwise it sees the main skeleton's stages as they are and
        the others' as ``"skeleton s of S: <stage>"``.

    Yields
    ------
    list of SegmentResult
        Per segment in order, one result per skeleton still in use. A segment that fails
        (numerically, or without confident detections) is a NaN result with its ``error``
        set; the other segments are unaffected. An exception of another skeleton than the
        main one is logged and that skeleton left out from there on; the main one's propagate.
    """
    frames = np.asarray(frames)
    lengths, offsets = np.asarray(group_lengths, float), np.asarray(marker_offsets, float)
    if lengths.ndim != 2 or offsets.ndim != 3 or len(lengths) != len(offsets) or len(lengths) < 1:
        raise ValueError(f"expected (S, G) group lengths and (S, M, 3) marker offsets for S >= 1 skeletons; got "
                         f"shapes {lengths.shape} and {offsets.shape}")
    _check_inputs(skeleton, cameras, frames, detections)
    if not checked and count_confident(detections, options.confidence_threshold)[1] == 0:
        raise InputDataError(f"detections: no detection is finite and more confident than "
                             f"{options.confidence_threshold:g} in the {len(frames)} frames asked for")
    plan = plan_segments(len(frames), options.segment_frames, options.overlap_frames)
    count = len(lengths)
    in_use = list(range(count))
    workers = min(options.workers, len(plan) * count)

    def jobs() -> Iterator[SegmentJob]:
        for index, (start, stop, p0, p1) in enumerate(plan):
            uv, confidence = detections.read(p0, p1)       # once per segment, for every skeleton
            uv = np.asarray(uv, dtype=float)
            valid = confident(uv, confidence, options.confidence_threshold)
            for s in range(count):
                if s not in in_use:             # left out after an exception
                    continue
                yield SegmentJob(skeleton, cameras, options, uv, valid, lengths[s], offsets[s],
                                 start, stop, p0, f"{frames[start]}-{frames[stop - 1]}", index, s)

    def reporter(s: int) -> ReconstructionProgress | None:
        if progress is None or s == 0:
            return progress

        def member(stage: str, done: int, total: int) -> None:
            progress(f"skeleton {s + 1} of {count}: {stage}", done, total)
        return member

    def results() -> Iterator[tuple[SegmentJob, Callable[[], SegmentResult]]]:
        if workers < 2:                        # computed when the caller asks for the result
            for job in jobs():
                yield job, lambda job=job: reconstruct_segment(job, reporter(job.member))
        else:
            from recon.segment_workers import ordered_map

            with closing(ordered_map(reconstruct_segment, jobs(), workers)) as done:
                for job, future in done:
                    yield job, future.result

    if progress is not None:
        progress("segment", 0, len(plan))
    group: list[SegmentResult] = []
    current = 0
    with closing(results()) as stream:         # ends the workers if the caller stops early
        for job, result in stream:
            if job.member not in in_use:       # left out after this job was submitted
                continue
            if job.index != current:
                yield group                    # the previous segment, before this one is computed
                group, current = [], job.index
                if progress is not None:
                    progress("segment", job.index, len(plan))
            try:
                segment = result()
            except Exception as error:
                if job.member == 0:
                    raise
                log.warning("ensemble skeleton %d of %d failed at frames %s and is left out from here on: %s",
                            job.member + 1, count, job.label, error)
                in_use.remove(job.member)
                continue
            if segment.error and job.member == 0:
                log.error("segment %d of %d failed: %s", job.index + 1, len(plan), segment.error)
            group.append(segment)
    if group:
        yield group
    if progress is not None:
        progress("segment", len(plan), len(plan))


def iter_segments(skeleton: Skeleton, cameras: CameraSet, frames: np.ndarray, uv: np.ndarray,
                  confidence: np.ndarray, group_lengths: np.ndarray, marker_offsets: np.ndarray, *,
                  options: ReconstructionOptions = ReconstructionOptions(),
                  progress: ReconstructionProgress | None = None) -> Iterator[SegmentResult]:
    """Reconstruct segment by segment (bounded memory); see :func:`reconstruct`.

    A segment that fails (a numerical failure, or no confident detection in it) is yielded
    with NaN arrays and its ``error`` set; the others are unaffected.
    """
    detections = InMemoryDetections.create(uv, confidence)
    for group in iter_segment_groups(skeleton, cameras, frames, detections, np.asarray(group_lengths)[None],
                                     np.asarray(marker_offsets)[None], options=options, progress=progress):
        yield group[0]


def reconstruct(skeleton: Skeleton, cameras: CameraSet, frames: np.ndarray, uv: np.ndarray,
                confidence: np.ndarray, group_lengths: np.ndarray, marker_offsets: np.ndarray, *,
                options: ReconstructionOptions = ReconstructionOptions(),
                progress: ReconstructionProgress | None = None) -> Reconstruction:
    """Reconstruct the 3D pose of every frame of a detections run, in memory.

    Parameters
    ----------
    skeleton, cameras
        The skeleton definition and the calibrated rig (camera axis of ``uv`` follows it).
    frames
        (T,) frame indices (consecutive frames, or every k-th for a coarser time step).
    uv, confidence
        (T, C, M, 2) px and (T, C, M) detections, markers in the skeleton's order.
    group_lengths, marker_offsets
        (G,) and (M, 3) mm: the learned animal (:mod:`recon.learn`).
    options
        See :class:`ReconstructionOptions`.
    progress
        Called as ``progress(stage, done, total)``.

    Returns
    -------
    Reconstruction
    """
    segments = list(iter_segments(skeleton, cameras, frames, uv, confidence, group_lengths, marker_offsets,
                                  options=options, progress=progress))
    fields = ("state_mean", "state_covariance", "joints", "joint_std", "markers", "rotations", "rotation_std",
              "reprojected_px")
    arrays = {f: np.concatenate([getattr(s, f) for s in segments], 0) for f in fields}
    return Reconstruction(variant=options.variant, frames=np.asarray(frames), segments=tuple(segments), **arrays)

