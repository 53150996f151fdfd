"""The smoother's measurement function: latent state -> normalised 2D marker positions.

``h(z)`` (acm-model.md section 6) maps a latent state through the erf-mapped joint limits
(:class:`~recon.latent.PoseSpace`), forward kinematics with the learned bone lengths and
marker offsets, and the camera projection, to image positions in normalised pixel units
``u / (W/2) - 1``, ``v / (H/2) - 1`` (W, H each camera's image size). The observation
vector of one frame is the flattened (camera, marker, xy) array, ``d = 2 C M`` entries. A
model with a floor (:mod:`recon.floor`) has K more entries after those, numbered ``d`` to
``d + K - 1``: the floor markers' penetrations, pseudo-observed as 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch

from recon.camera import CameraSet, CameraTensors
from recon.compiled_measurement import CompiledMeasurement, MeasurementTables, compiled_measurement
from recon.floor import FloorConstraint
from recon.kinematics import KinematicTree, PoseGeometry
from recon.latent import PoseSpace
from recon.projection import project_torch

F64 = torch.float64


@dataclass(frozen=True, eq=False)
class MarkerObservationModel:
    """``h(z)`` for one learned animal seen by one camera rig. Build with :meth:`create`.

    Attributes
    ----------
    space
        The latent state <-> pose mapping (it carries the limits of the variant).
    cameras
        The rig; the camera axis of the observations follows it.
    group_lengths
        (G,) mm.
    marker_offsets
        (M, 3) mm.
    floor
        The floor kept under the feet, or None.
    """

    space: PoseSpace
    cameras: CameraSet
    group_lengths: np.ndarray
    marker_offsets: np.ndarray
    _tree: KinematicTree
    _bone_lengths: torch.Tensor
    _offsets: torch.Tensor
    _camera_tensors: CameraTensors
    _half_size: torch.Tensor
    floor: FloorConstraint | None = None

    @classmethod
    def create(cls, space: PoseSpace, cameras: CameraSet, group_lengths: np.ndarray,
               marker_offsets: np.ndarray, floor: FloorConstraint | None = None) -> MarkerObservationModel:
        """Build the model.

        Parameters
        ----------
        space
            Pose space of the skeleton (with the variant's limits).
        cameras
            The cameras.
        group_lengths, marker_offsets
            (G,) and (M, 3) mm: the learned animal.
        floor
            Adds the floor markers' penetrations as entries ``d ...`` (see the module docstring).
        """
        skeleton = space.skeleton
        lengths = np.array(group_lengths, dtype=float)
        offsets = np.array(marker_offsets, dtype=float)
        if lengths.shape != (len(skeleton.length_groups),) or offsets.shape != (skeleton.n_markers, 3):
            raise ValueError(f"expected lengths ({len(skeleton.length_groups)},) and offsets "
                             f"({skeleton.n_markers}, 3); got {lengths.shape} and {offsets.shape}")
        if not (np.isfinite(lengths).all() and np.isfinite(offsets).all()):
            raise ValueError("lengths and offsets must be finite")
        tree = KinematicTree(skeleton)
        half = torch.tensor([[c.image_size[0] / 2.0, c.image_size[1] / 2.0] for c in cameras], dtype=F64)
        for a in (lengths, offsets):
            a.setflags(write=False)
        return cls(space, cameras, lengths, offsets, tree, tree.bone_lengths(torch.tensor(lengths, dtype=F64)),
                   torch.tensor(offsets, dtype=F64), cameras.to_torch(F64), half, floor)

    # ------------------------------------------------------------------------------------
    @property
    def n_state(self) -> int:
        return self.space.n_state

    @property
    def observation_shape(self) -> tuple[int, int, int]:
        """(C, M, 2)."""
        return (len(self.cameras), self.space.skeleton.n_markers, 2)

    @property
    def n_observations(self) -> int:
        c, m, k = self.observation_shape
        return c * m * k

    @property
    def n_floor(self) -> int:
        """K, the floor entries (0 without a floor)."""
        return 0 if self.floor is None else self.floor.n_markers

    @property
    def floor_entries(self) -> torch.Tensor:
        """(K,) the floor entries' indices, ``d ... d + K - 1``."""
        return torch.arange(self.n_observations, self.n_observations + self.n_floor)

    def normalise(self, uv_px: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(..., C, M, 2) px -> normalised units ``u/(W/2) - 1``."""
        uv = uv_px if isinstance(uv_px, torch.Tensor) else torch.tensor(np.asarray(uv_px, dtype=float))
        return uv.to(F64) / self._half_size[:, None, :] - 1.0

    def to_pixels(self, normalised: torch.Tensor) -> torch.Tensor:
        """(..., C, M, 2) normalised units -> px."""
        return (normalised + 1.0) * self._half_size[:, None, :]

    def geometry(self, z: torch.Tensor) -> tuple[PoseGeometry, torch.Tensor]:
        """Joints/bone frames and (..., M, 3) marker positions (mm) of (..., n) states."""
        root, rotations = self.space.to_pose(z)
        geometry = self._tree.forward(root, rotations, self._bone_lengths)
        return geometry, self._tree.markers(geometry, self._offsets)

    def project_markers(self, markers_mm: torch.Tensor) -> torch.Tensor:
        """(..., M, 3) mm -> (..., C, M, 2) normalised image positions (NaN behind a camera)."""
        uv = project_torch(markers_mm, self._camera_tensors).uv_px      # (..., M, C, 2)
        return uv.transpose(-2, -3) / self._half_size[:, None, :] - 1.0

    def __call__(self, z: torch.Tensor) -> torch.Tensor:
        """``h``: (N, n) states -> (N, d) flattened normalised (camera, marker, xy) positions."""
        _, markers = self.geometry(z)
        return self.project_markers(markers).reshape(z.shape[:-1] + (self.n_observations,))

    def _native_positions(self, entries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions of (camera, marker, xy) entries in the projection's native (marker, camera, xy)
        layout, and each entry's pixel-to-normalised scale."""
        C, M, _ = self.observation_shape
        entries = torch.as_tensor(entries, dtype=torch.long)
        if bool(((entries < 0) | (entries >= self.n_observations + self.n_floor)).any()):
            raise ValueError(f"observation entries must lie in [0, {self.n_observations + self.n_floor})")
        projected = entries < self.n_observations
        camera, rest = entries // (2 * M), entries % (2 * M)
        native = torch.where(projected, (rest // 2) * (2 * C) + camera * 2 + rest % 2, entries)
        scale = (1.0 / self._half_size).reshape(-1)[torch.where(projected, camera * 2 + rest % 2, 0)]
        return native, torch.where(projected, scale, 1.0)

    def in_native_order(self, entries: torch.Tensor) -> torch.Tensor:
        """The same (camera, marker, xy) entries, reordered as the projection lays them out
        (marker, camera, xy), floor entries last: with every entry kept, :meth:`selected` then
        needs no gather."""
        entries = torch.as_tensor(entries, dtype=torch.long)
        native, _ = self._native_positions(entries)
        return entries[torch.argsort(native)]

    @cached_property
    def compiled_tables(self) -> MeasurementTables:
        """The tables of :mod:`recon.compiled_measurement` for this animal and rig."""
        c = self.cameras
        return MeasurementTables.create(self.space, self._bone_lengths.numpy(), self.marker_offsets, c.rotation,
                                        c.translation_mm, c.focal_px, c.principal_point_px, c.distortion,
                                        np.array([cam.image_size for cam in c], dtype=float), self.floor)

    def compiled(self) -> CompiledMeasurement | None:
        """The compiled ``h`` over every entry, in the native (marker, camera, xy) layout and the
        floor entries after them (also the joint and rotation spreads of sigma points), or None
        without numba."""
        return compiled_measurement(self.compiled_tables, None)

    def selected(self, entries: torch.Tensor, *, compiled: bool = True):
        """``h`` restricted to some observation entries, in the order given.

        Parameters
        ----------
        entries
            (k,) indices into the flattened (camera, marker, xy) observation vector, or floor
            entries (:attr:`floor_entries`) after all of those (see :meth:`in_native_order` for
            the cheapest order).
        compiled
            Use the numba kernel of :mod:`recon.compiled_measurement` when numba is present
            (no gradients; several times faster on the filter's 2n sigma points); else, or
            when False, the differentiable torch path.

        Returns
        -------
        callable
            (N, n) states -> (N, k) the normalised positions of those entries.
        """
        native, scale = self._native_positions(entries)
        projected = native < self.n_observations
        n_projected = int(projected.sum())
        if bool(projected[n_projected:].any()):
            raise ValueError("the floor entries must come after the projected ones")
        width = self.n_observations + self.n_floor
        identity = len(native) == width and bool((native == torch.arange(len(native))).all())
        if compiled:
            fast = compiled_measurement(self.compiled_tables, None if identity else native.numpy())
            if fast is not None:
                return fast
        native_projected, scale = native[:n_projected], scale[:n_projected]
        floor_rows = native[n_projected:] - self.n_observations
        all_projected = n_projected == self.n_observations and bool(
            (native_projected == torch.arange(n_projected)).all())

        def measure(z: torch.Tensor) -> torch.Tensor:
            _, markers = self.geometry(z)
            flat = project_torch(markers, self._camera_tensors).uv_px.reshape(z.shape[:-1] + (-1,))
            if not all_projected:
                flat = flat[..., native_projected]
            out = torch.addcmul(torch.full((), -1.0, dtype=flat.dtype), flat, scale)
            if len(floor_rows) and self.floor is not None:
                out = torch.cat([out, self.floor.penetration(markers)[..., floor_rows]], dim=-1)
            return out

        return measure
