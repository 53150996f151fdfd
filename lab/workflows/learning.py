"""Learn the individual animal from a session's labels: ``lab learn-skeleton``.

Reads a labels run and a calibration run, maps them onto the rig's skeleton (cameras and
markers by NAME), fits the skeleton (:func:`recon.learn.learn_skeleton`) and stores the
result as a ``/skeleton/<run>`` in one provenance step. Nothing is written before the fit
has succeeded, and an existing run is refused before any work unless overwriting.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from detect.session_io import read_labels
from lab.errors import RunExistsError
from lab.session import Session, check_run_name
from lab.workflows.alignment import align_detections, align_labels
from lab.workflows.importing import resolve_context
from recon.learn import LearnedSkeleton, LearningOptions, Progress, learn_skeleton
from recon.session_io import read_calibration, write_learned_skeleton
from recon.skeleton import Skeleton
from recon.skeleton_ensemble import MemberProgress, learn_skeleton_ensemble

if TYPE_CHECKING:
    from recon.posefit import PoseFitOptions, PoseTrack

log = logging.getLogger(__name__)

DEFAULT_RUN = "learned"


def learn_session_skeleton(session_path: str | os.PathLike[str], *, labels_run: str | None = None,
                           calibration_run: str | None = None, name: str = DEFAULT_RUN,
                           overwrite: bool = False, skeleton_override: str | None = None,
                           options: LearningOptions = LearningOptions(),
                           progress: Progress | None = None, ensemble_members: int = 0, ensemble_seed: int = 0,
                           member_progress: MemberProgress | None = None) -> tuple[str, LearnedSkeleton, Skeleton]:
    """Fit the animal's skeleton to a session's labels and store it.

    Parameters
    ----------
    ensemble_members, ensemble_seed
        Also learn this many skeletons on bootstrap resamples of the labelled frames
        (:mod:`recon.skeleton_ensemble`), stored in the same run; ``lab reconstruct`` then
        carries their spread into the reported uncertainty. 0: none.
    member_progress
        Called as ``member_progress(k, members)`` before each ensemble member's fit.

    Returns
    -------
    run_path, learned, skeleton
        Where it was stored, the result, and the skeleton definition used.
    """
    if int(ensemble_members) < 0:
        raise ValueError(f"ensemble_members must be >= 0, got {ensemble_members}")
    path = Path(session_path)
    context = resolve_context(path, skeleton=skeleton_override)
    skeleton = context.skeleton
    check_run_name(name, kind="skeleton", file=path)
    with Session.open(path) as session:
        if name in session.runs("skeleton") and not overwrite:
            raise RunExistsError(f"session '{path}' already has a skeleton run '{name}'; pass --overwrite "
                                 "to replace it or --name for another")
        labels_path = session.run_path("labels", labels_run)
        calibration_path = session.run_path("calibration", calibration_run)
        labels = read_labels(session, labels_path.rsplit("/", 1)[1])
        cameras = read_calibration(session, calibration_path.rsplit("/", 1)[1])
    uv = align_labels(labels, cameras, skeleton, f"{path}:{labels_path}")
    animal = context.rig.animal
    log.info("learning the skeleton of a %g g %s from %d labelled frames (%d labels)", animal.weight_g,
             animal.species, len(labels.frames), int(np.isfinite(uv[..., 0]).sum()))
    learned = learn_skeleton(skeleton, cameras, labels.frames, uv, species=animal.species,
                             weight_g=animal.weight_g, options=options, progress=progress)
    ensemble = None
    if ensemble_members:
        log.info("learning %d more skeletons on bootstrap resamples of the labelled frames (seed %d)",
                 ensemble_members, ensemble_seed)
        ensemble = learn_skeleton_ensemble(skeleton, cameras, labels.frames, uv, members=int(ensemble_members),
                                           seed=int(ensemble_seed), species=animal.species,
                                           weight_g=animal.weight_g, options=options, progress=progress,
                                           member_progress=member_progress)
    parameters = {"labels": labels_path, "calibration": calibration_path, "name": name,
                  "species": animal.species, "weight_g": animal.weight_g,
                  "max_iterations": options.max_iterations, "loss": learned.loss,
                  "loss_scale_px": learned.loss_scale_px, "floor_px_per_mm": learned.floor_px_per_mm,
                  "floor_height_mm": learned.floor_height_mm, "ensemble_members": int(ensemble_members),
                  "ensemble_seed": int(ensemble_seed)}
    with Session.open(path, "r+") as session:
        with session.step("learn-skeleton", parameters) as step:
            run = write_learned_skeleton(session, name, skeleton, learned, overwrite=overwrite, attrs={
                "labels_run": labels_path, "calibration_run": calibration_path,
                "species": animal.species, "weight_g": animal.weight_g}, ensemble=ensemble)
            step.add_output(run)
    return run, learned, skeleton


def fit_session_poses(session_path: str | os.PathLike[str], *, detections_run: str | None = None,
                      skeleton_run: str | None = None, calibration_run: str | None = None,
                      name: str = "joint-angle", overwrite: bool = False,
                      options: PoseFitOptions | None = None,
                      progress: Callable[[int, int], None] | None = None) -> tuple[str, PoseTrack]:
    """Fit every frame of a detections run alone with the learned skeleton; store a reconstruction run.

    The run ``/reconstruction/<name>`` holds ``frame``, ``root_position``, ``rotations``,
    ``joints``, ``markers``, reprojected ``uv`` (px), ``rms_px``, ``observations`` and
    ``fitted``, with ``method = "joint angle model (per-frame fit)"``.
    """
    from detect.session_io import read_detections
    from recon.posefit import PoseFitOptions, fit_poses
    from recon.projection import project
    from recon.session_io import read_learned_skeleton
    from recon.skeleton import Skeleton as _Skeleton

    options = options or PoseFitOptions()
    path = Path(session_path)
    check_run_name(name, kind="reconstruction", file=path)
    with Session.open(path) as session:
        if name in session.runs("reconstruction") and not overwrite:
            raise RunExistsError(f"session '{path}' already has a reconstruction run '{name}'; pass --overwrite")
        detections_path = session.run_path("detection", detections_run)
        skeleton_path = session.run_path("skeleton", skeleton_run)
        calibration_path = session.run_path("calibration", calibration_run)
        detections = read_detections(session, detections_path.rsplit("/", 1)[1])
        text, lengths, offsets = read_learned_skeleton(session, skeleton_path.rsplit("/", 1)[1])
        cameras = read_calibration(session, calibration_path.rsplit("/", 1)[1])
    skeleton = _Skeleton.from_toml(text, source=f"{path}:{skeleton_path}/definition_toml")
    uv, confidence, cameras, _ = align_detections(detections, cameras, skeleton, f"{path}:{detections_path}")
    track = fit_poses(skeleton, cameras, detections.frames, uv, confidence, lengths, offsets, options=options,
                      progress=progress)
    reprojected = np.swapaxes(project(track.markers, cameras), 1, 2)
    with Session.open(path, "r+") as session:
        with session.step("fit-poses", {"detections": detections_path, "skeleton": skeleton_path,
                                        "calibration": calibration_path, "name": name,
                                        "confidence_threshold": options.confidence_threshold}) as step:
            with session.new_run("reconstruction", name, overwrite=overwrite) as run:
                run.write_array("frame", track.frames, dims=("frame",), units="1")
                run.write_array("root_position", track.root_position, dims=("frame", "xyz"), units="mm")
                run.write_array("rotations", track.rotations, dims=("frame", "bone", "xyz"), units="rad")
                run.write_array("joints", track.joints, dims=("frame", "joint", "xyz"), units="mm")
                run.write_array("markers", track.markers, dims=("frame", "marker", "xyz"), units="mm")
                run.write_array("uv", reprojected, dims=("frame", "camera", "marker", "xy"), units="px")
                run.write_array("rms_px", track.rms_px, dims=("frame",), units="px")
                run.write_array("observations", track.observations, dims=("frame",), units="1")
                run.write_array("fitted", track.fitted, dims=("frame",), units="1")
                run.write_attrs("", {"method": "joint angle model (per-frame fit)", "detections_run": detections_path,
                                     "skeleton_run": skeleton_path, "calibration_run": calibration_path,
                                     "wall_time_s": track.wall_time_s})
            step.add_output(run.path)
    return run.path, track
