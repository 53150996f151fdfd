"""The session file: one HDF5 file per recording, the contract between all stages.

The layout is documented in the design overview ("Session file (HDF5)"). This module
is the only code that opens session files for writing; it enforces the rules:

* root attributes ``schema = "lab-session"``, ``schema_version`` (semver; an unknown
  major is refused), ``session_id``, ``created_utc``, ``lab_version`` and
  ``modified_utc`` (updated whenever written data reach the disk);
* every dataset carries ``dims`` (axis names from :mod:`lab.axes`) and ``units``;
* raw ``/acquisition`` data are never rewritten; recordings append to
  :class:`Stream` datasets, which reach the disk at least once a second;
* derived results are runs, ``/<kind>/<name>``, written atomically through
  :meth:`Session.new_run` (a hidden temporary group renamed on success, see
  :mod:`lab.session_runs`), and replacing one needs ``overwrite=True``;
* ``/provenance/log`` holds one JSON record per completed step (:mod:`lab.provenance`).

Examples
--------
>>> with Session.create("s.h5", rig_toml=text) as s:                     # doctest: +SKIP
...     with s.step("label", {"source": "manual"}) as step:
...         with s.new_run("labels", "manual") as run:
...             step.add_output(run.write_array("uv", uv, dims=("frame", "camera",
...                                             "marker", "xy"), units="px"))
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import time
import tomllib
import uuid
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from lab import __version__
from lab.axes import check_dims, check_units
from lab.errors import (
    MissingDataError,
    RigFileError,
    RunExistsError,
    SessionError,
)
from lab.provenance import (
    Step,
    append_record,
    make_record,
    parse_utc,
    read_records,
    to_jsonable,
    utc_now,
)
from lab.session_io import (
    COMPRESSIONS,
    DATASET_ATTRS,
    STR_DTYPE,
    LabeledArray,
    NodeInfo,
    abs_path,
    check_session_file,
    convert_attrs,
    decode_str,
    describe_node,
    h5_open,
    missing_error,
    parse_schema_version,
    read_attrs,
    read_labeled,
    read_rows,
    set_labels,
    write_dataset,
)
from lab.session_runs import (
    ANALYSIS_KIND,
    RUN_ATTRS,
    RUN_KINDS,
    TMP_PREFIX,
    Run,
    RunArray,
    check_run_kind,
    check_run_name,
    remove_stale_runs,
)

__all__ = [
    "ANALYSIS_KIND", "FLUSH_INTERVAL_S", "ROOT_ATTRS", "RUN_ATTRS", "RUN_KINDS", "SCHEMA",
    "SCHEMA_VERSION", "LabeledArray", "NodeInfo", "Run", "RunArray", "Session", "Step", "Stream",
    "check_run_kind", "check_run_name", "parse_schema_version",
]

log = logging.getLogger(__name__)

#: Value of the root attribute ``schema``.
SCHEMA = "lab-session"
#: The schema version this kinelab writes (semver); it reads every ``1.x``.
SCHEMA_VERSION = "1.0.0"
#: Streams flush the file when this many seconds passed since the last flush.
FLUSH_INTERVAL_S = 1.0
#: Root attributes written by kinelab only.
ROOT_ATTRS: tuple[str, ...] = (
    "schema", "schema_version", "session_id", "created_utc", "lab_version", "modified_utc",
)

_KEY = object()  # guards Session() against direct construction


def _monotonic() -> float:
    return time.monotonic()


class Session:
    """An open session file. Create one with :meth:`create` or :meth:`open` only.

    Use it as a context manager, or call :meth:`close`. Paths are absolute HDF5
    paths such as ``"/acquisition/cameras/cam0/timestamp_ns"``.
    """

    def __init__(self, file: h5py.File, path: Path, mode: str, *, _key: object = None) -> None:
        if _key is not _KEY:
            raise TypeError("use Session.create(path) or Session.open(path), not Session()")
        self._file: h5py.File | None = file
        self._path = path
        self._mode = mode
        self._dirty = False
        self._last_flush = _monotonic()
        self._open_runs: list[Run] = []

    # ------------------------------------------------------------------ lifecycle

    @classmethod
    def create(cls, path: str | os.PathLike[str], *, rig_toml: str | None = None,
               overwrite: bool = False) -> Session:
        """Create a new, empty session file and return it open for writing (``"r+"``).

        Parameters
        ----------
        path
            The session file to create (``.h5``).
        rig_toml
            The rig file's text, stored verbatim under ``/rig/rig_toml`` with its SHA-256.
        overwrite
            Replace an existing file. The new file is written next to it and moved
            over it with :func:`os.replace`, so the old one survives a failure.

        Raises
        ------
        SessionError
            If the file exists and ``overwrite`` is false, or it cannot be written.
        RigFileError
            If ``rig_toml`` is not TOML text.
        """
        path = Path(path)
        if path.is_dir():
            raise SessionError(f"cannot create session '{path}': it is a directory")
        if path.exists() and not overwrite:
            raise SessionError(f"session file '{path}' already exists; pass overwrite=True "
                               "(--overwrite) to replace it")
        if not path.parent.is_dir():
            raise SessionError(f"cannot create session '{path}': directory '{path.parent}' "
                               "does not exist")
        if rig_toml is not None:
            _check_rig_toml(rig_toml, path)
        tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:12]}")
        session_id = uuid.uuid4().hex
        try:
            try:
                file = h5py.File(tmp, "w")
            except OSError as exc:
                raise SessionError(f"cannot create session '{path}': {exc}") from exc
            with file:
                now = utc_now()
                file.attrs.update({"schema": SCHEMA, "schema_version": SCHEMA_VERSION,
                                   "session_id": session_id, "created_utc": now,
                                   "lab_version": __version__, "modified_utc": now})
                if rig_toml is not None:
                    rig = file.create_group("rig")
                    ds = rig.create_dataset("rig_toml", data=rig_toml, dtype=STR_DTYPE)
                    set_labels(ds, (), "1")
                    rig.attrs["sha256"] = hashlib.sha256(rig_toml.encode("utf-8")).hexdigest()
            if path.exists() and not overwrite:
                raise SessionError(f"session file '{path}' appeared while it was being created")
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        log.debug("created session %s (id %s)", path, session_id)
        return cls.open(path, "r+")

    @classmethod
    def open(cls, path: str | os.PathLike[str], mode: str = "r") -> Session:
        """Open an existing session, after checking it is one this kinelab can read.

        The file is first inspected read-only, so a refused file is never modified.

        Parameters
        ----------
        path
            The session file.
        mode
            ``"r"`` (read only) or ``"r+"`` (read and write). Opening ``"r+"`` removes
            incomplete runs left by an interrupted step (logged as a warning).

        Raises
        ------
        SessionError
            If the file does not exist or is locked by another process.
        NotASessionError
            If it is not HDF5, or HDF5 without the session's root attributes.
        SchemaVersionError
            If its schema major version is not the one this kinelab reads.
        """
        if mode not in ("r", "r+"):
            raise ValueError(f"mode must be 'r' or 'r+', got {mode!r}")
        path = Path(path)
        check_session_file(path, schema=SCHEMA, schema_version=SCHEMA_VERSION)
        session = cls(h5_open(path, mode), path, mode, _key=_KEY)
        if mode == "r+":
            try:
                session._remove_stale_runs()
            except BaseException:
                session.close()
                raise
        return session

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._file is None else self._mode
        return f"Session('{self._path}', {state})"

    def close(self) -> None:
        """Abort runs still open, flush and close the file; closing twice is harmless."""
        if self._file is None:
            return
        try:
            for run in list(self._open_runs):
                log.warning("run %s/%s was neither committed nor aborted; discarding it",
                            run.kind, run.name)
                run.abort()
            self.flush()
        finally:
            self._file.close()
            self._file = None

    def flush(self) -> None:
        """Write ``modified_utc`` if anything changed and flush the file to disk."""
        file = self._h5()
        if self._mode == "r+":
            if self._dirty:
                file.attrs["modified_utc"] = utc_now()
                self._dirty = False
            file.flush()
        self._last_flush = _monotonic()

    # ------------------------------------------------------------------ properties

    @property
    def path(self) -> Path:
        """The session file."""
        return self._path

    @property
    def mode(self) -> str:
        """``"r"`` or ``"r+"``."""
        return self._mode

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._file is None

    @property
    def session_id(self) -> str:
        """The unique id written at creation."""
        return str(self.read_attrs("/")["session_id"])

    @property
    def schema_version(self) -> str:
        """The schema version the file was written with."""
        return str(self.read_attrs("/")["schema_version"])

    @property
    def rig_toml(self) -> str | None:
        """The rig file's text stored at creation, or None; checked against its SHA-256.

        Raises
        ------
        SessionError
            If the text no longer matches ``/rig`` attribute ``sha256``.
        """
        file = self._h5()
        if "rig/rig_toml" not in file:
            return None
        text = file["rig/rig_toml"].asstr()[()]
        expected = decode_str(file["rig"].attrs.get("sha256", ""))
        actual = hashlib.sha256(text.encode("utf-8")).hexdigest()
        if expected != actual:
            raise SessionError(f"'/rig/rig_toml' in '{self._path}' does not match /rig attribute "
                               f"'sha256' (expected {expected!r}, text hashes to {actual!r})")
        return str(text)

    # ------------------------------------------------------------------ reading

    def has(self, path: str) -> bool:
        """Whether a group or dataset exists at ``path``."""
        return abs_path(path) in self._h5()

    def children(self, path: str = "/", *, include_hidden: bool = False) -> list[str]:
        """Names of the members of the group at ``path``, sorted; hidden (``.``) ones skipped.

        Raises
        ------
        MissingDataError
            If there is no group at ``path``.
        """
        group = self._get(path)
        if not isinstance(group, h5py.Group):
            raise MissingDataError(f"'{abs_path(path)}' in '{self._path}' is a dataset, "
                                   "not a group")
        return sorted(n for n in group if include_hidden or not n.startswith("."))

    def describe(self, path: str) -> NodeInfo:
        """Shape, dtype, dims, units and attributes at ``path`` without reading the data."""
        return describe_node(self._get(path))

    def read_array(self, path: str) -> LabeledArray:
        """Read a dataset with its dims, units and attributes.

        Parameters
        ----------
        path
            Absolute path of the dataset, e.g. ``"/labels/manual/uv"``.

        Returns
        -------
        LabeledArray
            ``data`` has the dataset's shape; strings come back as a ``str`` array.

        Raises
        ------
        MissingDataError
            If nothing is stored there (the message lists what the nearest existing
            group holds) or it is a group.
        SessionError
            If the dataset lacks ``dims``/``units`` or they disagree with its shape.
        """
        return read_labeled(self._get(path), self._path)

    def read_rows(self, path: str, start: int, stop: int, step: int = 1) -> np.ndarray:
        """Rows ``start, start + step, ... < stop`` of a numeric dataset's first axis, the rest unread.

        Parameters
        ----------
        path
            Absolute path of the dataset.
        start, stop, step
            A slice of the first axis (clipped to its length like a slice; ``step >= 1``).

        Returns
        -------
        numpy.ndarray
            ``(k, *shape[1:])`` in the dataset's dtype; ``dims``/``units`` are not checked here.

        Raises
        ------
        MissingDataError
            If nothing is stored there or it is a group.
        InputDataError
            If the dataset holds strings or has no axes.
        DependencyError
            If the dataset is compressed with a filter this installation cannot decode.
        """
        return read_rows(self._get(path), self._path, start, stop, step)

    def read_attrs(self, path: str = "/") -> dict[str, Any]:
        """All attributes of the group or dataset at ``path`` as Python values.

        Strings come back as ``str``, string arrays as ``list[str]``, numeric scalars as
        ``int``/``float``/``bool`` and numeric arrays as numpy arrays.
        """
        return read_attrs(self._get(path))

    # ------------------------------------------------------------------ writing

    def write_array(self, path: str, data: Any, *, dims: Sequence[str], units: str,
                    attrs: Mapping[str, Any] | None = None, compression: str | None = "gzip",
                    overwrite: bool = False) -> str:
        """Write a dataset outside the derived runs (e.g. ``/sync/trigger_ns``).

        Parameters
        ----------
        path
            Absolute path; parent groups are created. Derived runs (``/labels``, ...)
            are written with :meth:`new_run`, the provenance with :meth:`log_step`.
        data
            Array-like of numbers, bools or str (stored as variable-length UTF-8).
        dims
            One axis name per axis of ``data`` (:data:`lab.axes.AXES`).
        units
            Units of the elements (:data:`lab.axes.UNITS`).
        attrs
            Further attributes (str, numbers, bools, lists of them, paths).
        compression
            ``"gzip"``, ``"lzf"`` or None; not applied to scalars, empty or string arrays.
        overwrite
            Replace an existing dataset (never allowed under ``/acquisition``).

        Returns
        -------
        str
            The dataset's absolute path.

        Raises
        ------
        SessionError
            If the session is read-only, the path belongs to a run, or the dataset
            exists (always under ``/acquisition``, else unless ``overwrite``).
        ValueError
            If ``dims`` does not fit ``data`` or a name/unit is unknown.
        """
        path = abs_path(path)
        self._check_free_area(path, "write")
        file = self._h5()
        if path in file:
            self._check_replace(path, overwrite)
            del file[path]
        write_dataset(file, path, data, dims, units, attrs, compression)
        self._touch()
        return path

    def write_attrs(self, path: str, attrs: Mapping[str, Any]) -> None:
        """Set attributes on a group (created if missing) or dataset outside the runs.

        Raises
        ------
        SessionError
            If read-only, inside a run, or the names are kinelab's own root attributes.
        ValueError
            If the attributes include ``dims``/``units`` of a dataset (set by write_array).
        """
        path = abs_path(path)
        self._check_free_area(path, "set attributes on")
        file = self._h5()
        reserved: Sequence[str] = ROOT_ATTRS if path == "/" else ()
        if path in file and isinstance(file[path], h5py.Dataset):
            reserved = DATASET_ATTRS
        converted = convert_attrs(attrs, f"'{path}' in '{self._path}'", reserved)
        target = file[path] if path in file else file.require_group(path)
        target.attrs.update(converted)
        self._touch()

    def create_stream(self, path: str, *, dtype: Any, row_shape: Sequence[int] = (),
                      dims: Sequence[str], units: str, chunk_rows: int | None = None,
                      attrs: Mapping[str, Any] | None = None,
                      compression: str | None = None) -> Stream:
        """Create an empty, growable dataset for recording and return its :class:`Stream`.

        Parameters
        ----------
        path
            Absolute path, e.g. ``"/acquisition/imu/tibia_L/gyro"``; must not exist.
        dtype
            Numeric or bool numpy dtype of the elements.
        row_shape
            Shape of one row; the dataset's shape is ``(n_rows, *row_shape)``.
        dims
            Axis names for ``1 + len(row_shape)`` axes, the row axis first.
        units
            Units of the elements.
        chunk_rows
            Rows per HDF5 chunk; by default about 64 KiB per chunk.
        attrs
            Further attributes.
        compression
            ``"gzip"``, ``"lzf"`` or None (the default: recording favours speed).

        Raises
        ------
        SessionError
            If read-only, the path exists or belongs to a run.
        """
        path = abs_path(path)
        self._check_free_area(path, "create a stream at")
        row_shape = tuple(int(n) for n in row_shape)
        dims = check_dims(dims, 1 + len(row_shape))
        check_units(units)
        dt = np.dtype(dtype)
        if dt.kind not in "biufc":
            raise TypeError(f"stream {path!r}: dtype {dt} is not numeric or bool")
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        converted = convert_attrs(attrs or {}, f"'{path}' in '{self._path}'", DATASET_ATTRS)
        file = self._h5()
        if path in file:
            self._check_replace(path, overwrite=False)
        row_bytes = max(1, dt.itemsize * int(np.prod(row_shape, dtype=np.int64)))
        chunk_rows = chunk_rows or max(1, (64 * 1024) // row_bytes)
        if chunk_rows < 1:
            raise ValueError(f"chunk_rows must be positive, got {chunk_rows}")
        ds = file.create_dataset(path, shape=(0, *row_shape), maxshape=(None, *row_shape),
                                 dtype=dt, chunks=(chunk_rows, *row_shape),
                                 compression=compression)
        set_labels(ds, dims, units)
        ds.attrs.update(converted)
        self._touch()
        return Stream(self, ds)

    # ------------------------------------------------------------------ runs

    def new_run(self, kind: str, name: str, *, overwrite: bool = False) -> Run:
        """Start writing a derived run ``/<kind>/<name>``; use the result as a context manager.

        Everything written through the :class:`Run` goes to a hidden temporary group,
        renamed to ``/<kind>/<name>`` when the ``with`` block ends normally. When it
        raises, the temporary group (and any group created for it) is deleted and the
        session is left as it was.

        Parameters
        ----------
        kind
            One of :data:`RUN_KINDS` or ``"analysis/<name>"``.
        name
            The run's name (see :func:`check_run_name`).
        overwrite
            Replace an existing run of that name, at commit time only.

        Raises
        ------
        RunExistsError
            If the run exists and ``overwrite`` is false (checked before any work).
        SessionError
            If the session is read-only or the name is invalid.
        """
        self._check_writable(f"a {kind} run")
        kind = check_run_kind(kind)
        name = check_run_name(name, kind=kind, file=self._path)
        file = self._h5()
        final = f"/{kind}/{name}"
        if final in file and not overwrite:
            raise RunExistsError(f"session '{self._path}' already has the {kind} run {name!r} "
                                 f"({final}); choose another name or pass overwrite=True "
                                 "(--overwrite) to replace it")
        if final in file and not isinstance(file[final], h5py.Group):
            raise SessionError(f"'{final}' in '{self._path}' is a dataset, not a run group")
        created = []
        parts = kind.split("/")
        for i in range(1, len(parts) + 1):
            group = "/" + "/".join(parts[:i])
            if group not in file:
                created.append(group)
        tmp = f"/{kind}/{TMP_PREFIX}{name}-{uuid.uuid4().hex[:8]}"
        file.require_group(tmp)
        run = Run(self, kind, name, tmp, created, overwrite)
        self._open_runs.append(run)
        return run

    def runs(self, kind: str) -> list[str]:
        """Names of the committed runs of ``kind``, sorted (incomplete runs never appear)."""
        kind = check_run_kind(kind)
        file = self._h5()
        if kind not in file:
            return []
        group = file[kind]
        return sorted(n for n in group if not n.startswith(".")
                      and group.get(n, getclass=True) is h5py.Group)

    def latest_run(self, kind: str) -> str:
        """The name of the most recently committed run of ``kind`` (by ``created_utc``).

        Raises
        ------
        MissingDataError
            If the session has no run of that kind.
        """
        names = self.runs(kind)
        if not names:
            raise MissingDataError(f"session '{self._path}' has no {kind} run (no group under "
                                   f"'/{kind}'); run the step that produces it first")
        file = self._h5()

        def key(name: str) -> tuple[str, str]:
            stamp = decode_str(file[kind][name].attrs.get("created_utc", ""))
            try:
                stamp = parse_utc(stamp).isoformat()
            except (ValueError, TypeError):
                stamp = ""
            return stamp, name

        return max(names, key=key)

    def run_path(self, kind: str, name: str | None = None) -> str:
        """The path ``/<kind>/<name>`` of a committed run; the latest one when ``name`` is None.

        Raises
        ------
        MissingDataError
            If there is no such run; the message lists the runs of that kind.
        """
        if name is None:
            name = self.latest_run(kind)
        elif name not in self.runs(kind):
            raise MissingDataError(f"session '{self._path}' has no {kind} run '{name}'; its {kind} "
                                   f"runs are: {', '.join(self.runs(kind)) or 'none'}")
        return f"/{check_run_kind(kind)}/{name}"

    # ------------------------------------------------------------------ provenance

    def log_step(self, command: str, parameters: Mapping[str, Any], started_utc: Any,
                 ended_utc: Any, outputs: Sequence[str] = (), status: str = "ok") -> dict[str, Any]:
        """Append one record to ``/provenance/log`` and flush.

        Parameters
        ----------
        command
            The step's name, e.g. ``"simulate"``.
        parameters
            JSON-serialisable parameters (numpy scalars/arrays and paths are converted).
        started_utc, ended_utc
            Aware datetimes or ISO 8601 strings.
        outputs
            Session paths the step wrote.
        status
            ``"ok"``, ``"failed"`` or ``"interrupted"``.

        Returns
        -------
        dict
            The record as stored.

        Raises
        ------
        SessionError
            If the session is read-only.
        TypeError, ValueError
            If a parameter cannot be stored as JSON (the message names it).
        """
        self._check_writable("a provenance record")
        record = make_record(command, parameters, started_utc, ended_utc, outputs, status)
        append_record(self._h5(), record)
        self._touch()
        self.flush()
        return record

    @contextlib.contextmanager
    def step(self, command: str, parameters: Mapping[str, Any] | None = None) -> Iterator[Step]:
        """Record a step around a block: its record is appended only if the block succeeds.

        The parameters are checked on entry, so a bad one fails before any work.
        Add outputs with ``step.add_output(path)`` inside the block.
        """
        self._check_writable("a provenance record")
        params = dict(parameters or {})
        to_jsonable(params)
        current = Step(command=command, parameters=params, started_utc=utc_now())
        yield current
        self.log_step(command, current.parameters, current.started_utc, utc_now(),
                      current.outputs, "ok")

    def provenance(self) -> list[dict[str, Any]]:
        """Every provenance record, oldest first.

        Raises
        ------
        SessionError
            If a record is not a JSON object.
        """
        try:
            return read_records(self._h5())
        except ValueError as exc:
            raise SessionError(f"provenance log of '{self._path}' is damaged: {exc}") from exc

    # ------------------------------------------------------------------ internals

    def _h5(self) -> h5py.File:
        if self._file is None:
            raise SessionError(f"session '{self._path}' is closed")
        return self._file

    def _touch(self) -> None:
        self._dirty = True

    def _maybe_flush(self) -> None:
        if _monotonic() - self._last_flush >= FLUSH_INTERVAL_S:
            self.flush()

    def _check_writable(self, what: str) -> None:
        self._h5()
        if self._mode != "r+":
            raise SessionError(f"session '{self._path}' is open read-only; cannot write {what}; "
                               "open it with mode='r+'")

    def _check_free_area(self, path: str, verb: str) -> None:
        """Refuse direct writes where only runs, the provenance log or create() may write."""
        self._check_writable(f"'{path}'")
        top = path.strip("/").split("/")[0]
        if top in RUN_KINDS or top == ANALYSIS_KIND:
            raise SessionError(f"cannot {verb} '{path}' in '{self._path}' directly: it belongs "
                               "to a derived run; write it inside `with session.new_run(kind, "
                               "name) as run:`")
        if top == "provenance":
            raise SessionError(f"cannot {verb} '{path}' in '{self._path}': the provenance log "
                               "is written by session.log_step() / session.step() only")
        if top == "rig":
            raise SessionError(f"cannot {verb} '{path}' in '{self._path}': the rig is stored "
                               "once, by Session.create(path, rig_toml=...)")

    def _check_replace(self, path: str, overwrite: bool) -> None:
        file = self._h5()
        if isinstance(file[path], h5py.Group):
            raise SessionError(f"'{path}' in '{self._path}' is a group; cannot write a "
                               "dataset there")
        if path == "/acquisition" or path.startswith("/acquisition/"):
            raise SessionError(f"'{path}' in '{self._path}' already exists and raw acquisition "
                               "data are never rewritten (record into a new session instead)")
        if not overwrite:
            raise SessionError(f"'{path}' in '{self._path}' already exists; pass overwrite=True "
                               "to replace it")

    def _get(self, path: str) -> h5py.Group | h5py.Dataset:
        path = abs_path(path)
        file = self._h5()
        if path not in file:
            raise missing_error(file, path, self._path)
        return file[path]

    def _forget_run(self, run: Run) -> None:
        if run in self._open_runs:
            self._open_runs.remove(run)

    def _remove_stale_runs(self) -> None:
        """Delete temporary run groups left by a crash (see :func:`remove_stale_runs`)."""
        removed, restored = remove_stale_runs(self._h5())
        if removed:
            log.warning("%s: removed %d incomplete run(s) left by an interrupted step: %s",
                        self._path, len(removed), ", ".join(removed))
        if restored:
            log.warning("%s: restored run(s) whose replacement was interrupted: %s",
                        self._path, ", ".join(restored))
        if removed or restored:
            self._touch()
            self.flush()


class Stream:
    """A growable dataset being recorded; get one from :meth:`Session.create_stream`.

    Appends go to the file at once; the file is flushed when :data:`FLUSH_INTERVAL_S`
    passed since the last flush, on :meth:`flush` and when the session closes, so a
    crash loses at most the last second.
    """

    def __init__(self, session: Session, dataset: h5py.Dataset) -> None:
        self._session = session
        self._ds = dataset
        self.path: str = dataset.name
        self.dtype: np.dtype = dataset.dtype
        self.row_shape: tuple[int, ...] = tuple(dataset.shape[1:])
        self.dims: tuple[str, ...] = tuple(read_attrs(dataset)["dims"])
        self.units: str = str(dataset.attrs["units"])

    def __len__(self) -> int:
        self._session._h5()
        return int(self._ds.shape[0])

    def __repr__(self) -> str:
        return f"Stream({self.path!r}, {self.dtype}, row_shape={self.row_shape})"

    def append(self, rows: Any) -> int:
        """Append rows, shape ``(n, *row_shape)``, or one row of shape ``row_shape``.

        Returns
        -------
        int
            The number of rows after appending.

        Raises
        ------
        ValueError
            If the rows have the wrong shape.
        TypeError
            If their dtype cannot be cast to the stream's without changing kind
            (e.g. floats into an integer stream).
        SessionError
            If the session is closed.
        """
        self._session._check_writable(f"stream '{self.path}'")
        rows = np.asarray(rows)
        if rows.ndim == len(self.row_shape):
            rows = rows[np.newaxis]
        where = f"stream '{self.path}' in '{self._session.path}'"
        if tuple(rows.shape[1:]) != self.row_shape:
            raise ValueError(f"{where} takes rows of shape {self.row_shape} (dims {self.dims}); "
                             f"got an array of shape {rows.shape}")
        if not np.can_cast(rows.dtype, self.dtype, casting="same_kind"):
            raise TypeError(f"{where} holds {self.dtype}; cannot append {rows.dtype} rows")
        start = int(self._ds.shape[0])
        if rows.shape[0]:
            self._ds.resize(start + rows.shape[0], axis=0)
            self._ds[start:] = rows.astype(self.dtype, copy=False)
            self._session._touch()
        self._session._maybe_flush()
        return start + rows.shape[0]

    def flush(self) -> None:
        """Flush the session file now."""
        self._session.flush()


# ---------------------------------------------------------------------- helpers


def _check_rig_toml(text: str, path: Path) -> None:
    if not isinstance(text, str):
        raise TypeError(f"rig_toml is the rig file's text (str), got {type(text).__name__}; "
                        "read the file first, e.g. Path(rig).read_text()")
    try:
        tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigFileError(f"the rig text given for session '{path}' is not TOML ({exc}); "
                           "rig_toml must be the file's content, not its path") from exc
