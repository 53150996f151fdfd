"""A whole simulated recording as a session file: the simulated rig end to end.

Composes the simulated twins of every stage: the trigger master and cameras (``acq.sim``),
ground-truth motion and the true camera geometry (``recon``), and the detector and a
labeller (``detect.simulated``). The session it writes has the layout of a real one plus
``/ground_truth/sim``:

``/rig``, ``/sync``, ``/acquisition/cameras/<cam>``
    the rig text, trigger times, clock pairs and per-frame camera metadata;
``/calibration/truth``
    the exact cameras;
``/detection/sim``
    detector-like 2D observations of every frame (noise, occlusions, outliers);
``/labels/sim``
    manual-label-like 2D labels of a subset of frames;
``/ground_truth/sim``
    joints, markers, bone rotations, bone lengths, marker offsets, behaviour, paw contacts,
    and per-observation truth (visible, outlier).

Everything is computed in memory first and written to a temporary file that replaces the
target only when complete, so a failure never leaves a half session, and an existing
session is only replaced with ``overwrite``.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from acq.session_io import write_camera_frames, write_sync
from acq.sim import SimCamera, SimClock, SimTrigger
from detect.observations import MarkerDetections, MarkerLabels
from detect.session_io import write_detections, write_labels
from detect.simulated import DetectorNoise, LabelNoise, simulate_detections, simulate_labels
from lab import __version__
from lab.errors import ConfigError, SessionError
from lab.rig import Rig
from lab.session import Session
from recon.camera import CameraSet, look_at
from recon.motion import (
    BEHAVIOURS,
    SimulatedMotion,
    facing_cosine,
    missing_for_motion,
    simulate_motion,
)
from recon.projection import project
from recon.session_io import write_calibration, write_ground_truth
from recon.skeleton import Skeleton, load_rig_skeleton

log = logging.getLogger(__name__)

RUN_NAME = "sim"
TRUTH_CALIBRATION = "truth"
#: Stand-in for the host's monotonic clock at the first trigger (10 s after boot).
_HOST_OFFSET_NS = 10_000_000_000


@dataclass(frozen=True)
class SimulationSettings:
    """What to simulate.

    Attributes
    ----------
    frames
        Number of frames (triggers), >= 1.
    seed
        Every random draw derives from it.
    labelled_frames
        Number of frames to label by "hand" (evenly spread), 0 for none.
    noise
        The simulated detector's parameters.
    label_noise
        The simulated labeller's parameters.
    """

    frames: int
    seed: int = 0
    labelled_frames: int = 200
    noise: DetectorNoise = field(default_factory=DetectorNoise)
    label_noise: LabelNoise = field(default_factory=LabelNoise)


@dataclass(frozen=True)
class SimulationSummary:
    """What a simulation produced (for the console and tests)."""

    path: Path
    frames: int
    rate_hz: float
    cameras: tuple[str, ...]
    markers: int
    species: str
    weight_g: float
    behaviour_fraction: dict[str, float]
    observations: int
    visible_fraction: float
    confident_fraction: float
    outliers: int
    labelled_frames: int
    labels: int
    wall_time_s: float


def cameras_from_rig(rig: Rig) -> CameraSet:
    """The true cameras of a simulated rig (every camera must have ``backend = "sim"``).

    Raises
    ------
    ConfigError
        If a camera is not simulated.
    """
    real = [c.name for c in rig.cameras if c.backend != "sim" or c.sim is None]
    if real:
        raise ConfigError(f"{rig.source}: simulation needs simulated cameras (backend = \"sim\" with a "
                          f"[cameras.sim] table); not simulated: {', '.join(real)}")
    cameras = []
    for cam in rig.cameras:
        assert cam.sim is not None  # checked above
        cameras.append(look_at(cam.name, cam.sim.position_mm, cam.sim.look_at_mm,
                               focal_px=cam.sim.focal_length_px, image_size=(cam.width, cam.height),
                               principal_point_px=cam.sim_principal_point_px(),
                               distortion=cam.sim.distortion))
    return CameraSet.create(cameras)


def check_simulatable(skeleton: Skeleton, rig: Rig) -> None:
    """Refuse a skeleton the motion generator cannot animate (it animates the ACM rodent's bones).

    Raises
    ------
    ConfigError
        Naming the rig's ``animal.skeleton`` and what is missing.
    """
    missing = missing_for_motion(skeleton)
    if missing:
        raise ConfigError(f"{rig.source}: animal.skeleton: the simulator animates the ACM rodent skeleton "
                          f"(bones, length groups and joints of 'acm-rodent'); '{skeleton.name}' ({skeleton.source}) "
                          f"lacks {', '.join(missing)}. Other skeletons work for reconstruction, not for "
                          "simulation.")


def _true_projections(motion: SimulatedMotion, cameras: CameraSet) -> tuple[np.ndarray, np.ndarray]:
    uv, depth = project(motion.markers, cameras, return_depth=True)  # (T, M, C, 2), (T, M, C)
    return np.swapaxes(uv, 1, 2), np.swapaxes(depth, 1, 2) > 0


def _labelled_frames(n_frames: int, count: int) -> np.ndarray:
    count = min(count, n_frames)
    if count <= 0:
        return np.zeros(0, dtype=np.int64)
    return np.unique(np.linspace(0, n_frames - 1, count).round().astype(np.int64))


def simulate_session(rig: Rig, out: str | os.PathLike[str], settings: SimulationSettings, *,
                     overwrite: bool = False, captured: bool = False) -> SimulationSummary:
    """Simulate a recording on a simulated rig and write it as a session file.

    With ``captured``, ``out`` is a session recorded by ``lab capture`` from the same rig
    (its simulated cameras filmed the animal of the same seed): its ``/sync`` and
    ``/acquisition`` are kept and the simulation adds only the truth, detections and
    labels, for the recorded number of triggers.

    Parameters
    ----------
    rig
        A rig whose cameras are all simulated; its ``[animal]`` sets species, weight and
        skeleton, ``[sync]`` the frame rate, ``[arena]`` the arena size.
    out
        The session file to write.
    settings
        Frames, seed, labelled frames, detector noise.
    overwrite
        Replace an existing file (only once the new one is complete).

    Returns
    -------
    SimulationSummary
    """
    started = time.perf_counter()
    out = Path(out)
    if settings.frames < 1:
        raise ConfigError(f"simulation: --frames must be at least 1, got {settings.frames}")
    if out.is_dir():
        raise SessionError(f"cannot write the session to '{out}': it is a folder; give a file name "
                           "such as session.h5")
    if captured:
        with Session.open(out) as recorded:
            n_recorded = len(recorded.read_array("/sync/trigger_ns").data)
        if n_recorded != settings.frames:
            raise SessionError(f"'{out}' recorded {n_recorded} triggers but the simulation was asked for "
                               f"{settings.frames} frames")
    elif out.exists() and not overwrite:
        raise SessionError(f"session file '{out}' already exists; pass --overwrite to replace it")
    if not out.parent.is_dir():
        raise SessionError(f"cannot write '{out}': directory '{out.parent}' does not exist")
    if rig.toml_text is None:
        raise ConfigError(f"{rig.source}: the rig's text is needed to record it in the session")
    cameras = cameras_from_rig(rig)
    skeleton = load_rig_skeleton(rig)
    check_simulatable(skeleton, rig)
    arena = (rig.arena.length_mm, rig.arena.width_mm) if rig.arena else (1050.0, 800.0)
    rate = rig.sync.frame_rate_hz
    species, weight = rig.animal.species, rig.animal.weight_g
    log.info("simulating %d frames at %g Hz of a %g g %s on rig %s", settings.frames, rate, weight,
             species, rig.name)

    # --- everything in memory first ---
    motion = simulate_motion(skeleton, n_frames=settings.frames, rate_hz=rate, species=species,
                             weight_g=weight, seed=settings.seed, arena_mm=arena)
    true_uv, in_front = _true_projections(motion, cameras)
    facing = facing_cosine(skeleton, motion, cameras.centres_mm)
    sizes = np.array([c.image_size for c in cameras], dtype=float)
    rng = np.random.default_rng([settings.seed, 1])
    observed = simulate_detections(true_uv, in_front, facing, sizes, skeleton.mirror_marker, rng,
                                   settings.noise)
    frames = np.arange(settings.frames, dtype=np.int64)
    detections = MarkerDetections.create(frames, observed.uv, observed.confidence, cameras.names,
                                         skeleton.marker_names, model="simulated detector")
    chosen = _labelled_frames(settings.frames, settings.labelled_frames)
    label_uv = simulate_labels(true_uv[chosen], observed.visible[chosen], rng, settings.label_noise)
    labels = MarkerLabels.create(chosen, label_uv, cameras.names, skeleton.marker_names)
    trigger = SimTrigger(rate_hz=rate, pulse_width_us=rig.sync.pulse_width_us, start_ns=1_000_000_000)
    trigger_ns = trigger.trigger_times(settings.frames)
    host_clock = SimClock(offset_ns=_HOST_OFFSET_NS, drift_ppm=12.0)
    clock_map = trigger.clock_map(trigger_ns, host_clock)
    records = {}
    for i, cam in enumerate(rig.cameras):
        assert cam.sim is not None
        twin = SimCamera(cam.name, SimClock(offset_ns=int(5e9) + 1_000_003 * i, drift_ppm=cam.sim.clock_drift_ppm,
                                            jitter_ns=cam.sim.timestamp_jitter_ns),
                         first_frame_id=1, seed=settings.seed * 100 + i)
        records[cam.name] = twin.acquire(trigger_ns)

    # --- then the file, atomically ---
    tmp = out.with_name(f".{out.name}.partial-{uuid.uuid4().hex[:8]}")
    try:
        if captured:
            shutil.copy2(out, tmp)
        with (Session.open(tmp, "r+") if captured else Session.create(tmp, rig_toml=rig.toml_text)) as session:
            parameters = {"rig": rig.source, "frames": settings.frames, "seed": settings.seed,
                          "labelled_frames": settings.labelled_frames, "captured": captured,
                          "label_noise": asdict(settings.label_noise)}
            with session.step("simulate", parameters) as step:
                if not captured:
                    write_sync(session, trigger_ns, clock_map,
                               attrs={"device": "sim", "rate_hz": rate,
                                      "pulse_width_us": rig.sync.pulse_width_us})
                for cam in rig.cameras if not captured else ():
                    write_camera_frames(session, cam.name, records[cam.name], attrs={
                        "serial": cam.id or f"sim-{cam.name}", "model": cam.model or "simulated",
                        "width": cam.width, "height": cam.height, "pixel_format": cam.pixel_format,
                        "exposure_us": cam.exposure_us, "video_file": "", "video_sha256": "",
                        "codec": "none", "dropped_frames": int(settings.frames - len(records[cam.name]))})
                step.add_output(write_calibration(session, TRUTH_CALIBRATION, cameras,
                                                  source="simulation (exact cameras)"))
                step.add_output(write_detections(session, RUN_NAME, detections))
                step.add_output(write_labels(session, RUN_NAME, labels, source="simulated labeller"))
                extra = {"visible": (observed.visible, ("frame", "camera", "marker"), "1"),
                         "outlier": (observed.outlier, ("frame", "camera", "marker"), "1")}
                step.add_output(write_ground_truth(
                    session, RUN_NAME, skeleton, motion, extra=extra,
                    attrs={"seed": settings.seed, "species": species, "weight_g": weight,
                           "simulator_version": __version__}))
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)

    valid = np.isfinite(observed.uv[..., 0])
    counts = np.bincount(motion.behaviour, minlength=len(BEHAVIOURS)) / motion.n_frames
    summary = SimulationSummary(
        path=out, frames=settings.frames, rate_hz=rate, cameras=cameras.names, markers=skeleton.n_markers,
        species=species, weight_g=weight, behaviour_fraction=dict(zip(BEHAVIOURS, counts.tolist())),
        observations=int(valid.sum()), visible_fraction=float(observed.visible.sum() / max(valid.sum(), 1)),
        confident_fraction=float(detections.valid().sum() / max(valid.sum(), 1)),
        outliers=int(observed.outlier.sum()), labelled_frames=len(chosen), labels=labels.n_labels,
        wall_time_s=time.perf_counter() - started)
    log.info("wrote %s in %.1f s", out, summary.wall_time_s)
    return summary


@dataclass(frozen=True)
class ConsistencyCheck:
    """How well the stored truth, cameras and observations agree (a self-check of a session).

    Attributes
    ----------
    triangulation_error_mm
        (median, p95) distance between markers triangulated from confident detections and
        the true markers, mm.
    triangulated_fraction
        Fraction of (frame, marker) pairs seen confidently by at least two cameras.
    label_error_px
        (median, p95) distance between the labels and the true markers projected through the
        stored calibration, px.
    """

    triangulation_error_mm: tuple[float, float]
    triangulated_fraction: float
    label_error_px: tuple[float, float]


def check_simulated_session(path: str | os.PathLike[str]) -> ConsistencyCheck:
    """Read a simulated session back and check its parts against each other."""
    from detect.session_io import read_detections, read_labels
    from recon.session_io import read_calibration
    from recon.triangulation import triangulate

    with Session.open(path) as session:
        cameras = read_calibration(session, TRUTH_CALIBRATION)
        detections = read_detections(session, RUN_NAME)
        labels = read_labels(session, RUN_NAME)
        truth = session.read_array(f"/ground_truth/{RUN_NAME}/markers").data
    weights = detections.valid().astype(float)  # (T, C, M)
    uv = np.swapaxes(detections.uv, 1, 2)  # (T, M, C, 2)
    points = triangulate(uv, cameras, np.swapaxes(weights, 1, 2))
    error = np.linalg.norm(points - truth, axis=-1)
    seen = np.isfinite(error)
    projected = np.swapaxes(project(truth[labels.frames], cameras), 1, 2)  # (F, C, M, 2)
    label_error = np.linalg.norm(labels.uv - projected, axis=-1)
    label_error = label_error[np.isfinite(label_error)]

    def median_p95(values: np.ndarray) -> tuple[float, float]:
        if values.size == 0:
            return (float("nan"), float("nan"))
        return (float(np.median(values)), float(np.percentile(values, 95)))

    return ConsistencyCheck(triangulation_error_mm=median_p95(error[seen]),
                            triangulated_fraction=float(seen.mean()),
                            label_error_px=median_p95(label_error))
