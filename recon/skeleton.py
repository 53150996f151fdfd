"""Skeleton definitions: the data file format and the validated :class:`Skeleton` object.

A skeleton definition is a TOML file (the built-in one is
``recon/skeletons/acm-rodent.toml``, the ACM rat/mouse skeleton). It lists

``[skeleton]``
    ``name``, ``description``, ``root`` (the root joint; its position is the root
    translation of a pose), ``species`` (the species its allometry covers) and
    ``floor_markers`` (optional: the markers that never go below the floor, i.e. the
    feet; skeleton learning and the smoother keep them above it, see
    :mod:`recon.floor`).
``[[bones]]``
    In state order. ``name``, ``parent`` and ``child`` joints, ``length`` (a length
    group name: bones of one group share one learned length), ``free`` (the moving
    Rodrigues components, a subset of ``"xyz"``), ``limits_deg`` (``{x = [lo, hi], ...}``
    for free components; a free component without limits is unbounded, which only the
    global rotation should be) and ``rest_rotation_deg`` (the constant rest orientation
    C0 as a rotation vector in degrees, not inherited by children). A bone with
    ``mirror = "<bone>"`` is the mirror image of that bone through the animal's y-z
    plane and takes its length group, free components, limits (x equal, y and z
    negated and swapped) and rest rotation (y and z negated).
``[lengths]``
    ``reference_weight_g`` and ``typical_mm`` (one typical length per group for an
    animal of that weight, scaled isometrically for other weights).
``[allometry]``
    ``sd_factor`` and one table per species mapping length groups to either
    ``{mean_per_g, sd_per_g}`` (linear in body weight) or ``{mean_mm, sd_mm}``. Length
    boxes are mean +- sd_factor * sd clipped at 0; groups without allometry are [0, inf).
``[[markers]]``
    ``name``, ``joint``, ``offset`` (x, y, z components in the frame of the bone that
    ends at the joint: a number = fixed, ``"free"``, ``">=0"``, ``"<=0"`` or
    ``[low, high]`` in mm), optional ``offset_above_weight = {weight_g, offset}`` for
    heavier animals, ``aliases`` (names other tools use) or ``mirror = "<marker>"``
    (offset x negated).

Frames (acm-model.md section 1): at rest every bone points along +z of the root
frame; bone-local x is the animal's right, y dorsal, z along the bone.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from lab.errors import ConfigError, SkeletonDefinitionError
from lab.rig import Rig, builtin_skeleton_names
from lab.validation import parse_toml_model
from recon.rotations import MIRROR_ROTATION_VECTOR, rotation_matrix_from_rvec

log = logging.getLogger(__name__)

AXIS_NAMES = ("x", "y", "z")
_BUILTIN_PACKAGE = "recon.skeletons"


# --------------------------------------------------------------------------------------------
# The file format (strict pydantic models)
# --------------------------------------------------------------------------------------------

class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Name = Annotated[str, Field(min_length=1, pattern=r"^[A-Za-z0-9_.\-]+$")]
Interval = tuple[float, float]
OffsetComponent = float | Literal["free", ">=0", "<=0"] | Interval


class SkeletonInfo(_Strict):
    name: Name
    description: str = ""
    root: Name
    species: list[Name] = Field(default_factory=list)
    floor_markers: list[Name] = Field(default_factory=list)


class BoneSpec(_Strict):
    name: Name
    parent: Name
    child: Name
    mirror: Name | None = None
    length: Name | None = None
    free: str | None = None
    limits_deg: dict[Literal["x", "y", "z"], Interval] | None = None
    rest_rotation_deg: tuple[float, float, float] | None = None

    @field_validator("free")
    @classmethod
    def _free_components(cls, value: str | None) -> str | None:
        if value is None:
            return value
        if any(c not in "xyz" for c in value) or len(set(value)) != len(value):
            raise ValueError(f"expected distinct letters from 'xyz' (e.g. \"xz\" or \"\"), got {value!r}")
        return value

    @model_validator(mode="after")
    def _mirror_or_own(self) -> BoneSpec:
        own = {"length": self.length, "free": self.free, "limits_deg": self.limits_deg,
               "rest_rotation_deg": self.rest_rotation_deg}
        if self.mirror is not None:
            given = [k for k, v in own.items() if v is not None]
            if given:
                raise ValueError(f"a mirrored bone takes {', '.join(given)} from '{self.mirror}'; "
                                 "remove them here")
        else:
            missing = [k for k in ("length", "free") if own[k] is None]
            if missing:
                raise ValueError(f"expected {' and '.join(missing)} (or mirror = \"<bone>\")")
        return self


class WeightOverride(_Strict):
    weight_g: Annotated[float, Field(gt=0)]
    offset: tuple[OffsetComponent, OffsetComponent, OffsetComponent]


class MarkerSpec(_Strict):
    name: Name
    joint: Name
    mirror: Name | None = None
    offset: tuple[OffsetComponent, OffsetComponent, OffsetComponent] | None = None
    offset_above_weight: WeightOverride | None = None
    aliases: list[Name] = Field(default_factory=list)

    @model_validator(mode="after")
    def _mirror_or_own(self) -> MarkerSpec:
        if self.mirror is not None and (self.offset is not None or self.offset_above_weight is not None):
            raise ValueError(f"a mirrored marker takes its offset from '{self.mirror}'; remove it here")
        if self.mirror is None and self.offset is None:
            raise ValueError('expected offset = [x, y, z] (or mirror = "<marker>")')
        return self


class LengthsSpec(_Strict):
    reference_weight_g: Annotated[float, Field(gt=0)]
    typical_mm: dict[Name, Annotated[float, Field(gt=0)]]


class LinearAllometry(_Strict):
    mean_per_g: Annotated[float, Field(gt=0)]
    sd_per_g: Annotated[float, Field(ge=0)]


class FixedAllometry(_Strict):
    mean_mm: Annotated[float, Field(gt=0)]
    sd_mm: Annotated[float, Field(ge=0)]


class AllometrySpec(_Strict):
    sd_factor: Annotated[float, Field(gt=0)] = 10.0
    species: dict[Name, dict[Name, LinearAllometry | FixedAllometry]] = Field(default_factory=dict)

    @model_validator(mode="before")
    @classmethod
    def _species_tables(cls, data: object) -> object:
        if isinstance(data, dict) and "species" not in data:
            data = dict(data)
            tables = {k: data.pop(k) for k in list(data) if k != "sd_factor"}
            data["species"] = tables
        return data


class SkeletonFile(_Strict):
    """The whole skeleton definition file, as written."""

    skeleton: SkeletonInfo
    bones: list[BoneSpec] = Field(min_length=1)
    lengths: LengthsSpec
    allometry: AllometrySpec = AllometrySpec()
    markers: list[MarkerSpec] = Field(default_factory=list)


# --------------------------------------------------------------------------------------------
# The validated in-memory skeleton
# --------------------------------------------------------------------------------------------



@dataclass(frozen=True, eq=False)
class Skeleton:
    """A validated skeleton: the tree, its rotation limits, markers and allometry, as arrays.

    Build it with :func:`load_skeleton` or :meth:`Skeleton.from_toml`; the constructor
    is not meant to be called directly.

    Attributes
    ----------
    name, description, species
        From the definition's ``[skeleton]`` table.
    joint_names
        (J,) joint names; joint 0 is the root, joint ``b + 1`` is the child of bone ``b``.
    bone_names
        (B,) bone names in state order.
    bone_parent_joint
        (B,) index of each bone's parent joint.
    bone_parent_bone
        (B,) index of the bone ending at the parent joint, -1 when the parent is the root.
    bone_depth
        (B,) 0 for bones leaving the root, parent depth + 1 otherwise.
    length_groups
        (G,) length group names, in order of first use.
    bone_length_group
        (B,) length group index of each bone.
    rest_rotation
        (B, 3, 3) constant rest orientations C0 (identity for most bones).
    free
        (B, 3) which Rodrigues components move.
    limits
        (B, 3, 2) rad, [low, high] per component; (-inf, inf) for unbounded free
        components and (0, 0) for fixed ones.
    marker_names
        (M,) marker names.
    marker_joint
        (M,) joint each marker is attached to.
    marker_bone
        (M,) bone ending at that joint (its frame carries the offset), -1 for the root.
    marker_offset_bounds
        (M, 3, 2) mm, [low, high] per offset component for animals up to the override weight.
    marker_offset_bounds_heavy
        (M, 3, 2) mm, bounds above ``marker_heavy_weight_g`` (equal to the above when none).
    marker_heavy_weight_g
        (M,) weight above which the heavy bounds apply, ``inf`` when never.
    mirror_bone, mirror_joint, mirror_marker
        Index of each element's mirror image (itself for central elements).
    marker_is_mirror
        (M,) True for markers defined as the mirror image of another (their offsets are
        not free: they follow the original's, x negated).
    marker_aliases
        Alias -> marker name.
    floor_markers
        (K,) indices of the markers that never go below the floor (the feet): the
        ``[skeleton]`` table's ``floor_markers`` names, in that order.
    typical_mm, reference_weight_g
        Typical length per group (G,) for an animal of the reference weight.
    allometry, sd_factor
        Species -> {group: (kind, mean, sd)} with kind "per_g" or "mm".
    source, definition_toml
        Where the definition came from and its verbatim text (stored with results).
    """

    name: str
    description: str
    species: tuple[str, ...]
    joint_names: tuple[str, ...]
    bone_names: tuple[str, ...]
    bone_parent_joint: np.ndarray
    bone_parent_bone: np.ndarray
    bone_depth: np.ndarray
    length_groups: tuple[str, ...]
    bone_length_group: np.ndarray
    rest_rotation: np.ndarray
    free: np.ndarray
    limits: np.ndarray
    marker_names: tuple[str, ...]
    marker_joint: np.ndarray
    marker_bone: np.ndarray
    marker_offset_bounds: np.ndarray
    marker_offset_bounds_heavy: np.ndarray
    marker_heavy_weight_g: np.ndarray
    mirror_bone: np.ndarray
    mirror_joint: np.ndarray
    mirror_marker: np.ndarray
    marker_is_mirror: np.ndarray
    marker_aliases: dict[str, str]
    floor_markers: np.ndarray
    typical_mm: np.ndarray
    reference_weight_g: float
    allometry: dict[str, dict[str, tuple[str, float, float]]]
    sd_factor: float
    source: str
    definition_toml: str = field(repr=False)

    # ---- sizes -------------------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_bones(self) -> int:
        return len(self.bone_names)

    @property
    def n_markers(self) -> int:
        return len(self.marker_names)

    @property
    def n_length_groups(self) -> int:
        return len(self.length_groups)

    @property
    def n_free(self) -> int:
        """Number of free rotation components (the state has ``3 + n_free`` entries)."""
        return int(self.free.sum())

    @property
    def root_joint(self) -> str:
        return self.joint_names[0]

    # ---- look-ups ------------------------------------------------------------------------------
    def joint_index(self, name: str) -> int:
        """Index of a joint by name (ConfigError listing the joints if unknown)."""
        return _index_of(self.joint_names, name, "joint", self.name)

    def bone_index(self, name: str) -> int:
        """Index of a bone by name (ConfigError listing the bones if unknown)."""
        return _index_of(self.bone_names, name, "bone", self.name)

    def marker_index(self, name: str) -> int:
        """Index of a marker by its name or one of its aliases (ConfigError if unknown)."""
        if name in self.marker_aliases:
            name = self.marker_aliases[name]
        return _index_of(self.marker_names, name, "marker", self.name)

    def find_marker(self, name: str) -> int | None:
        """Index of a marker by name or alias, None when the skeleton has no such marker."""
        name = self.marker_aliases.get(name, name)
        try:
            return self.marker_names.index(name)
        except ValueError:
            return None

    # ---- per-animal boxes ----------------------------------------------------------------------
    def _check_species(self, species: str) -> None:
        if species not in self.allometry and self.species and species not in self.species:
            raise ConfigError(f"skeleton '{self.name}' ({self.source}) has no data for species "
                              f"'{species}'; it covers: {', '.join(self.species) or 'none'}")

    def length_bounds(self, species: str, weight_g: float) -> np.ndarray:
        """Box constraints on the length of each group from the allometry.

        Parameters
        ----------
        species
            A species the definition covers (e.g. ``"rat"``).
        weight_g
            Body weight, g.

        Returns
        -------
        numpy.ndarray
            (G, 2) mm: mean -+ sd_factor * sd clipped at 0; [0, inf) where no allometry.
        """
        self._check_species(species)
        bounds = np.tile(np.array([0.0, np.inf]), (self.n_length_groups, 1))
        for group, (kind, mean, sd) in self.allometry.get(species, {}).items():
            g = self.length_groups.index(group)
            scale = weight_g if kind == "per_g" else 1.0
            bounds[g] = [max(0.0, (mean - self.sd_factor * sd) * scale),
                         (mean + self.sd_factor * sd) * scale]
        return bounds

    def allometric_mean(self, species: str, weight_g: float) -> np.ndarray:
        """(G,) mm allometric mean length per group, NaN where the group has no allometry."""
        self._check_species(species)
        means = np.full(self.n_length_groups, np.nan)
        for group, (kind, mean, _sd) in self.allometry.get(species, {}).items():
            means[self.length_groups.index(group)] = mean * (weight_g if kind == "per_g" else 1.0)
        return means

    def typical_lengths(self, species: str, weight_g: float) -> np.ndarray:
        """A typical, well-proportioned length per group for an animal of this weight.

        Allometric groups take their allometric mean; the others scale the definition's
        ``typical_mm`` isometrically by ``(weight_g / reference_weight_g) ** (1/3)``.

        Returns
        -------
        numpy.ndarray
            (G,) mm.
        """
        lengths = self.typical_mm * (weight_g / self.reference_weight_g) ** (1.0 / 3.0)
        means = self.allometric_mean(species, weight_g)
        return np.where(np.isfinite(means), means, lengths)

    def offset_bounds(self, weight_g: float) -> np.ndarray:
        """(M, 3, 2) mm marker offset boxes for an animal of this weight."""
        heavy = (weight_g > self.marker_heavy_weight_g)[:, None, None]
        return np.where(heavy, self.marker_offset_bounds_heavy, self.marker_offset_bounds)

    def bone_lengths_from_groups(self, group_lengths: np.ndarray) -> np.ndarray:
        """Expand (..., G) group lengths to (..., B) bone lengths."""
        return np.asarray(group_lengths)[..., self.bone_length_group]

    # ---- construction --------------------------------------------------------------------------
    @classmethod
    def from_toml(cls, text: str, source: str = "<string>") -> Skeleton:
        """Parse and validate a skeleton definition.

        Parameters
        ----------
        text
            The TOML text of the definition.
        source
            The file name used in error messages.

        Raises
        ------
        SkeletonDefinitionError
            Malformed TOML, a wrong key or value, or an impossible skeleton; the message
            names the file, the key path and what was expected.
        """
        spec = parse_toml_model(text, source, SkeletonFile, SkeletonDefinitionError)
        return _build(spec, source, text)


def _index_of(names: tuple[str, ...], name: str, what: str, skeleton: str) -> int:
    try:
        return names.index(name)
    except ValueError:
        raise ConfigError(f"skeleton '{skeleton}' has no {what} '{name}'; "
                          f"its {what}s are: {', '.join(names)}") from None


def _component_bounds(value: OffsetComponent, where: str, source: str) -> tuple[float, float]:
    if isinstance(value, str):
        return {"free": (-np.inf, np.inf), ">=0": (0.0, np.inf), "<=0": (-np.inf, 0.0)}[value]
    if isinstance(value, tuple):
        low, high = value
        if not low <= high:
            raise SkeletonDefinitionError(f"{source}: {where}: expected [low, high] with low <= high, "
                                          f"got [{low}, {high}]")
        return float(low), float(high)
    return float(value), float(value)


def _mirror_interval(low: float, high: float) -> tuple[float, float]:
    return -high, -low


def _build(spec: SkeletonFile, source: str, text: str) -> Skeleton:
    def fail(where: str, message: str) -> SkeletonDefinitionError:
        return SkeletonDefinitionError(f"{source}: {where}: {message}")

    root = spec.skeleton.root
    bones = spec.bones
    names = [b.name for b in bones]
    by_name: dict[str, int] = {}
    for i, b in enumerate(bones):
        if b.name in by_name:
            raise fail(f"bones[{i}].name", f"bone '{b.name}' is defined twice (also bones[{by_name[b.name]}])")
        by_name[b.name] = i

    # --- the tree: every joint but the root is the child of exactly one bone ---
    child_of: dict[str, int] = {}
    for i, b in enumerate(bones):
        if b.child == root:
            raise fail(f"bones[{i}].child", f"the root joint '{root}' cannot be a bone's child")
        if b.child in child_of:
            raise fail(f"bones[{i}].child", f"joint '{b.child}' already ends bone "
                       f"'{bones[child_of[b.child]].name}'; each joint ends exactly one bone")
        child_of[b.child] = i
    parent_bone = np.full(len(bones), -1)
    for i, b in enumerate(bones):
        if b.parent == root:
            continue
        if b.parent not in child_of:
            raise fail(f"bones[{i}].parent", f"joint '{b.parent}' is neither the root '{root}' nor "
                       "the child of any bone")
        parent_bone[i] = child_of[b.parent]
    depth = np.full(len(bones), -1)
    for i in range(len(bones)):
        chain, j = [], i
        while j != -1 and depth[j] < 0:
            if j in chain:
                loop = " -> ".join(bones[k].name for k in chain[chain.index(j):] + [j])
                raise fail(f"bones[{i}]", f"the bones form a cycle ({loop}); they must form a tree "
                           f"rooted at '{root}'")
            chain.append(j)
            j = parent_bone[j]
        base = -1 if j == -1 else depth[j]
        for k in reversed(chain):
            base += 1
            depth[k] = base
    if not any(b.parent == root for b in bones):
        raise fail("bones", f"no bone leaves the root joint '{root}'")

    # --- resolve mirrors ---
    def resolved(i: int) -> BoneSpec:
        b = bones[i]
        if b.mirror is None:
            return b
        if b.mirror not in by_name:
            raise fail(f"bones[{i}].mirror", f"unknown bone '{b.mirror}'; bones are: {', '.join(names)}")
        target = bones[by_name[b.mirror]]
        if target.mirror is not None:
            raise fail(f"bones[{i}].mirror", f"'{b.mirror}' is itself a mirror; mirror the original bone")
        return target

    groups: list[str] = []
    bone_group = np.zeros(len(bones), dtype=np.int64)
    rest = np.zeros((len(bones), 3, 3))
    free = np.zeros((len(bones), 3), dtype=bool)
    limits = np.zeros((len(bones), 3, 2))
    mirror_bone = np.arange(len(bones))
    for i, b in enumerate(bones):
        src = resolved(i)
        mirrored = b.mirror is not None
        if mirrored:
            original = by_name[b.mirror]
            if mirror_bone[original] != original:
                raise fail(f"bones[{i}].mirror", f"'{b.mirror}' is already mirrored by "
                           f"'{bones[mirror_bone[original]].name}'; a bone has one mirror image")
            mirror_bone[i] = original
            mirror_bone[original] = i
        assert src.length is not None and src.free is not None  # guaranteed by BoneSpec
        if src.length not in groups:
            groups.append(src.length)
        bone_group[i] = groups.index(src.length)
        rvec = np.radians(np.array(src.rest_rotation_deg or (0.0, 0.0, 0.0)))
        if mirrored:
            rvec = rvec * MIRROR_ROTATION_VECTOR
        rest[i] = rotation_matrix_from_rvec(rvec)
        where = f"bones[{by_name[src.name]}].limits_deg"
        for axis, interval in (src.limits_deg or {}).items():
            if axis not in src.free:
                raise fail(f"{where}.{axis}", f"a limit is given for component {axis}, which is not free "
                           f"(free = \"{src.free}\")")
            low, high = interval
            if not low < high:
                raise fail(f"{where}.{axis}", f"expected [low, high] with low < high, got [{low}, {high}]")
        for a, axis in enumerate(AXIS_NAMES):
            if axis not in src.free:
                continue
            free[i, a] = True
            interval = (src.limits_deg or {}).get(axis)
            low, high = (-np.inf, np.inf) if interval is None else np.radians(interval)
            if mirrored and a > 0:
                low, high = _mirror_interval(low, high)
            limits[i, a] = (low, high)

    # --- joints: root first, then the child of each bone in bone order ---
    joint_names = (root,) + tuple(b.child for b in bones)
    joint_of = {n: j for j, n in enumerate(joint_names)}
    mirror_joint = np.arange(len(joint_names))
    for i in range(len(bones)):
        mirror_joint[i + 1] = mirror_bone[i] + 1
    for i, b in enumerate(bones):
        if b.mirror is not None:
            original = bones[mirror_bone[i]]
            expected = joint_names[mirror_joint[joint_of[original.parent]]]
            if b.parent != expected:
                raise fail(f"bones[{i}].parent", f"a mirror of '{original.name}' must start at the mirror "
                           f"image of its parent joint '{original.parent}', i.e. at '{expected}', got "
                           f"'{b.parent}'")

    # --- lengths ---
    typical = spec.lengths.typical_mm
    missing = [g for g in groups if g not in typical]
    if missing:
        raise fail("lengths.typical_mm", f"expected a typical length for every length group; missing: "
                   f"{', '.join(missing)}")
    unknown = [g for g in typical if g not in groups]
    if unknown:
        raise fail("lengths.typical_mm", f"unknown length groups {', '.join(unknown)}; groups are: "
                   f"{', '.join(groups)}")
    allometry: dict[str, dict[str, tuple[str, float, float]]] = {}
    for species, table in spec.allometry.species.items():
        allometry[species] = {}
        for group, entry in table.items():
            if group not in groups:
                raise fail(f"allometry.{species}.{group}", f"unknown length group; groups are: "
                           f"{', '.join(groups)}")
            if isinstance(entry, LinearAllometry):
                allometry[species][group] = ("per_g", entry.mean_per_g, entry.sd_per_g)
            else:
                allometry[species][group] = ("mm", entry.mean_mm, entry.sd_mm)

    # --- markers ---
    markers = spec.markers
    marker_index: dict[str, int] = {}
    aliases: dict[str, str] = {}
    n = len(markers)
    m_joint = np.zeros(n, dtype=np.int64)
    m_bone = np.zeros(n, dtype=np.int64)
    bounds = np.zeros((n, 3, 2))
    bounds_heavy = np.zeros((n, 3, 2))
    heavy_weight = np.full(n, np.inf)
    mirror_marker = np.arange(n)
    for i, m in enumerate(markers):
        if m.name in marker_index:
            raise fail(f"markers[{i}].name", f"marker '{m.name}' is defined twice")
        marker_index[m.name] = i
    for i, m in enumerate(markers):
        where = f"markers[{i}]"
        if m.joint not in joint_of:
            raise fail(f"{where}.joint", f"unknown joint '{m.joint}'; joints are: {', '.join(joint_names)}")
        m_joint[i] = joint_of[m.joint]
        m_bone[i] = m_joint[i] - 1
        src, sign = m, 1.0
        if m.mirror is not None:
            if m.mirror not in marker_index:
                raise fail(f"{where}.mirror", f"unknown marker '{m.mirror}'")
            src = markers[marker_index[m.mirror]]
            if src.mirror is not None:
                raise fail(f"{where}.mirror", f"'{m.mirror}' is itself a mirror; mirror the original marker")
            sign = -1.0
            original = marker_index[m.mirror]
            if mirror_marker[original] != original:
                raise fail(f"{where}.mirror", f"'{m.mirror}' is already mirrored by "
                           f"'{markers[mirror_marker[original]].name}'; a marker has one mirror image")
            expected = joint_names[mirror_joint[joint_of[src.joint]]] if src.joint in joint_of else src.joint
            if m.joint != expected:
                raise fail(f"{where}.joint", f"a mirror of marker '{src.name}' must sit on the mirror image "
                           f"of its joint '{src.joint}', i.e. on '{expected}', got '{m.joint}'")
            mirror_marker[i] = original
            mirror_marker[original] = i
        src_where = f"markers[{marker_index[src.name]}]"
        assert src.offset is not None  # guaranteed by MarkerSpec
        for a in range(3):
            low, high = _component_bounds(src.offset[a], f"{src_where}.offset[{a}]", source)
            if a == 0 and sign < 0:
                low, high = _mirror_interval(low, high)
            bounds[i, a] = (low, high)
        bounds_heavy[i] = bounds[i]
        if src.offset_above_weight is not None:
            heavy_weight[i] = src.offset_above_weight.weight_g
            for a in range(3):
                low, high = _component_bounds(src.offset_above_weight.offset[a],
                                              f"{src_where}.offset_above_weight.offset[{a}]", source)
                if a == 0 and sign < 0:
                    low, high = _mirror_interval(low, high)
                bounds_heavy[i, a] = (low, high)
        if m_joint[i] == 0 and (np.any(bounds[i] != 0.0) or np.any(bounds_heavy[i] != 0.0)):
            raise fail(f"{where}.offset", f"marker '{m.name}' sits on the root joint '{root}', which has "
                       "no bone frame: its offset must be [0, 0, 0]")
        for alias in m.aliases:
            if alias in aliases or (alias in marker_index and alias != m.name):
                raise fail(f"{where}.aliases", f"alias '{alias}' is already used")
            aliases[alias] = m.name

    floor_markers = []
    for k, name in enumerate(spec.skeleton.floor_markers):
        if name not in marker_index:
            raise fail(f"skeleton.floor_markers[{k}]", f"unknown marker '{name}'")
        if marker_index[name] in floor_markers:
            raise fail(f"skeleton.floor_markers[{k}]", f"marker '{name}' is listed twice")
        floor_markers.append(marker_index[name])

    skeleton = Skeleton(
        name=spec.skeleton.name,
        description=spec.skeleton.description,
        species=tuple(spec.skeleton.species),
        joint_names=joint_names,
        bone_names=tuple(names),
        bone_parent_joint=np.array([joint_of[b.parent] for b in bones], dtype=np.int64),
        bone_parent_bone=parent_bone.astype(np.int64),
        bone_depth=depth.astype(np.int64),
        length_groups=tuple(groups),
        bone_length_group=bone_group,
        rest_rotation=rest,
        free=free,
        limits=limits,
        marker_names=tuple(m.name for m in markers),
        marker_joint=m_joint,
        marker_bone=m_bone,
        marker_offset_bounds=bounds,
        marker_offset_bounds_heavy=bounds_heavy,
        marker_heavy_weight_g=heavy_weight,
        mirror_bone=mirror_bone,
        mirror_joint=mirror_joint,
        mirror_marker=mirror_marker,
        marker_is_mirror=np.array([m.mirror is not None for m in markers], dtype=bool),
        marker_aliases=aliases,
        floor_markers=np.array(floor_markers, dtype=np.int64),
        typical_mm=np.array([typical[g] for g in groups]),
        reference_weight_g=spec.lengths.reference_weight_g,
        allometry=allometry,
        sd_factor=spec.allometry.sd_factor,
        source=source,
        definition_toml=text,
    )
    for arr in (skeleton.bone_parent_joint, skeleton.bone_parent_bone, skeleton.bone_depth,
                skeleton.bone_length_group, skeleton.rest_rotation, skeleton.free, skeleton.limits,
                skeleton.marker_joint, skeleton.marker_bone, skeleton.marker_offset_bounds,
                skeleton.marker_offset_bounds_heavy, skeleton.marker_heavy_weight_g,
                skeleton.mirror_bone, skeleton.mirror_joint, skeleton.mirror_marker,
                skeleton.marker_is_mirror, skeleton.floor_markers, skeleton.typical_mm):
        arr.setflags(write=False)
    log.debug("skeleton %s: %d joints, %d bones, %d free components, %d markers", skeleton.name,
              skeleton.n_joints, skeleton.n_bones, skeleton.n_free, skeleton.n_markers)
    return skeleton


def builtin_skeletons() -> list[str]:
    """Names of the skeleton definitions shipped with kinelab (``recon/skeletons/*.toml``)."""
    return builtin_skeleton_names()


def load_skeleton(name_or_path: str | Path) -> Skeleton:
    """Load a built-in skeleton by name (``"acm-rodent"``) or a definition file by path.

    Parameters
    ----------
    name_or_path
        A built-in name (see :func:`builtin_skeletons`) or a path to a ``.toml`` file.

    Raises
    ------
    SkeletonDefinitionError
        The file is missing or invalid, or the built-in name is unknown.
    """
    text_name = str(name_or_path)
    if isinstance(name_or_path, Path) or text_name.endswith(".toml") or "/" in text_name:
        path = Path(name_or_path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise SkeletonDefinitionError(f"{path}: skeleton definition file not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise SkeletonDefinitionError(f"{path}: cannot read skeleton definition: {exc}") from None
        return Skeleton.from_toml(text, source=str(path))
    available = builtin_skeletons()
    if text_name not in available:
        raise SkeletonDefinitionError(f"unknown built-in skeleton '{text_name}'; built-in skeletons: "
                                      f"{', '.join(available)} (or give a path to a .toml definition)")
    text = resources.files(_BUILTIN_PACKAGE).joinpath(f"{text_name}.toml").read_text(encoding="utf-8")
    return Skeleton.from_toml(text, source=f"built-in skeleton '{text_name}'")


def load_rig_skeleton(rig: Rig) -> Skeleton:
    """The skeleton a rig's ``animal.skeleton`` names (built-in, or a file beside the rig).

    Raises
    ------
    RigFileError
        If the rig names a skeleton that does not exist.
    SkeletonDefinitionError
        If the definition is invalid.
    """
    where = rig.skeleton_path()
    return load_skeleton(where[1] if isinstance(where, tuple) else where)
