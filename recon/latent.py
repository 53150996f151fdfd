"""The normalised latent pose state and its mapping to poses (acm-model.md section 6).

The state ``z`` has ``3 + n_free`` entries (50 for the ACM rodent): the root
translation, then every free Rodrigues component in bone order (x, y, z within a
bone). The mapping to a pose is

- root translation ``t0 = 500 mm * z_t`` (50 cm, the reference's normalisation);
- an unbounded component (the global head rotation) ``r = (pi/2) * z``;
- a bounded component with limits [lo, hi], centre ``c`` and half range ``h``:
  ``r = c + h * erf((sqrt(pi)/2) * z)``, slope ``h`` at ``z = 0`` and saturating at the
  limits, so no pose outside the limits can be represented.

The inverse uses ``erfinv`` with ``(r - c)/h`` clamped to +-0.9 so start values stay finite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from recon.skeleton import AXIS_NAMES, Skeleton

ROOT_SCALE_MM = 500.0
ROTATION_SCALE_RAD = math.pi / 2.0
_ERF_GAIN = math.sqrt(math.pi) / 2.0
INVERSE_CLAMP = 0.9


#: States per chunk of :meth:`PoseSpace.to_pose`.
_CHUNK_STATES = 2048


def _columns(array: torch.Tensor, index: torch.Tensor | slice) -> torch.Tensor:
    """``array[:, index]``: a view for a slice, else a new array, from ``index_select``
    without an autograd graph and from advanced indexing with one (``index_select``'s
    backward, a parallel scatter, stalls on a busy machine)."""
    if isinstance(index, slice) or (torch.is_grad_enabled() and array.requires_grad):
        return array[:, index]
    return array.index_select(1, index)


def _index_or_slice(index: np.ndarray, device: torch.device) -> torch.Tensor | slice:
    """``index`` as a slice where it is a contiguous range, else as a tensor."""
    if len(index) and np.array_equal(index, np.arange(index[0], index[0] + len(index))):
        return slice(int(index[0]), int(index[0]) + len(index))
    return torch.as_tensor(index, device=device)


@dataclass(frozen=True, eq=False)
class PoseSpace:
    """Latent state <-> pose for one skeleton and one set of rotation limits.

    Build it with :meth:`create`.

    Attributes
    ----------
    skeleton
        The skeleton whose free components make up the state.
    limits
        (B, 3, 2) rad, the limits used (the skeleton's, or replaced ones for ablations).
    free_flat_index
        (n_free,) indices of the free components into a flattened (B * 3) rotation array.
    centre, half_range
        (n_free,) rad; ``half_range`` is ``inf`` for unbounded components.
    bounded
        (n_free,) bool.
    """

    skeleton: Skeleton
    limits: np.ndarray
    free_flat_index: np.ndarray
    centre: np.ndarray
    half_range: np.ndarray
    bounded: np.ndarray

    @classmethod
    def create(cls, skeleton: Skeleton, limits: np.ndarray | None = None) -> PoseSpace:
        """Build the pose space.

        Parameters
        ----------
        skeleton
            The skeleton.
        limits
            Optional (B, 3, 2) rad limits replacing the skeleton's (e.g. relaxed limits
            for the paper's "temporal model" ablation); infinite bounds mean unbounded.
        """
        lim = np.array(skeleton.limits if limits is None else limits, dtype=float)
        if lim.shape != skeleton.limits.shape:
            raise ValueError(f"limits must have shape {skeleton.limits.shape}, got {lim.shape}")
        flat = np.flatnonzero(skeleton.free.reshape(-1))
        lo = lim.reshape(-1, 2)[flat, 0]
        hi = lim.reshape(-1, 2)[flat, 1]
        bounded = np.isfinite(lo) & np.isfinite(hi)
        if np.any(np.isfinite(lo) != np.isfinite(hi)):
            raise ValueError("half-bounded rotation components are not supported by the erf mapping")
        if np.any(bounded & ~(hi > lo)):
            raise ValueError("every bounded component needs low < high")
        centre = np.zeros(len(flat))
        centre[bounded] = 0.5 * (lo[bounded] + hi[bounded])
        half = np.full(len(flat), np.inf)
        half[bounded] = 0.5 * (hi[bounded] - lo[bounded])
        for arr in (lim, flat, centre, half, bounded):
            arr.setflags(write=False)
        return cls(skeleton, lim, flat, centre, half, bounded)

    @property
    def n_state(self) -> int:
        """Length of the latent state: 3 + number of free components."""
        return 3 + len(self.free_flat_index)

    def state_names(self) -> list[str]:
        """One label per state entry, e.g. ``root.x``, ``humerus_L.z``."""
        names = [f"root.{a}" for a in AXIS_NAMES]
        for flat in self.free_flat_index:
            names.append(f"{self.skeleton.bone_names[flat // 3]}.{AXIS_NAMES[flat % 3]}")
        return names

    # ------------------------------------------------------------------------------------
    def _constants(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        centre = torch.as_tensor(np.array(self.centre), dtype=like.dtype, device=like.device)
        half = torch.as_tensor(np.where(self.bounded, self.half_range, 1.0), dtype=like.dtype,
                               device=like.device)
        bounded = torch.as_tensor(np.array(self.bounded), device=like.device)
        return centre, half, bounded

    def to_pose(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Map latent states to poses.

        Parameters
        ----------
        z
            (..., n_state) latent states (normalised units).

        Returns
        -------
        root_position : torch.Tensor
            (..., 3) mm.
        rotations : torch.Tensor
            (..., B, 3) rad; fixed components are 0.
        """
        if z.shape[-1] != self.n_state:
            raise ValueError(f"expected (..., {self.n_state}) latent states, got {tuple(z.shape)}")
        bounded_column, centre, half, unbounded_column, assemble = self._pose_tables(z)
        # bounded components c + h erf(g z), unbounded (pi/2) z, then one gather places them
        # (and a zero column for the fixed ones) in the flattened (B * 3) rotations, in chunks
        # of states that keep the work arrays in the CPU cache
        states = z.reshape(-1, self.n_state)
        rotations = z.new_empty((states.shape[0], self.skeleton.n_bones * 3))
        for start in range(0, states.shape[0], _CHUNK_STATES):
            stop = start + _CHUNK_STATES
            free = states[start:stop, 3:]
            bounded = torch.addcmul(centre, half, torch.erf(_columns(free, bounded_column) * _ERF_GAIN))
            unbounded = _columns(free, unbounded_column) * ROTATION_SCALE_RAD
            pieces = torch.cat([free.new_zeros((free.shape[0], 1)), bounded, unbounded], dim=1)
            if torch.is_grad_enabled() and pieces.requires_grad:
                rotations[start:stop] = pieces[:, assemble]
            else:
                torch.index_select(pieces, 1, assemble, out=rotations[start:stop])
        return ROOT_SCALE_MM * z[..., :3], rotations.view(z.shape[:-1] + (self.skeleton.n_bones, 3))

    def _pose_tables(self, like: torch.Tensor) -> tuple[torch.Tensor | slice, ...]:
        """For :meth:`to_pose`, cached per dtype and device: the free columns of the bounded
        components (a slice if contiguous) with their centres and half ranges, those of the
        unbounded ones, and the source column (0 = zero, then bounded, then unbounded) of
        every flattened rotation."""
        cache = self.__dict__.setdefault("_pose_table_cache", {})
        key = (like.dtype, like.device)
        if key not in cache:
            bounded = np.flatnonzero(self.bounded)
            unbounded = np.flatnonzero(~self.bounded)
            source = np.zeros(self.skeleton.n_bones * 3, dtype=np.int64)
            source[self.free_flat_index[bounded]] = 1 + np.arange(len(bounded))
            source[self.free_flat_index[unbounded]] = 1 + len(bounded) + np.arange(len(unbounded))
            cache[key] = (_index_or_slice(bounded, like.device),
                          torch.tensor(self.centre[bounded], dtype=like.dtype, device=like.device),
                          torch.tensor(self.half_range[bounded], dtype=like.dtype, device=like.device),
                          _index_or_slice(unbounded, like.device),
                          torch.as_tensor(source, device=like.device))
        return cache[key]

    def from_pose(self, root_position: torch.Tensor, rotations: torch.Tensor,
                  clamp: float = INVERSE_CLAMP) -> torch.Tensor:
        """Latent states of poses (the inverse of :meth:`to_pose`, clamped for bounded ones).

        Parameters
        ----------
        root_position
            (..., 3) mm.
        rotations
            (..., B, 3) rad; only the free components are read.
        clamp
            Bounded components are first clamped to ``centre +- clamp * half_range`` so the
            inverse erf stays finite (0.9 by the specification).

        Returns
        -------
        torch.Tensor
            (..., n_state).
        """
        centre, half, bounded = self._constants(rotations)
        index = torch.as_tensor(np.array(self.free_flat_index), device=rotations.device)
        values = rotations.reshape(rotations.shape[:-2] + (-1,))[..., index]
        ratio = ((values - centre) / half).clamp(-clamp, clamp)
        free = torch.where(bounded, torch.erfinv(ratio) / _ERF_GAIN, values / ROTATION_SCALE_RAD)
        return torch.cat([root_position / ROOT_SCALE_MM, free], dim=-1)

    def free_values(self, rotations: torch.Tensor) -> torch.Tensor:
        """(..., n_free) the free components of (..., B, 3) rotations, rad."""
        index = torch.as_tensor(np.array(self.free_flat_index), device=rotations.device)
        return rotations.reshape(rotations.shape[:-2] + (-1,))[..., index]
