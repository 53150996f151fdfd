"""Provenance records of a session: which command ran, with which parameters, when.

Every completed step appends one JSON record to the session's ``/provenance/log``
dataset (a resizable 1-D dataset of variable-length UTF-8 strings, one record per
element). A record is a JSON object with the keys

``command``
    The step's name (``"simulate"``, ``"calibrate"``, ...).
``lab_version``
    The kinelab version that ran the step.
``parameters``
    The step's parameters as a JSON object (see :func:`to_jsonable`).
``started_utc``, ``ended_utc``
    ISO 8601 UTC time stamps (``2026-05-09T07:35:25.123456Z``).
``outputs``
    Session paths the step wrote (list of str).
``status``
    One of :data:`STATUSES`.

This module holds the record format and the low-level read/append on an open
:class:`h5py.File`; :class:`lab.session.Session` exposes it as ``log_step``,
``step`` and ``provenance``.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import PurePath
from typing import Any

import h5py
import numpy as np

from lab import __version__
from lab.axes import RECORD

log = logging.getLogger(__name__)

#: Where the provenance log lives in a session.
LOG_PATH = "/provenance/log"
#: The allowed values of a record's ``status``.
STATUSES: tuple[str, ...] = ("ok", "failed", "interrupted")
#: The keys of every record, in the order they are written.
RECORD_KEYS: tuple[str, ...] = (
    "command", "lab_version", "parameters", "started_utc", "ended_utc", "outputs", "status",
)


def utc_now() -> str:
    """Return the current time as an ISO 8601 UTC string with microseconds and a ``Z`` suffix."""
    return format_utc(_dt.datetime.now(_dt.UTC))


def format_utc(moment: _dt.datetime | str) -> str:
    """Format a time stamp the way sessions store it (ISO 8601, UTC, ``Z`` suffix).

    Parameters
    ----------
    moment
        A timezone-aware :class:`datetime.datetime`, or an ISO 8601 string with an
        offset (``Z`` or ``+hh:mm``); converted to UTC.

    Returns
    -------
    str
        E.g. ``"2026-05-09T07:35:25.123456Z"``.

    Raises
    ------
    ValueError
        If the string is not ISO 8601 or the time stamp has no timezone (a naive
        time is ambiguous; use ``datetime.now(timezone.utc)``).
    """
    if isinstance(moment, str):
        try:
            moment = _dt.datetime.fromisoformat(moment)
        except ValueError as exc:
            raise ValueError(f"time stamp {moment!r} is not ISO 8601 "
                             "(expected e.g. '2026-05-09T07:35:25Z')") from exc
    if not isinstance(moment, _dt.datetime):
        raise TypeError(f"expected a datetime or an ISO 8601 string, got {type(moment).__name__}")
    if moment.tzinfo is None or moment.utcoffset() is None:
        raise ValueError(f"time stamp {moment.isoformat()} has no timezone; "
                         "pass a UTC time such as datetime.now(timezone.utc)")
    utc = moment.astimezone(_dt.UTC)
    return utc.replace(tzinfo=None).isoformat(timespec="microseconds") + "Z"


def parse_utc(text: str) -> _dt.datetime:
    """Parse a stored ISO 8601 UTC time stamp into an aware :class:`datetime.datetime`."""
    return _dt.datetime.fromisoformat(format_utc(text).replace("Z", "+00:00"))


def to_jsonable(value: Any, where: str = "parameters") -> Any:
    """Convert parameters to plain JSON values, or say exactly which one cannot be.

    Accepted: ``None``, ``bool``, ``int``, finite ``float``, ``str``; numpy scalars and
    arrays (to numbers / nested lists); :class:`pathlib.PurePath` (to str);
    :class:`datetime.datetime` (to ISO 8601); pydantic models (``model_dump(mode="json")``);
    dataclass instances; lists, tuples and sets; mappings with ``str`` keys.

    Parameters
    ----------
    value
        The value to convert.
    where
        The name of the value, used in the error message (nested keys are appended,
        e.g. ``parameters.solver.tol``).

    Returns
    -------
    Any
        A value :func:`json.dumps` writes without a custom encoder and with ``allow_nan=False``.

    Raises
    ------
    TypeError
        If a value has no JSON form (a function, an open file, a non-str key, ...).
    ValueError
        If a float is NaN or infinite (JSON has neither).
    """
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, str):
        return str(value)
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(_finite(value, where))
    if isinstance(value, np.generic):
        if isinstance(value, (np.bytes_, np.void, np.datetime64, np.timedelta64)):
            raise TypeError(f"{where} is numpy {value.dtype}; provenance parameters must be "
                            "JSON values (str, int, float, bool, None, lists, str-keyed dicts)")
        return to_jsonable(value.item(), where)
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biufU":
            raise TypeError(f"{where} is a numpy array of dtype {value.dtype}; only numeric, "
                            "bool and str arrays can be recorded as provenance parameters")
        return to_jsonable(value.tolist(), where)
    if isinstance(value, PurePath):
        return str(value)
    if isinstance(value, _dt.datetime):
        return format_utc(value) if value.tzinfo is not None else value.isoformat()
    if hasattr(value, "model_dump") and callable(value.model_dump):
        return to_jsonable(value.model_dump(mode="json"), where)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable(dataclasses.asdict(value), where)
    if isinstance(value, Mapping):
        out: dict[str, Any] = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise TypeError(f"{where} has the key {key!r} of type {type(key).__name__}; "
                                "JSON object keys must be str")
            out[key] = to_jsonable(item, f"{where}.{key}")
        return out
    if isinstance(value, (Sequence, set, frozenset)) and not isinstance(value, (bytes, bytearray)):
        items = sorted(value, key=repr) if isinstance(value, (set, frozenset)) else value
        return [to_jsonable(item, f"{where}[{i}]") for i, item in enumerate(items)]
    raise TypeError(f"{where} is a {type(value).__module__}.{type(value).__qualname__} "
                    f"({value!r:.60}); provenance parameters must be JSON values (str, int, "
                    "float, bool, None, lists, str-keyed dicts), numpy scalars/arrays or paths")


def _finite(value: float, where: str) -> float:
    if not math.isfinite(value):
        raise ValueError(f"{where} is {value}; JSON has no NaN or infinity, "
                         "record it as None or a string instead")
    return value


def make_record(
    command: str,
    parameters: Mapping[str, Any],
    started_utc: _dt.datetime | str,
    ended_utc: _dt.datetime | str,
    outputs: Sequence[str] = (),
    status: str = "ok",
) -> dict[str, Any]:
    """Build and validate one provenance record.

    Parameters
    ----------
    command
        The step's name; non-empty.
    parameters
        The step's parameters; converted by :func:`to_jsonable`.
    started_utc, ended_utc
        When the step started and ended (aware datetimes or ISO 8601 strings).
    outputs
        Session paths the step wrote.
    status
        One of :data:`STATUSES`.

    Returns
    -------
    dict
        The record, with the keys of :data:`RECORD_KEYS`.

    Raises
    ------
    TypeError, ValueError
        If a field is malformed (a programming error); the message names the field.
    """
    if not isinstance(command, str) or not command.strip():
        raise ValueError(f"provenance command must be a non-empty str, got {command!r}")
    if not isinstance(parameters, Mapping):
        raise TypeError(f"provenance parameters must be a dict, got {type(parameters).__name__}")
    if status not in STATUSES:
        raise ValueError(f"provenance status {status!r} is not one of {STATUSES}")
    if isinstance(outputs, str):
        raise TypeError("provenance outputs must be a list of session paths, not one str")
    start, end = format_utc(started_utc), format_utc(ended_utc)
    if parse_utc(end) < parse_utc(start):
        raise ValueError(f"provenance step {command!r} ends ({end}) before it starts ({start})")
    return {
        "command": command,
        "lab_version": __version__,
        "parameters": to_jsonable(dict(parameters)),
        "started_utc": start,
        "ended_utc": end,
        "outputs": [str(o) for o in outputs],
        "status": status,
    }


def encode_record(record: Mapping[str, Any]) -> str:
    """Serialise a record to the JSON text stored in the log (compact, UTF-8, no NaN)."""
    return json.dumps(record, ensure_ascii=False, allow_nan=False, separators=(",", ":"))


def append_record(file: h5py.File, record: Mapping[str, Any]) -> int:
    """Append one record to ``/provenance/log`` of an open, writable file.

    Parameters
    ----------
    file
        The session's HDF5 file, open for writing.
    record
        A record from :func:`make_record`.

    Returns
    -------
    int
        The record's index in the log (0 for the first).
    """
    text = encode_record(record)
    if LOG_PATH in file:
        ds = file[LOG_PATH]
    else:
        ds = file.create_dataset(LOG_PATH, shape=(0,), maxshape=(None,), chunks=(64,),
                                 dtype=h5py.string_dtype("utf-8"))
        ds.attrs["dims"] = np.array([RECORD], dtype=h5py.string_dtype("utf-8"))
        ds.attrs["units"] = "1"
    index = ds.shape[0]
    ds.resize((index + 1,))
    ds[index] = text
    log.debug("provenance record %d: %s", index, record.get("command"))
    return index


def read_records(file: h5py.File) -> list[dict[str, Any]]:
    """Return every record of ``/provenance/log`` in order; an empty list when there is none.

    Raises
    ------
    ValueError
        If an element is not a JSON object (the caller adds the file name).
    """
    if LOG_PATH not in file:
        return []
    texts = file[LOG_PATH].asstr()[()]
    records: list[dict[str, Any]] = []
    for i, text in enumerate(texts):
        try:
            record = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{LOG_PATH}[{i}] is not JSON: {exc}") from exc
        if not isinstance(record, dict):
            raise ValueError(f"{LOG_PATH}[{i}] is a JSON {type(record).__name__}, "
                             "expected an object")
        records.append(record)
    return records


@dataclasses.dataclass
class Step:
    """A step being recorded by :meth:`lab.session.Session.step`.

    Attributes
    ----------
    command : str
        The step's name.
    parameters : dict
        Its parameters; may be extended inside the block (checked again at the end).
    started_utc : str
        When the block was entered (ISO 8601 UTC).
    outputs : list of str
        Session paths the step wrote; add with :meth:`add_output`.
    """

    command: str
    parameters: dict[str, Any]
    started_utc: str
    outputs: list[str] = dataclasses.field(default_factory=list)

    def add_output(self, path: str) -> str:
        """Note a session path the step wrote; returns ``path`` for chaining."""
        self.outputs.append(str(path))
        return path
