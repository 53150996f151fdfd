"""Calibration and skeleton-fit files of the reference ACM implementation (bbo-lab/ACM).

All are numpy files, read with the restricted loader :mod:`lab.safe_pickle`.

``multicalibration.npy`` (calibcam's multi-camera ChArUco calibration), a dict with
    ``A_fit`` (C, 4) intrinsics ordered ``[fx, cx, fy, cy]`` px; ``k_fit`` (C, 5) OpenCV
    ``[k1, k2, p1, p2, k3]``; ``RX1_fit`` (C, 3, 3) (or ``rX1_fit`` (C, 3) Rodrigues) and
    ``tX1_fit`` (C, 3): world -> camera, ``X_c = R X + t``, in units of board squares, in the
    frame of the reference camera. Optional: ``nCameras``, ``headers`` (per camera a dict with
    the image width ``w`` and height ``h`` px) and ``recFileNames`` (the calibration videos,
    ``cam1_...``).
``origin_coord.npy``, a dict with
    ``origin`` (3,) and ``coord`` (3, 3) whose columns are the arena axes in calibration
    coordinates: ``x_calib = coord @ x_arena + origin``.
``x_calib.npy``, the reference's learned skeleton and poses, a float vector of
    28 bone lengths (cm; entries 0-18 are the 19 unique lengths in :data:`REFERENCE_LENGTHS`
    order, the rest unused), 43 x 3 marker offsets (cm; rows 0-28 are
    :data:`REFERENCE_MARKER_ROWS`, right markers reuse the left row with x negated, the rest
    unused), then F x 87 pose values (root translation t0 (3,) cm, then one Rodrigues vector
    (rad) per bone in :data:`REFERENCE_BONES` order, the first being the global rotation).

The arena frame of the imported calibration: the fold ``t' = t + R origin``, ``R' = R coord``
makes ``X_c = R' x_arena + t'`` (board squares), then ``t'`` is scaled by the board's square
size to mm. Positions are mm, angles rad, image coordinates px (origin at the centre of the
top-left pixel, as calibcam/OpenCV).

Everything maps BY NAME onto the skeleton: the reference's bone order, unique-length order
and marker rows are the constants below, each translated to kinelab's ``acm-rodent`` names.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import PurePath

import numpy as np

from lab.errors import InputDataError
from lab.safe_pickle import describe_keys, load_npy
from recon.camera import Camera, CameraSet
from recon.rotations import rotation_matrix_from_rvec
from recon.skeleton import Skeleton

__all__ = [
    "FRAMES_ORDER_NOTE",
    "REFERENCE_BONES",
    "REFERENCE_BONE_LENGTH",
    "REFERENCE_LENGTHS",
    "REFERENCE_MARKER_ROWS",
    "AcmSkeletonFit",
    "read_acm_calibration",
    "read_acm_skeleton_fit",
]

log = logging.getLogger(__name__)

#: The reference's bone order (x_calib rotations): (reference name, kinelab bone name).
REFERENCE_BONES: tuple[tuple[str, str], ...] = (
    ("head", "head"), ("cervical", "cervical"), ("clavicle left", "clavicle_L"),
    ("clavicle right", "clavicle_R"), ("thoracic", "thoracic"), ("humerus left", "humerus_L"),
    ("radius left", "radius_L"), ("humerus right", "humerus_R"), ("radius right", "radius_R"),
    ("lumbar", "lumbar"), ("pelvis left", "pelvis_L"), ("pelvis right", "pelvis_R"),
    ("sacrum", "sacrum"), ("femur left", "femur_L"), ("femur right", "femur_R"),
    ("tibia left", "tibia_L"), ("metatarsus left", "metatarsus_L"), ("tibia right", "tibia_R"),
    ("metatarsus right", "metatarsus_R"), ("toe left", "toe_L"), ("toe right", "toe_R"),
    ("tail 1", "tail_1"), ("tail 2", "tail_2"), ("tail 3", "tail_3"), ("tail 4", "tail_4"),
    ("tail 5", "tail_5"), ("metacarpal left", "metacarpal_L"),
    ("metacarpal right", "metacarpal_R"),
)
#: The reference's unique bone lengths (x_calib entries 0-18): (reference, kinelab group).
REFERENCE_LENGTHS: tuple[tuple[str, str], ...] = (
    ("head", "head"), ("cervical", "cervical"), ("clavicle", "clavicle"),
    ("thoracic", "thoracic"), ("humerus", "humerus"), ("radius", "radius"), ("lumbar", "lumbar"),
    ("pelvis", "pelvis"), ("sacrum", "sacrum"), ("femur", "femur"), ("tibia", "tibia"),
    ("metatarsus", "metatarsus"), ("toe", "toe"), ("tail 1", "tail_1"), ("tail 2", "tail_2"),
    ("tail 3", "tail_3"), ("tail 4", "tail_4"), ("tail 5", "tail_5"),
    ("metacarpal", "metacarpal"),
)
#: Index into :data:`REFERENCE_LENGTHS` of each reference bone (right bones reuse the left).
REFERENCE_BONE_LENGTH: tuple[int, ...] = (
    0, 1, 2, 2, 3, 4, 5, 4, 5, 6, 7, 7, 8, 9, 9, 10, 11, 10, 11, 12, 12, 13, 14, 15, 16, 17,
    18, 18)
#: The unique marker-offset rows 0-28 of x_calib: (ACM marker name, kinelab marker name).
REFERENCE_MARKER_ROWS: tuple[tuple[str, str], ...] = (
    ("spot_ankle_left", "ankle_L"), ("spot_elbow_left", "elbow_L"),
    ("spot_finger_left_001", "finger_L_001"), ("spot_finger_left_002", "finger_L_002"),
    ("spot_finger_left_003", "finger_L_003"), ("spot_head_001", "head_001"),
    ("spot_head_002", "head_002"), ("spot_head_003", "head_003"), ("spot_hip_left", "hip_L"),
    ("spot_knee_left", "knee_L"), ("spot_paw_front_left", "paw_front_L"),
    ("spot_paw_hind_left", "paw_hind_L"), ("spot_shoulder_left", "shoulder_L"),
    ("spot_side_left", "side_L"),
    *((f"spot_spine_{i:03d}", f"spine_{i:03d}") for i in range(1, 7)),
    *((f"spot_tail_{i:03d}", f"tail_{i:03d}") for i in range(1, 7)),
    *((f"spot_toe_left_{i:03d}", f"toe_L_{i:03d}") for i in range(1, 4)),
)
#: Stored with every fit: which frames the poses belong to.
FRAMES_ORDER_NOTE = ("pose f belongs to the f-th labelled frame of the matching "
                     "labels_manual.npz in ASCENDING frame order (not the dict's insertion order)")

_N_LENGTH_SLOTS = 28
_N_MARKER_SLOTS = 43
_POSE_SIZE = 3 + 3 * len(REFERENCE_BONES)
_HEADER_SIZE = _N_LENGTH_SLOTS + 3 * _N_MARKER_SLOTS
_CM_TO_MM = 10.0
_ROTATION_TOLERANCE = 1e-6
_CAMERA_FILE = re.compile(r"^(cam\d+)(?=[_.\-]|$)", re.IGNORECASE)


# ---------------------------------------------------------------------------- helpers


def _load_dict(path: str | os.PathLike[str]) -> dict[object, object]:
    content = load_npy(path)
    if not isinstance(content, dict):
        raise InputDataError(f"{path}: expected a pickled dict (np.save of a dict), got "
                             f"{type(content).__name__}")
    return content


def _key(content: dict[object, object], key: str, source: str) -> object:
    if key not in content:
        raise InputDataError(f"{source}: missing key {key!r}; keys present: "
                             f"{describe_keys(content)}")
    return content[key]


def _float_array(value: object, shape: tuple[int, ...], source: str, key: str) -> np.ndarray:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputDataError(f"{source}: key {key!r}: expected a numeric array of shape {shape}, "
                             f"got {type(value).__name__}") from None
    if array.shape != shape:
        raise InputDataError(f"{source}: key {key!r}: expected shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InputDataError(f"{source}: key {key!r}: expected finite values, got "
                             f"{int((~np.isfinite(array)).sum())} NaN or infinite")
    return array


def _check_rotation(matrix: np.ndarray, source: str, key: str) -> None:
    error = float(np.abs(matrix.T @ matrix - np.eye(3)).max())
    det = float(np.linalg.det(matrix))
    if error > _ROTATION_TOLERANCE or abs(det - 1.0) > _ROTATION_TOLERANCE:
        raise InputDataError(f"{source}: key {key!r}: expected a rotation matrix (orthonormal, "
                             f"determinant +1, within {_ROTATION_TOLERANCE}), got "
                             f"max|M^T M - I| = {error:.3g} and det = {det:.6g}")


def _camera_count(content: dict[object, object], source: str) -> int:
    declared = content.get("nCameras")
    if declared is not None:
        if isinstance(declared, (int, np.integer)) and not isinstance(declared, bool) \
                and int(declared) > 0:
            return int(declared)
        raise InputDataError(f"{source}: key 'nCameras': expected a positive integer, got "
                             f"{declared!r}")
    shape = np.shape(_key(content, "A_fit", source))
    if len(shape) != 2 or shape[0] < 1:
        raise InputDataError(f"{source}: key 'A_fit': expected shape (C, 4), got {shape}")
    return int(shape[0])


def _default_camera_names(content: dict[object, object], count: int) -> tuple[str, ...]:
    """cam1..camN from recFileNames basenames like ``cam1_...``, else cam0..cam(N-1)."""
    files = content.get("recFileNames")
    if isinstance(files, (list, tuple)) and len(files) == count:
        names = []
        for file in files:
            match = _CAMERA_FILE.match(PurePath(str(file).replace("\\", "/")).name)
            names.append(match.group(1).lower() if match else "")
        if all(names) and len(set(names)) == count:
            return tuple(names)
    return tuple(f"cam{i}" for i in range(count))


def _header_sizes(content: dict[object, object], count: int,
                  source: str) -> list[tuple[int, int]] | None:
    headers = content.get("headers")
    if headers is None:
        return None
    if not isinstance(headers, (list, tuple)) or len(headers) != count:
        raise InputDataError(f"{source}: key 'headers': expected a list of {count} dicts (one "
                             f"per camera), got {type(headers).__name__}"
                             + (f" of length {len(headers)}" if isinstance(headers, (list, tuple))
                                else ""))
    sizes = []
    for i, header in enumerate(headers):
        if not isinstance(header, dict) or "w" not in header or "h" not in header:
            raise InputDataError(f"{source}: key 'headers'[{i}]: expected a dict with the image "
                                 f"width 'w' and height 'h' in px, got "
                                 f"{describe_keys(header)}")
        w, h = header["w"], header["h"]
        if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and int(v) > 0
                   for v in (w, h)):
            raise InputDataError(f"{source}: key 'headers'[{i}]: expected positive integer 'w' "
                                 f"and 'h' (px), got w={w!r}, h={h!r}")
        sizes.append((int(w), int(h)))
    return sizes


def _given_sizes(image_size: tuple[int, int] | Sequence[tuple[int, int]] | None,
                 count: int) -> list[tuple[int, int]] | None:
    if image_size is None:
        return None
    array = np.asarray(image_size)
    if array.shape == (2,):
        array = np.tile(array, (count, 1))
    if array.shape != (count, 2):
        raise InputDataError(f"image_size: expected (width, height) px or one per camera "
                             f"({count}, 2), got shape {array.shape}")
    return [(int(w), int(h)) for w, h in array]


# ---------------------------------------------------------------------------- calibration


def read_acm_calibration(multicalibration_path: str | os.PathLike[str],
                         origin_coord_path: str | os.PathLike[str], *, square_mm: float,
                         camera_names: Sequence[str] | None = None,
                         image_size: tuple[int, int] | Sequence[tuple[int, int]] | None = None
                         ) -> CameraSet:
    """Read an ACM calibration and its arena frame into cameras in the arena frame (mm).

    Parameters
    ----------
    multicalibration_path
        ``multicalibration.npy``.
    origin_coord_path
        ``origin_coord.npy``.
    square_mm
        Side of one calibration-board square, mm (65 for the ACM paper's board); the file's
        translations are in squares.
    camera_names
        (C,) names in the file's camera order; by default ``cam1``.. from the
        ``recFileNames`` basenames when they start with ``camN_``, else ``cam0``...
    image_size
        ``(width, height)`` px, for all cameras or one per camera. Needed when the file has
        no ``headers``; when both are given they must agree.

    Returns
    -------
    CameraSet
        C cameras, world = arena frame, translations mm, OpenCV distortion.

    Raises
    ------
    InputDataError
        If a file is not a restricted-loadable dict, a key is missing (the message lists the
        keys present), has the wrong shape or non-finite values, a rotation is not one, the
        image size is unknown or disagrees with ``image_size``, or the number of camera names
        differs from the file's cameras.
    """
    if not np.isfinite(square_mm) or square_mm <= 0:
        raise InputDataError(f"square_mm: expected a positive board square size in mm, got "
                             f"{square_mm!r}")
    source = str(multicalibration_path)
    content = _load_dict(multicalibration_path)
    count = _camera_count(content, source)
    intrinsics = _float_array(_key(content, "A_fit", source), (count, 4), source, "A_fit")
    distortion = _float_array(_key(content, "k_fit", source), (count, 5), source, "k_fit")
    if "RX1_fit" in content or "rX1_fit" not in content:
        rotations = _float_array(_key(content, "RX1_fit", source), (count, 3, 3), source,
                                 "RX1_fit")
        for i in range(count):
            _check_rotation(rotations[i], source, f"RX1_fit[{i}]")
    else:
        rvecs = _float_array(content["rX1_fit"], (count, 3), source, "rX1_fit")
        rotations = np.stack([rotation_matrix_from_rvec(r) for r in rvecs])
    translations = _float_array(_key(content, "tX1_fit", source), (count, 3), source, "tX1_fit")

    origin_source = str(origin_coord_path)
    arena = _load_dict(origin_coord_path)
    origin = _float_array(_key(arena, "origin", origin_source), (3,), origin_source, "origin")
    coord = _float_array(_key(arena, "coord", origin_source), (3, 3), origin_source, "coord")
    _check_rotation(coord, origin_source, "coord")

    names = tuple(camera_names) if camera_names is not None else _default_camera_names(content,
                                                                                        count)
    if len(names) != count:
        raise InputDataError(f"{source}: the calibration holds {count} cameras but "
                             f"{len(names)} camera names were given ({', '.join(names)}); "
                             "expected one name per camera, in the file's order")
    sizes = _header_sizes(content, count, source)
    given = _given_sizes(image_size, count)
    if sizes is None and given is None:
        raise InputDataError(f"{source}: the file has no 'headers' with the image size; give "
                             "image_size=(width, height) px")
    if sizes is not None and given is not None and sizes != given:
        raise InputDataError(f"{source}: key 'headers': image sizes {sizes} (w, h) differ from "
                             f"the expected {given} (e.g. the rig's camera width and height)")
    final_sizes: list[tuple[int, int]] = sizes if sizes is not None else (given or [])

    cameras = []
    for i, name in enumerate(names):
        fx, cx, fy, cy = intrinsics[i]
        rotation = rotations[i] @ coord
        translation_mm = (translations[i] + rotations[i] @ origin) * square_mm
        try:
            cameras.append(Camera.create(name, fx=fx, fy=fy, cx=cx, cy=cy,
                                         image_size=final_sizes[i], rotation=rotation,
                                         translation_mm=translation_mm,
                                         distortion=distortion[i]))
        except InputDataError as exc:
            raise InputDataError(f"{source}: camera {i} ({name}): {exc.message}") from None
    try:
        camera_set = CameraSet.create(cameras)
    except InputDataError as exc:
        raise InputDataError(f"{source}: {exc.message}") from None
    log.debug("%s: %d cameras (%s), arena frame from %s, %g mm per board square", source, count,
             ", ".join(names), origin_source, square_mm)
    return camera_set


# ---------------------------------------------------------------------------- skeleton fit


@dataclass(frozen=True, eq=False)
class AcmSkeletonFit:
    """The reference's learned skeleton and poses (``x_calib.npy``) in a skeleton's order.

    Attributes
    ----------
    group_lengths_mm
        (G,) mm, one per ``length_group_names`` (the skeleton's length groups).
    marker_offsets_mm
        (M, 3) mm, in the frame of the bone ending at each marker's joint, skeleton order.
    frames_order_note
        Which frames the poses belong to (:data:`FRAMES_ORDER_NOTE`).
    root_position_mm
        (F, 3) mm, the root joint in the arena frame.
    rotations
        (F, B, 3) rad, one Rodrigues vector per bone in the skeleton's bone order.
    length_group_names, marker_names, bone_names
        The skeleton's names for the G, M and B axes.
    """

    group_lengths_mm: np.ndarray
    marker_offsets_mm: np.ndarray
    frames_order_note: str
    root_position_mm: np.ndarray
    rotations: np.ndarray
    length_group_names: tuple[str, ...]
    marker_names: tuple[str, ...]
    bone_names: tuple[str, ...]

    @property
    def n_frames(self) -> int:
        """Number of poses F."""
        return int(self.root_position_mm.shape[0])


def _skeleton_bone_slots(skeleton: Skeleton, source: str) -> np.ndarray:
    """For each skeleton bone, its position in :data:`REFERENCE_BONES`."""
    reference = {ours: i for i, (_ref, ours) in enumerate(REFERENCE_BONES)}
    missing = [b for b in skeleton.bone_names if b not in reference]
    if missing:
        raise InputDataError(f"{source}: skeleton '{skeleton.name}' has bones the ACM layout "
                             f"does not hold: {', '.join(missing)}; expected the ACM bones "
                             f"{', '.join(o for _r, o in REFERENCE_BONES)}")
    return np.array([reference[b] for b in skeleton.bone_names], dtype=np.int64)


def _skeleton_length_slots(skeleton: Skeleton, bone_slots: np.ndarray, source: str) -> np.ndarray:
    """For each skeleton length group, its entry in :data:`REFERENCE_LENGTHS`, checked against
    the reference's bone -> length assignment."""
    reference = {ours: i for i, (_ref, ours) in enumerate(REFERENCE_LENGTHS)}
    missing = [g for g in skeleton.length_groups if g not in reference]
    if missing:
        raise InputDataError(f"{source}: skeleton '{skeleton.name}' has length groups the ACM "
                             f"layout does not hold: {', '.join(missing)}")
    slots = np.array([reference[g] for g in skeleton.length_groups], dtype=np.int64)
    for b, bone in enumerate(skeleton.bone_names):
        expected = REFERENCE_BONE_LENGTH[bone_slots[b]]
        if slots[skeleton.bone_length_group[b]] != expected:
            raise InputDataError(
                f"{source}: skeleton '{skeleton.name}' gives bone {bone!r} the length group "
                f"{skeleton.length_groups[skeleton.bone_length_group[b]]!r} but the ACM layout "
                f"gives it {REFERENCE_LENGTHS[expected][1]!r}")
    return slots


def _skeleton_marker_rows(skeleton: Skeleton, source: str) -> tuple[np.ndarray, np.ndarray]:
    """For each skeleton marker, its x_calib row and the x sign (-1 for mirrored markers)."""
    rows: dict[int, int] = {}
    for row, (acm_name, ours) in enumerate(REFERENCE_MARKER_ROWS):
        index = skeleton.find_marker(ours)
        if index is None:
            index = skeleton.find_marker(acm_name)
        if index is not None:
            rows[index] = row
    marker_rows = np.zeros(skeleton.n_markers, dtype=np.int64)
    signs = np.ones(skeleton.n_markers)
    missing = []
    for m, name in enumerate(skeleton.marker_names):
        if m in rows:
            marker_rows[m] = rows[m]
        elif int(skeleton.mirror_marker[m]) in rows:
            marker_rows[m] = rows[int(skeleton.mirror_marker[m])]
            signs[m] = -1.0
        else:
            missing.append(name)
    if missing:
        raise InputDataError(f"{source}: skeleton '{skeleton.name}' has markers with no row in "
                             f"the ACM layout (nor a mirrored one): {', '.join(missing)}")
    return marker_rows, signs


def read_acm_skeleton_fit(x_calib_path: str | os.PathLike[str],
                          skeleton: Skeleton) -> AcmSkeletonFit:
    """Read the reference's learned skeleton and poses (``x_calib.npy``), mapped by name.

    Parameters
    ----------
    x_calib_path
        The ``.npy`` file: a 1-D float vector, see the module docstring.
    skeleton
        The skeleton to express it in (the ACM bones, length groups and markers by name).

    Returns
    -------
    AcmSkeletonFit
        Lengths, offsets and root positions converted from cm to mm; rotations (rad) in the
        skeleton's bone order. The poses follow the labelled frames of the matching
        ``labels_manual.npz`` in ascending frame order.

    Raises
    ------
    InputDataError
        If the file is not a 1-D finite float vector of ``28 + 129 + 87 F`` values, a used
        length is not positive, or the skeleton has bones, length groups or markers the ACM
        layout lacks.
    """
    source = str(x_calib_path)
    raw = load_npy(x_calib_path)
    if not isinstance(raw, np.ndarray) or raw.ndim != 1 or raw.dtype.kind not in "fiu":
        shape = getattr(raw, "shape", None)
        raise InputDataError(f"{source}: expected a 1-D float array (x_calib), got "
                             f"{type(raw).__name__}" + (f" of shape {shape}" if shape else ""))
    values = raw.astype(np.float64)
    poses_size = values.size - _HEADER_SIZE
    if poses_size < 0 or poses_size % _POSE_SIZE:
        raise InputDataError(f"{source}: expected {_N_LENGTH_SLOTS} bone lengths + "
                             f"{_N_MARKER_SLOTS} x 3 marker offsets + F x {_POSE_SIZE} pose values "
                             f"= {_HEADER_SIZE} + {_POSE_SIZE} F values, got {values.size}")
    if not np.all(np.isfinite(values)):
        raise InputDataError(f"{source}: expected finite values, got "
                             f"{int((~np.isfinite(values)).sum())} NaN or infinite")
    lengths = values[:len(REFERENCE_LENGTHS)] * _CM_TO_MM
    if np.any(lengths <= 0):
        bad = [REFERENCE_LENGTHS[i][0] for i in np.flatnonzero(lengths <= 0)]
        raise InputDataError(f"{source}: bone lengths (entries 0-{len(REFERENCE_LENGTHS) - 1}): "
                             f"expected positive lengths in cm, got <= 0 for {', '.join(bad)}")
    offsets = values[_N_LENGTH_SLOTS:_HEADER_SIZE].reshape(_N_MARKER_SLOTS, 3) * _CM_TO_MM
    poses = values[_HEADER_SIZE:].reshape(-1, _POSE_SIZE)

    bone_slots = _skeleton_bone_slots(skeleton, source)
    length_slots = _skeleton_length_slots(skeleton, bone_slots, source)
    marker_rows, signs = _skeleton_marker_rows(skeleton, source)

    marker_offsets = offsets[marker_rows] * np.stack([signs, np.ones_like(signs),
                                                      np.ones_like(signs)], axis=-1)
    rotations = poses[:, 3:].reshape(len(poses), len(REFERENCE_BONES), 3)[:, bone_slots]
    fit = AcmSkeletonFit(
        group_lengths_mm=lengths[length_slots], marker_offsets_mm=marker_offsets,
        frames_order_note=FRAMES_ORDER_NOTE, root_position_mm=poses[:, :3] * _CM_TO_MM,
        rotations=rotations, length_group_names=tuple(skeleton.length_groups),
        marker_names=tuple(skeleton.marker_names), bone_names=tuple(skeleton.bone_names))
    for array in (fit.group_lengths_mm, fit.marker_offsets_mm, fit.root_position_mm,
                  fit.rotations):
        array.setflags(write=False)
    log.debug("%s: skeleton fit with %d poses for skeleton '%s'", source, fit.n_frames,
             skeleton.name)
    return fit
