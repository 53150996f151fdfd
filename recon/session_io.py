"""Thin readers and writers between recon's objects and the session file.

Layouts (all lengths mm, angles rad, pixels px):

``/calibration/<run>``
    ``camera_names`` (camera,), ``K`` (camera, row, col) px, ``distortion`` (camera,
    coefficient) as OpenCV's k1 k2 p1 p2 k3, ``rvec`` (camera, xyz) rad and ``tvec``
    (camera, xyz) mm (world -> camera, X_c = R X + t), ``image_size`` (camera, xy) px;
    attrs ``source``, ``rms_px``.
``/skeleton/<run>``
    A learned animal: the definition's text, ``group_lengths`` (length_group,) with
    ``length_bounds`` (length_group, bound) and ``length_binding`` (-1 lower, 0 inside, +1 upper),
    ``bone_lengths`` (bone,), ``marker_offsets`` (marker, xyz) with ``offset_bounds`` and
    ``offset_binding``, the fitted poses of the labelled frames (``frame``, ``root_position``,
    ``rotations``), every label's reprojection ``errors`` (frame, camera, marker) px, residual
    statistics overall (attrs), ``per_marker`` and ``per_camera`` (count, mean, median, rmse,
    p95), the objective ``history`` and the optimiser's record in the attrs. With a bootstrap
    ensemble (:mod:`recon.skeleton_ensemble`) also ``ensemble/group_lengths`` (member,
    length_group) mm, ``ensemble/marker_offsets`` (member, marker, xyz) mm,
    ``ensemble/frame_counts`` (member, frame) and ``ensemble/rmse_px`` (member,), and the
    attrs ``ensemble_members`` and ``ensemble_seed`` (0 members: no ensemble).
``/ground_truth/<run>``
    What a simulation knows exactly: ``joints`` (frame, joint, xyz), ``markers`` (frame,
    marker, xyz), ``rotations`` (frame, bone, xyz) Rodrigues vectors, ``group_lengths``
    (length_group,), ``bone_lengths`` (bone,), ``marker_offsets`` (marker, xyz), ``behaviour``
    (frame,) with names in attrs, ``stance`` (frame, paw), the names, and the skeleton
    definition's text in the attrs.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lab.errors import InputDataError
from lab.session import Session
from lab.session_runs import Run
from recon.camera import Camera, CameraSet
from recon.learn import LearnedSkeleton, ResidualStatistics
from recon.motion import BEHAVIOURS, PAWS, SimulatedMotion
from recon.skeleton import Skeleton
from recon.skeleton_ensemble import SkeletonEnsemble


def write_calibration(session: Session, name: str, cameras: CameraSet, *, source: str,
                      rms_px: float = float("nan"), overwrite: bool = False,
                      extra: Callable[[Run], None] | None = None) -> str:
    """Store a camera calibration as the run ``/calibration/<name>``; returns the run path.

    ``extra``, if given, writes more content into the same run before it is committed (the
    run appears whole or not at all)."""
    with session.new_run("calibration", name, overwrite=overwrite) as run:
        if extra is not None:
            extra(run)
        run.write_array("camera_names", np.array(cameras.names), dims=("camera",), units="1")
        K = np.stack([c.camera_matrix for c in cameras])
        run.write_array("K", K, dims=("camera", "row", "col"), units="px")
        run.write_array("distortion", np.stack([c.distortion for c in cameras]),
                        dims=("camera", "coefficient"), units="1")
        run.write_array("rvec", np.stack([c.rvec for c in cameras]), dims=("camera", "xyz"), units="rad")
        run.write_array("tvec", np.stack([c.translation_mm for c in cameras]), dims=("camera", "xyz"),
                        units="mm")
        run.write_array("image_size", np.array([c.image_size for c in cameras], dtype=np.int64),
                        dims=("camera", "xy"), units="px")
        run.write_attrs("", {"source": source, "rms_px": float(rms_px)})
    return run.path


def read_calibration(session: Session, name: str | None = None) -> CameraSet:
    """The cameras of ``/calibration/<name>`` (the latest run when ``name`` is None)."""
    base = session.run_path("calibration", name)
    names = [str(n) for n in session.read_array(f"{base}/camera_names").data]
    K = session.read_array(f"{base}/K").data
    dist = session.read_array(f"{base}/distortion").data
    rvec = session.read_array(f"{base}/rvec").data
    tvec = session.read_array(f"{base}/tvec").data
    size = session.read_array(f"{base}/image_size").data
    cameras = [Camera.from_opencv(n, K[i], dist[i], rvec[i], tvec[i], (int(size[i, 0]), int(size[i, 1])))
               for i, n in enumerate(names)]
    return CameraSet.create(cameras)


def write_ground_truth(session: Session, name: str, skeleton: Skeleton, motion: SimulatedMotion, *,
                       attrs: dict[str, object], extra: dict[str, tuple[np.ndarray, tuple[str, ...], str]]
                       | None = None, overwrite: bool = False) -> str:
    """Store a simulation's truth as the run ``/ground_truth/<name>``; returns the run path.

    Parameters
    ----------
    extra
        Further arrays as name -> (data, dims, units), e.g. per-observation truth flags.
    """
    frames = np.arange(motion.n_frames, dtype=np.int64)
    with session.new_run("ground_truth", name, overwrite=overwrite) as run:
        run.write_array("frame", frames, dims=("frame",), units="1")
        run.write_array("joints", motion.joints, dims=("frame", "joint", "xyz"), units="mm")
        run.write_array("markers", motion.markers, dims=("frame", "marker", "xyz"), units="mm")
        run.write_array("root_position", motion.root_position, dims=("frame", "xyz"), units="mm")
        run.write_array("rotations", motion.rotations, dims=("frame", "bone", "xyz"), units="rad")
        run.write_array("group_lengths", motion.group_lengths, dims=("length_group",), units="mm")
        run.write_array("bone_lengths", skeleton.bone_lengths_from_groups(motion.group_lengths),
                        dims=("bone",), units="mm")
        run.write_array("marker_offsets", motion.marker_offsets, dims=("marker", "xyz"), units="mm")
        run.write_array("behaviour", motion.behaviour, dims=("frame",), units="1",
                        attrs={"names": list(BEHAVIOURS)})
        run.write_array("stance", motion.stance, dims=("frame", "paw"), units="1",
                        attrs={"paws": list(PAWS)})
        run.write_array("joint_names", np.array(skeleton.joint_names), dims=("joint",), units="1")
        run.write_array("bone_names", np.array(skeleton.bone_names), dims=("bone",), units="1")
        run.write_array("marker_names", np.array(skeleton.marker_names), dims=("marker",), units="1")
        run.write_array("length_groups", np.array(skeleton.length_groups), dims=("length_group",),
                        units="1")
        for key, (data, dims, units) in (extra or {}).items():
            run.write_array(key, data, dims=dims, units=units)
        run.write_attrs("", {**attrs, "rate_hz": motion.rate_hz, "skeleton": skeleton.name,
                             "skeleton_definition": skeleton.definition_toml,
                             "stride_frequency_hz": motion.stride_frequency_hz})
    return run.path


def _statistics_rows(stats: list[ResidualStatistics]) -> np.ndarray:
    return np.array([[s.count, s.mean, s.median, s.rmse, s.p95] for s in stats], dtype=float).reshape(-1, 5)


def write_learned_skeleton(session: Session, name: str, skeleton: Skeleton, learned: LearnedSkeleton, *,
                           attrs: dict[str, object], overwrite: bool = False,
                           ensemble: SkeletonEnsemble | None = None) -> str:
    """Store a learned skeleton (and its bootstrap ensemble, if any) as the run
    ``/skeleton/<name>``; returns the run path."""
    overall = learned.overall
    with session.new_run("skeleton", name, overwrite=overwrite) as run:
        if ensemble is not None:
            run.write_array("ensemble/group_lengths", ensemble.group_lengths, dims=("member", "length_group"),
                            units="mm")
            run.write_array("ensemble/marker_offsets", ensemble.marker_offsets, dims=("member", "marker", "xyz"),
                            units="mm")
            run.write_array("ensemble/frame_counts", ensemble.frame_counts, dims=("member", "frame"), units="1",
                            attrs={"meaning": "times each labelled frame was drawn for the member's resample"})
            run.write_array("ensemble/rmse_px", ensemble.rmse_px, dims=("member",), units="px")
        run.write_array("definition_toml", np.array(skeleton.definition_toml), dims=(), units="1")
        run.write_array("length_groups", np.array(skeleton.length_groups), dims=("length_group",), units="1")
        run.write_array("group_lengths", learned.group_lengths, dims=("length_group",), units="mm")
        run.write_array("length_bounds", learned.length_bounds, dims=("length_group", "bound"), units="mm")
        run.write_array("length_binding", learned.length_binding(), dims=("length_group",), units="1")
        run.write_array("bone_names", np.array(skeleton.bone_names), dims=("bone",), units="1")
        run.write_array("bone_lengths", skeleton.bone_lengths_from_groups(learned.group_lengths),
                        dims=("bone",), units="mm")
        run.write_array("marker_names", np.array(skeleton.marker_names), dims=("marker",), units="1")
        run.write_array("marker_offsets", learned.marker_offsets, dims=("marker", "xyz"), units="mm")
        run.write_array("offset_bounds", learned.offset_bounds, dims=("marker", "xyz", "bound"), units="mm")
        run.write_array("offset_binding", learned.offset_binding(), dims=("marker", "xyz"), units="1")
        run.write_array("frame", learned.frames, dims=("frame",), units="1")
        run.write_array("root_position", learned.root_position, dims=("frame", "xyz"), units="mm")
        run.write_array("rotations", learned.rotations, dims=("frame", "bone", "xyz"), units="rad")
        run.write_array("camera_names", np.array(learned.camera_names), dims=("camera",), units="1")
        run.write_array("errors", learned.errors, dims=("frame", "camera", "marker"), units="px")
        run.write_array("per_marker", _statistics_rows(learned.per_marker()), dims=("marker", "statistic"),
                        units="px", attrs={"columns": ["count", "mean", "median", "rmse", "p95"]})
        run.write_array("per_camera", _statistics_rows(learned.per_camera()), dims=("camera", "statistic"),
                        units="px", attrs={"columns": ["count", "mean", "median", "rmse", "p95"]})
        run.write_array("history", learned.history, dims=("iteration",), units="1",
                        attrs={"quantity": "objective after each iteration, px^2: mean squared reprojection "
                                           "error, then the polish's loss (see attrs 'loss')"})
        run.write_attrs("", {**attrs, "skeleton": skeleton.name, "iterations": learned.iterations,
                             "evaluations": learned.evaluations, "wall_time_s": learned.wall_time_s,
                             "converged": learned.converged, "message": learned.message,
                             "loss": learned.loss, "loss_scale_px": learned.loss_scale_px,
                             "floor_px_per_mm": learned.floor_px_per_mm, "floor_height_mm": learned.floor_height_mm,
                             "labels": overall.count, "mean_px": overall.mean, "median_px": overall.median,
                             "rmse_px": overall.rmse, "p95_px": overall.p95,
                             "ensemble_members": 0 if ensemble is None else ensemble.members,
                             "ensemble_seed": -1 if ensemble is None else ensemble.seed})
    return run.path


def read_learned_skeleton(session: Session, name: str | None = None) -> tuple[str, np.ndarray, np.ndarray]:
    """(definition text, group lengths (G,) mm, marker offsets (M, 3) mm) of a skeleton run."""
    base = session.run_path("skeleton", name)
    text = str(session.read_array(f"{base}/definition_toml").data)
    return (text, session.read_array(f"{base}/group_lengths").data,
            session.read_array(f"{base}/marker_offsets").data)


def read_skeleton_ensemble(session: Session, name: str | None = None) -> SkeletonEnsemble | None:
    """The bootstrap ensemble of a skeleton run, or None when it has none.

    Raises
    ------
    InputDataError
        If the stored ensemble's arrays do not fit together (names the run and the array).
    """
    base = session.run_path("skeleton", name)
    if not session.has(f"{base}/ensemble/group_lengths"):
        return None
    arrays = {key: session.read_array(f"{base}/ensemble/{key}").data
              for key in ("group_lengths", "marker_offsets", "frame_counts", "rmse_px")}
    seed = session.read_attrs(base).get("ensemble_seed", -1)
    try:
        return SkeletonEnsemble.create(arrays["group_lengths"], arrays["marker_offsets"], arrays["frame_counts"],
                                       int(seed), arrays["rmse_px"])
    except (ValueError, TypeError) as exc:
        raise InputDataError(f"{session.path}:{base}/ensemble/{exc}") from None
