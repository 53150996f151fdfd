"""Forward kinematics of a :class:`~recon.skeleton.Skeleton` in torch (acm-model.md sections 1-2).

For bone ``b`` with ancestors ``a1 ... ak`` (root side first) the bone frame is
``C_b = R(r_a1) ... R(r_ak) R(r_b) C0_b`` where ``R`` is the Rodrigues map and ``C0_b``
the bone's rest rotation (not inherited). The child joint is
``X_child = X_parent + length_b * C_b[:, 2]`` and marker ``m`` on joint ``j`` sits at
``X_j + C_{b(j)} v_m``. All computations are batched over any leading pose dimensions
and vectorised over the bones of one tree depth, with no Python loop over poses or bones.
Everything is differentiable; use float64.

Internally the poses are flattened and processed in chunks of ``_CHUNK_POSES``, with the
pose axis last and the bones first, in tree-depth order (rotation matrices as
``(bone, 3, 3, pose)``, points as ``(point, xyz, pose)``): then the bones of one depth are
one contiguous block, a batch of 3x3 products is one broadcast multiply and sum over
contiguous memory (far cheaper than torch's batched ``@`` on ``(pose, bone, 3, 3)``), the
work arrays of a chunk stay in the CPU cache, and a public pose-first output is one
transpose of a ``(bone * 9, pose)`` array, made only when it is first used.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from recon.rotations import rotation_matrix_along
from recon.skeleton import Skeleton
from recon.tensor_layout import transpose_into

#: Poses per chunk of :meth:`KinematicTree.forward` and :meth:`KinematicTree.markers`.
_CHUNK_POSES = 512


def _compose(left: torch.Tensor, right: torch.Tensor, out: torch.Tensor | None = None
             ) -> torch.Tensor:
    """Batched 3x3 products ``left @ right`` of (k, 3, 3, n) arrays (either may broadcast),
    into ``out`` if given (no autograd)."""
    if left.shape[0] * left.shape[-1] < 1024:  # fewest kernel launches
        return torch.sum(left.unsqueeze(3) * right.unsqueeze(1), 2, out=out)
    l0, l1, l2 = left.split(1, 2)  # fewest passes over memory
    r0, r1, r2 = right.split(1, 1)
    return torch.mul(l0, r0, out=out).addcmul_(l1, r1).addcmul_(l2, r2)


def _take(array: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``array[index]`` along the first axis: ``index_select`` without an autograd graph, else
    advanced indexing, whose backward (``index_put_``) does not stall like ``index_add_``'s
    parallel scatter on a busy machine."""
    if torch.is_grad_enabled() and array.requires_grad:
        return array[index]
    return array.index_select(0, index)


def _parents(block: torch.Tensor, where: tuple[int, int] | torch.Tensor | None) -> torch.Tensor:
    """The parents of a tree depth from the previous depth's block (see ``_parent_in_level``)."""
    if where is None:
        return block
    if isinstance(where, tuple):
        return block.narrow(0, *where)
    return _take(block, where)


def _batch_shape(*shapes: torch.Size) -> torch.Size:
    """``torch.broadcast_shapes``, without its cost when all shapes are equal."""
    return shapes[0] if all(shape == shapes[0] for shape in shapes) else torch.broadcast_shapes(*shapes)


@dataclass(frozen=True)
class _Workspace:
    """The pose-last arrays of one :meth:`KinematicTree.forward` call, chunk by chunk.

    Attributes
    ----------
    tree
        The tree that computed them (their bone order is its depth order).
    batch
        The leading pose shape of the outputs.
    frames
        Per chunk: (B + 1, 3, 3, n) bone frames in depth order, then the identity.
    points
        Per chunk: (1 + B, 3, n) mm, the root, then every bone's child joint in depth order.
    grad_enabled
        The autograd mode of the call, under which the pose-first outputs are made.
    """

    tree: KinematicTree
    batch: torch.Size
    frames: list[torch.Tensor]
    points: list[torch.Tensor]
    grad_enabled: bool

    def pose_first(self, chunks: list[torch.Tensor], rows: torch.Tensor, shape: tuple[int, ...]
                   ) -> torch.Tensor:
        """``(batch..., *shape)`` from the given rows (first axis) of pose-last chunks."""
        with torch.set_grad_enabled(self.grad_enabled):
            out = chunks[0].new_empty(self.batch + shape)
            flat, start = out.view((-1,) + shape), 0
            for chunk in chunks:
                transpose_into(_take(chunk, rows), flat[start:start + chunk.shape[-1]])
                start += chunk.shape[-1]
        return out


@dataclass(frozen=True)
class PoseGeometry:
    """The result of forward kinematics for a batch of poses.

    Attributes
    ----------
    joints
        (..., J, 3) joint positions, mm, in the frame of the root translation (arena).
    bone_frames
        (..., B, 3, 3) bone frames ``C_b`` (columns: the bone's x, y, z axes).

    Notes
    -----
    A geometry from :meth:`KinematicTree.forward` keeps that call's pose-last arrays, which
    :meth:`KinematicTree.markers` uses directly; ``joints`` and ``bone_frames`` are
    transposed out of them on first access (under the autograd mode of the call), so a
    caller that only needs markers never pays for them.
    """

    joints: torch.Tensor
    bone_frames: torch.Tensor
    #: Set by :meth:`KinematicTree.forward`; ``None`` for a geometry built otherwise.
    _workspace: _Workspace | None = field(default=None, init=False, repr=False, compare=False)

    def __getattr__(self, name: str) -> torch.Tensor:
        # only reached for an attribute not yet set: the outputs of KinematicTree.forward
        workspace = self.__dict__.get("_workspace")
        if workspace is None or name not in ("joints", "bone_frames"):
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        tree = workspace.tree
        if name == "joints":
            value = workspace.pose_first(workspace.points, tree._joint_point,
                                         (len(tree._joint_point), 3))
        else:
            value = workspace.pose_first(workspace.frames, tree._bone_position,
                                         (len(tree._bone_position), 3, 3))
        object.__setattr__(self, name, value)
        return value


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
        n_bones = skeleton.n_bones
        depth = skeleton.bone_depth
        # depth order, each depth one block, its bones sorted by their parent's place in the
        # previous block: then most parents are the previous block itself or a slice of it
        order = list(np.flatnonzero(depth == 0))
        self._level_sizes = [len(order)]
        #: per depth > 0: where its parents are in the previous block: None (the block
        #: itself, or its single bone broadcast), a (start, length) slice, or an index
        self._parent_in_level: list[tuple[int, int] | torch.Tensor | None] = []
        for d in range(1, int(depth.max()) + 1):
            previous = order[len(order) - self._level_sizes[-1]:]
            bones = np.flatnonzero(depth == d)
            slot = np.array([previous.index(p) for p in skeleton.bone_parent_bone[bones]])
            bones, slot = bones[np.argsort(slot, kind="stable")], np.sort(slot)
            if len(previous) == 1 or np.array_equal(slot, np.arange(len(previous))):
                self._parent_in_level.append(None)
            elif np.array_equal(slot, np.arange(slot[0], slot[0] + len(slot))):
                self._parent_in_level.append((int(slot[0]), len(slot)))
            else:
                self._parent_in_level.append(torch.as_tensor(slot, device=self.device))
            order.extend(bones)
            self._level_sizes.append(len(bones))
        order = np.array(order)
        position = np.empty(n_bones, dtype=np.int64)  # bone -> its place in depth order
        position[order] = np.arange(n_bones)
        self._depth_order = torch.as_tensor(order, device=self.device)
        self._bone_position = torch.as_tensor(position, device=self.device)
        rest = np.asarray(skeleton.rest_rotation, dtype=np.float64)
        with_rest = np.flatnonzero(np.any(rest != np.eye(3), axis=(1, 2)))
        self._rest_slots = torch.as_tensor(position[with_rest], device=self.device)
        # (R, 3, 3, 1): C0 of the bones with a rest rotation, for frames = chain @ C0
        self._rest = torch.tensor(rest[with_rest][..., None], dtype=dtype, device=self.device)
        self._identity = torch.eye(3, dtype=dtype, device=self.device)[None, :, :, None]
        self._length_group = torch.tensor(skeleton.bone_length_group, device=self.device)
        self._marker_joint = torch.tensor(skeleton.marker_joint, device=self.device)
        self._marker_bone_slot = torch.tensor(skeleton.marker_bone + 1, device=self.device)
        # joints and markers in the workspace arrays (root point 0, identity frame B)
        self._joint_point = torch.as_tensor(np.concatenate([[0], 1 + position]), device=self.device)
        self._marker_point = self._joint_point[self._marker_joint]
        self._marker_frame = torch.as_tensor(
            np.where(skeleton.marker_bone < 0, n_bones, position[skeleton.marker_bone]),
            device=self.device)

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
        lengths_batch = bone_lengths.shape[:-1]
        batch = _batch_shape(root_position.shape[:-1], rotations.shape[:-2],
                             *([lengths_batch] if lengths_batch else []))
        n_bones = self.skeleton.n_bones
        n = batch.numel()
        vectors = rotations.expand(batch + rotations.shape[-2:]).reshape(n, n_bones, 3)
        roots = root_position.expand(batch + (3,)).reshape(n, 3)
        lengths = bone_lengths.expand(batch + (n_bones,)).reshape(n, n_bones) \
            if bone_lengths.dim() > 1 else None
        fixed_lengths = None if lengths is not None else \
            _take(bone_lengths, self._depth_order)[:, None, None]  # (B, 1, 1)
        frames, points = [], []
        for start in range(0, max(n, 1), _CHUNK_POSES):
            stop = start + _CHUNK_POSES
            chunk_lengths = fixed_lengths if lengths is None else \
                _take(lengths[start:stop].t(), self._depth_order).unsqueeze(1)
            chunk_frames, chunk_points = self._chunk(vectors[start:stop], roots[start:stop],
                                                     chunk_lengths)
            frames.append(chunk_frames)
            points.append(chunk_points)
        geometry = object.__new__(PoseGeometry)  # joints and bone_frames made on first access
        object.__setattr__(geometry, "_workspace",
                           _Workspace(self, batch, frames, points, torch.is_grad_enabled()))
        return geometry

    def _chunk(self, vectors: torch.Tensor, roots: torch.Tensor, lengths: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames (B + 1, 3, 3, n) and points (1 + B, 3, n) of (n, B, 3) rotation vectors,
        (n, 3) roots and (B, 1, n) or (B, 1, 1) lengths in depth order."""
        n, n_bones = vectors.shape[:2]
        graph = torch.is_grad_enabled() and (vectors.requires_grad or roots.requires_grad
                                             or lengths.requires_grad)
        # (B, 3, n) in depth order -> (B, 3, 3, n), one block per depth
        local = rotation_matrix_along(_take(vectors.permute(1, 2, 0), self._depth_order).contiguous(), 1)
        blocks = local.split(self._level_sizes)
        # frames (B + 1, 3, 3, n): the chains, then the identity; written in place without a graph
        frames = None if graph else local.new_empty((n_bones + 1, 3, 3, n))
        targets = [None] * len(blocks) if graph else frames.split(self._level_sizes + [1])
        chains = [blocks[0] if graph else targets[0].copy_(blocks[0])]
        for own, where, target in zip(blocks[1:], self._parent_in_level, targets[1:]):
            chains.append(_compose(_parents(chains[-1], where), own, target))
        identity = self._identity.to(local.dtype).expand(1, 3, 3, n)
        if graph:
            frames = torch.cat(chains + [identity])
        else:
            targets[-1].copy_(identity)
        if len(self._rest_slots):  # frames = chain @ C0 where C0 is not the identity
            bare = _take(frames, self._rest_slots)
            frames.index_copy_(0, self._rest_slots, _compose(bare, self._rest.to(local.dtype)))
        # points (1 + B, 3, n): the root, then child joints X_parent + length * frame z axis
        steps = (frames[:-1, :, 2] * lengths).split(self._level_sizes)  # (k, 3, n) each
        points = None if graph else local.new_empty((n_bones + 1, 3, n))
        targets = [None] * len(steps) if graph else points[1:].split(self._level_sizes)
        point = roots.t().unsqueeze(0) if graph else points[0:1].copy_(roots.t())
        pieces = [point]
        for step, where, target in zip(steps, [None] + self._parent_in_level, targets):
            point = torch.add(_parents(point, where), step, out=target)
            pieces.append(point)
        return frames, torch.cat(pieces) if graph else points

    def _own_workspace(self, geometry: PoseGeometry) -> _Workspace | None:
        workspace = geometry._workspace
        return workspace if workspace is not None and workspace.tree is self else None

    def marker_frames(self, geometry: PoseGeometry) -> torch.Tensor:
        """(..., M, 3, 3) the frame carrying each marker's offset (identity on the root joint)."""
        workspace = self._own_workspace(geometry)
        if workspace is not None:
            return workspace.pose_first(workspace.frames, self._marker_frame,
                                        (len(self._marker_frame), 3, 3))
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
        workspace = self._own_workspace(geometry)
        if workspace is None or torch.broadcast_shapes(workspace.batch, offsets.shape[:-2]) \
                != workspace.batch:
            anchors = geometry.joints[..., self._marker_joint, :]
            return anchors + (self.marker_frames(geometry) @ offsets.unsqueeze(-1)).squeeze(-1)
        batch, n_markers = workspace.batch, offsets.shape[-2]
        if offsets.dim() > 2:  # (M, 3, n): per pose
            per_pose = offsets.expand(batch + offsets.shape[-2:]).reshape(-1, n_markers, 3)
            per_pose = per_pose.permute(1, 2, 0)
        else:  # (M, 3, 1)
            per_pose, components = None, offsets.unsqueeze(-1).split(1, 1)
        markers, start = None, 0
        for frames, points in zip(workspace.frames, workspace.points, strict=True):
            n = frames.shape[-1]
            if per_pose is not None:
                components = per_pose[..., start:start + n].split(1, 1)
            # X_j + sum_a C[:, a] v_a, with the frames' columns as (M, 3, 1, n) views
            columns = _take(frames, self._marker_frame).split(1, 2)
            carried = _take(points, self._marker_point).unsqueeze(2)
            for column, component in zip(columns, components, strict=True):
                carried = carried.addcmul_(column, component.unsqueeze(1))
            if markers is None:
                markers = carried.new_empty(batch + (n_markers, 3))
            transpose_into(carried, markers.view(-1, n_markers, 3)[start:start + n])
            start += n
        return markers


def forward_kinematics(skeleton: Skeleton, root_position: torch.Tensor, rotations: torch.Tensor,
                       bone_lengths: torch.Tensor) -> PoseGeometry:
    """One-off forward kinematics (builds a :class:`KinematicTree`; reuse one in loops)."""
    tree = KinematicTree(skeleton, dtype=rotations.dtype, device=rotations.device)
    return tree.forward(root_position, rotations, bone_lengths)
