"""The smoother's inner loops compiled with numba (:mod:`recon.compiled_kernels`), for inference.

The measurement function ``h`` is the same map as :class:`recon.measurement.MarkerObservationModel`
(latent state -> erf-mapped pose -> forward kinematics -> markers -> camera projection ->
normalised image positions), written as one loop per pose so that a pose's work stays in
registers and the CPU cache instead of the hundreds of small tensor operations (and their
per-call overhead) of the batched torch path: the unscented filter calls ``h`` on ``2n = 100``
sigma points per frame, sequentially over frames, where the torch path costs about 1.6 ms per
call. On top of ``h`` the module offers the whole cubature filter, the RTS smoother, the R
M-step fused with ``h`` and the joint spreads of sigma points, each the compiled twin of the
torch code in :mod:`recon.unscented`, :mod:`recon.em` and :mod:`recon.reconstruct`.

There are no gradients: learning and the per-frame fits keep the differentiable torch path,
and the tests hold the two paths to round-off of each other. numba is imported lazily;
without it (or with ``KINELAB_COMPILED_MEASUREMENT=0``) the factories here return ``None`` and
the callers keep the torch path.

Output layout of ``h``: the projection's native ``(marker, camera, xy)`` order, flattened, in
normalised units ``u / (W/2) - 1``; NaN for a marker behind a camera (depth <= 0). With a
floor (:mod:`recon.floor`) the K floor markers' penetrations follow, in the floor's order.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from functools import cache

import numpy as np
import torch

from recon.floor import FloorConstraint
from recon.latent import PoseSpace

log = logging.getLogger(__name__)

#: Set to 0 to disable the compiled path (the torch path is then used everywhere).
ENVIRONMENT_SWITCH = "KINELAB_COMPILED_MEASUREMENT"
#: Calls with fewer poses run in the calling thread (a filter step has 2n = 100).
PARALLEL_MIN_POSES = 1000


@dataclass(frozen=True, eq=False)
class MeasurementTables:
    """Everything the kernel needs, as contiguous float64 / int64 numpy arrays.

    Attributes
    ----------
    free_flat_index
        (F,) index of each free state component (state entries 3..) in the flattened (B * 3)
        rotation vectors.
    bounded, centre, half_range
        (F,) whether each free component has limits, their centre and half range (rad).
    bone_order
        (B,) bones in an order where every bone comes after its parent (tree depth order).
    bone_parent_joint
        (B,) parent joint of each bone (joint 0 is the root, joint ``b + 1`` the child of ``b``).
    bone_parent_bone
        (B,) bone ending at that joint, -1 for the root.
    rest_rotation
        (B, 3, 3) the rest orientation ``C0`` of each bone (not inherited by children).
    bone_lengths
        (B,) mm.
    marker_joint, marker_bone
        (M,) joint of each marker and the bone whose frame carries its offset (-1: none).
    marker_offsets
        (M, 3) mm.
    rotation, translation, focal, principal, distortion, inverse_half_size
        Camera parameters: (C, 3, 3) world-to-camera R, (C, 3) t mm, (C, 2) px, (C, 2) px,
        (C, 5) OpenCV ``k1, k2, p1, p2, k3``, (C, 2) ``2/W, 2/H``.
    floor_slot, floor_height, floor_inverse_sd
        The floor (:mod:`recon.floor`): (M,) each marker's row among the K penetrations that
        follow the projections in ``h``'s output (-1: not a floor marker), (K,) the floor's
        height, mm, and (K,) ``1 / sd``, 1/mm. K = 0 without a floor.
    """

    free_flat_index: np.ndarray
    bounded: np.ndarray
    centre: np.ndarray
    half_range: np.ndarray
    bone_order: np.ndarray
    bone_parent_joint: np.ndarray
    bone_parent_bone: np.ndarray
    rest_rotation: np.ndarray
    bone_lengths: np.ndarray
    marker_joint: np.ndarray
    marker_bone: np.ndarray
    marker_offsets: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    focal: np.ndarray
    principal: np.ndarray
    distortion: np.ndarray
    inverse_half_size: np.ndarray
    floor_slot: np.ndarray
    floor_height: np.ndarray
    floor_inverse_sd: np.ndarray

    @classmethod
    def create(cls, space: PoseSpace, bone_lengths: np.ndarray, marker_offsets: np.ndarray,
               rotation: np.ndarray, translation: np.ndarray, focal: np.ndarray, principal: np.ndarray,
               distortion: np.ndarray, image_size: np.ndarray, floor: FloorConstraint | None = None
               ) -> MeasurementTables:
        """Collect the tables of one animal and rig (shapes as in the attributes; ``image_size``
        (C, 2) px; ``floor`` None: no penetrations in the output)."""
        skeleton = space.skeleton
        f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)
        i64 = lambda a: np.ascontiguousarray(a, dtype=np.int64)
        if floor is None:
            slots, height, inverse_sd = np.full(skeleton.n_markers, -1), np.zeros(0), np.zeros(0)
        else:
            slots = floor.marker_slots(skeleton.n_markers)
            height = np.full(floor.n_markers, floor.height_mm)
            inverse_sd = np.full(floor.n_markers, 1.0 / floor.sd_mm)
        return cls(
            free_flat_index=i64(space.free_flat_index), bounded=np.ascontiguousarray(space.bounded, dtype=np.bool_),
            centre=f64(space.centre), half_range=f64(np.where(space.bounded, space.half_range, 1.0)),
            bone_order=i64(np.argsort(skeleton.bone_depth, kind="stable")),
            bone_parent_joint=i64(skeleton.bone_parent_joint), bone_parent_bone=i64(skeleton.bone_parent_bone),
            rest_rotation=f64(skeleton.rest_rotation), bone_lengths=f64(bone_lengths),
            marker_joint=i64(skeleton.marker_joint), marker_bone=i64(skeleton.marker_bone),
            marker_offsets=f64(marker_offsets), rotation=f64(rotation), translation=f64(translation),
            focal=f64(focal), principal=f64(principal), distortion=f64(distortion),
            inverse_half_size=f64(2.0 / np.asarray(image_size, dtype=np.float64)),
            floor_slot=i64(slots), floor_height=f64(height), floor_inverse_sd=f64(inverse_sd))

    @property
    def width(self) -> int:
        """Entries of ``h``'s whole output: M * C * 2 projections, then K penetrations."""
        return self.marker_joint.shape[0] * self.rotation.shape[0] * 2 + self.floor_height.shape[0]

    def arguments(self) -> tuple[np.ndarray, ...]:
        return (self.free_flat_index, self.bounded, self.centre, self.half_range, self.bone_order,
                self.bone_parent_joint, self.bone_parent_bone, self.rest_rotation, self.bone_lengths,
                self.marker_joint, self.marker_bone, self.marker_offsets, self.rotation, self.translation,
                self.focal, self.principal, self.distortion, self.inverse_half_size, self.floor_slot,
                self.floor_height, self.floor_inverse_sd)


@cache
def _kernels():
    """The numba kernels module, or None when numba is unavailable or switched off."""
    if os.environ.get(ENVIRONMENT_SWITCH, "1").strip() == "0":
        log.info("compiled measurement switched off (%s=0): using the torch path", ENVIRONMENT_SWITCH)
        return None
    try:
        import numba
    except ImportError:
        log.info("numba is not installed: the smoother uses the (slower) torch measurement path")
        return None
    if "NUMBA_THREADING_LAYER" not in os.environ:
        # numba's own thread pool: no second OpenMP runtime beside torch's
        numba.config.THREADING_LAYER = "workqueue"
    from recon import compiled_kernels

    log.debug("compiled measurement: numba %s, %d threads (kernels compile on first use, then are cached "
              "next to recon/compiled_kernels.py)", numba.__version__, numba.get_num_threads())
    return compiled_kernels


def limit_kernel_threads(threads: int) -> None:
    """Let the compiled kernels' batched drivers use at most ``threads`` threads.

    Parameters
    ----------
    threads
        The limit (at least 1, at most numba's thread count). Selects the kernels'
        threading layer first, as their first use would; a no-op without numba.
    """
    if _kernels() is None:
        return
    import numba

    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))


class CompiledMeasurement:
    """``h`` at some native-layout entries, compiled (see the module docstring).

    Parameters
    ----------
    kernels
        The :mod:`recon.compiled_kernels` module.
    tables
        The animal and the rig.
    entries
        (k,) indices into the native (marker, camera, xy) flattened output.
    """

    def __init__(self, kernels, tables: MeasurementTables, entries: np.ndarray) -> None:
        self._kernels = kernels
        self._arguments = tables.arguments()
        self._entries = np.ascontiguousarray(entries, dtype=np.int64)

    @staticmethod
    def _blocks(count: int) -> int:
        import numba

        return max(1, min(numba.get_num_threads(), count))

    @staticmethod
    def _states(z: torch.Tensor) -> np.ndarray:
        if z.requires_grad and torch.is_grad_enabled():
            raise RuntimeError("the compiled measurement has no gradients; use the torch path")
        return np.ascontiguousarray(z.detach().numpy(), dtype=np.float64)

    def __call__(self, z: torch.Tensor) -> torch.Tensor:
        """(..., n) states -> (..., k) normalised positions (NaN behind a camera)."""
        states = self._states(z).reshape(-1, z.shape[-1])
        out = np.empty((states.shape[0], len(self._entries)))
        if states.shape[0] < PARALLEL_MIN_POSES:
            self._kernels.measure_poses_serial(states, self._entries, out, *self._arguments)
        else:
            self._kernels.measure_poses(states, self._entries, out, self._blocks(states.shape[0]), *self._arguments)
        return torch.from_numpy(out).reshape(z.shape[:-1] + (len(self._entries),))

    def mean_squared_residuals(self, points: torch.Tensor, observations: torch.Tensor) -> torch.Tensor:
        """Per frame, the mean over its points of ``(y - h(point))**2``, without storing h.

        Parameters
        ----------
        points
            (F, P, n) states (e.g. the sigma points of each frame's posterior).
        observations
            (F, k) observations at the entries (any finite value where unobserved).

        Returns
        -------
        torch.Tensor
            (F, k); NaN where one of the frame's points projected behind a camera.
        """
        states = self._states(points)
        y = np.ascontiguousarray(observations.detach().numpy(), dtype=np.float64)
        if states.ndim != 3 or y.shape != (states.shape[0], len(self._entries)):
            raise ValueError(f"expected (F, P, n) points and (F, {len(self._entries)}) observations; "
                             f"got {states.shape} and {y.shape}")
        out = np.empty(y.shape)
        self._kernels.mean_squared_residuals(states, y, self._entries, out, self._blocks(states.shape[0]),
                                             *self._arguments)
        return torch.from_numpy(out)


    def cubature_filter(self, observations: torch.Tensor, weights: torch.Tensor, initial_mean: torch.Tensor,
                        initial_covariance: torch.Tensor, transition_covariance: torch.Tensor,
                        observation_variance: torch.Tensor, jitter_start: float, jitter_max: float
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, np.ndarray]:
        """The whole cubature filter in compiled code (see :func:`recon.unscented.unscented_filter`).

        Parameters
        ----------
        observations, weights
            (K, T, d) y (finite) and 1.0 where observed, else 0.0; d = this measurement's entries.
        initial_mean, initial_covariance, transition_covariance, observation_variance
            (K, n), (K, n, n), (n, n), (d,).
        jitter_start, jitter_max
            The relative Cholesky jitter range.

        Returns
        -------
        means, covariances, log_likelihood, status
            (K, T + 1, n), (K, T + 1, n, n), (K, T) and the (K, 3) per-chain status: largest
            jitter, dropped entries, first failed step (0: none).
        """
        array = lambda x: np.ascontiguousarray(x.detach().numpy(), dtype=np.float64)
        y, w = array(observations), array(weights)
        K, T, d = y.shape
        if d != len(self._entries) or w.shape != y.shape:
            raise ValueError(f"expected (K, T, {len(self._entries)}) observations and weights; got {y.shape} "
                             f"and {w.shape}")
        n = initial_mean.shape[-1]
        means = np.empty((K, T + 1, n))
        covariances = np.empty((K, T + 1, n, n))
        log_likelihood = np.zeros((K, T))
        status = np.zeros((K, 3))
        self._kernels.cubature_filter(y, w, array(initial_mean), array(initial_covariance),
                                      array(transition_covariance), array(observation_variance), self._entries,
                                      means, covariances, log_likelihood, status, jitter_start, jitter_max,
                                      *self._arguments)
        return torch.from_numpy(means), torch.from_numpy(covariances), torch.from_numpy(log_likelihood), status

    def joint_and_rotation_spread(self, points: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Per frame, the standard deviations over its points (population, ``1/P``) of the joint
        positions and of the rotation vectors.

        Parameters
        ----------
        points
            (F, P, n) states (the sigma points of each frame's posterior).

        Returns
        -------
        joint_std, rotation_std
            (F, J, 3) mm and (F, B, 3) rad.
        """
        states = self._states(points)
        if states.ndim != 3:
            raise ValueError(f"expected (F, P, n) points; got {states.shape}")
        n_bones = self._arguments[4].shape[0]
        joint_std = np.empty((states.shape[0], n_bones + 1, 3))
        rotation_std = np.empty((states.shape[0], n_bones, 3))
        self._kernels.joint_and_rotation_spread(states, joint_std, rotation_std, self._blocks(states.shape[0]),
                                                *self._arguments[:9])
        return joint_std, rotation_std


def compiled_measurement(tables: MeasurementTables, entries: np.ndarray | None) -> CompiledMeasurement | None:
    """``h`` restricted to some native-layout entries, compiled; None without numba.

    Parameters
    ----------
    tables
        The animal and the rig.
    entries
        (k,) indices into the native (marker, camera, xy) flattened output, or None for all.
    """
    kernels = _kernels()
    if kernels is None:
        return None
    return CompiledMeasurement(kernels, tables, np.arange(tables.width) if entries is None else entries)


def compiled_rts_smoother(means: torch.Tensor, covariances: torch.Tensor, transition_covariance: torch.Tensor,
                          jitter_start: float, jitter_max: float
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, np.ndarray] | None:
    """The random walk's RTS smoother in compiled code, or None without numba.

    Parameters
    ----------
    means, covariances
        (K, T + 1, n) and (K, T + 1, n, n) filtered.
    transition_covariance
        (n, n) Q.
    jitter_start, jitter_max
        The relative Cholesky jitter range.

    Returns
    -------
    smoothed means, smoothed covariances, cross covariances, status
        Shaped like the inputs, (K, T, n, n) ``Cov(z_t, z_t-1)``, and the (K, 2) per-chain status
        (largest jitter, first failed step or 0).
    """
    kernels = _kernels()
    if kernels is None:
        return None
    array = lambda x: np.ascontiguousarray(x.detach().numpy(), dtype=np.float64)
    m, p = array(means), array(covariances)
    K, steps, n = m.shape
    smoothed_means, smoothed_covariances = np.empty_like(m), np.empty_like(p)
    cross = np.empty((K, steps - 1, n, n))
    status = np.zeros((K, 2))
    kernels.rts_smoother(m, p, array(transition_covariance), smoothed_means, smoothed_covariances, cross, status,
                         jitter_start, jitter_max)
    return torch.from_numpy(smoothed_means), torch.from_numpy(smoothed_covariances), torch.from_numpy(cross), status
