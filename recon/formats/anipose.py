"""Anipose calibrations (``calibration.toml``, aniposelib's ``CameraGroup.dump``) <-> cameras.

Layout
------
One table per camera, named ``[cam_0]``, ``[cam_1]``, ... in camera order, and a
``[metadata]`` table (aniposelib stores e.g. ``adjusted = false`` and the bundle-adjustment
``error`` there)::

    [cam_0]
    name = "A"
    size = [1280, 1024]                       # (width, height), px
    matrix = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]   # px
    distortions = [k1, k2, p1, p2, k3]        # OpenCV's order
    rotation = [rx, ry, rz]                   # world -> camera rotation vector, rad
    translation = [tx, ty, tz]                # world -> camera t, board units

    [metadata]
    adjusted = false

``X_c = R X + t`` with ``R`` from ``rotation`` by Rodrigues' formula, exactly kinelab's
convention (and OpenCV's; pixel centres at integers). aniposelib's translations are in the
units of the calibration board's square size, usually mm when the board was described in mm;
this module reads and writes **mm**: give ``units_mm_per_unit`` (e.g. 1000 for a file in
metres, as Pose2Sim writes) when the file uses other units.

Reading is a little more lenient than aniposelib's own writer: every top-level table with
any of the keys ``size``, ``matrix``, ``distortions``, ``rotation``, ``translation`` is a
camera, whatever its name (other tables and keys, e.g. an ``[alignment]`` some tools add,
are ignored with a logged warning), taken in FILE order (aniposelib's loader sorts the table
names as strings, so it reorders ``cam_10`` before ``cam_2``); ``size`` may hold
integer-valued floats; ``distortions`` may have 4 to 14 OpenCV coefficients as long as those
after ``k3`` are zero. Fisheye cameras (``fisheye = true``) are refused: kinelab has only
OpenCV's pinhole model. Writing uses ``repr`` of every float, which reads back bit for bit.
"""

from __future__ import annotations

import logging
import math
import os
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from lab.errors import InputDataError
from lab.validation import describe_toml_error
from recon.camera import Camera, CameraSet

__all__ = ["CAMERA_KEYS", "format_anipose_calibration", "read_anipose_calibration",
           "read_anipose_metadata", "write_anipose_calibration"]

log = logging.getLogger(__name__)

#: The keys of one camera table, as aniposelib's ``Camera.get_dict`` writes them.
CAMERA_KEYS: tuple[str, ...] = ("name", "size", "matrix", "distortions", "rotation",
                                "translation")
_EXPECTED = ("tables [cam_0], [cam_1], ... with the keys " + ", ".join(CAMERA_KEYS)
             + " (aniposelib's CameraGroup.dump)")
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
MetadataValue = bool | int | float | str


# ---------------------------------------------------------------------------- reading


def _load(path: str | os.PathLike[str]) -> dict[str, object]:
    source = str(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise InputDataError(f"{source}: file not found") from None
    except IsADirectoryError:
        raise InputDataError(f"{source}: expected an Anipose calibration.toml, got a "
                             "directory") from None
    except PermissionError as exc:
        raise InputDataError(f"{source}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputDataError(f"{source}: {describe_toml_error(exc)}") from None
    except UnicodeDecodeError as exc:
        raise InputDataError(f"{source}: not a UTF-8 text file ({exc.reason} at byte "
                             f"{exc.start})") from None


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _numbers(value: object, shape: tuple[int, ...] | None, where: str, key: str) -> np.ndarray:
    """A TOML (nested) array of numbers as float64 of ``shape`` (any 1-D length if None)."""
    expected = f"shape {shape}" if shape is not None else "a flat array"

    def nested(item: object) -> object:
        if isinstance(item, list):
            return [nested(x) for x in item]
        if not _is_number(item):
            raise InputDataError(f"{where}: key {key!r}: expected an array of numbers with "
                                 f"{expected}, got {item!r} in it")
        return item

    if not isinstance(value, list):
        raise InputDataError(f"{where}: key {key!r}: expected an array of numbers with "
                             f"{expected}, got {value!r}")
    try:
        array = np.array(nested(value), dtype=np.float64)
    except ValueError:  # ragged rows
        raise InputDataError(f"{where}: key {key!r}: expected an array of numbers with "
                             f"{expected}, got rows of different lengths: {value!r}") from None
    if (shape is not None and array.shape != shape) or (shape is None and array.ndim != 1):
        raise InputDataError(f"{where}: key {key!r}: expected {expected}, got shape "
                             f"{array.shape}: {value!r}")
    if not np.all(np.isfinite(array)):
        raise InputDataError(f"{where}: key {key!r}: expected finite values, got "
                             f"{array.tolist()}")
    return array


def _size(value: object, where: str) -> tuple[int, int]:
    size = _numbers(value, (2,), where, "size")
    if np.any(size <= 0) or np.any(size != np.round(size)):
        raise InputDataError(f"{where}: key 'size': expected two positive integers (width, "
                             f"height) in px, got {value!r}")
    return int(size[0]), int(size[1])


def _camera(table: dict[str, object], where: str, scale: float) -> Camera:
    missing = [key for key in CAMERA_KEYS if key not in table]
    if missing:
        raise InputDataError(f"{where}: missing key {missing[0]!r}; keys present: "
                             f"{', '.join(map(repr, table)) or 'none'}; expected {_EXPECTED}")
    fisheye = table.get("fisheye", False)
    if not isinstance(fisheye, bool):
        raise InputDataError(f"{where}: key 'fisheye': expected true or false, got {fisheye!r}")
    if fisheye:
        raise InputDataError(f"{where}: key 'fisheye': fisheye cameras are not supported "
                             "(kinelab uses OpenCV's pinhole model with k1, k2, p1, p2, k3)")
    name = table["name"]
    if isinstance(name, int) and not isinstance(name, bool):
        name = str(name)  # aniposelib stores str(name)
    if not isinstance(name, str) or not name.strip():
        raise InputDataError(f"{where}: key 'name': expected a non-empty string, got {name!r}")
    matrix = _numbers(table["matrix"], (3, 3), where, "matrix")
    distortions = _numbers(table["distortions"], None, where, "distortions")
    rotation = _numbers(table["rotation"], (3,), where, "rotation")
    translation = _numbers(table["translation"], (3,), where, "translation")
    size = _size(table["size"], where)
    try:
        return Camera.from_opencv(name, matrix, distortions, rotation, translation * scale, size)
    except InputDataError as exc:
        raise InputDataError(f"{where}: {exc.message}") from None


def _check_scale(units_mm_per_unit: float) -> float:
    scale = float(units_mm_per_unit)
    if not math.isfinite(scale) or scale <= 0:
        raise InputDataError(f"units_mm_per_unit: expected a positive number of mm per unit of "
                             f"the file's translations, got {units_mm_per_unit!r}")
    return scale


def read_anipose_calibration(path: str | os.PathLike[str], *,
                             units_mm_per_unit: float = 1.0) -> CameraSet:
    """Read an Anipose ``calibration.toml`` into cameras.

    Parameters
    ----------
    path
        The TOML file (layout in the module docstring).
    units_mm_per_unit
        mm per unit of the file's ``translation`` values: 1 (default) for a file in mm,
        10 for cm, 1000 for m.

    Returns
    -------
    CameraSet
        C cameras in the file's table order, world frame = the file's, translations mm.

    Raises
    ------
    InputDataError
        If the file is missing or not TOML, has no camera tables (not an Anipose file), a
        camera table lacks a key or has one of the wrong shape, type or non-finite values,
        a camera is invalid (skew, non-zero higher distortion terms, non-positive focal
        length), names repeat, or ``units_mm_per_unit`` is not positive. The message names
        the file, the table and the key.
    """
    scale = _check_scale(units_mm_per_unit)
    source = str(path)
    document = _load(path)
    if not isinstance(document.get("metadata", {}), dict):
        raise InputDataError(f"{source}: key 'metadata': expected a table, got "
                             f"{document['metadata']!r}")
    tables = {key: value for key, value in document.items() if key != "metadata"
              and isinstance(value, dict) and any(k in value for k in CAMERA_KEYS[1:])}
    if not tables:
        found = ", ".join(f"[{k}]" if isinstance(v, dict) else repr(k)
                          for k, v in document.items()) or "nothing"
        raise InputDataError(f"{source}: not an Anipose calibration: expected {_EXPECTED}; "
                             f"found {found}")
    ignored = [key for key in document if key not in tables and key != "metadata"]
    if ignored:
        log.warning("%s: ignoring %s (not camera tables: no key %s)", source,
                    ", ".join(map(repr, ignored)), ", ".join(CAMERA_KEYS[1:]))
    cameras = [_camera(table, f"{source}: table [{key}]", scale)
               for key, table in tables.items()]
    try:
        camera_set = CameraSet.create(cameras)
    except InputDataError as exc:
        raise InputDataError(f"{source}: {exc.message}") from None
    log.debug("%s: %d Anipose cameras (%s), %g mm per unit", source, len(camera_set),
              ", ".join(camera_set.names), scale)
    return camera_set


def read_anipose_metadata(path: str | os.PathLike[str]) -> dict[str, object]:
    """The ``[metadata]`` table of an Anipose ``calibration.toml`` (empty if it has none).

    Raises
    ------
    InputDataError
        If the file is missing or not TOML, or ``metadata`` is not a table.
    """
    document = _load(path)
    metadata = document.get("metadata", {})
    if not isinstance(metadata, dict):
        raise InputDataError(f"{path}: key 'metadata': expected a table, got {metadata!r}")
    return metadata


# ---------------------------------------------------------------------------- writing


def _toml_string(text: str) -> str:
    """A TOML basic string (quotes, backslashes and control characters escaped)."""
    escapes = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f",
               "\r": "\\r"}
    out = []
    for char in text:
        if char in escapes:
            out.append(escapes[char])
        elif ord(char) < 0x20 or ord(char) == 0x7F:
            out.append(f"\\u{ord(char):04X}")
        else:
            out.append(char)
    return '"' + "".join(out) + '"'


def _toml_float(value: float) -> str:
    """``repr`` of a float: the shortest text that reads back to the same double."""
    return repr(float(value))  # 'inf' / 'nan' are TOML too; cameras never hold them


def _toml_floats(values: np.ndarray) -> str:
    if values.ndim == 1:
        return "[" + ", ".join(_toml_float(v) for v in values) + "]"
    return "[" + ", ".join(_toml_floats(row) for row in values) + "]"


def _toml_value(value: object, key: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return _toml_float(float(value))
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v, key) for v in value) + "]"
    raise TypeError(f"metadata[{key!r}]: expected a bool, int, float, str or a list of them, "
                    f"got {type(value).__name__}")


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.match(key) else _toml_string(key)


def format_anipose_calibration(cameras: CameraSet, *, units_mm_per_unit: float = 1.0,
                               metadata: Mapping[str, MetadataValue] | None = None) -> str:
    """The text of :func:`write_anipose_calibration` (TOML, newline-terminated)."""
    scale = _check_scale(units_mm_per_unit)
    lines: list[str] = []
    for i, camera in enumerate(cameras):
        width, height = camera.image_size
        lines += [f"[cam_{i}]",
                  f"name = {_toml_string(camera.name)}",
                  f"size = [{width}, {height}]",
                  f"matrix = {_toml_floats(camera.camera_matrix)}",
                  f"distortions = {_toml_floats(camera.distortion)}",
                  f"rotation = {_toml_floats(camera.rvec)}",
                  f"translation = {_toml_floats(camera.translation_mm / scale)}",
                  ""]
    lines.append("[metadata]")
    for key, value in (metadata or {}).items():
        if not isinstance(key, str):
            raise TypeError(f"metadata keys must be strings, got {key!r}")
        lines.append(f"{_toml_key(key)} = {_toml_value(value, key)}")
    return "\n".join(lines) + "\n"


def write_anipose_calibration(path: str | os.PathLike[str], cameras: CameraSet, *,
                              units_mm_per_unit: float = 1.0,
                              metadata: Mapping[str, MetadataValue] | None = None) -> None:
    """Write cameras as an Anipose ``calibration.toml`` (UTF-8), overwriting ``path``.

    Parameters
    ----------
    path
        The file to write.
    cameras
        C cameras; written as ``[cam_0]`` ... ``[cam_{C-1}]`` in camera order.
    units_mm_per_unit
        mm per unit of the written translations: 1 (default) writes mm.
    metadata
        The ``[metadata]`` table (bool, int, float, str or lists of them), e.g.
        ``{"adjusted": False, "error": 0.4}``; empty by default (as aniposelib writes it).

    Raises
    ------
    InputDataError
        If ``units_mm_per_unit`` is not positive.
    TypeError
        If a metadata value is of another type.
    OSError
        If the file cannot be written.
    """
    text = format_anipose_calibration(cameras, units_mm_per_unit=units_mm_per_unit,
                                      metadata=metadata)
    Path(path).write_text(text, encoding="utf-8")
    log.debug("wrote %d cameras to %s (Anipose TOML)", len(cameras), path)
