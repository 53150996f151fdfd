"""Writing and reading a reconstruction run, ``/reconstruction/<run>`` (``lab reconstruct``).

The algorithm (:mod:`recon.reconstruct`) never touches files; this module stores its
:class:`~recon.reconstruct.SegmentResult` s one segment at a time into preallocated, chunked
datasets, so a recording of 100,000 frames is never held in memory, and reads a run back.

Layout (``T`` frames, ``n`` state entries, ``J`` joints, ``B`` bones, ``M`` markers, ``C``
cameras, ``S`` segments, ``I`` the EM iteration cap); every dataset carries ``dims`` and
``units``:

``frame`` (frame,)
    The frame indices reconstructed.
``state_mean`` (frame, state), ``state_covariance`` (frame, state, state2)
    The smoothed latent state and its covariance, normalised units (covariance NaN for the
    per-frame variants, everything NaN for the surface model).
``root_position`` (frame, xyz) mm; ``joints``, ``joint_std`` (frame, joint, xyz) mm
    The root joint; every joint and the posterior standard deviation of each coordinate.
``markers`` (frame, marker, xyz) mm
    The surface markers.
``rotations``, ``rotation_std`` (frame, bone, xyz) rad
    The Rodrigues joint angles and their posterior standard deviation.
``uv`` (frame, camera, marker, xy) px
    The markers reprojected into each camera.
``rms_px`` (frame,) px, ``observations`` (frame,)
    RMS reprojection error against the confident detections used, and their number.
``segments/start_frame``, ``segments/stop_frame`` (segment,)
    The frames each segment owns, ``start_frame <= frame < stop_frame``.
``segments/mu0`` (segment, state); ``segments/V0``, ``segments/Q`` (segment, state, state2)
    The EM-learned initial mean and covariance and the random walk's step covariance.
``segments/R``, ``segments/observed_dimensions`` (segment, camera, marker, xy)
    The learned diagonal observation variance (normalised px^2, the flattened observation
    vector's (camera, marker, xy) order) and which entries were observed (learned) at all.
``segments/log_likelihood`` (segment, iteration), ``segments/parameter_change`` (segment, iteration)
    EM's traces, ``I + 1`` and ``I`` entries, NaN padded.
``segments/iterations``, ``segments/converged``, ``segments/wall_time_s`` (s), ``segments/error``
    EM's M-steps, whether its stopping rule was met, the segment's time, and why it failed
    ('' when it did not).
``segments/skeletons`` (segment,)
    How many skeletons the segment's joints, markers, angles and SDs pool (1: the skeleton
    run's own alone; more with its bootstrap ensemble, :mod:`recon.skeleton_ensemble`).

The run's attributes name the variant, the method, the runs used, the settings, the
uncertainty method, the total wall time and the names of the state entries, joints, bones,
markers and cameras (``state_names``, ``joint_names``, ...). Normalised units: the state as
in :mod:`recon.latent`, image positions ``u / (W/2) - 1`` as in :mod:`recon.measurement`.
A failed segment's frames are NaN and its ``error`` says why.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from lab.errors import SessionError
from lab.session import Run, RunArray, Session

if TYPE_CHECKING:  # reading a run needs no torch
    from recon.reconstruct import SegmentResult

log = logging.getLogger(__name__)

_NORMALISED_UV = "normalised image units squared: (u / (W/2) - 1, v / (H/2) - 1), W x H the image size"
_NORMALISED_STATE = "normalised latent state (recon.latent): root / 500 mm, erf-mapped joint angles"
_PX_ATTRS = {"origin": "centre of the top-left pixel (OpenCV)"}


@dataclass(frozen=True)
class ReconstructionShape:
    """The sizes of a reconstruction run, known before the first segment is computed.

    Attributes
    ----------
    frames
        (T,) frame indices that will be reconstructed.
    segments
        (start, stop) positions into ``frames`` owned by each segment.
    n_state, n_joints, n_bones, n_markers, n_cameras
        Array sizes.
    max_iterations
        EM's iteration cap (length of the padded traces).
    """

    frames: np.ndarray
    segments: tuple[tuple[int, int], ...]
    n_state: int
    n_joints: int
    n_bones: int
    n_markers: int
    n_cameras: int
    max_iterations: int


class ReconstructionWriter:
    """Fills a reconstruction run segment by segment; make it inside ``session.new_run(...)``.

    Parameters
    ----------
    run
        The open run ``/reconstruction/<name>``.
    shape
        Its sizes.

    Examples
    --------
    >>> with session.new_run("reconstruction", "acm") as run:          # doctest: +SKIP
    ...     writer = ReconstructionWriter(run, shape)
    ...     for segment in iter_segments(...):
    ...         writer.write_segment(segment, rms_px, observations)
    ...     writer.finish(attrs)
    """

    def __init__(self, run: Run, shape: ReconstructionShape) -> None:
        self._run = run
        self.shape = shape
        T, n, C, M = len(shape.frames), shape.n_state, shape.n_cameras, shape.n_markers
        run.write_array("frame", np.asarray(shape.frames, dtype=np.int64), dims=("frame",), units="1")

        def array(path: str, rows: Sequence[int], dims: tuple[str, ...], units: str,
                  attrs: Mapping[str, Any] | None = None, dtype: str = "float64") -> RunArray:
            return run.create_array(path, (T, *rows), dtype=dtype, dims=dims, units=units, attrs=attrs)

        self._frame_arrays: dict[str, RunArray] = {
            "state_mean": array("state_mean", (n,), ("frame", "state"), "1", {"meaning": _NORMALISED_STATE}),
            "state_covariance": array("state_covariance", (n, n), ("frame", "state", "state2"), "1",
                                      {"meaning": _NORMALISED_STATE}),
            "root_position": array("root_position", (3,), ("frame", "xyz"), "mm"),
            "joints": array("joints", (shape.n_joints, 3), ("frame", "joint", "xyz"), "mm"),
            "joint_std": array("joint_std", (shape.n_joints, 3), ("frame", "joint", "xyz"), "mm"),
            "markers": array("markers", (M, 3), ("frame", "marker", "xyz"), "mm"),
            "rotations": array("rotations", (shape.n_bones, 3), ("frame", "bone", "xyz"), "rad"),
            "rotation_std": array("rotation_std", (shape.n_bones, 3), ("frame", "bone", "xyz"), "rad"),
            "uv": array("uv", (C, M, 2), ("frame", "camera", "marker", "xy"), "px", _PX_ATTRS),
            "rms_px": array("rms_px", (), ("frame",), "px"),
            "observations": array("observations", (), ("frame",), "1", dtype="int64"),
        }
        S, d = len(shape.segments), (C, M, 2)
        self._table: dict[str, np.ndarray] = {
            "mu0": np.full((S, n), np.nan), "V0": np.full((S, n, n), np.nan), "Q": np.full((S, n, n), np.nan),
            "R": np.full((S, *d), np.nan), "observed_dimensions": np.zeros((S, *d), dtype=bool),
            "log_likelihood": np.full((S, shape.max_iterations + 1), np.nan),
            "parameter_change": np.full((S, shape.max_iterations), np.nan),
            "iterations": np.zeros(S, dtype=np.int64), "converged": np.zeros(S, dtype=bool),
            "wall_time_s": np.full(S, np.nan), "skeletons": np.zeros(S, dtype=np.int64),
        }
        self._errors = [""] * S
        self._done = np.zeros(S, dtype=bool)

    def _segment_index(self, segment: SegmentResult) -> int:
        try:
            return self.shape.segments.index((segment.start, segment.stop))
        except ValueError:
            raise ValueError(f"segment {segment.start}..{segment.stop} is not one of the planned segments "
                             f"{list(self.shape.segments)}") from None

    def write_segment(self, segment: SegmentResult, rms_px: np.ndarray, observations: np.ndarray) -> None:
        """Store one segment's frames and its learned noise.

        Parameters
        ----------
        segment
            From :func:`recon.reconstruct.iter_segments`.
        rms_px, observations
            (k,) the RMS reprojection error and the number of detections used per frame.
        """
        s = self._segment_index(segment)
        a = segment.start
        parts = {"state_mean": segment.state_mean, "state_covariance": segment.state_covariance,
                 "root_position": segment.joints[:, 0], "joints": segment.joints, "joint_std": segment.joint_std,
                 "markers": segment.markers, "rotations": segment.rotations, "rotation_std": segment.rotation_std,
                 "uv": segment.reprojected_px, "rms_px": rms_px, "observations": observations}
        for key, data in parts.items():
            self._frame_arrays[key].write(a, data)
        t = self._table
        C, M = self.shape.n_cameras, self.shape.n_markers
        if segment.noise is not None:
            noise = segment.noise
            t["mu0"][s] = noise.initial_mean.numpy()
            t["V0"][s] = noise.initial_covariance.numpy()
            t["Q"][s] = noise.transition_covariance.numpy()
            t["R"][s] = noise.observation_variance.numpy().reshape(C, M, 2)
        t["observed_dimensions"][s] = np.asarray(segment.observed_dimensions, dtype=bool).reshape(C, M, 2)
        ll, change = np.asarray(segment.log_likelihood, float), np.asarray(segment.parameter_change, float)
        t["log_likelihood"][s, :len(ll)] = ll[:self.shape.max_iterations + 1]
        t["parameter_change"][s, :len(change)] = change[:self.shape.max_iterations]
        t["iterations"][s] = segment.iterations
        t["converged"][s] = segment.converged
        t["wall_time_s"][s] = segment.wall_time_s
        t["skeletons"][s] = segment.skeletons
        self._errors[s] = segment.error or ""
        self._done[s] = True

    def finish(self, attrs: Mapping[str, Any]) -> None:
        """Write the per-segment table and the run's attributes (call once, after the last segment).

        Raises
        ------
        SessionError
            If a planned segment was never written.
        """
        if not self._done.all():
            missing = [self.shape.segments[s] for s in np.flatnonzero(~self._done)]
            raise SessionError(f"run '{self._run.path}': segments {missing} were never written")
        frames = self.shape.frames
        starts = np.array([frames[a] for a, _ in self.shape.segments], dtype=np.int64)
        stops = np.array([frames[b - 1] + 1 for _, b in self.shape.segments], dtype=np.int64)
        run, t = self._run, self._table
        seg = ("segment",)
        run.write_array("segments/start_frame", starts, dims=seg, units="1")
        run.write_array("segments/stop_frame", stops, dims=seg, units="1",
                        attrs={"meaning": "last frame the segment owns + 1"})
        run.write_array("segments/mu0", t["mu0"], dims=seg + ("state",), units="1",
                        attrs={"meaning": _NORMALISED_STATE})
        run.write_array("segments/V0", t["V0"], dims=seg + ("state", "state2"), units="1")
        run.write_array("segments/Q", t["Q"], dims=seg + ("state", "state2"), units="1",
                        attrs={"meaning": "covariance of the random walk's step, per frame step"})
        run.write_array("segments/R", t["R"], dims=seg + ("camera", "marker", "xy"), units="1",
                        attrs={"meaning": "diagonal observation variance, " + _NORMALISED_UV})
        run.write_array("segments/observed_dimensions", t["observed_dimensions"],
                        dims=seg + ("camera", "marker", "xy"), units="1",
                        attrs={"meaning": "observation entries ever observed (R is learned there)"})
        run.write_array("segments/log_likelihood", t["log_likelihood"], dims=seg + ("iteration",), units="1",
                        attrs={"meaning": "marginal log-likelihood after k M-steps (entry 0: initial), NaN padded"})
        run.write_array("segments/parameter_change", t["parameter_change"], dims=seg + ("iteration",), units="1",
                        attrs={"meaning": "mean relative parameter change of M-step k + 1, NaN padded"})
        run.write_array("segments/iterations", t["iterations"], dims=seg, units="1")
        run.write_array("segments/converged", t["converged"], dims=seg, units="1")
        run.write_array("segments/wall_time_s", t["wall_time_s"], dims=seg, units="s")
        run.write_array("segments/skeletons", t["skeletons"], dims=seg, units="1",
                        attrs={"meaning": "skeletons pooled into the segment's joints and SDs (1: the run's own)"})
        run.write_array("segments/error", np.array(self._errors, dtype=str).reshape(-1), dims=seg, units="1",
                        attrs={"meaning": "why the segment failed (its frames are NaN); empty when it did not"})
        run.write_attrs("", dict(attrs))


@dataclass(frozen=True, eq=False)
class StoredSegment:
    """One segment of a stored reconstruction.

    Attributes
    ----------
    start_frame, stop_frame
        The frames it owns, ``start_frame <= frame < stop_frame``.
    mu0, V0, Q, R
        The learned noise ((n,), (n, n), (n, n), (C, M, 2) normalised); NaN when not learned.
    observed_dimensions
        (C, M, 2) bool.
    log_likelihood, parameter_change
        EM traces (padding removed).
    iterations, converged, wall_time_s, error
        As stored (``error`` is '' for a segment that did not fail).
    skeletons
        Skeletons pooled (1 for runs written before this was stored).
    """

    start_frame: int
    stop_frame: int
    mu0: np.ndarray
    V0: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    observed_dimensions: np.ndarray
    log_likelihood: np.ndarray
    parameter_change: np.ndarray
    iterations: int
    converged: bool
    wall_time_s: float
    error: str
    skeletons: int = 1


@dataclass(frozen=True, eq=False)
class StoredReconstruction:
    """A reconstruction run read back (:func:`read_reconstruction`).

    Attributes
    ----------
    path
        The run's path.
    frames
        (T,) frame indices.
    state_mean, state_covariance
        (T, n) and (T, n, n), or None when not asked for.
    root_position, joints, joint_std, markers, rotations, rotation_std, uv, rms_px, observations
        As stored (see the module's table).
    segments
        The per-segment records.
    attrs
        The run's attributes (variant, method, runs used, names, ...).
    """

    path: str
    frames: np.ndarray
    state_mean: np.ndarray | None
    state_covariance: np.ndarray | None
    root_position: np.ndarray
    joints: np.ndarray
    joint_std: np.ndarray
    markers: np.ndarray
    rotations: np.ndarray
    rotation_std: np.ndarray
    uv: np.ndarray
    rms_px: np.ndarray
    observations: np.ndarray
    segments: tuple[StoredSegment, ...]
    attrs: dict[str, Any]


def read_reconstruction(session: Session, name: str | None = None, *, state: bool = False
                        ) -> StoredReconstruction:
    """Read ``/reconstruction/<name>`` (the latest run when ``name`` is None).

    Parameters
    ----------
    session
        The open session.
    name
        The run.
    state
        Also read ``state_mean`` and ``state_covariance`` (the latter is ``T n^2`` values:
        2 GB for 100,000 frames of the ACM rodent).

    Raises
    ------
    MissingDataError
        If the run or one of its datasets is missing (e.g. a per-frame run of ``lab fit-poses``
        has no ``segments``).
    """
    base = session.run_path("reconstruction", name)

    def read(key: str) -> np.ndarray:
        return session.read_array(f"{base}/{key}").data

    table = {key: read(f"segments/{key}") for key in (
        "start_frame", "stop_frame", "mu0", "V0", "Q", "R", "observed_dimensions", "log_likelihood",
        "parameter_change", "iterations", "converged", "wall_time_s", "error")}
    pooled = read("segments/skeletons") if session.has(f"{base}/segments/skeletons") else \
        np.ones(len(table["start_frame"]), dtype=np.int64)
    segments = []
    for s in range(len(table["start_frame"])):
        ll, change = table["log_likelihood"][s], table["parameter_change"][s]
        segments.append(StoredSegment(
            int(table["start_frame"][s]), int(table["stop_frame"][s]), table["mu0"][s], table["V0"][s],
            table["Q"][s], table["R"][s], table["observed_dimensions"][s].astype(bool), ll[np.isfinite(ll)],
            change[np.isfinite(change)], int(table["iterations"][s]), bool(table["converged"][s]),
            float(table["wall_time_s"][s]), str(table["error"][s]), int(pooled[s])))
    return StoredReconstruction(
        path=base, frames=read("frame"), state_mean=read("state_mean") if state else None,
        state_covariance=read("state_covariance") if state else None, root_position=read("root_position"),
        joints=read("joints"), joint_std=read("joint_std"), markers=read("markers"), rotations=read("rotations"),
        rotation_std=read("rotation_std"), uv=read("uv"), rms_px=read("rms_px"), observations=read("observations"),
        segments=tuple(segments), attrs=session.read_attrs(base))
