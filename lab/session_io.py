"""HDF5 storage primitives of the session file, used by :mod:`lab.session` only.

Path normalisation, the conversion of arrays and attributes to and from HDF5
(strings as variable-length UTF-8), writing and reading datasets with their
``dims``/``units`` attributes, and opening files with errors that name the file.
Stages use :class:`lab.session.Session`, never this module.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path, PurePath
from typing import Any

import h5py
import numpy as np

from lab import __version__
from lab.axes import check_dims, check_units
from lab.errors import InputDataError, MissingDataError, NotASessionError, SchemaVersionError, SessionError
from lab.hdf5_filters import require_filters

log = logging.getLogger(__name__)

#: HDF5 dtype of every string dataset and string attribute: variable-length UTF-8.
STR_DTYPE = h5py.string_dtype("utf-8")
#: Allowed values of the ``compression`` arguments.
COMPRESSIONS: tuple[str | None, ...] = ("gzip", "lzf", None)
#: Attributes of every dataset, written by kinelab only.
DATASET_ATTRS: tuple[str, ...] = ("dims", "units")


@dataclasses.dataclass(frozen=True, eq=False)
class LabeledArray:
    """An array read from a session with its axis names, units and other attributes.

    Attributes
    ----------
    data : numpy.ndarray
        The values; string datasets come back as a ``str`` (``<U``) array.
    dims : tuple of str
        One axis name per axis of ``data`` (see :mod:`lab.axes`).
    units : str
        The units of every element (see :data:`lab.axes.UNITS`).
    attrs : dict
        The dataset's other attributes.
    path : str
        Where the dataset lives in the session.
    """

    data: np.ndarray
    dims: tuple[str, ...]
    units: str
    attrs: dict[str, Any] = dataclasses.field(default_factory=dict)
    path: str = ""


@dataclasses.dataclass(frozen=True)
class NodeInfo:
    """What is stored at one path, without reading the data.

    Attributes
    ----------
    path : str
        Absolute path in the session.
    is_group : bool
        True for a group, False for a dataset.
    shape : tuple of int or None
        The dataset's shape (None for a group).
    dtype : str or None
        ``"str"`` for string datasets, else the numpy dtype name (None for a group).
    dims : tuple of str
        The dataset's axis names (empty for a group or when missing).
    units : str or None
        The dataset's units (None for a group or when missing).
    attrs : dict
        Every other attribute.
    """

    path: str
    is_group: bool
    shape: tuple[int, ...] | None
    dtype: str | None
    dims: tuple[str, ...]
    units: str | None
    attrs: dict[str, Any]


def abs_path(path: str) -> str:
    """Normalise an HDF5 path to absolute form (``"a//b/"`` → ``"/a/b"``).

    Raises
    ------
    TypeError
        If ``path`` is not a str.
    ValueError
        If it has ``.`` or ``..`` components.
    """
    if not isinstance(path, str):
        raise TypeError(f"session paths are str, got {type(path).__name__}")
    parts = [p for p in path.split("/") if p]
    if any(p in (".", "..") for p in parts):
        raise ValueError(f"session path {path!r} must not contain '.' or '..'")
    return "/" + "/".join(parts)


def visible_members(group: h5py.Group) -> list[str]:
    """Sorted member names of a group, hidden ones (starting with ``.``) left out."""
    return sorted(n for n in group if not n.startswith("."))


def decode_str(value: Any) -> str:
    """An attribute value as str (bytes decoded as UTF-8, 0-d arrays unwrapped)."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray) and value.shape == ():
        return decode_str(value[()])
    return str(value)


def prepare_data(data: Any, where: str) -> tuple[np.ndarray, Any]:
    """Return the array to store and its HDF5 dtype (variable-length UTF-8 for strings).

    Raises
    ------
    TypeError
        For object arrays of non-str values and dtypes other than numbers, bools, str.
    """
    arr = np.asarray(data)
    kind = arr.dtype.kind
    if kind == "U":
        return arr.astype(object), STR_DTYPE
    if kind == "S":
        return np.vectorize(lambda b: b.decode("utf-8"), otypes=[object])(arr), STR_DTYPE
    if kind == "O":
        if all(isinstance(x, str) for x in arr.flat):
            return arr, STR_DTYPE
        raise TypeError(f"{where}: object arrays may hold only str (found "
                        f"{sorted({type(x).__name__ for x in arr.flat})})")
    if kind not in "biufc":
        raise TypeError(f"{where}: dtype {arr.dtype} cannot be stored; use numbers, bools or str "
                        "(time stamps are int64 ns)")
    return arr, arr.dtype


def write_dataset(file: h5py.File, path: str, data: Any, dims: Sequence[str], units: str,
                  attrs: Mapping[str, Any] | None, compression: str | None) -> h5py.Dataset:
    """Create a dataset with ``dims``/``units`` and further attributes (parents created).

    Parameters
    ----------
    file
        The open, writable file.
    path
        Absolute path of the new dataset; must not exist.
    data
        Array-like of numbers, bools or str.
    dims
        One axis name per axis of ``data``.
    units
        Units of the elements.
    attrs
        Further attributes (see :func:`to_attr`).
    compression
        One of :data:`COMPRESSIONS`; not applied to scalars, empty or string arrays.

    Raises
    ------
    ValueError
        If ``dims`` does not fit the data, a name or unit is unknown, or an attribute
        name is reserved.
    TypeError
        If the data or an attribute cannot be stored.
    """
    where = f"dataset {path!r}"
    if compression not in COMPRESSIONS:
        raise ValueError(f"{where}: compression must be one of {COMPRESSIONS}, "
                         f"got {compression!r}")
    arr, dtype = prepare_data(data, where)
    try:
        dims = check_dims(dims, arr.ndim)
        check_units(units)
    except ValueError as exc:
        raise ValueError(f"{where} of shape {arr.shape}: {exc}") from exc
    converted = convert_attrs(attrs or {}, where, DATASET_ATTRS)
    kwargs: dict[str, Any] = {}
    if compression and arr.ndim and arr.size and dtype is not STR_DTYPE:
        kwargs = {"compression": compression, "shuffle": True}
    ds = file.create_dataset(path, data=arr, dtype=dtype, **kwargs)
    set_labels(ds, dims, units)
    ds.attrs.update(converted)
    return ds


def create_empty_dataset(file: h5py.File, path: str, shape: Sequence[int], dtype: Any, dims: Sequence[str],
                         units: str, attrs: Mapping[str, Any] | None, compression: str | None,
                         chunk_rows: int | None = None) -> h5py.Dataset:
    """Create a preallocated, chunked numeric dataset (filled with NaN, or 0 for integers and bools).

    The dataset is chunked along its first axis, so it can be filled a block of rows at a time
    (a long recording written segment by segment without holding it in memory).

    Parameters
    ----------
    file
        The open, writable file.
    path
        Absolute path of the new dataset; must not exist.
    shape
        The full shape; the first axis is the one written in blocks.
    dtype
        Numeric or bool numpy dtype.
    dims, units, attrs, compression
        As :func:`write_dataset`.
    chunk_rows
        Rows per chunk; by default about 256 KiB per chunk.

    Raises
    ------
    ValueError
        If ``dims`` does not fit ``shape``, a name or unit is unknown, or ``shape`` is empty.
    TypeError
        If the dtype is not numeric or bool.
    """
    where = f"dataset {path!r}"
    shape = tuple(int(n) for n in shape)
    if not shape or any(n < 0 for n in shape):
        raise ValueError(f"{where}: a preallocated dataset needs at least one axis and sizes >= 0, got {shape}")
    if compression not in COMPRESSIONS:
        raise ValueError(f"{where}: compression must be one of {COMPRESSIONS}, got {compression!r}")
    dt = np.dtype(dtype)
    if dt.kind not in "biufc":
        raise TypeError(f"{where}: dtype {dt} is not numeric or bool")
    try:
        dims = check_dims(dims, len(shape))
        check_units(units)
    except ValueError as exc:
        raise ValueError(f"{where} of shape {shape}: {exc}") from exc
    converted = convert_attrs(attrs or {}, where, DATASET_ATTRS)
    row_bytes = max(1, dt.itemsize * int(np.prod(shape[1:], dtype=np.int64)))
    rows = chunk_rows or max(1, (256 * 1024) // row_bytes)
    kwargs: dict[str, Any] = {}
    if shape[0] and all(shape):
        kwargs["chunks"] = (max(1, min(rows, shape[0])), *shape[1:])
        if compression:
            kwargs.update(compression=compression, shuffle=True)
    fill = np.nan if dt.kind in "fc" else 0
    ds = file.create_dataset(path, shape=shape, dtype=dt, fillvalue=fill, **kwargs)
    set_labels(ds, dims, units)
    ds.attrs.update(converted)
    return ds


def set_labels(ds: h5py.Dataset, dims: Sequence[str], units: str) -> None:
    """Write the ``dims`` (string array) and ``units`` attributes of a dataset."""
    ds.attrs["dims"] = np.array(list(dims), dtype=STR_DTYPE)
    ds.attrs["units"] = units


def convert_attrs(attrs: Mapping[str, Any], where: str,
                  reserved: Sequence[str] = ()) -> dict[str, Any]:
    """Check and convert attributes for HDF5; nothing is written if one is bad.

    Raises
    ------
    TypeError
        If ``attrs`` is not a mapping, a name is not a non-empty str, or a value has
        no attribute form.
    ValueError
        If a name is in ``reserved``.
    """
    if not isinstance(attrs, Mapping):
        raise TypeError(f"attributes for {where} must be a dict, got {type(attrs).__name__}")
    converted = {}
    for key, value in attrs.items():
        if not isinstance(key, str) or not key:
            raise TypeError(f"attribute names for {where} must be non-empty str, got {key!r}")
        if key in reserved:
            raise ValueError(f"attribute {key!r} of {where} is set by kinelab and cannot be "
                             "written")
        converted[key] = to_attr(value, f"attribute {key!r} of {where}")
    return converted


def to_attr(value: Any, where: str) -> Any:
    """Convert one attribute value: str, numbers, bools, paths (POSIX str) or lists of them."""
    if isinstance(value, (bool, np.bool_)):
        return np.bool_(value)
    if isinstance(value, (int, float, complex, np.number)):
        return value
    if isinstance(value, str):
        return str(value)
    if isinstance(value, PurePath):
        return value.as_posix()
    if isinstance(value, (list, tuple, np.ndarray)):
        if isinstance(value, np.ndarray):
            arr = value
        else:
            arr = np.asarray(value) if len(value) else np.empty(0)
        if arr.dtype.kind in "UO" and all(isinstance(x, str) for x in arr.flat):
            return np.array(arr.tolist(), dtype=STR_DTYPE)
        if arr.dtype.kind in "biufc":
            return arr
    raise TypeError(f"{where} is a {type(value).__name__}; attributes hold str, numbers, bools, "
                    "paths or lists of them (store nested data as JSON text: json.dumps)")


def from_attr(value: Any) -> Any:
    """An HDF5 attribute as a Python value: str, list of str, int/float/bool or numpy array."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "OS":
            return [decode_str(v) for v in value.tolist()]
        return value
    if isinstance(value, np.generic):
        return value.item()
    return value


def read_attrs(obj: h5py.Group | h5py.Dataset) -> dict[str, Any]:
    """All attributes of a group or dataset, sorted by name, through :func:`from_attr`."""
    return {key: from_attr(obj.attrs[key]) for key in sorted(obj.attrs)}


def describe_node(obj: h5py.Group | h5py.Dataset) -> NodeInfo:
    """A :class:`NodeInfo` for a group or dataset (no data read)."""
    attrs = read_attrs(obj)
    if isinstance(obj, h5py.Group):
        return NodeInfo(obj.name, True, None, None, (), None, attrs)
    dims = attrs.pop("dims", ())
    units = attrs.pop("units", None)
    dtype = "str" if h5py.check_string_dtype(obj.dtype) else obj.dtype.name
    return NodeInfo(obj.name, False, tuple(obj.shape), dtype,
                    tuple([dims] if isinstance(dims, str) else dims),
                    None if units is None else str(units), attrs)


def read_labeled(obj: h5py.Group | h5py.Dataset, file: Path) -> LabeledArray:
    """Read a dataset with its labels; ``file`` is only used in messages.

    Raises
    ------
    MissingDataError
        If ``obj`` is a group (the message lists its members).
    SessionError
        If ``dims`` or ``units`` is missing or ``dims`` disagrees with the shape.
    DependencyError
        If the dataset is compressed with a filter this installation cannot decode.
    """
    if isinstance(obj, h5py.Group):
        members = ", ".join(visible_members(obj)) or "nothing"
        raise MissingDataError(f"'{obj.name}' in '{file}' is a group, not a dataset; it holds: "
                               f"{members}")
    require_filters(obj, str(file))
    if h5py.check_string_dtype(obj.dtype):
        raw = obj.asstr()[()]
        data = np.asarray(raw, dtype=str) if np.size(raw) else np.empty(obj.shape, dtype=str)
    else:
        data = np.asarray(obj[()])
    attrs = read_attrs(obj)
    for key, expected in (("dims", f"{obj.ndim} axis names"), ("units", "a units string")):
        if key not in attrs:
            raise SessionError(f"dataset '{obj.name}' in '{file}' has no '{key}' attribute "
                               f"(expected {expected}); every session dataset carries dims "
                               "and units")
    dims = attrs.pop("dims")
    dims = tuple([dims] if isinstance(dims, str) else dims)
    if len(dims) != obj.ndim:
        raise SessionError(f"dataset '{obj.name}' in '{file}' has 'dims' {list(dims)} for "
                           f"{len(dims)} axes but its shape {obj.shape} has {obj.ndim}")
    return LabeledArray(data=data, dims=dims, units=str(attrs.pop("units")), attrs=attrs,
                        path=obj.name)


def read_rows(obj: h5py.Group | h5py.Dataset, file: Path, start: int, stop: int, step: int = 1) -> np.ndarray:
    """Rows ``start, start + step, ... < stop`` of a numeric dataset's first axis, the others unread
    (:meth:`lab.session.Session.read_rows`); ``file`` is only used in messages."""
    if isinstance(obj, h5py.Group):
        raise MissingDataError(f"'{obj.name}' in '{file}' is a group, not a dataset")
    if obj.ndim == 0 or h5py.check_string_dtype(obj.dtype):
        raise InputDataError(f"'{obj.name}' in '{file}': expected a numeric array to read rows of; "
                             f"found {obj.dtype} of shape {obj.shape}")
    if int(step) < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    require_filters(obj, str(file))
    return np.asarray(obj[int(start):int(stop):int(step)])


def missing_error(file: h5py.File, path: str, filename: Path) -> MissingDataError:
    """The error for a path that does not exist, listing the nearest existing group."""
    parts = path.strip("/").split("/")
    parent = "/"
    for i in range(len(parts) - 1, 0, -1):
        candidate = "/" + "/".join(parts[:i])
        if candidate in file and isinstance(file[candidate], h5py.Group):
            parent = candidate
            break
    members = ", ".join(visible_members(file[parent])) or "nothing"
    return MissingDataError(f"session '{filename}' has no '{path}'; the nearest existing "
                            f"group '{parent}' holds: {members}")


def h5_open(path: Path, mode: str) -> h5py.File:
    """Open an HDF5 file, turning h5py's OSError into a :mod:`lab.errors` class.

    Raises
    ------
    SessionError
        If the file is locked by another process or permission is denied.
    NotASessionError
        If HDF5 cannot read it (damaged or truncated).
    """
    try:
        return h5py.File(path, mode)
    except OSError as exc:
        text = str(exc)
        if "lock" in text.lower():
            raise SessionError(f"session '{path}' is in use by another process (HDF5 file "
                               f"lock); close the other program first ({text})") from exc
        if "ermission" in text:
            raise SessionError(f"session '{path}' cannot be opened with mode {mode!r}: "
                               "permission denied") from exc
        raise NotASessionError(f"'{path}' starts like an HDF5 file but cannot be opened "
                               f"(damaged or truncated?): {text}") from exc


_MAGIC: tuple[tuple[bytes, str], ...] = (
    (b"\x89PNG", "a PNG image"), (b"\xff\xd8\xff", "a JPEG image"),
    (b"PK\x03\x04", "a ZIP archive (.zip, .npz, ...)"), (b"\x1f\x8b", "gzip-compressed data"),
    (b"\x93NUMPY", "a NumPy .npy array"), (b"RIFF", "a RIFF file (AVI video or WAV audio)"),
    (b"\x1aE\xdf\xa3", "a Matroska/WebM video"), (b"CDF\x01", "a netCDF-3 file"),
    (b"%PDF", "a PDF document"),
)


def describe_file(path: Path) -> str:
    """A short description of a (non-HDF5) file from its first bytes, for error messages.

    Returns
    -------
    str
        E.g. ``"an empty file"``, ``"a PNG image"`` or
        ``"a text file of 12 bytes starting with 'hello'"``.
    """
    try:
        with open(path, "rb") as fh:
            head = fh.read(512)
        size = path.stat().st_size
    except OSError:
        return "an unreadable file"
    if not head:
        return "an empty file"
    if head[4:8] == b"ftyp":
        return "an MP4/QuickTime video"
    for magic, what in _MAGIC:
        if head.startswith(magic):
            return what
    text = None
    for cut in range(4):  # the 512-byte head may end inside a UTF-8 character
        try:
            text = head[: len(head) - cut].decode("utf-8")
            break
        except UnicodeDecodeError:
            continue
    if text is not None and "\x00" not in text:
        lines = text.splitlines()
        first = lines[0] if lines else ""
        return f"a text file of {size} bytes starting with {first[:40]!r}"
    return f"a binary file of {size} bytes"


def parse_schema_version(text: str) -> tuple[int, int, int]:
    """Split ``"MAJOR.MINOR.PATCH"`` into integers.

    Raises
    ------
    ValueError
        If ``text`` is not a semantic version (pre-release/build suffixes are ignored).
    """
    parts = str(text).split("-", 1)[0].split("+", 1)[0].split(".")
    if len(parts) != 3 or not all(p.isdigit() for p in parts):
        raise ValueError(f"{text!r} is not a semantic version MAJOR.MINOR.PATCH")
    major, minor, patch = (int(p) for p in parts)
    return major, minor, patch


def check_session_file(path: Path, *, schema: str, schema_version: str) -> None:
    """Check that ``path`` is a session this kinelab reads, opening it read-only.

    Parameters
    ----------
    path
        The file.
    schema, schema_version
        The expected root attribute ``schema`` and the version this kinelab writes;
        any version with the same major is accepted (a newer minor with a warning).

    Raises
    ------
    SessionError
        If the file does not exist, cannot be read or is locked.
    NotASessionError
        If it is not HDF5 (the message says what it seems to be), or HDF5 without
        the right ``schema`` attribute.
    SchemaVersionError
        If ``schema_version`` is missing, not semver, or of another major.
    """
    if not path.exists():
        raise SessionError(f"session file '{path}' does not exist")
    if path.is_dir():
        raise NotASessionError(f"'{path}' is a directory, not a session file "
                               "(expected an HDF5 file written by kinelab)")
    try:
        is_hdf5 = h5py.is_hdf5(path)
    except OSError as exc:
        raise SessionError(f"session file '{path}' cannot be read: {exc}") from exc
    if not is_hdf5:
        raise NotASessionError(f"'{path}' is not a kinelab session: it is {describe_file(path)}, "
                               "not an HDF5 file")
    with h5_open(path, "r") as file:
        _check_root_attrs(file.attrs, path, schema, schema_version)


def _check_root_attrs(attrs: h5py.AttributeManager, path: Path, expected_schema: str,
                      expected_version: str) -> None:
    if "schema" not in attrs:
        raise NotASessionError(f"'{path}' is an HDF5 file but not a kinelab session: root "
                               f"attribute 'schema' is missing (expected {expected_schema!r})")
    found_schema = decode_str(attrs["schema"])
    if found_schema != expected_schema:
        raise NotASessionError(f"'{path}' is an HDF5 file but not a kinelab session: root "
                               f"attribute 'schema' is {found_schema!r}, "
                               f"expected {expected_schema!r}")
    if "schema_version" not in attrs:
        raise SchemaVersionError(f"'{path}' lacks the root attribute 'schema_version' (expected "
                                 f"a semantic version such as {expected_version!r})")
    found = decode_str(attrs["schema_version"])
    ours = parse_schema_version(expected_version)
    try:
        theirs = parse_schema_version(found)
    except ValueError:
        raise SchemaVersionError(f"'{path}': root attribute 'schema_version' is {found!r}, "
                                 f"expected a semantic version such as "
                                 f"{expected_version!r}") from None
    if theirs[0] != ours[0]:
        writer = decode_str(attrs.get("lab_version", "unknown"))
        advice = ("upgrade kinelab" if theirs[0] > ours[0]
                  else f"read it with the kinelab that wrote it ({writer})")
        raise SchemaVersionError(f"'{path}' was written by schema {found}; this kinelab "
                                 f"({__version__}) reads schema {ours[0]}.x; {advice}")
    if theirs[1] > ours[1]:
        log.warning("%s was written by schema %s, newer than this kinelab's %s; reading it, "
                    "but data added by the newer schema may be ignored",
                    path, found, expected_version)
