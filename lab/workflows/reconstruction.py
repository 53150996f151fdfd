"""Reconstruct the 3D skeleton of a detections run: ``lab reconstruct``.

Reads a detections run, a learned skeleton run and a calibration run, maps the detections
onto the calibration's cameras and the skeleton's markers by NAME (aliases included), runs
:func:`recon.reconstruct.iter_segments` over the frames asked for (pooled over the skeleton run's
bootstrap ensemble when it has one: :mod:`recon.skeleton_ensemble`) and stores each segment as
soon as it is done into ``/reconstruction/<name>`` (layout: :mod:`recon.reconstruction_io`),
inside one provenance step. The detections are read a stretch of frames at a time (once to check
them all before any work, then a segment at a time), so memory does not grow with the length
of the recording beyond the frame indices and 4 bytes per confident detection for the summary.
The run's layout (shapes, names, dims and units) is checked whole; its values only in the frames
asked for.

Everything a user can get wrong (missing runs, too few cameras, markers the skeleton does
not know, frame ranges outside the run, no confident detection, a damaged calibration or
skeleton, an existing run) is refused before any work and before anything is written.

Failed segments: a segment whose reconstruction fails (a numerical failure, or no
confident detection in it) is recorded in the run with NaN arrays and its error message,
the other segments are stored normally, the run is committed and the step logged (its
parameters list ``failed_segments``), and then :class:`PartialReconstructionError` (a
:class:`~lab.errors.NumericalError`, exit code 8) names the failed frame ranges. When every
segment fails, nothing is written (an existing run replaced with ``overwrite`` survives) and
a :class:`~lab.errors.NumericalError` lists each segment's error.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lab.errors import InputDataError, MissingDataError, NumericalError, RunExistsError
from lab.session import Session, check_run_name
from lab.workflows.alignment import DetectionAlignment, plan_detection_alignment

if TYPE_CHECKING:  # the stages import torch; the CLI imports this module lazily anyway
    from recon.camera import CameraSet
    from recon.reconstruct import ReconstructionOptions, ReconstructionProgress
    from recon.skeleton import Skeleton
    from recon.skeleton_ensemble import SkeletonEnsemble

log = logging.getLogger(__name__)

#: ``method`` attribute of the run, per variant.
METHODS: dict[str, str] = {
    "acm": "ACM: joint angle limits and temporal model (unscented RTS smoother, noise learned by EM; "
           "the final pass is in final_pass)",
    "temporal": "temporal model without joint angle limits (unscented RTS smoother, noise learned by EM; "
                "the final pass is in final_pass)",
    "joint-angle": "joint angle model (per-frame fit)",
    "naive": "naive skeleton model (per-frame fit without joint angle limits)",
    "surface": "surface model (every marker triangulated from its confident detections, linear DLT)",
}
#: ``uncertainty`` attribute of the run: the temporal variants' and the others'.
UNCERTAINTY = ("cubature sigma points of the smoothing posterior through forward kinematics, given the "
               "skeleton run (its own error is not included)")
#: ``uncertainty`` attribute when the skeleton run's bootstrap ensemble is pooled in (``{members}``: S).
POOLED_UNCERTAINTY = ("mixture of {members} reconstructions, with the skeleton run's skeleton and its bootstrap "
                      "ensemble: per-coordinate variance = mean of the members' posterior variances (cubature "
                      "sigma points through forward kinematics) + variance between the members' means; joints, "
                      "markers and angles are the members' mean, the state and the noise the main skeleton's")
NO_UNCERTAINTY = "none (NaN): per-frame variants have no posterior"
#: the value of an EM or final-pass attribute in a per-frame run
PER_FRAME_NONE = "none (per-frame variant)"
#: ``final_pass`` attribute of a temporal run.
FINAL_PASSES_DESCRIBED: dict[str, str] = {
    "linearised": ("linearised: one more filter and RTS smoother with EM's noise, the measurement linearised by "
                   "statistical linear regression about the unscented pass's smoothed posterior"),
    "unscented": "unscented: the unscented filter and RTS smoother with EM's noise",
}


@dataclass(frozen=True)
class SegmentSummary:
    """What one segment did.

    Attributes
    ----------
    start_frame, stop_frame
        The frames it owns, ``start_frame <= frame < stop_frame``.
    iterations, converged
        EM's (0 and False for the per-frame variants).
    wall_time_s
        Its time.
    error
        None, or why it failed.
    skeletons
        Skeletons pooled into its joints and SDs (fewer than asked when some failed).
    """

    start_frame: int
    stop_frame: int
    iterations: int
    converged: bool
    wall_time_s: float
    error: str | None
    skeletons: int = 1


@dataclass(frozen=True, eq=False)
class ReconstructionOutcome:
    """The result of :func:`reconstruct_session` (the arrays are in the session).

    Attributes
    ----------
    run
        The run written, ``/reconstruction/<name>``.
    variant, method
        What was run.
    frames
        (T,) the frame indices reconstructed.
    step
        Every ``step``-th frame was used.
    segments
        One summary per segment.
    wall_time_s
        Time of the whole reconstruction, writing included.
    reprojection_px
        (median, p95) px of the distance between the reprojected markers and the confident
        detections used (NaN when none was reconstructed).
    detections_used
        Number of confident detections the reconstruction used.
    cameras
        The cameras used (the calibration's that the detections have).
    missing_markers
        Markers of the skeleton the detections do not have (reconstructed from the model alone).
    skeleton_members
        Skeletons asked to be pooled: 1, or 1 + the skeleton run's ensemble members (each
        segment's ``skeletons`` says how many were).
    """

    run: str
    variant: str
    method: str
    frames: np.ndarray
    step: int
    segments: tuple[SegmentSummary, ...]
    wall_time_s: float
    reprojection_px: tuple[float, float]
    detections_used: int
    cameras: tuple[str, ...]
    missing_markers: tuple[str, ...] = field(default=())
    skeleton_members: int = 1

    @property
    def failed(self) -> tuple[SegmentSummary, ...]:
        """The segments that failed."""
        return tuple(s for s in self.segments if s.error)

    @property
    def iterations(self) -> int:
        """EM iterations of all segments together."""
        return int(sum(s.iterations for s in self.segments))


class PartialReconstructionError(NumericalError):
    """Some segments failed; the others were stored. ``outcome`` describes what was written."""

    def __init__(self, message: str, outcome: ReconstructionOutcome) -> None:
        super().__init__(message)
        self.outcome = outcome


class _StoredDetections:
    """The frames at ``positions`` of a detections run, read from the session a stretch at a time and
    aligned (:class:`recon.detection_stretches.DetectionStretches`).

    ``positions`` are evenly spaced rows of the run (a range, every ``step``-th: see
    :func:`_frame_positions`), so each read is one strided slice; ``frames`` are the frame indices
    they held when checked, compared again at every read (the run may not change in between).
    """

    def __init__(self, session: Session, run: str, positions: np.ndarray, frames: np.ndarray,
                 alignment: DetectionAlignment) -> None:
        steps = np.unique(np.diff(positions))
        if len(steps) > 1:
            raise ValueError(f"positions must be evenly spaced; got steps {steps[:5]}")
        self._step = int(steps[0]) if len(steps) else 1
        self._session, self._run, self._alignment = session, run, alignment
        self._positions, self._frames = positions, frames

    @property
    def shape(self) -> tuple[int, int, int]:
        """(T, C, M)."""
        return len(self._positions), len(self._alignment.camera_columns), self._alignment.n_markers

    def read(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """(k, C, M, 2) px and (k, C, M) of positions ``start <= t < stop``."""
        from detect.session_io import read_detection_rows

        rows = self._positions[start:stop]
        if not len(rows):
            c, m = self.shape[1:]
            return np.zeros((0, c, m, 2)), np.zeros((0, c, m))
        stretch = read_detection_rows(self._session, self._run, int(rows[0]), int(rows[-1]) + 1, self._step)
        if not np.array_equal(stretch.frames, self._frames[start:stop]):
            raise InputDataError(f"{self._session.path}:/detection/{self._run}: frame: the run changed while it was "
                                 f"being reconstructed (frames {self._frames[start]} to {self._frames[stop - 1]})")
        return self._alignment.apply(stretch.uv, stretch.confidence)


@dataclass(frozen=True, eq=False)
class _Inputs:
    """The checked inputs of a reconstruction; the detections stay in the file (``positions``
    along the run's frame axis), read a segment at a time through ``alignment``."""

    skeleton: Skeleton
    cameras: CameraSet
    frames: np.ndarray
    positions: np.ndarray
    alignment: DetectionAlignment
    detections_used: int
    group_lengths: np.ndarray
    marker_offsets: np.ndarray
    missing_markers: tuple[str, ...]
    ensemble: SkeletonEnsemble | None


def _frame_positions(frames: np.ndarray, start: int | None, stop: int | None, step: int, source: str) -> np.ndarray:
    """Positions into ``frames`` of the frames ``start <= frame < stop``, every ``step``-th."""
    lo, hi = int(frames[0]), int(frames[-1]) + 1
    span = f"its frames are {lo} to {hi - 1} ({len(frames)} frames)"
    first = lo if start is None else int(start)
    end = hi if stop is None else int(stop)
    if not lo <= first < hi:
        raise InputDataError(f"{source}: start frame {first} (--start) is outside the run: {span}")
    if not lo < end <= hi:
        raise InputDataError(f"{source}: stop frame {end} (--stop, exclusive) is outside the run: {span}; "
                             f"expected {lo + 1} to {hi}")
    if end <= first:
        raise InputDataError(f"{source}: frames {first} to {end} (--start, --stop) are an empty range; expected "
                             "start < stop")
    positions = np.flatnonzero((frames >= first) & (frames < end))[::step]
    if len(positions) < 2:
        raise InputDataError(f"{source}: frames {first} <= frame < {end}, every {step}th, select "
                             f"{len(positions)} frame(s); reconstruction needs at least two ({span})")
    gaps = np.unique(np.diff(frames[positions]))
    if len(gaps) > 1:
        log.warning("%s: the selected frames are not evenly spaced (steps of %s frames); the temporal model "
                    "treats consecutive selected frames as one time step", source,
                    ", ".join(str(int(g)) for g in gaps[:5]))
    return positions


def _floor_or_none(options: ReconstructionOptions, skeleton: Skeleton, skeleton_path: str, calibration_path: str,
                   calibration_frame: str) -> ReconstructionOptions:
    """The options with the floor switched off (and a warning saying why) where it cannot apply:
    a skeleton definition without floor markers, or a calibration not in an arena frame (z up,
    the floor at z = 0)."""
    from recon.reconstruct import TEMPORAL_VARIANTS

    if options.variant not in TEMPORAL_VARIANTS or options.floor_sd_mm is None:
        return options
    if len(skeleton.floor_markers) == 0:
        log.warning("the skeleton run %s names no floor markers (learned before kinelab kept the feet above the "
                    "floor, or its definition lists none): reconstructing without a floor; learn the skeleton "
                    "again to use it", skeleton_path)
    elif calibration_frame != "arena":
        log.warning("the calibration %s is in the frame of a camera, not an arena frame with z up (calibrate "
                    "with --floor-view): reconstructing without a floor", calibration_path)
    else:
        return options
    return dataclasses.replace(options, floor_sd_mm=None)


def _read_inputs(session: Session, path: Path, detections_path: str, skeleton_path: str, calibration_path: str,
                 start: int | None, stop: int | None, step: int, threshold: float, with_ensemble: bool) -> _Inputs:
    from detect.session_io import read_detection_names
    from recon.detection_stretches import count_confident
    from recon.session_io import read_calibration, read_learned_skeleton, read_skeleton_ensemble
    from recon.skeleton import Skeleton

    run_name = detections_path.rsplit("/", 1)[1]
    run_frames, camera_names, marker_names = read_detection_names(session, run_name)
    try:
        cameras = read_calibration(session, calibration_path.rsplit("/", 1)[1])
    except InputDataError as exc:
        raise InputDataError(f"{path}:{calibration_path}: {exc}") from None
    text, lengths, offsets = read_learned_skeleton(session, skeleton_path.rsplit("/", 1)[1])
    skeleton = Skeleton.from_toml(text, source=f"{path}:{skeleton_path}/definition_toml")
    for key, data, shape in (("group_lengths", lengths, (len(skeleton.length_groups),)),
                             ("marker_offsets", offsets, (skeleton.n_markers, 3))):
        data = np.asarray(data)
        where = f"{path}:{skeleton_path}/{key}"
        if data.shape != shape or not np.issubdtype(data.dtype, np.number):
            raise InputDataError(f"{where}: expected numbers (mm) of shape {shape} for skeleton '{skeleton.name}'; "
                                 f"found {data.dtype} of shape {data.shape}")
        if not np.isfinite(data).all():
            raise InputDataError(f"{where}: expected finite mm values; found {int((~np.isfinite(data)).sum())} "
                                 "non-finite ones")
    ensemble = None
    if with_ensemble:
        # an InputDataError from here names the file, the run and the array
        ensemble = read_skeleton_ensemble(session, skeleton_path.rsplit("/", 1)[1])
        if ensemble is not None and (ensemble.group_lengths.shape[1:] != np.shape(lengths)
                                     or ensemble.marker_offsets.shape[1:] != np.shape(offsets)):
            raise InputDataError(f"{path}:{skeleton_path}/ensemble: expected members of shapes "
                                 f"{np.shape(lengths)} and {np.shape(offsets)} like the run's own skeleton; found "
                                 f"{ensemble.group_lengths.shape[1:]} and {ensemble.marker_offsets.shape[1:]}")
    source = f"{path}:{detections_path}"
    positions = _frame_positions(run_frames, start, stop, step, source)
    alignment = plan_detection_alignment(camera_names, marker_names, cameras, skeleton, source)
    frames = run_frames[positions]
    # every stretch read and checked now, before any work (a bad value late in a long run fails here)
    finite, confident = count_confident(_StoredDetections(session, run_name, positions, frames, alignment),
                                        threshold)
    if not confident:
        raise InputDataError(f"{source}: none of the {finite} finite detections of frames {frames[0]} to "
                             f"{frames[-1]} is more confident than {threshold:g} (--confidence); nothing to "
                             "reconstruct from")
    return _Inputs(skeleton, alignment.cameras_used, frames, positions, alignment, confident,
                   np.asarray(lengths, float), np.asarray(offsets, float), alignment.missing_markers, ensemble)


def _reprojection(reprojected: np.ndarray, uv: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                      np.ndarray]:
    """(per-frame RMS px, per-frame count, the errors px of the valid detections)."""
    error = np.linalg.norm(reprojected - uv, axis=-1)                    # (k, C, M)
    count = valid.sum(axis=(1, 2))
    squared = np.where(valid, error, 0.0) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(squared.sum(axis=(1, 2)) / count)
    rms[count == 0] = np.nan
    used = error[valid]
    return rms, count, used[np.isfinite(used)].astype(np.float32)


def reconstruct_session(session_path: str | os.PathLike[str], *, detections_run: str | None = None,
                        skeleton_run: str | None = None, calibration_run: str | None = None,
                        name: str | None = None, overwrite: bool = False, start: int | None = None,
                        stop: int | None = None, step: int = 1, options: ReconstructionOptions | None = None,
                        progress: ReconstructionProgress | None = None,
                        skeleton_ensemble: bool = True) -> ReconstructionOutcome:
    """Reconstruct the frames of a detections run and store them as ``/reconstruction/<name>``.

    Parameters
    ----------
    session_path
        The session file.
    detections_run, skeleton_run, calibration_run
        The runs to use (default: the latest of each kind).
    name
        The run to write (default: the variant's name).
    overwrite
        Replace an existing run of that name.
    start, stop
        Frame indices, ``start <= frame < stop`` (default: the whole detections run).
    step
        Use every ``step``-th of those frames (the reference's time step).
    options
        :class:`recon.reconstruct.ReconstructionOptions` (variant, confidence, EM, segments).
    progress
        Called as ``progress(stage, done, total)`` (stages ``"segment"``, ``"EM"`` and
        ``"final pass"``; with an ensemble also ``"skeleton s of S: EM"`` and so on).
    skeleton_ensemble
        When the skeleton run holds a bootstrap ensemble (``lab learn-skeleton --ensemble``)
        and the variant is temporal, reconstruct with every member too and pool them
        (:mod:`recon.skeleton_ensemble`): the reported SDs then include the skeleton's
        uncertainty. False: the run's own skeleton only.

    Returns
    -------
    ReconstructionOutcome

    Raises
    ------
    RunExistsError
        If the run exists and ``overwrite`` is false (nothing is read or written).
    MissingDataError
        If a run to use is missing.
    InputDataError
        For unusable inputs (see the module's description).
    PartialReconstructionError
        When some segments failed (the others are stored).
    NumericalError
        When every segment failed (nothing is stored).
    """
    from recon.detection_stretches import confident
    from recon.latent import PoseSpace
    from recon.reconstruct import (
        TEMPORAL_VARIANTS,
        ReconstructionOptions,
        plan_segments,
    )
    from recon.reconstruction_io import ReconstructionShape, ReconstructionWriter
    from recon.skeleton_ensemble import iter_pooled_segments

    options = options or ReconstructionOptions()
    if int(step) < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    path = Path(session_path)
    name = options.variant if name is None else name
    check_run_name(name, kind="reconstruction", file=path)
    with Session.open(path) as session:
        if name in session.runs("reconstruction") and not overwrite:
            raise RunExistsError(f"session '{path}' already has a reconstruction run '{name}'; pass --overwrite "
                                 "to replace it or --name for another")
        detections_path = session.run_path("detection", detections_run)
        skeleton_path = session.run_path("skeleton", skeleton_run)
        calibration_path = session.run_path("calibration", calibration_run)
        inputs = _read_inputs(session, path, detections_path, skeleton_path, calibration_path, start, stop,
                              int(step), options.confidence_threshold, skeleton_ensemble)
        calibration_frame = str(session.read_attrs(calibration_path).get("frame", "arena"))
    skeleton, cameras = inputs.skeleton, inputs.cameras
    options = _floor_or_none(options, skeleton, skeleton_path, calibration_path, calibration_frame)
    plan = plan_segments(len(inputs.frames), options.segment_frames, options.overlap_frames)
    space = PoseSpace.create(skeleton)
    shape = ReconstructionShape(inputs.frames, tuple((a, b) for a, b, _, _ in plan), space.n_state,
                                skeleton.n_joints, skeleton.n_bones, skeleton.n_markers, len(cameras),
                                options.em.max_iterations)
    temporal = options.variant in TEMPORAL_VARIANTS
    lengths, offsets = inputs.group_lengths[None], inputs.marker_offsets[None]
    if inputs.ensemble is not None and temporal:
        lengths = np.concatenate([lengths, inputs.ensemble.group_lengths])
        offsets = np.concatenate([offsets, inputs.ensemble.marker_offsets])
    elif inputs.ensemble is not None:
        log.info("the %s variant has no posterior: the skeleton ensemble of %s is not used", options.variant,
                 skeleton_path)
    members = len(lengths)
    uncertainty = (POOLED_UNCERTAINTY.format(members=members) if members > 1 else UNCERTAINTY) if temporal \
        else NO_UNCERTAINTY
    floored = temporal and options.floor_sd_mm is not None
    floor_markers = [skeleton.marker_names[m] for m in skeleton.floor_markers] if floored else []
    floor_sd_mm = float(options.floor_sd_mm or 0.0) if floored else 0.0     # 0: no floor
    first, last = int(inputs.frames[0]), int(inputs.frames[-1])
    parameters = {"detections": detections_path, "skeleton": skeleton_path, "calibration": calibration_path,
                  "name": name, "variant": options.variant, "start": first, "stop": last + 1, "step": int(step),
                  "confidence_threshold": options.confidence_threshold, "stop_rule": options.em.stop,
                  "max_iterations": options.em.max_iterations, "segment_frames": options.segment_frames,
                  "overlap_frames": options.overlap_frames, "chain_frames": options.chain_frames,
                  "chain_overlap": options.chain_overlap, "skeleton_members": members, "workers": options.workers,
                  "final_pass": options.final_pass if temporal else PER_FRAME_NONE,
                  "floor_sd_mm": floor_sd_mm, "floor_height_mm": options.floor_height_mm}
    log.info("reconstructing %d frames (%d to %d, step %d) of %s with the %s variant in %d segment(s)",
             len(inputs.frames), first, last, step, detections_path, options.variant, len(plan))
    began = time.perf_counter()
    summaries: list[SegmentSummary] = []
    errors: list[np.ndarray] = []
    with Session.open(path, "r+") as session:
        with session.step("reconstruct", parameters) as record:
            with session.new_run("reconstruction", name, overwrite=overwrite) as run:
                writer = ReconstructionWriter(run, shape)
                # read a segment at a time: memory does not grow with the recording's length
                detections = _StoredDetections(session, detections_path.rsplit("/", 1)[1], inputs.positions,
                                               inputs.frames, inputs.alignment)
                for segment in iter_pooled_segments(skeleton, cameras, inputs.frames, detections, lengths, offsets,
                                                    options=options, progress=progress, checked=True):
                    uv, confidence = detections.read(segment.start, segment.stop)
                    valid = confident(uv, confidence, options.confidence_threshold)
                    rms, count, used = _reprojection(segment.reprojected_px, uv, valid)
                    writer.write_segment(segment, rms, count)
                    errors.append(used)
                    summaries.append(SegmentSummary(int(inputs.frames[segment.start]),
                                                    int(inputs.frames[segment.stop - 1]) + 1, segment.iterations,
                                                    segment.converged, segment.wall_time_s, segment.error,
                                                    segment.skeletons))
                failed = [s for s in summaries if s.error]
                if len(failed) == len(summaries):
                    raise NumericalError(f"reconstruction of {path}:{detections_path} failed in every segment, "
                                         "nothing was written: " + "; ".join(s.error or "" for s in failed))
                wall = time.perf_counter() - began
                writer.finish({
                    "variant": options.variant, "method": METHODS[options.variant],
                    "detections_run": detections_path, "skeleton_run": skeleton_path,
                    "calibration_run": calibration_path, "confidence_threshold": options.confidence_threshold,
                    "start_frame": first, "stop_frame": last + 1, "step": int(step),
                    "stop_rule": options.em.stop if temporal else PER_FRAME_NONE,
                    "parameter_tolerance": options.em.parameter_tolerance,
                    "likelihood_tolerance": options.em.likelihood_tolerance,
                    "max_iterations": options.em.max_iterations, "segment_frames": options.segment_frames,
                    "overlap_frames": options.overlap_frames, "chain_frames": options.chain_frames,
                    "chain_overlap": options.chain_overlap, "initial_variance": options.initial_variance,
                    "final_pass": FINAL_PASSES_DESCRIBED[options.final_pass] if temporal
                    else PER_FRAME_NONE,
                    "floor_sd_mm": floor_sd_mm, "floor_height_mm": options.floor_height_mm,
                    "floor_markers": floor_markers,
                    "uncertainty": uncertainty, "skeleton_members": members, "wall_time_s": wall,
                    "failed_segments": len(failed), "skeleton": skeleton.name,
                    "state_names": space.state_names(), "joint_names": list(skeleton.joint_names),
                    "bone_names": list(skeleton.bone_names), "marker_names": list(skeleton.marker_names),
                    "camera_names": list(cameras.names), "missing_markers": list(inputs.missing_markers)})
            if failed:
                record.parameters["failed_segments"] = [[s.start_frame, s.stop_frame] for s in failed]
            record.add_output(run.path)
    used = np.concatenate(errors) if errors else np.zeros(0, np.float32)
    reprojection = ((float(np.median(used)), float(np.percentile(used, 95))) if used.size
                    else (float("nan"), float("nan")))
    outcome = ReconstructionOutcome(run.path, options.variant, METHODS[options.variant], inputs.frames, int(step),
                                    tuple(summaries), time.perf_counter() - began, reprojection,
                                    inputs.detections_used, tuple(cameras.names), inputs.missing_markers, members)
    if failed:
        ranges = "; ".join(f"frames {s.start_frame}-{s.stop_frame - 1}: {s.error}" for s in failed)
        raise PartialReconstructionError(
            f"{len(failed)} of {len(summaries)} segments of the reconstruction failed ({ranges}); the other "
            f"segments are stored in {path}:{run.path}, the failed frames are NaN there (see segments/error)",
            outcome)
    return outcome


def read_truth_errors(session_path: str | os.PathLike[str], run: str, truth: str = "sim") -> np.ndarray:
    """(T, J) mm: distance of a reconstruction's joints from a simulation's true joints.

    Raises
    ------
    MissingDataError
        If the session has no ``/ground_truth/<truth>`` (not a simulation).
    """
    from recon.reconstruction_io import read_reconstruction

    with Session.open(session_path) as session:
        base = session.run_path("reconstruction", run.rsplit("/", 1)[-1])
        if not session.has(f"/ground_truth/{truth}/joints"):
            raise MissingDataError(f"session '{session_path}' has no /ground_truth/{truth}: it is not a simulation")
        stored = read_reconstruction(session, base.rsplit("/", 1)[1])
        truth_frames = session.read_array(f"/ground_truth/{truth}/frame").data
        joints = session.read_array(f"/ground_truth/{truth}/joints").data
    index = np.clip(np.searchsorted(truth_frames, stored.frames), 0, len(truth_frames) - 1)
    if not np.array_equal(truth_frames[index], stored.frames):
        raise MissingDataError(f"session '{session_path}': /ground_truth/{truth} lacks frames of {base}")
    return np.linalg.norm(stored.joints - joints[index], axis=-1)
