"""The floor: the feet never go below it.

The arena frame has z up and its origin on the floor (``overview.md``, units table), so the
floor is the plane ``z = height_mm`` with ``height_mm = 0`` unless a rig says otherwise. A
skeleton definition names the markers that stand on it (``floor_markers``, the feet: paws,
fingers and toes of the ACM rodent).

Skeleton learning and the smoother both use one soft, one-sided penalty per floor marker and
pose, the *penetration*::

    g_m = min(0, z_m - height_mm) / sd_mm

which is 0 above the floor and grows linearly below it. The smoother observes ``g_m = 0`` at
every frame with unit variance (a pseudo-observation: a foot ``sd_mm`` below the floor costs
as much as a marker one learned standard deviation off its detection); skeleton learning adds
``(FLOOR_PX_PER_MM * depth_mm)**2`` per labelled pose and floor marker to its sum of squared
pixel errors (the same ``g`` with ``sd_mm = 1 / FLOOR_PX_PER_MM``, in px).

Why: with one camera seeing a foot, its depth along that camera's ray is free within the
joint limits, and the model without a floor places it up to 2 cm below the table surface
(``benchmarks/RESULTS.md``, "The floor"). The labelled frames show the real feet on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:                 # torch is imported where it is used: the CLI reads the defaults here
    import torch

    from recon.skeleton import Skeleton

#: The floor in the arena frame, mm (the frame's origin is on it).
FLOOR_HEIGHT_MM = 0.0
#: Depth below the floor that costs one unit of the smoother's pseudo-observation, mm: the
#: scale of the measured feet's own scatter about the floor on the published rig (triangulated
#: table_2 feet: the labelled frames' lowest foot marker 1st / 5th percentile -5.7 / -2.9 mm, median
#: +0.9 mm; confident DeepLabCut detections' 5th percentile -6.0 to +2.6 mm per foot marker).
FLOOR_SD_MM = 3.0
#: Skeleton learning's floor term: a foot 1 mm below the floor costs as much as a label this
#: many px off (``recon.learn.LearningOptions.floor_px_per_mm``).
FLOOR_PX_PER_MM = 1.0


@dataclass(frozen=True, eq=False)
class FloorConstraint:
    """The floor and the markers kept above it. Build with :meth:`create`.

    Attributes
    ----------
    markers
        (K,) indices of the floor markers in the skeleton's marker order (K >= 1).
    height_mm
        The floor's height in the arena frame, mm.
    sd_mm
        Penetration scale, mm (> 0).
    """

    markers: np.ndarray
    height_mm: float
    sd_mm: float

    @classmethod
    def create(cls, skeleton: Skeleton, height_mm: float = FLOOR_HEIGHT_MM,
               sd_mm: float = FLOOR_SD_MM) -> FloorConstraint | None:
        """The skeleton's floor markers on a floor at ``height_mm``; None when the skeleton names
        none (its definition has no ``floor_markers``).

        Raises
        ------
        ValueError
            If ``height_mm`` is not finite or ``sd_mm`` not a positive finite number.
        """
        if not math.isfinite(height_mm):
            raise ValueError(f"the floor height must be finite, got {height_mm!r}")
        if not (math.isfinite(sd_mm) and sd_mm > 0):
            raise ValueError(f"the floor's penetration scale must be a positive number of mm, got {sd_mm!r}")
        if len(skeleton.floor_markers) == 0:
            return None
        markers = np.array(skeleton.floor_markers, dtype=np.int64)
        markers.setflags(write=False)
        return cls(markers, float(height_mm), float(sd_mm))

    @property
    def n_markers(self) -> int:
        """K, the floor markers."""
        return len(self.markers)

    @cached_property
    def _index(self) -> torch.Tensor:
        import torch

        return torch.tensor(self.markers)

    def penetration(self, markers_mm: torch.Tensor) -> torch.Tensor:
        """``g``: (..., M, 3) marker positions, mm, arena frame -> (..., K) ``min(0, z - height) / sd``."""
        import torch

        z = markers_mm[..., self._index, 2]
        return torch.clamp(z - self.height_mm, max=0.0) / self.sd_mm

    def marker_slots(self, n_markers: int) -> np.ndarray:
        """(M,) each marker's row among the K penetrations, -1 for the others (the compiled
        kernels' table)."""
        slots = np.full(n_markers, -1, dtype=np.int64)
        slots[self.markers] = np.arange(self.n_markers)
        return slots
