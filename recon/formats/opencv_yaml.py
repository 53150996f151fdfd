"""Camera rigs in OpenCV ``cv2.FileStorage`` files (YAML, XML or JSON) <-> cameras.

Rig layout (:func:`write_opencv_calibration`, :func:`read_opencv_calibration`); the extension
sets the format: ``.yml``/``.yaml``, ``.xml`` or ``.json``, each optionally ``.gz``. In YAML::

    %YAML 1.2
    ---
    # kinelab camera rig (OpenCV conventions): X_c = R X + t, t in mm
    units: mm                      # of tvec; optional on reading, must be "mm" if present
    camera_count: 4                # optional on reading; must match the cameras if present
    camera_names: [ "cam1", ... ]  # optional on reading; must match the names if present
    cameras:
       -
          name: "cam1"
          image_width: 1280        # px
          image_height: 1024       # px
          camera_matrix: !!opencv-matrix    # K, 3 x 3, px, no skew
          distortion_coefficients: !!opencv-matrix   # 1 x 5: k1, k2, p1, p2, k3
          R: !!opencv-matrix       # world -> camera rotation, 3 x 3
          rvec: !!opencv-matrix    # the same rotation as a Rodrigues vector, 3 x 1, rad
          tvec: !!opencv-matrix    # world -> camera translation, 3 x 1, mm

A camera needs ``R`` or ``rvec``: both are written; when both are read they must agree to
1e-6 and ``R`` (stored exactly) is used. Matrices may also be plain (nested) sequences or
untagged ``rows``/``cols``/``data`` maps; ``distortion_coefficients`` may hold 4 to 14 values
in one row or column, those after ``k3`` zero.

Single-camera files (OpenCV's calibration sample) hold ``camera_matrix``,
``distortion_coefficients``, ``image_width`` and ``image_height`` at the top level:
:func:`read_opencv_intrinsics` reads them (or one camera of a rig);
:func:`read_opencv_calibration` takes such a file as a one-camera rig only when it also holds
``R`` or ``rvec`` and ``tvec`` (mm), naming the camera by its ``name`` or ``camera_name``,
else after the file.

Precision: FileStorage writes doubles with 17 significant digits, which read back bit for
bit, so a write-read round trip is exact.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from lab.errors import InputDataError
from recon.camera import Camera, CameraSet
from recon.rotations import rotation_matrix_from_rvec

__all__ = ["OpenCVIntrinsics", "read_opencv_calibration", "read_opencv_intrinsics",
           "write_opencv_calibration"]

log = logging.getLogger(__name__)

#: Largest accepted ``max|R - Rodrigues(rvec)|`` when a camera holds both.
RVEC_AGREEMENT = 1e-6
_SUFFIXES = (".yml", ".yaml", ".xml", ".json")
_INTRINSIC_KEYS = ("camera_matrix", "distortion_coefficients", "image_width", "image_height")
_COMMENT = "kinelab camera rig (OpenCV conventions): X_c = R X + t, t in mm"


class OpenCVIntrinsics(NamedTuple):
    """One camera's intrinsics as OpenCV takes them."""

    camera_matrix: np.ndarray  #: K, shape (3, 3), px
    dist_coeffs: np.ndarray  #: (k1, k2, p1, p2, k3), shape (5,)
    image_size: tuple[int, int]  #: (width, height), px


def _check_suffix(path: str | os.PathLike[str]) -> None:
    suffixes = [s.lower() for s in Path(path).suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes.pop()
    if not suffixes or suffixes[-1] not in _SUFFIXES:
        raise InputDataError(f"{path}: expected an OpenCV FileStorage file ending in "
                             f"{', '.join(_SUFFIXES)} (optionally .gz), which sets the format")


def _open(path: str | os.PathLike[str]) -> cv2.FileStorage:
    source = str(path)
    if not os.path.isfile(path):  # (FileStorage would only log its own message)
        raise InputDataError(f"{source}: " + ("expected an OpenCV FileStorage file, got a "
                                              "directory" if os.path.isdir(path)
                                              else "file not found"))
    try:
        storage = cv2.FileStorage(source, cv2.FILE_STORAGE_READ)
        opened = storage.isOpened()
    except (cv2.error, SystemError) as exc:  # a parse error surfaces as SystemError
        reason = str(exc.__cause__ or exc).strip().splitlines()[-1]
        raise InputDataError(f"{source}: not a readable OpenCV FileStorage file (YAML, XML "
                             f"or JSON): {reason}") from None
    if not opened:
        raise InputDataError(f"{source}: cannot open as an OpenCV FileStorage file")
    if not storage.root().isMap():
        raise InputDataError(f"{source}: expected a map of keys at the top level")
    return storage


def _get(node: cv2.FileNode, key: str) -> cv2.FileNode | None:
    """The child ``key`` of a map node, or None when absent."""
    child = node.getNode(key)
    return None if child.empty() or child.isNone() else child


def _require(node: cv2.FileNode, key: str, where: str) -> cv2.FileNode:
    child = _get(node, key)
    if child is None:
        raise InputDataError(f"{where}: missing key {key!r}; keys present: "
                             f"{', '.join(map(repr, node.keys())) or 'none'}")
    return child


def _number(node: cv2.FileNode, where: str, key: str) -> float:
    if not (node.isInt() or node.isReal()):
        raise InputDataError(f"{where}: key {key!r}: expected a number, got a {_kind(node)}")
    return float(node.real())


def _kind(node: cv2.FileNode) -> str:
    for test, name in ((node.isMap, "map"), (node.isSeq, "sequence"), (node.isString, "string"),
                       (node.isInt, "integer"), (node.isReal, "number")):
        if test():
            return name
    return "empty value"


def _sequence(node: cv2.FileNode, where: str, key: str) -> list[object]:
    return [_sequence(item, where, key) if item.isSeq() else _number(item, where, key)
            for item in (node.at(i) for i in range(node.size()))]


def _array(node: cv2.FileNode, where: str, key: str) -> np.ndarray:
    """An ``!!opencv-matrix`` or ``-nd-matrix``, a rows/cols/data map or a (nested) sequence."""
    keys = set(node.keys()) if node.isMap() else set()
    if {"rows", "cols", "data"} <= keys or {"sizes", "dt", "data"} <= keys:
        if "dt" in keys:
            try:
                matrix = node.mat()
            except cv2.error as exc:
                raise InputDataError(f"{where}: key {key!r}: damaged matrix "
                                     f"({str(exc).strip().splitlines()[-1]})") from None
            return np.zeros((0, 0)) if matrix is None else np.asarray(matrix, np.float64)
        rows, cols = (_integer(node.getNode(k), where, f"{key}.{k}") for k in ("rows", "cols"))
        data = np.array(_sequence(node.getNode("data"), where, f"{key}.data"))
        if data.ndim != 1 or data.size != rows * cols:
            raise InputDataError(f"{where}: key {key!r}: 'data' holds {data.size} values, "
                                 f"expected rows x cols = {rows} x {cols}")
        return data.reshape(rows, cols)
    if node.isSeq():
        try:
            return np.array(_sequence(node, where, key), dtype=np.float64)
        except ValueError:
            raise InputDataError(f"{where}: key {key!r}: expected a matrix, got a sequence of "
                                 "rows of different lengths") from None
    raise InputDataError(f"{where}: key {key!r}: expected a matrix (!!opencv-matrix or a "
                         f"sequence of numbers), got a {_kind(node)}")


def _matrix(node: cv2.FileNode, where: str, key: str, shape: tuple[int, int] | range
            ) -> np.ndarray:
    """A (3, 3) matrix, or for a range of lengths a vector (flat, one row or one column)."""
    array = _array(node, where, key)
    if isinstance(shape, range):
        if array.ndim > 2 or max(array.shape, default=1) != array.size or array.size not in shape:
            span = f"{shape.start}" + (f" to {shape.stop - 1}" if len(shape) > 1 else "")
            raise InputDataError(f"{where}: key {key!r}: expected {span} values in one row or "
                                 f"column, got shape {array.shape}")
        array = array.ravel()
    elif array.shape != shape:
        raise InputDataError(f"{where}: key {key!r}: expected shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InputDataError(f"{where}: key {key!r}: expected finite values, got "
                             f"{array.tolist()}")
    return array


def _integer(node: cv2.FileNode, where: str, key: str) -> int:
    value = _number(node, where, key)
    if value <= 0 or value != round(value):
        raise InputDataError(f"{where}: key {key!r}: expected a positive integer, got {value:g}")
    return int(value)


def _string(node: cv2.FileNode, where: str, key: str) -> str:
    if not node.isString():
        raise InputDataError(f"{where}: key {key!r}: expected a string, got a {_kind(node)}")
    return node.string()


def _intrinsics(node: cv2.FileNode, where: str, name: str) -> OpenCVIntrinsics:
    matrix = _matrix(_require(node, "camera_matrix", where), where, "camera_matrix", (3, 3))
    dist = _matrix(_require(node, "distortion_coefficients", where), where,
                   "distortion_coefficients", range(4, 15))
    size = (_integer(_require(node, "image_width", where), where, "image_width"),
            _integer(_require(node, "image_height", where), where, "image_height"))
    try:  # the camera model's own checks (no skew, no terms beyond k3)
        camera = Camera.from_opencv(name, matrix, dist, np.zeros(3), np.zeros(3), size)
    except InputDataError as exc:
        raise InputDataError(f"{where}: {exc.message}") from None
    return OpenCVIntrinsics(camera.camera_matrix, np.array(camera.distortion), size)


def _camera(node: cv2.FileNode, where: str, name: str) -> Camera:
    intrinsics = _intrinsics(node, where, name)
    r_node, rvec_node = _get(node, "R"), _get(node, "rvec")
    if r_node is None and rvec_node is None:
        raise InputDataError(f"{where}: missing key 'R' (3 x 3) or 'rvec' (3 x 1), the "
                             f"world -> camera rotation; keys present: "
                             f"{', '.join(map(repr, node.keys()))}")
    rvec = None if rvec_node is None else _matrix(rvec_node, where, "rvec", range(3, 4))
    rotation = None if r_node is None else _matrix(r_node, where, "R", (3, 3))
    if rotation is not None and rvec is not None:
        disagreement = float(np.abs(rotation_matrix_from_rvec(rvec) - rotation).max())
        if disagreement > RVEC_AGREEMENT:
            raise InputDataError(f"{where}: keys 'R' and 'rvec' describe different rotations "
                                 f"(max|R - Rodrigues(rvec)| = {disagreement:.3g}, expected "
                                 f"<= {RVEC_AGREEMENT})")
    tvec = _matrix(_require(node, "tvec", where), where, "tvec", range(3, 4))
    k = intrinsics.camera_matrix
    pose = {"rotation": rotation} if rotation is not None else {"rvec": rvec}
    try:
        return Camera.create(name, fx=k[0, 0], fy=k[1, 1], cx=k[0, 2], cy=k[1, 2],
                             image_size=intrinsics.image_size, translation_mm=tvec,
                             distortion=intrinsics.dist_coeffs, **pose)
    except InputDataError as exc:
        raise InputDataError(f"{where}: {exc.message}") from None


def _check_header(root: cv2.FileNode, source: str, names: list[str]) -> None:
    units, count, listed = (_get(root, k) for k in ("units", "camera_count", "camera_names"))
    if units is not None and _string(units, source, "units") != "mm":
        raise InputDataError(f"{source}: key 'units': expected \"mm\" (tvec in mm), got "
                             f"{units.string()!r}")
    if count is not None and _integer(count, source, "camera_count") != len(names):
        raise InputDataError(f"{source}: key 'camera_count' is {int(count.real())} but "
                             f"'cameras' holds {len(names)} cameras")
    if listed is None:
        return
    items = [listed.at(i) for i in range(listed.size())] if listed.isSeq() else [listed]
    given = [_string(item, source, "camera_names") for item in items]
    if given != names:
        raise InputDataError(f"{source}: key 'camera_names' {given} differs from the "
                             f"cameras' names {names}")


def _camera_nodes(root: cv2.FileNode, source: str) -> list[tuple[cv2.FileNode, str, str]]:
    """(node, where, name) per camera of a rig file, or of a single-camera file."""
    cameras = _get(root, "cameras")
    if cameras is None:
        if _get(root, "camera_matrix") is None:
            raise InputDataError(f"{source}: not an OpenCV camera calibration: expected the key "
                                 f"'cameras' (a rig) or {', '.join(_INTRINSIC_KEYS)} (one "
                                 f"camera); keys present: "
                                 f"{', '.join(map(repr, root.keys())) or 'none'}")
        named = [n.string() for n in (_get(root, k) for k in ("name", "camera_name"))
                 if n is not None and n.isString()]
        return [(root, source, (named or [Path(source).name.split(".")[0] or "camera"])[0])]
    if not cameras.isSeq() or cameras.size() == 0:
        raise InputDataError(f"{source}: key 'cameras': expected a non-empty sequence of "
                             f"maps (one per camera), got a {_kind(cameras)}")
    found = []
    for i in range(cameras.size()):
        node, where = cameras.at(i), f"{source}: cameras[{i}]"
        if not node.isMap():
            raise InputDataError(f"{where}: expected a map, got a {_kind(node)}")
        name = _string(_require(node, "name", where), where, "name")
        found.append((node, f"{where} ({name})", name))
    _check_header(root, source, [name for _node, _where, name in found])
    return found


def read_opencv_calibration(path: str | os.PathLike[str]) -> CameraSet:
    """Read a camera rig from an OpenCV FileStorage file (layout in the module docstring).

    Parameters
    ----------
    path
        A ``.yml``/``.yaml``, ``.xml`` or ``.json`` file (optionally ``.gz``).

    Returns
    -------
    CameraSet
        The cameras in file order, translations mm.

    Raises
    ------
    InputDataError
        If the file is missing or unreadable, a key is missing, of the wrong type or shape or
        not finite, ``R`` and ``rvec`` disagree, a camera is invalid, names repeat or differ
        from ``camera_names``, or there are no extrinsics; naming file, camera and key.
    """
    source = str(path)
    _check_suffix(path)
    storage = _open(path)
    try:
        root = storage.root()
        nodes = _camera_nodes(root, source)
        if _get(root, "cameras") is None and _get(root, "tvec") is None:
            raise InputDataError(f"{source}: holds one camera's intrinsics "
                                 f"({', '.join(_INTRINSIC_KEYS)}) but no extrinsics ('R' or "
                                 "'rvec', and 'tvec' in mm); read it with "
                                 "read_opencv_intrinsics")
        cameras = [_camera(node, where, name) for node, where, name in nodes]
    finally:
        storage.release()
    try:
        camera_set = CameraSet.create(cameras)
    except InputDataError as exc:
        raise InputDataError(f"{source}: {exc.message}") from None
    log.debug("%s: %d cameras (%s) from OpenCV FileStorage", source, len(camera_set),
              ", ".join(camera_set.names))
    return camera_set


def read_opencv_intrinsics(path: str | os.PathLike[str],
                           camera: str | int | None = None) -> OpenCVIntrinsics:
    """Read one camera's intrinsics from a single-camera or a rig FileStorage file.

    Parameters
    ----------
    path
        A single-camera calibration (top-level ``camera_matrix``, ``distortion_coefficients``,
        ``image_width``, ``image_height``) or a rig file.
    camera
        For a rig file: the camera's name or position; may be omitted for a one-camera rig.

    Raises
    ------
    InputDataError
        As :func:`read_opencv_calibration`; also if ``camera`` is not in the rig or is
        omitted for a rig of several cameras.
    """
    source = str(path)
    _check_suffix(path)
    storage = _open(path)
    try:
        nodes = _camera_nodes(storage.root(), source)
        names = [name for _node, _where, name in nodes]
        if camera is None and len(nodes) > 1:
            raise InputDataError(f"{source}: holds {len(nodes)} cameras ({', '.join(names)}); "
                                 "say which one (camera=name or position)")
        index = 0 if camera is None else names.index(camera) if camera in names else camera
        if not isinstance(index, int) or not 0 <= index < len(nodes):
            raise InputDataError(f"{source}: no camera {camera!r}; cameras (positions "
                                 f"0-{len(nodes) - 1}): {', '.join(names)}")
        node, where, name = nodes[index]
        return _intrinsics(node, where, name)
    finally:
        storage.release()


def write_opencv_calibration(path: str | os.PathLike[str], cameras: CameraSet) -> None:
    """Write cameras as an OpenCV FileStorage rig file, overwriting ``path``.

    Parameters
    ----------
    path
        The file; its extension (``.yml``, ``.yaml``, ``.xml``, ``.json``, optionally
        ``.gz``) sets the format.
    cameras
        C cameras, written in camera order with ``R``, ``rvec`` and ``tvec`` (mm).

    Raises
    ------
    InputDataError
        If the extension is not one of those (OSError if the file cannot be written).
    """
    _check_suffix(path)
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not storage.isOpened():
        raise OSError(f"{path}: cannot open for writing (OpenCV FileStorage)")
    try:
        if not str(path).lower().removesuffix(".gz").endswith(".json"):
            storage.writeComment(_COMMENT)  # JSON has no comments
        storage.write("units", "mm")
        storage.write("camera_count", len(cameras))
        storage.startWriteStruct("camera_names", cv2.FileNode_SEQ)
        for camera in cameras:
            storage.write("", camera.name)
        storage.endWriteStruct()
        storage.startWriteStruct("cameras", cv2.FileNode_SEQ)
        for camera in cameras:
            storage.startWriteStruct("", cv2.FileNode_MAP)
            for key, value in (
                    ("name", camera.name), ("image_width", int(camera.image_size[0])),
                    ("image_height", int(camera.image_size[1])),
                    ("camera_matrix", camera.camera_matrix),
                    ("distortion_coefficients", np.array(camera.distortion)[None, :]),
                    ("R", np.array(camera.rotation)), ("rvec", camera.rvec[:, None]),
                    ("tvec", np.array(camera.translation_mm)[:, None])):
                storage.write(key, value)
            storage.endWriteStruct()
        storage.endWriteStruct()
    finally:
        storage.release()
    log.debug("wrote %d cameras to %s (OpenCV FileStorage)", len(cameras), path)
