"""A restricted loader for ``.npy`` and ``.npz`` files that may hold pickled Python objects.

``numpy.load(..., allow_pickle=True)`` runs any pickle, and a pickle can run any code: an
importer of files a lab was sent must not do that. This module reads the ``.npy`` header
itself (:mod:`numpy.lib.format`), loads plain arrays without pickle, and unpickles object
arrays with an :class:`pickle.Unpickler` whose ``find_class`` resolves ONLY:

* numpy array and scalar reconstruction (``numpy.core.multiarray._reconstruct`` and
  ``scalar``, and their ``numpy._core`` spellings), ``numpy.ndarray`` and ``numpy.dtype``;
* numpy scalar types used as values (classes deriving from ``numpy.generic`` such as
  ``numpy.uint8``, e.g. in the ACM multicalibration headers);
* the builtins ``dict``, ``list``, ``tuple``, ``set``, ``frozenset``, ``int``, ``float``,
  ``complex``, ``str``, ``bytes``, ``bool``, ``slice``, and ``collections.OrderedDict``.

Anything else is refused with :class:`lab.errors.InputDataError` before it is imported, so
nothing from the file runs. The names are resolved to this process's objects without
importing the module the pickle names (``numpy.core`` is deprecated in numpy 2 and never
imported here).

Examples
--------
>>> calibration = load_npy("multicalibration.npy")        # doctest: +SKIP
>>> labels = load_npz("labels_manual.npz")["arr_0"]        # doctest: +SKIP
"""

from __future__ import annotations

import builtins
import collections
import contextlib
import io
import logging
import os
import pickle
import zipfile
from collections.abc import Iterator
from typing import IO, Any

import numpy as np
from numpy.lib import format as npy_format

from lab.errors import InputDataError

__all__ = ["RestrictedUnpickler", "describe_keys", "load_npy", "load_npz"]

log = logging.getLogger(__name__)

#: Longest ``.npy`` header accepted (numpy's own default limit).
MAX_HEADER_SIZE = 10_000

_REFUSAL = "only numpy arrays, numbers, strings, lists, tuples and dicts are allowed"


def _multiarray_function(name: str) -> Any:
    """``numpy._core.multiarray.<name>`` (numpy 2) or ``numpy.core.multiarray.<name>`` (1.x)."""
    try:
        from numpy._core import multiarray  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core import multiarray  # type: ignore[no-redef]
    return getattr(multiarray, name)


def _numpy_scalar_types() -> dict[str, type]:
    """Every public ``numpy.<Name>`` class deriving from ``numpy.generic``, by name."""
    found: dict[str, type] = {}
    pending: list[type] = [np.generic]
    while pending:
        cls = pending.pop()
        pending.extend(cls.__subclasses__())
        if getattr(np, cls.__name__, None) is cls:
            found[cls.__name__] = cls
    return found


def _allowed_globals() -> dict[tuple[str, str], Any]:
    allowed: dict[tuple[str, str], Any] = {}
    for module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(module, "_reconstruct")] = _multiarray_function("_reconstruct")
        allowed[(module, "scalar")] = _multiarray_function("scalar")
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    for name, cls in _numpy_scalar_types().items():
        allowed[("numpy", name)] = cls
    for name in ("dict", "list", "tuple", "set", "frozenset", "int", "float", "complex", "str",
                 "bytes", "bool", "slice"):
        allowed[("builtins", name)] = getattr(builtins, name)
        allowed[("__builtin__", name)] = getattr(builtins, name)  # protocol 0-2 pickles of Python 2
    allowed[("collections", "OrderedDict")] = collections.OrderedDict
    return allowed


_ALLOWED: dict[tuple[str, str], Any] | None = None


def _allowed() -> dict[tuple[str, str], Any]:
    global _ALLOWED
    if _ALLOWED is None:
        _ALLOWED = _allowed_globals()
    return _ALLOWED


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only the globals listed in the module docstring.

    Parameters
    ----------
    file
        A binary file positioned at the pickle.
    source
        The file's name, used in error messages.
    """

    def __init__(self, file: IO[bytes], source: str) -> None:
        super().__init__(file, encoding="latin1")
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        """Return the allowed object ``module.name``; refuse everything else.

        Raises
        ------
        InputDataError
            If ``module.name`` is not on the allow-list (nothing is imported).
        """
        found = _allowed().get((module, name))
        if found is None:
            raise InputDataError(f"{self._source}: refusing to unpickle {module}.{name}: "
                                 f"{_REFUSAL}")
        return found

    def persistent_load(self, pid: Any) -> Any:
        raise InputDataError(f"{self._source}: refusing to unpickle a persistent id: {_REFUSAL}")


def _read_header(fh: IO[bytes], source: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    try:
        version = npy_format.read_magic(fh)
    except (ValueError, EOFError) as exc:
        raise InputDataError(f"{source}: not a numpy .npy file ({exc})") from None
    try:
        if version == (1, 0):
            shape, fortran, dtype = npy_format.read_array_header_1_0(
                fh, max_header_size=MAX_HEADER_SIZE)
        elif version == (2, 0):
            shape, fortran, dtype = npy_format.read_array_header_2_0(
                fh, max_header_size=MAX_HEADER_SIZE)
        else:
            raise InputDataError(f"{source}: unsupported .npy format version "
                                 f"{version[0]}.{version[1]} (expected 1.0 or 2.0)")
    except (ValueError, EOFError, SyntaxError, TypeError) as exc:
        raise InputDataError(f"{source}: damaged .npy header ({exc})") from None
    return tuple(int(n) for n in shape), bool(fortran), np.dtype(dtype)


def _read_array(fh: IO[bytes], source: str) -> np.ndarray:
    """Read one ``.npy`` stream from the start; object arrays through the restricted unpickler."""
    start = fh.tell()
    shape, _fortran, dtype = _read_header(fh, source)
    if not dtype.hasobject:
        fh.seek(start)
        try:
            return npy_format.read_array(fh, allow_pickle=False,
                                         max_header_size=MAX_HEADER_SIZE)
        except (ValueError, EOFError, OSError) as exc:
            raise InputDataError(f"{source}: damaged or truncated .npy data ({exc})") from None
    try:
        array = RestrictedUnpickler(fh, source).load()
    except InputDataError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError,
            KeyError, MemoryError, OverflowError, UnicodeDecodeError) as exc:
        raise InputDataError(f"{source}: damaged or truncated pickled .npy data "
                             f"({type(exc).__name__}: {exc})") from None
    if not isinstance(array, np.ndarray):
        raise InputDataError(f"{source}: expected a pickled numpy array after the .npy header, "
                             f"got {type(array).__name__}")
    if array.shape != shape:
        raise InputDataError(f"{source}: the pickled array has shape {array.shape} but the "
                             f".npy header says {shape}")
    return array


def _unwrap(array: np.ndarray) -> object:
    """A 0-d object array (how ``np.save`` stores a dict) becomes its item."""
    if array.dtype.hasobject and array.ndim == 0:
        return array.item()
    return array


@contextlib.contextmanager
def _file_errors(source: str, expected: str) -> Iterator[None]:
    """Turn the OS's errors on opening ``source`` into InputDataError messages."""
    try:
        yield
    except FileNotFoundError:
        raise InputDataError(f"{source}: file not found") from None
    except IsADirectoryError:
        raise InputDataError(f"{source}: expected a {expected}, got a directory") from None
    except PermissionError as exc:
        raise InputDataError(f"{source}: cannot read: {exc.strerror}") from None


@contextlib.contextmanager
def _zip_errors(source: str) -> Iterator[None]:
    try:
        yield
    except (zipfile.BadZipFile, EOFError) as exc:
        raise InputDataError(f"{source}: not a numpy .npz archive (zip) or truncated ({exc})") from None


def load_npy(path: str | os.PathLike[str]) -> object:
    """Load a ``.npy`` file without running arbitrary pickles.

    Parameters
    ----------
    path
        The file.

    Returns
    -------
    object
        A numpy array; for a 0-d object array (how ``np.save`` stores a dict or any other
        single object) the object itself, e.g. the ``dict``.

    Raises
    ------
    InputDataError
        If the file is missing, not a ``.npy`` file, truncated or damaged, or its pickle
        names anything outside the allow-list (the message names the file and the global).
    """
    source = str(path)
    with _file_errors(source, ".npy file"), open(path, "rb") as fh:
        result = _unwrap(_read_array(fh, source))
    log.debug("loaded %s (restricted unpickler)", source)
    return result


def load_npz(path: str | os.PathLike[str]) -> dict[str, object]:
    """Load every array of an ``.npz`` archive without running arbitrary pickles.

    Parameters
    ----------
    path
        The archive (``numpy.savez`` / ``savez_compressed``).

    Returns
    -------
    dict
        Member name without ``.npy`` (e.g. ``"arr_0"``) -> array, or the object of a 0-d
        object array (see :func:`load_npy`), in archive order.

    Raises
    ------
    InputDataError
        If the file is missing, not a zip archive, a member is not ``.npy`` data, is damaged,
        or pickles anything outside the allow-list.
    """
    source = str(path)
    result: dict[str, object] = {}
    with _file_errors(source, ".npz file"), _zip_errors(source):
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():
                if info.is_dir():
                    continue
                key = info.filename.removesuffix(".npy")
                where = f"{source}:{info.filename}"
                try:
                    data = archive.read(info)
                except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
                    raise InputDataError(f"{where}: damaged archive member ({exc})") from None
                result[key] = _unwrap(_read_array(io.BytesIO(data), where))
    log.debug("loaded %s: %s (restricted unpickler)", source, ", ".join(result) or "no arrays")
    return result


def describe_keys(value: object) -> str:
    """The keys of a dict as a short comma-separated list, for error messages."""
    if isinstance(value, dict):
        return ", ".join(repr(k) for k in value) or "none"
    return f"(not a dict: {type(value).__name__})"

