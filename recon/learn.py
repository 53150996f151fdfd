"""Learning the individual animal: bone lengths, marker offsets and one pose per labelled frame.

acm-model.md section 5. The unknowns are the skeleton's length groups (left and right share
one), the free components of the marker offsets (right markers mirror the left ones), and
the root position and free joint rotations of every labelled frame. The objective is the mean
squared pixel distance between the labels and the projected markers over every labelled
(frame, camera, marker); it is minimised with L-BFGS-B inside box constraints (allometric
length boxes, marker offset boxes, joint angle limits) with exact float64 gradients from
torch autograd. Variables are normalised for the optimiser: lengths and offsets by 10 mm,
the root by 500 mm, rotations by pi/2.

The fit runs in three stages on one objective:

1. the poses alone on a typical, well-proportioned skeleton, starting from each frame's own
   labels (:mod:`recon.initialise`), by bounded Levenberg-Marquardt;
2. everything together by bounded Levenberg-Marquardt with the Schur complement
   (:mod:`recon.gauss_newton`, analytic Jacobians) - a few dozen iterations where first-order
   methods need thousands;
3. every frame again from fresh starts on the now learned skeleton, keeping the better pose
   (frames fitted while the skeleton was wrong can sit in poor local minima);
4. L-BFGS-B from there (the reference's ftol/gtol/maxls), which finishes the box-constrained
   minimum; it also stops once the RMS error stalls. This polish also keeps the skeleton's
   floor markers (the feet) above the floor (:mod:`recon.floor`, ``LearningOptions.floor_px_per_mm``).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.optimize
import torch
from threadpoolctl import threadpool_limits

from lab.errors import InputDataError, NumericalError
from recon.camera import CameraSet
from recon.gauss_newton import ReprojectionProblem, Scales, levenberg_marquardt
from recon.floor import FLOOR_HEIGHT_MM, FLOOR_PX_PER_MM, FloorConstraint
from recon.initialise import initial_poses, neutral_rotations, typical_rotations
from recon.skeleton import Skeleton

log = logging.getLogger(__name__)

LENGTH_SCALE_MM = 10.0
ROOT_SCALE_MM = 500.0
ROTATION_SCALE = math.pi / 2
F64 = torch.float64

#: objectives of the final polish (``LearningOptions.loss``)
LOSSES = ("soft_l1", "mse")

#: progress(stage, iteration, objective in px^2: the mean squared error; in a soft-L1 polish, that loss's mean)
Progress = Callable[[str, int, float], None]


@dataclass(frozen=True)
class LearningOptions:
    """Optimiser settings (acm-model.md 5; where a default differs from the reference
    implementation's, the attribute says why).

    Attributes
    ----------
    ftol, gtol, maxls
        L-BFGS-B's settings, the reference's: ftol 2^-23, gtol 0, 200 line-search steps.
    maxcor
        L-BFGS-B's number of corrections. The reference used 100; with ~10^4 variables
        L-BFGS-B's own bookkeeping then costs ~0.1 s per iteration, more than the objective,
        so the default is 20 (the preconditioning below keeps the iteration count low).
    stall_window, stall_gain_px
        The L-BFGS-B stage also stops when the square root of its objective (the RMS error
        under "mse"; the root of the mean soft-L1 loss, px, under "soft_l1") fell by less than
        ``stall_gain_px`` over the last ``stall_window`` iterations (0 disables this): the
        reference's ftol keeps polishing the fourth decimal of the error for thousands of
        iterations.
    precondition
        Rescale every variable by the norm of its Jacobian column at the start of each stage
        (Jacobi preconditioning), so that a unit step moves the projections about equally
        for every variable; the minimum is the same, it is reached in far fewer iterations.
    max_iterations
        Iteration cap of the final L-BFGS-B stage.
    pose_iterations, joint_iterations, restart_iterations
        Iteration caps of the Levenberg-Marquardt stages (poses alone, everything, and each
        fresh start of the poses on the learned skeleton).
    cycles
        Rounds of (fresh starts of every frame's pose, L-BFGS-B polish); the second round
        frees frames that the first polish left in a poor local minimum (table_2 under "mse":
        RMS error 3.741 -> 3.726 px, median 2.008 -> 1.998 px; a third and fourth round gain
        < 0.003 px).
    loss
        Objective of the final L-BFGS-B polish (the Levenberg-Marquardt stages before it
        always minimise the mean squared error):

        - "soft_l1" (the default): the mean of ``2 f^2 (sqrt(1 + r^2 / f^2) - 1)`` over the
          labels, ``f = loss_scale_px``, ``r`` the pixel distance. It is the squared error for
          ``r`` well below ``f`` (the weight of a 5 px residual is 0.89 of the squared error's)
          and grows only linearly beyond, so a few labels on the wrong spot pull less on the
          skeleton. On six simulated animals labelled like real labels
          (``LabelNoise.realistic``) it learned the lengths outside the tail more accurately
          than the mean squared error in every case (mean error 1.57 against 2.35 mm), and
          equally well on Gaussian labels (``benchmarks/RESULTS.md``).
        - "mse": the specification's and the reference implementation's objective, the mean
          squared reprojection error; use it to reproduce the paper's fit.
    loss_scale_px
        ``f`` of "soft_l1", px.
    initial_length_scale
        Factor on the typical skeleton the fit starts from (1: the typical proportions); for
        checking how much the optimum depends on its start.
    floor_px_per_mm, floor_height_mm
        The L-BFGS-B polish keeps the skeleton's floor markers (the feet) above the floor
        ``z = floor_height_mm`` (arena frame, mm): it adds ``(floor_px_per_mm * d)**2`` per
        labelled pose and floor marker to the sum of the label losses, ``d`` = how far the
        marker is below the floor, mm (:mod:`recon.floor`): a foot 1 mm below costs as much as
        a label 1 px off. With that weight the lowest feet of table_2's labelled poses reach
        about as far below the floor as the triangulated labels themselves (5th percentile
        -4.1 mm against the labels' -2.9 mm); without the floor the fit puts them up to 19 mm
        below it, with the same label error (``benchmarks/RESULTS.md``, "The floor"). The polish's objective, its
        history and its stall rule include this term; the fresh starts between the polishes
        compare poses by their label error alone. None: no floor (the specification's
        objective; also when the skeleton names no floor markers).
    """

    ftol: float = 2.0 ** -23
    gtol: float = 0.0
    maxcor: int = 20
    maxls: int = 200
    precondition: bool = True
    stall_window: int = 150
    stall_gain_px: float = 0.002
    max_iterations: int = 5000
    pose_iterations: int = 30
    joint_iterations: int = 100
    restart_iterations: int = 30
    cycles: int = 2
    loss: str = "soft_l1"
    loss_scale_px: float = 10.0
    initial_length_scale: float = 1.0
    floor_px_per_mm: float | None = FLOOR_PX_PER_MM
    floor_height_mm: float = FLOOR_HEIGHT_MM


@dataclass(frozen=True)
class ResidualStatistics:
    """Reprojection errors of a set of points, px."""

    count: int
    mean: float
    median: float
    rmse: float
    p95: float

    @classmethod
    def of(cls, errors: np.ndarray) -> ResidualStatistics:
        """Statistics of the finite entries of ``errors`` (NaN entries are ignored)."""
        e = np.asarray(errors, dtype=float)
        e = e[np.isfinite(e)]
        if e.size == 0:
            return cls(0, math.nan, math.nan, math.nan, math.nan)
        return cls(int(e.size), float(e.mean()), float(np.median(e)), float(np.sqrt(np.mean(e ** 2))),
                   float(np.percentile(e, 95)))


@dataclass(frozen=True, eq=False)
class LearnedSkeleton:
    """The individual animal learned from labelled frames.

    Attributes
    ----------
    group_lengths
        (G,) mm, one length per length group of the skeleton.
    length_bounds
        (G, 2) mm, the boxes used.
    marker_offsets
        (M, 3) mm, in each marker's bone frame.
    offset_bounds
        (M, 3, 2) mm, the boxes used.
    frames
        (F,) the labelled frames.
    root_position, rotations
        (F, 3) mm and (F, B, 3) rad: the fitted pose of each labelled frame.
    errors
        (F, C, M) px reprojection error of each label, NaN where unlabelled.
    camera_names
        (C,) the cameras of ``errors``.
    iterations, evaluations
        L-BFGS-B iterations and objective evaluations, both stages together.
    wall_time_s
        Time of the whole fit, s.
    converged, message
        Whether the joint fit stopped on its tolerance (not the iteration cap), and why.
    history
        (K,) objective after each iteration, px^2: the mean squared error in the
        Levenberg-Marquardt stages, then ``loss``'s mean in the L-BFGS-B polish.
    loss, loss_scale_px
        The polish's objective (``LearningOptions.loss``) and its scale, px.
    floor_px_per_mm, floor_height_mm
        The polish's floor (``LearningOptions``), px/mm and mm; ``floor_px_per_mm`` 0: none.
    """

    group_lengths: np.ndarray
    length_bounds: np.ndarray
    marker_offsets: np.ndarray
    offset_bounds: np.ndarray
    frames: np.ndarray
    root_position: np.ndarray
    rotations: np.ndarray
    errors: np.ndarray
    camera_names: tuple[str, ...]
    iterations: int
    evaluations: int
    wall_time_s: float
    converged: bool
    message: str
    history: np.ndarray
    loss: str = "mse"
    loss_scale_px: float = 0.0
    floor_px_per_mm: float = 0.0
    floor_height_mm: float = 0.0

    def length_binding(self, tolerance_mm: float = 1e-3) -> np.ndarray:
        """(G,) int: -1 where a length sits on its lower bound, +1 on its upper, 0 inside."""
        lo, hi = self.length_bounds[:, 0], self.length_bounds[:, 1]
        at_hi = np.isfinite(hi) & (self.group_lengths >= hi - tolerance_mm)
        at_lo = (self.group_lengths <= lo + tolerance_mm) & (lo > 0) | (self.group_lengths <= tolerance_mm)
        return np.where(at_hi, 1, np.where(at_lo, -1, 0))

    def offset_binding(self, tolerance_mm: float = 1e-3) -> np.ndarray:
        """(M, 3) int: -1/+1 where a FREE offset component sits on a bound, 0 otherwise."""
        lo, hi = self.offset_bounds[..., 0], self.offset_bounds[..., 1]
        free = hi > lo
        at_hi = free & np.isfinite(hi) & (self.marker_offsets >= hi - tolerance_mm)
        at_lo = free & np.isfinite(lo) & (self.marker_offsets <= lo + tolerance_mm)
        return np.where(at_hi, 1, np.where(at_lo, -1, 0))

    @property
    def overall(self) -> ResidualStatistics:
        """Errors of all labels."""
        return ResidualStatistics.of(self.errors)

    def per_camera(self) -> list[ResidualStatistics]:
        """Errors per camera, in ``camera_names`` order."""
        return [ResidualStatistics.of(self.errors[:, c]) for c in range(self.errors.shape[1])]

    def per_marker(self) -> list[ResidualStatistics]:
        """Errors per marker, in the skeleton's marker order."""
        return [ResidualStatistics.of(self.errors[:, :, m]) for m in range(self.errors.shape[2])]


class _Layout:
    """The optimiser's variable vector: [lengths (G), free offsets (K), poses (F x P)], normalised."""

    def __init__(self, skeleton: Skeleton, n_frames: int, offset_bounds: np.ndarray) -> None:
        self.G = skeleton.n_length_groups
        M = skeleton.n_markers
        self.free_rotation = np.flatnonzero(skeleton.free.reshape(-1))
        self.P = 3 + len(self.free_rotation)
        self.F = n_frames
        # offsets = A @ v + b (mm): free components of original markers are variables;
        # mirrored markers follow them with x negated; fixed components are constants
        columns: list[tuple[int, int]] = []
        for m in range(M):
            if skeleton.marker_is_mirror[m]:
                continue
            for a in range(3):
                if offset_bounds[m, a, 1] > offset_bounds[m, a, 0]:
                    columns.append((m, a))
        self.K = len(columns)
        A = np.zeros((M * 3, self.K))
        b = np.where(offset_bounds[..., 0] == offset_bounds[..., 1], offset_bounds[..., 0], 0.0).reshape(-1)
        for k, (m, a) in enumerate(columns):
            A[m * 3 + a, k] = LENGTH_SCALE_MM
            partner = skeleton.mirror_marker[m]
            if partner != m:
                A[partner * 3 + a, k] = -LENGTH_SCALE_MM if a == 0 else LENGTH_SCALE_MM
        self.offset_columns = columns
        self.A = A
        self.b = b
        self.size = self.G + self.K + self.F * self.P



def _bounds(layout: _Layout, skeleton: Skeleton, length_bounds: np.ndarray,
            offset_bounds: np.ndarray) -> list[tuple[float | None, float | None]]:
    def scaled(value: float, scale: float) -> float | None:
        return None if not np.isfinite(value) else float(value / scale)

    bounds: list[tuple[float | None, float | None]] = []
    for lo, hi in length_bounds:
        bounds.append((scaled(max(lo, 0.0), LENGTH_SCALE_MM), scaled(hi, LENGTH_SCALE_MM)))
    for m, a in layout.offset_columns:
        lo, hi = offset_bounds[m, a]
        bounds.append((scaled(lo, LENGTH_SCALE_MM), scaled(hi, LENGTH_SCALE_MM)))
    limits = skeleton.limits.reshape(-1, 2)[layout.free_rotation]
    pose = [(None, None)] * 3 + [(scaled(lo, ROTATION_SCALE), scaled(hi, ROTATION_SCALE)) for lo, hi in limits]
    return bounds + pose * layout.F


class _Objective:
    """Mean squared reprojection error (or its soft-L1 version) of the normalised vector and its
    exact autograd gradient."""

    def __init__(self, problem: ReprojectionProblem, layout: _Layout, *, soft_l1_px: float = 0.0,
                 floor: FloorConstraint | None = None) -> None:
        self.problem = problem
        self.layout = layout
        self.soft_l1_px = float(soft_l1_px)  # 0: mean squared error
        self.floor = floor                     # None: no floor term (set for the polish)
        self.mask = (problem.sqrt_w > 0)  # (F, M, C)
        self.count = int(self.mask.sum())
        self.evaluations = 0

    def split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(global (G + K,), poses (F, P)) of the normalised vector."""
        n_global = self.layout.G + self.layout.K
        return x[:n_global], x[n_global:].reshape(self.layout.F, self.layout.P)

    def squared_errors(self, x: torch.Tensor) -> torch.Tensor:
        """(F, M, C) squared pixel distance of every observation (0 where unobserved)."""
        return self.problem.residuals(*self.split(x)).square().sum(-1)

    def __call__(self, x_np: np.ndarray) -> tuple[float, np.ndarray]:
        self.evaluations += 1
        x = torch.tensor(x_np, dtype=F64, requires_grad=True)
        glob, poses = self.split(x)
        markers = self.problem.markers(glob, poses)
        squared = self.problem.residuals(glob, poses, markers).square().sum(-1)
        f2 = self.soft_l1_px ** 2
        total = squared.sum() if f2 == 0 else (2 * f2 * (torch.sqrt(1 + squared / f2) - 1)).sum()
        if self.floor is not None:           # (depth below the floor / sd)^2, px^2 (sd = 1 / px per mm)
            total = total + self.floor.penetration(markers).square().sum()
        loss = total / self.count
        loss.backward()
        value = float(loss.detach())
        if not math.isfinite(value):
            raise NumericalError("skeleton learning: the objective became non-finite")
        return value, x.grad.numpy().copy()


def jacobi_scale(problem: ReprojectionProblem, layout: _Layout, x: np.ndarray) -> np.ndarray:
    """Jacobi preconditioning of the layout vector ``x``: the optimiser works on ``y = x / s``
    with ``s = 1 / |Jacobian column|`` (normalised to a median of 1; 1 for columns that do
    not move any projection), so a unit step moves the projections about equally for every
    variable."""
    n_global = layout.G + layout.K
    xt = torch.as_tensor(x, dtype=F64)
    norms = problem.column_norms(xt[:n_global], xt[n_global:].reshape(layout.F, layout.P))
    positive = norms > 1e-9 * max(norms.max(), 1e-300)
    scale = np.where(positive, 1.0 / np.maximum(norms, 1e-300), 1.0)
    return scale / (np.median(scale[positive]) if positive.any() else 1.0)


def _check_inputs(skeleton: Skeleton, cameras: CameraSet, uv: np.ndarray) -> None:
    expected = (cameras.names and len(cameras), skeleton.n_markers)
    if uv.ndim != 4 or uv.shape[1:] != (len(cameras), skeleton.n_markers, 2):
        raise InputDataError(f"labels: expected uv of shape (frame, {expected[0]} cameras, {expected[1]} "
                             f"markers, 2), got {uv.shape}")
    if uv.shape[0] == 0:
        raise InputDataError("labels: no labelled frames")
    per_frame = np.isfinite(uv[..., 0]).sum(axis=(1, 2))
    if np.all(per_frame == 0):
        raise InputDataError("labels: every frame is empty; nothing to learn from")


def learn_skeleton(skeleton: Skeleton, cameras: CameraSet, frames: np.ndarray, uv: np.ndarray, *,
                   species: str, weight_g: float, options: LearningOptions = LearningOptions(),
                   progress: Progress | None = None) -> LearnedSkeleton:
    """Fit bone lengths, marker offsets and one pose per labelled frame.

    Parameters
    ----------
    skeleton
        The skeleton definition (its allometry for ``species`` gives the length boxes).
    cameras
        Calibrated cameras, in the order of ``uv``'s camera axis.
    frames
        (F,) frame indices of the labelled frames.
    uv
        (F, C, M, 2) px labels in the skeleton's marker order, NaN where unlabelled.
    species, weight_g
        The animal.
    options
        Optimiser settings.
    progress
        Called as ``progress(stage, iteration, objective_px2)`` after each iteration (the
        objective of the stage: see ``LearnedSkeleton.history``).

    Returns
    -------
    LearnedSkeleton
    """
    started = time.perf_counter()
    uv = np.asarray(uv, dtype=float)
    _check_inputs(skeleton, cameras, uv)
    length_bounds = skeleton.length_bounds(species, weight_g)
    offset_bounds = skeleton.offset_bounds(weight_g)
    if options.loss not in LOSSES or not options.loss_scale_px > 0:
        raise ValueError(f"loss must be 'mse' or 'soft_l1' with loss_scale_px > 0, got {options.loss!r}, "
                         f"{options.loss_scale_px!r}")
    if not options.initial_length_scale > 0:
        raise ValueError(f"initial_length_scale must be > 0, got {options.initial_length_scale!r}")
    if options.floor_px_per_mm is not None and not (math.isfinite(options.floor_px_per_mm)
                                                    and options.floor_px_per_mm > 0):
        raise ValueError(f"floor_px_per_mm must be a positive number or None, got {options.floor_px_per_mm!r}")
    # g = min(0, z - height) / sd with sd = 1 / weight: the penalty (weight * depth)^2 is g^2 px^2
    floor = None if options.floor_px_per_mm is None else FloorConstraint.create(
        skeleton, options.floor_height_mm, 1.0 / options.floor_px_per_mm)
    typical = np.clip(skeleton.typical_lengths(species, weight_g) * options.initial_length_scale,
                      length_bounds[:, 0], length_bounds[:, 1])
    layout = _Layout(skeleton, uv.shape[0], offset_bounds)
    problem = ReprojectionProblem(skeleton, cameras, uv, None, layout.A, layout.b, layout.free_rotation,
                                  Scales(LENGTH_SCALE_MM, ROOT_SCALE_MM, ROTATION_SCALE))
    objective = _Objective(problem, layout)
    bounds = _bounds(layout, skeleton, length_bounds, offset_bounds)

    root, rotations, usable = initial_poses(skeleton, cameras, uv, None)
    if not usable.all():
        log.warning("%d labelled frames have too few labels to triangulate their snout and body axis; "
                    "they start from the median position", int((~usable).sum()))
    x0 = np.zeros(layout.size)
    x0[:layout.G] = typical / LENGTH_SCALE_MM
    poses = np.concatenate([root / ROOT_SCALE_MM,
                            rotations.reshape(layout.F, -1)[:, layout.free_rotation] / ROTATION_SCALE], axis=1)
    x0[layout.G + layout.K:] = poses.reshape(-1)
    x0 = np.clip(x0, [lo if lo is not None else -np.inf for lo, _ in bounds],
                 [hi if hi is not None else np.inf for _, hi in bounds])

    history: list[float] = []
    iterations = 0
    lower = np.array([-np.inf if lo is None else lo for lo, _ in bounds])
    upper = np.array([np.inf if hi is None else hi for _, hi in bounds])
    n_global = layout.G + layout.K
    glob_bounds = np.stack([lower[:n_global], upper[:n_global]], 1)
    pose_bounds = np.stack([lower[n_global:n_global + layout.P], upper[n_global:n_global + layout.P]], 1)

    def lm(stage: str, x: np.ndarray, optimise_global: bool, max_iterations: int) -> np.ndarray:
        nonlocal iterations

        def report(_it: int, cost: float) -> None:
            nonlocal iterations
            iterations += 1
            history.append(cost / objective.count)
            if progress is not None:
                progress(stage, iterations, cost / objective.count)

        result = levenberg_marquardt(problem, x[:n_global], x[n_global:].reshape(layout.F, layout.P),
                                     glob_bounds, pose_bounds, optimise_global=optimise_global,
                                     max_iterations=max_iterations, progress=report)
        log.info("%s: %d Levenberg-Marquardt iterations, RMS error %.3f px (%s)", stage, result.iterations,
                 math.sqrt(result.cost / objective.count), result.message)
        return result.x

    def lbfgsb(stage: str, x: np.ndarray, max_iterations: int) -> scipy.optimize.OptimizeResult:
        nonlocal iterations
        scale = jacobi_scale(problem, layout, x) if options.precondition else np.ones_like(x)

        def scaled_bound(value: float | None, k: int) -> float | None:
            return None if value is None else value / scale[k]

        y_bounds = [(scaled_bound(lo, k), scaled_bound(hi, k)) for k, (lo, hi) in enumerate(bounds)]

        def fun(y: np.ndarray) -> tuple[float, np.ndarray]:
            value, grad = objective(y * scale)
            return value, grad * scale

        rms_trace: list[float] = []

        def callback(intermediate_result: scipy.optimize.OptimizeResult) -> None:
            nonlocal iterations
            iterations += 1
            history.append(float(intermediate_result.fun))
            rms_trace.append(math.sqrt(max(float(intermediate_result.fun), 0.0)))
            if progress is not None:
                progress(stage, iterations, float(intermediate_result.fun))
            window = options.stall_window
            if window and len(rms_trace) > window and rms_trace[-1 - window] - rms_trace[-1] < options.stall_gain_px:
                raise StopIteration  # scipy's way to end a minimisation from the callback

        # one BLAS thread: OpenBLAS workers spinning after L-BFGS-B's BLAS calls otherwise
        # steal both cores from torch (measured: 4x slower objective evaluations)
        with threadpool_limits(limits=1, user_api="blas"):
            result = scipy.optimize.minimize(fun, x / scale, jac=True, method="L-BFGS-B", bounds=y_bounds,
                                             callback=callback,
                                             options={"ftol": options.ftol, "gtol": options.gtol,
                                                      "maxcor": options.maxcor, "maxls": options.maxls,
                                                      "maxiter": max_iterations,
                                                      "maxfun": 20 * max_iterations})
        log.info("%s: %d L-BFGS-B iterations, %s %.3f px (%s)", stage, result.nit,
                 "RMS error" if objective.soft_l1_px == 0 else "root of the mean soft-L1 loss",
                 math.sqrt(result.fun), result.message)
        result.x = result.x * scale
        return result

    def frame_costs(glob: np.ndarray, poses: np.ndarray, index: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            r = problem.select_frames(index).residuals(torch.as_tensor(glob, dtype=F64),
                                                       torch.as_tensor(poses, dtype=F64))
        return r.square().sum(dim=(1, 2, 3)).numpy()

    def restart_poses(x: np.ndarray) -> np.ndarray:
        """Every frame fitted again from fresh starts on the learned skeleton; the better pose is kept.

        Frames fitted while the skeleton was still wrong can sit in poor local minima (a limb
        bent the wrong way); measured on table_2 this lowers the RMS error from 3.81 to 3.76 px.
        """
        glob, poses = x[:n_global], x[n_global:].reshape(layout.F, layout.P).copy()
        counts = objective.mask.sum(dim=(1, 2)).numpy()
        poor = np.flatnonzero(counts > 0)
        costs = np.zeros(layout.F)
        costs[poor] = frame_costs(glob, poses[poor], poor)
        if poor.size == 0:
            return x
        best, best_cost = poses[poor].copy(), costs[poor].copy()
        for posture in (typical_rotations(skeleton), neutral_rotations(skeleton)):
            root_p, rot_p, _ = initial_poses(skeleton, cameras, uv[poor], None, posture)
            start = np.concatenate([root_p / ROOT_SCALE_MM,
                                    rot_p.reshape(len(poor), -1)[:, layout.free_rotation] / ROTATION_SCALE], 1)
            start = np.clip(start, pose_bounds[:, 0], pose_bounds[:, 1])
            result = levenberg_marquardt(problem.select_frames(poor), glob, start, glob_bounds, pose_bounds,
                                         optimise_global=False, max_iterations=options.restart_iterations)
            candidate = result.x[n_global:].reshape(len(poor), layout.P)
            cost = frame_costs(glob, candidate, poor)
            better = cost < best_cost
            best[better], best_cost[better] = candidate[better], cost[better]
        improved = int((best_cost < costs[poor] - 1e-9).sum())
        log.info("re-fitted %d frames from fresh starts; %d improved", len(poor), improved)
        poses[poor] = best
        return np.concatenate([glob, poses.reshape(-1)])

    with threadpool_limits(limits=1, user_api="blas"):
        x = lm("poses", x0, False, options.pose_iterations)
        x = lm("skeleton", x, True, options.joint_iterations)
        x = restart_poses(x)
    if options.loss == "soft_l1":
        objective.soft_l1_px = options.loss_scale_px
    objective.floor = floor
    final = lbfgsb("polish", x, options.max_iterations)
    for cycle in range(1, options.cycles):
        with threadpool_limits(limits=1, user_api="blas"):
            x = restart_poses(final.x)
        final = lbfgsb(f"polish {cycle + 1}", x, options.max_iterations)
    converged = final.nit < options.max_iterations

    x = torch.as_tensor(final.x, dtype=F64)
    with torch.no_grad():
        lengths, offsets, root_t, rotations_t = problem.decode(*objective.split(x))
        errors = torch.sqrt(objective.squared_errors(x)).numpy()
    errors = np.where(objective.mask.numpy(), errors, np.nan)
    return LearnedSkeleton(
        group_lengths=lengths.numpy().copy(), length_bounds=length_bounds, marker_offsets=offsets.numpy().copy(),
        offset_bounds=offset_bounds, frames=np.asarray(frames, dtype=np.int64), root_position=root_t.numpy().copy(),
        rotations=rotations_t.numpy().copy(), errors=np.swapaxes(errors, 1, 2), camera_names=cameras.names,
        iterations=iterations, evaluations=objective.evaluations, wall_time_s=time.perf_counter() - started,
        converged=converged, message=str(final.message), history=np.array(history), loss=options.loss,
        loss_scale_px=options.loss_scale_px if options.loss == "soft_l1" else 0.0,
        floor_px_per_mm=0.0 if floor is None else float(options.floor_px_per_mm or 0.0),
        floor_height_mm=0.0 if floor is None else floor.height_mm)
