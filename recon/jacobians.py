"""Analytic Jacobians of marker positions with respect to pose and skeleton parameters.

For Gauss-Newton / Levenberg-Marquardt fits (skeleton learning, per-frame pose fitting),
where forward-mode autograd would need one pass per variable. With ``C_b`` the rotation
chain of bone ``b`` (without its rest rotation), ``s_b`` its start joint and ``J_l`` the left
Jacobian of the rotation-vector map, a change of component ``a`` of bone ``b``'s rotation
vector turns everything downstream of ``b`` about ``s_b`` with the world axis
``w = C_parent(b) J_l(r_b) e_a``: ``dp = w x (p - s_b)``; a change of a bone's length moves
everything downstream of the bone's child joint along the bone; an offset component moves
its marker along the carrying bone's frame axis; the root translation moves everything.
All shapes are batched over frames; verified against autograd in the tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from recon.kinematics import KinematicTree
from recon.skeleton import Skeleton

_SMALL = 1e-8


def left_jacobian(rvec: torch.Tensor) -> torch.Tensor:
    """Left Jacobian of the rotation-vector map, ``(..., 3) -> (..., 3, 3)``.

    ``d/de exp([r + e]x) = [J_l(r) de]x exp([r]x)``, ``J_l = I + (1 - cos t)/t^2 [r]x +
    (t - sin t)/t^3 [r]x^2`` with series near ``t = 0``.
    """
    t2 = (rvec * rvec).sum(-1)
    small = t2 < _SMALL
    safe = torch.where(small, torch.ones_like(t2), t2)
    t = torch.sqrt(safe)
    a = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / safe)
    b = torch.where(small, 1.0 / 6.0 - t2 / 120.0, (t - torch.sin(t)) / (safe * t))
    x, y, z = rvec.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(rvec.shape + (3,))
    eye = torch.eye(3, dtype=rvec.dtype, device=rvec.device)
    return eye + a[..., None, None] * skew + b[..., None, None] * (skew @ skew)


@dataclass(frozen=True)
class MarkerJacobians:
    """Markers and their derivatives for a batch of F poses.

    Attributes
    ----------
    markers
        (F, M, 3) mm.
    d_rotation
        (F, R, M, 3) mm per rad, one column per free rotation component (bone order, x y z).
    d_length
        (F, G, M, 3) mm per mm, one column per length group.
    d_offset
        (F, M, 3, 3) mm per mm: the carrying frame of each marker (column a = offset axis a).
    """

    markers: torch.Tensor
    d_rotation: torch.Tensor
    d_length: torch.Tensor
    d_offset: torch.Tensor


class MarkerJacobian:
    """Precomputed tree tables for :meth:`evaluate` (one per skeleton)."""

    def __init__(self, skeleton: Skeleton) -> None:
        self.skeleton = skeleton
        self.tree = KinematicTree(skeleton)
        B = skeleton.n_bones
        ancestor = np.eye(B, dtype=bool)  # ancestor[b, c]: b is c or an ancestor of c
        for c in range(B):
            p = skeleton.bone_parent_bone[c]
            while p >= 0:
                ancestor[p, c] = True
                p = skeleton.bone_parent_bone[p]
        carrying = skeleton.marker_bone  # -1 for markers on the root
        downstream = np.zeros((B, skeleton.n_markers), dtype=bool)  # bone b moves marker m
        for m, c in enumerate(carrying):
            if c >= 0:
                downstream[:, m] = ancestor[:, c]
        free = np.flatnonzero(skeleton.free.reshape(-1))
        self.free_bone = torch.as_tensor(free // 3)
        self.free_axis = torch.as_tensor(free % 3)
        self.rotation_moves = torch.as_tensor(downstream[free // 3], dtype=torch.float64)  # (R, M)
        self._length_bone_moves = torch.as_tensor(downstream, dtype=torch.float64)  # (B, M)
        self._group_of_bone = torch.tensor(skeleton.bone_length_group)
        self._parent = torch.as_tensor(np.where(skeleton.bone_parent_bone < 0, B, skeleton.bone_parent_bone))
        self._start_joint = torch.tensor(skeleton.bone_parent_joint)

    def evaluate(self, root: torch.Tensor, rotations: torch.Tensor, group_lengths: torch.Tensor,
                 offsets: torch.Tensor) -> MarkerJacobians:
        """Markers and Jacobians.

        Parameters
        ----------
        root
            (F, 3) mm.
        rotations
            (F, B, 3) rad.
        group_lengths
            (G,) mm.
        offsets
            (M, 3) mm.
        """
        tree = self.tree
        F = root.shape[0]
        geometry = tree.forward(root, rotations, tree.bone_lengths(group_lengths))
        markers = tree.markers(geometry, offsets)
        # rotation chains without rest rotation: C_rot = C_b C0_b^T; the parent's chain for each bone
        rest = torch.tensor(self.skeleton.rest_rotation, dtype=root.dtype)
        chains = geometry.bone_frames @ rest.transpose(-1, -2)  # (F, B, 3, 3)
        eye = torch.eye(3, dtype=root.dtype).expand(F, 1, 3, 3)
        parent_chain = torch.cat([chains, eye], dim=1)[:, self._parent]  # (F, B, 3, 3)
        # rotation columns: axis w = C_parent J_l(r_b) e_a, dp = w x (p - s_b)
        Jl = left_jacobian(rotations)  # (F, B, 3, 3)
        columns = (parent_chain @ Jl)[:, self.free_bone].transpose(-1, -2)  # (F, R, column, xyz)
        axes = columns[:, torch.arange(len(self.free_bone)), self.free_axis]  # (F, R, 3)
        starts = geometry.joints[:, self._start_joint[self.free_bone]]  # (F, R, 3)
        lever = markers[:, None, :, :] - starts[:, :, None, :]  # (F, R, M, 3)
        d_rotation = torch.cross(axes[:, :, None, :].expand_as(lever), lever, dim=-1) \
            * self.rotation_moves[None, :, :, None]
        # length columns: bone b's direction, for every marker downstream of b, summed per group
        directions = geometry.bone_frames[..., :, 2]  # (F, B, 3)
        per_bone = directions[:, :, None, :] * self._length_bone_moves[None, :, :, None]  # (F, B, M, 3)
        d_length = torch.zeros(F, self.skeleton.n_length_groups, self.skeleton.n_markers, 3, dtype=root.dtype)
        d_length = d_length.index_add(1, self._group_of_bone, per_bone)
        d_offset = tree.marker_frames(geometry)  # (F, M, 3, 3)
        return MarkerJacobians(markers=markers, d_rotation=d_rotation, d_length=d_length, d_offset=d_offset)
