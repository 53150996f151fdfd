"""Forward kinematics of a :class:`~recon.skeleton.Skeleton` in torch (acm-model.md sections 1-2).

For bone ``b`` with ancestors ``a1 ... ak`` (root side first) the bone frame is
``C_b = R(r_a1) ... R(r_ak) R(r_b) C0_b`` where ``R`` is the Rodrigues map and ``C0_b``
the bone's rest rotation (not inherited). The child joint is
``X_child = X_parent + length_b * C_b[:, 2]`` and marker ``m`` on joint ``j`` sits at
``X_j + C_{b(j)} v_m``. All computations are batched over any leading pose dimensions
and vectorised over the bones of one tree depth: one batched matrix product per depth,
no Python loop over poses or bones. Everything is differentiable; use float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from recon.rotations import rotation_matrix_from_rvec_torch as rodrigues
from recon.skeleton import Skeleton


@dataclass(frozen=True)
class PoseGeometry:
    """The result of forward kinematics for a batch of poses.

    Attributes
    ----------
    joints
        (..., J, 3) joint positions, mm, in the frame of the root translation (arena).
    bone_frames
        (..., B, 3, 3) bone frames ``C_b`` (columns: the bone's x, y, z axes).
    """

    joints: torch.Tensor
    bone_frames: torch.Tensor


class KinematicTree:
    """Precomputed index tensors for batched forward kinematics of one skeleton.

    Parameters
    ----------
    skeleton
        The skeleton; its bone order is the order of ``rotations`` and ``bone_lengths``.
    dtype, device
        Torch dtype and device of the constants (float64 recommended).
    """

    def __init__(self, skeleton: Skeleton, *, dtype: torch.dtype = torch.float64,
                 device: torch.device | str | None = None) -> None:
        self.skeleton = skeleton
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        depth = skeleton.bone_depth
        self._levels: list[torch.Tensor] = []
        self._parent_slot: list[torch.Tensor] = []
        position_in_level = np.zeros(skeleton.n_bones, dtype=np.int64)
        for d in range(int(depth.max()) + 1):
            bones = np.flatnonzero(depth == d)
            position_in_level[bones] = np.arange(len(bones))
            self._levels.append(torch.as_tensor(bones, device=self.device))
            parents = skeleton.bone_parent_bone[bones]
            if d > 0 and np.any(parents < 0):  # cannot happen for a validated skeleton
                raise ValueError("bone depth and parents disagree")
            self._parent_slot.append(torch.as_tensor(position_in_level[parents] if d > 0 else
                                                     np.zeros(len(bones), dtype=np.int64),
                                                     device=self.device))
        level_order = np.concatenate([lv.cpu().numpy() for lv in self._levels])
        self._to_bone_order = torch.as_tensor(np.argsort(level_order), device=self.device)
        self._rest_z = torch.tensor(skeleton.rest_rotation[:, :, 2], dtype=dtype, device=self.device)
        self._rest = torch.tensor(skeleton.rest_rotation, dtype=dtype, device=self.device)
        self._length_group = torch.tensor(skeleton.bone_length_group, device=self.device)
        self._marker_joint = torch.tensor(skeleton.marker_joint, device=self.device)
        self._marker_bone_slot = torch.tensor(skeleton.marker_bone + 1, device=self.device)

    # ---------------------------------------------------------------------------------------
    def bone_lengths(self, group_lengths: torch.Tensor) -> torch.Tensor:
        """Expand (..., G) group lengths to (..., B) bone lengths (mm)."""
        return group_lengths[..., self._length_group]

    def forward(self, root_position: torch.Tensor, rotations: torch.Tensor,
                bone_lengths: torch.Tensor) -> PoseGeometry:
        """Joint positions and bone frames of a batch of poses.

        Parameters
        ----------
        root_position
            (..., 3) root joint position, mm.
        rotations
            (..., B, 3) one Rodrigues vector per bone, rad (fixed components should be 0;
            they are used as given).
        bone_lengths
            (B,) or (..., B) bone lengths, mm (see :meth:`bone_lengths` for groups).

        Returns
        -------
        PoseGeometry
            ``joints`` (..., J, 3) with joint 0 the root and joint ``b + 1`` the child of
            bone ``b``; ``bone_frames`` (..., B, 3, 3).
        """
        batch = torch.broadcast_shapes(root_position.shape[:-1], rotations.shape[:-2],
                                       bone_lengths.shape[:-1])
        local = rodrigues(rotations)  # (..., B, 3, 3)
        frames_by_level: list[torch.Tensor] = []
        chains_by_level: list[torch.Tensor] = []
        joints_by_level: list[torch.Tensor] = []
        root = root_position.expand(batch + (3,))
        for d, bones in enumerate(self._levels):
            own = local[..., bones, :, :]
            if d == 0:
                chain = own
                start = root.unsqueeze(-2)
            else:
                slot = self._parent_slot[d]
                chain = chains_by_level[d - 1][..., slot, :, :] @ own
                start = joints_by_level[d - 1][..., slot, :]
            direction = (chain @ self._rest_z[bones].unsqueeze(-1)).squeeze(-1)
            length = bone_lengths[..., bones].unsqueeze(-1)
            chains_by_level.append(chain)
            joints_by_level.append(start + length * direction)
            frames_by_level.append(chain @ self._rest[bones])
        frames = torch.cat(frames_by_level, dim=-3)[..., self._to_bone_order, :, :]
        children = torch.cat(joints_by_level, dim=-2)[..., self._to_bone_order, :]
        joints = torch.cat([root.unsqueeze(-2), children], dim=-2)
        return PoseGeometry(joints=joints, bone_frames=frames.expand(batch + frames.shape[-3:]))

    def marker_frames(self, geometry: PoseGeometry) -> torch.Tensor:
        """(..., M, 3, 3) the frame carrying each marker's offset (identity on the root joint)."""
        frames = geometry.bone_frames
        eye = torch.eye(3, dtype=frames.dtype, device=frames.device).expand(frames.shape[:-3] + (1, 3, 3))
        return torch.cat([eye, frames], dim=-3)[..., self._marker_bone_slot, :, :]

    def markers(self, geometry: PoseGeometry, offsets: torch.Tensor) -> torch.Tensor:
        """Marker positions ``X_j + C_b(j) v_m``.

        Parameters
        ----------
        geometry
            Output of :meth:`forward`.
        offsets
            (M, 3) or (..., M, 3) marker offsets in their bone frames, mm (markers on
            the root joint use the identity frame; their offsets should be 0).

        Returns
        -------
        torch.Tensor
            (..., M, 3) marker positions, mm.
        """
        anchors = geometry.joints[..., self._marker_joint, :]
        return anchors + (self.marker_frames(geometry) @ offsets.unsqueeze(-1)).squeeze(-1)


def forward_kinematics(skeleton: Skeleton, root_position: torch.Tensor, rotations: torch.Tensor,
                       bone_lengths: torch.Tensor) -> PoseGeometry:
    """One-off forward kinematics (builds a :class:`KinematicTree`; reuse one in loops)."""
    tree = KinematicTree(skeleton, dtype=rotations.dtype, device=rotations.device)
    return tree.forward(root_position, rotations, bone_lengths)
