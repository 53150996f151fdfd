"""Readers of 2D marker data written by other tools (ACM, DeepLabCut) into typed objects.

The readers return an :class:`ImportResult`: the :class:`~detect.observations.MarkerLabels` or
:class:`~detect.observations.MarkerDetections` in the skeleton's marker order, and what the
name mapping did (which names of the file became which markers, names the skeleton does not
know, markers the file never mentions). They never touch a session; the CLI writes the result
with :mod:`detect.session_io`.

Markers are always matched BY NAME, never by position: a file's name maps to a skeleton
marker when it is the marker's name or one of its aliases (e.g. ACM's ``spot_knee_left`` ->
``knee_L``). ``detect`` must not import ``recon``, so the skeleton's naming is passed as plain
data, a :class:`MarkerNaming` (build it from a skeleton with :meth:`MarkerNaming.of`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Generic, TypeVar

from lab.errors import InputDataError

__all__ = ["ImportResult", "MarkerNaming", "NameMap"]

log = logging.getLogger(__name__)

T = TypeVar("T")


@dataclass(frozen=True)
class NameMap:
    """How the marker names found in one input map onto the skeleton's markers.

    Attributes
    ----------
    index
        Name in the file -> index of the skeleton marker (only names that map).
    unknown
        Names in the file the skeleton does not know (ignored), in first-seen order.
    missing
        Skeleton markers no name of the file maps to, in skeleton order.
    """

    index: dict[str, int]
    unknown: tuple[str, ...]
    missing: tuple[str, ...]


@dataclass(frozen=True)
class MarkerNaming:
    """A skeleton's marker names and aliases, as plain data.

    Attributes
    ----------
    marker_names
        (M,) the skeleton's markers, in the order of the marker axis.
    aliases
        Alias -> marker name (e.g. ``"spot_knee_left" -> "knee_L"``).
    """

    marker_names: tuple[str, ...]
    aliases: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.marker_names)
        if not names:
            raise ValueError("MarkerNaming needs at least one marker name")
        if len(set(names)) != len(names):
            raise ValueError(f"MarkerNaming: marker names repeat: {names}")
        aliases = {str(k): str(v) for k, v in dict(self.aliases).items()}
        stray = sorted(v for v in set(aliases.values()) if v not in names)
        if stray:
            raise ValueError(f"MarkerNaming: aliases point to unknown markers {stray}")
        object.__setattr__(self, "marker_names", names)
        object.__setattr__(self, "aliases", aliases)

    @classmethod
    def of(cls, skeleton: object) -> MarkerNaming:
        """The naming of any object with ``marker_names`` and ``marker_aliases`` (a Skeleton)."""
        return cls(tuple(skeleton.marker_names),
                   dict(getattr(skeleton, "marker_aliases", {})))

    def resolve(self, name: str) -> str | None:
        """The marker a name stands for: the name itself if it is a marker, else its alias
        target; None when the skeleton knows neither."""
        if name in self.marker_names:
            return name
        return self.aliases.get(name)

    def aliases_with_prefix(self, prefix: str) -> list[str]:
        """The aliases starting with ``prefix`` (e.g. ACM's ``"spot_"``), sorted."""
        return sorted(a for a in self.aliases if a.startswith(prefix))

    def map_names(self, names: Iterable[str], source: str) -> NameMap:
        """Map the names of an input onto the markers.

        Parameters
        ----------
        names
            Marker names as the input spells them (repeats are fine).
        source
            The input's name for messages (the file).

        Raises
        ------
        InputDataError
            If two different names of the input map to the same marker (e.g. both
            ``knee_L`` and ``spot_knee_left``): the input is ambiguous.
        """
        index: dict[str, int] = {}
        by_marker: dict[str, str] = {}
        unknown: list[str] = []
        for name in names:
            name = str(name)
            if name in index or name in unknown:
                continue
            marker = self.resolve(name)
            if marker is None:
                unknown.append(name)
                continue
            if marker in by_marker:
                raise InputDataError(f"{source}: marker names {by_marker[marker]!r} and {name!r} "
                                     f"both mean the skeleton's marker {marker!r}; expected one "
                                     "name per marker")
            by_marker[marker] = name
            index[name] = self.marker_names.index(marker)
        missing = tuple(m for m in self.marker_names if m not in by_marker)
        if unknown:
            log.warning("%s: %d marker name(s) unknown to the skeleton, ignored: %s", source,
                        len(unknown), ", ".join(unknown))
        return NameMap(index, tuple(unknown), missing)


@dataclass(frozen=True)
class ImportResult(Generic[T]):
    """What a reader produced from a foreign file.

    Attributes
    ----------
    observations
        The :class:`~detect.observations.MarkerLabels` or
        :class:`~detect.observations.MarkerDetections`, markers in the skeleton's order (NaN
        for markers the file lacks).
    source
        The file(s) read.
    mapping
        Name in the file -> skeleton marker name, for the names that mapped.
    unknown_names
        Names in the file the skeleton does not know (ignored).
    missing_markers
        Skeleton markers the file never mentions (all NaN).
    missing_cameras
        Cameras of the camera axis with no input file (all NaN); DeepLabCut only.
    """

    observations: T
    source: str
    mapping: dict[str, str]
    unknown_names: tuple[str, ...]
    missing_markers: tuple[str, ...]
    missing_cameras: tuple[str, ...] = ()


def check_camera_count(count: int, camera_names: Sequence[str], source: str, what: str) -> None:
    """Raise InputDataError when a file's camera count differs from the names given."""
    if count != len(camera_names):
        raise InputDataError(f"{source}: {what}: the file holds {count} cameras but "
                             f"{len(camera_names)} camera names were given "
                             f"({', '.join(camera_names)}); expected one name per camera of the "
                             "file (are the rig and the file from the same setup?)")
