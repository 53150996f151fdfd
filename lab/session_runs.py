"""Derived runs of a session: the kinds, run names, and the atomic :class:`Run` writer.

A run is a group ``/<kind>/<name>``. It is written into a hidden temporary group
``/<kind>/.tmp-<name>-<hex>`` and renamed when complete, so an interrupted step
leaves no half result; :func:`remove_stale_runs` clears what a crash left behind.
Import these names from :mod:`lab.session`; runs are made by
:meth:`lab.session.Session.new_run`.
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Mapping, Sequence
from pathlib import PurePath
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from lab import __version__
from lab.errors import MissingDataError, RunExistsError, SessionError
from lab.provenance import utc_now
from lab.session_io import (
    DATASET_ATTRS,
    LabeledArray,
    abs_path,
    convert_attrs,
    create_empty_dataset,
    read_labeled,
    write_dataset,
)

if TYPE_CHECKING:
    from lab.session import Session

log = logging.getLogger(__name__)

#: Kinds of derived runs, each a top-level group holding one subgroup per run.
#: ``ground_truth`` holds the simulator's truth; ``board_detection`` the ChArUco corners of
#: calibration recordings. Analyses are ``"analysis/<name>"``.
RUN_KINDS: frozenset[str] = frozenset(
    {"calibration", "board_detection", "labels", "detection", "skeleton", "reconstruction", "ground_truth"}
)
#: Prefix of the analysis kinds, ``"analysis/<name>"``.
ANALYSIS_KIND = "analysis"
#: Attributes every committed run carries, set at commit.
RUN_ATTRS: tuple[str, ...] = ("created_utc", "lab_version", "kind")

TMP_PREFIX = ".tmp-"  # a run being written; removed when found after a crash
OLD_PREFIX = ".old-"  # a run being replaced, parked during the commit


def check_run_kind(kind: str) -> str:
    """Validate a run kind: one of :data:`RUN_KINDS` or ``"analysis/<name>"``.

    Raises
    ------
    ValueError
        If the kind is unknown (kinds come from code, not from users).
    """
    if isinstance(kind, str) and kind in RUN_KINDS:
        return kind
    if isinstance(kind, str) and kind.startswith(ANALYSIS_KIND + "/"):
        name = kind[len(ANALYSIS_KIND) + 1:]
        if name and "/" not in name and not name.startswith(".") and name == name.strip():
            return kind
    raise ValueError(f"unknown run kind {kind!r}; expected one of {sorted(RUN_KINDS)} "
                     f"or '{ANALYSIS_KIND}/<name>'")


def check_run_name(name: str, *, kind: str = "", file: str | PurePath = "") -> str:
    """Validate a run name: non-empty, no ``/``, not starting with ``.``, no surrounding spaces.

    Raises
    ------
    SessionError
        If the name is invalid (run names are often typed by users).
    """
    if (not isinstance(name, str) or not name or name != name.strip() or "/" in name
            or name.startswith(".")):
        where = f" for the {kind} run" if kind else ""
        in_file = f" in '{file}'" if file else ""
        raise SessionError(f"invalid run name {name!r}{where}{in_file}: a run name must be "
                           "non-empty, contain no '/', not start with '.', and have no "
                           "leading or trailing spaces")
    return name


def kind_groups(file: h5py.File) -> list[str]:
    """The run-kind groups present in a file, e.g. ``["labels", "analysis/gait"]``."""
    found = [k for k in sorted(RUN_KINDS) if isinstance(file.get(k), h5py.Group)]
    analysis = file.get(ANALYSIS_KIND)
    if isinstance(analysis, h5py.Group):
        found += [f"{ANALYSIS_KIND}/{n}" for n in sorted(analysis)
                  if isinstance(analysis.get(n), h5py.Group) and not n.startswith(".")]
    return found


def remove_stale_runs(file: h5py.File) -> tuple[list[str], list[str]]:
    """Delete temporary run groups left by a crash; put back a run parked mid-replacement.

    Parameters
    ----------
    file
        The session file, open for writing.

    Returns
    -------
    removed, restored : list of str
        Paths of the groups deleted and of the runs restored.
    """
    removed: list[str] = []
    restored: list[str] = []
    for kind in kind_groups(file):
        group = file[kind]
        for name in [n for n in group if n.startswith(TMP_PREFIX)]:
            del group[name]
            removed.append(f"/{kind}/{name}")
        for name in [n for n in group if n.startswith(OLD_PREFIX)]:
            original = name[len(OLD_PREFIX):-9]  # strip "-<8 hex digits>"
            if original and original not in group:
                group.move(name, original)
                restored.append(f"/{kind}/{original}")
            else:
                del group[name]
                removed.append(f"/{kind}/{name}")
    return removed, restored


class Run:
    """A derived run being written; made by :meth:`lab.session.Session.new_run`.

    Use it as a context manager: a normal exit commits, an exception aborts.
    Paths given to its methods are relative to the run, e.g. ``"uv"`` or ``"cam0/K"``.

    Attributes
    ----------
    kind, name : str
        The run's kind and name.
    path : str
        ``/<kind>/<name>``, where the run is once committed.
    state : str
        ``"open"``, ``"committed"`` or ``"aborted"``.
    """

    def __init__(self, session: Session, kind: str, name: str, tmp: str, created: list[str],
                 overwrite: bool) -> None:
        self._session = session
        self.kind = kind
        self.name = name
        self.path = f"/{kind}/{name}"
        self._tmp = tmp
        self._created = created
        self._overwrite = overwrite
        self.state = "open"

    def __repr__(self) -> str:
        return f"Run({self.path!r}, {self.state})"

    def __enter__(self) -> Run:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *_: object) -> None:
        if self.state != "open":
            return
        if exc_type is None:
            try:
                self.commit()
            except BaseException:
                self.abort()
                raise
        else:
            self.abort()
            log.info("run %s discarded after %s", self.path, exc_type.__name__)

    def write_array(self, path: str, data: Any, *, dims: Sequence[str], units: str,
                    attrs: Mapping[str, Any] | None = None,
                    compression: str | None = "gzip") -> str:
        """Write a dataset into the run; arguments as :meth:`lab.session.Session.write_array`.

        Returns
        -------
        str
            The dataset's path once the run is committed (e.g. ``"/labels/manual/uv"``).

        Raises
        ------
        SessionError
            If the run is no longer open or the dataset was already written.
        ValueError
            If ``dims`` does not fit the data or a name/unit is unknown.
        """
        file, target, rel = self._new_dataset(path)
        write_dataset(file, target, data, dims, units, attrs, compression)
        return f"{self.path}/{rel}"

    def create_array(self, path: str, shape: Sequence[int], *, dtype: Any = "float64", dims: Sequence[str],
                     units: str, attrs: Mapping[str, Any] | None = None, compression: str | None = "gzip",
                     chunk_rows: int | None = None) -> RunArray:
        """Preallocate a dataset in the run, to be filled block by block along its first axis.

        The dataset starts as NaN (0 for integers and bools); write rows with
        :meth:`RunArray.write`. Like everything in the run it appears only at commit.

        Parameters
        ----------
        path
            Relative path in the run, e.g. ``"joints"``.
        shape
            The full shape, e.g. ``(n_frames, n_joints, 3)``.
        dtype, dims, units, attrs, compression
            As :meth:`write_array` (numeric or bool dtypes only).
        chunk_rows
            Rows of the first axis per HDF5 chunk (about 256 KiB per chunk by default).

        Raises
        ------
        SessionError
            If the run is no longer open or the dataset was already written.
        """
        file, target, rel = self._new_dataset(path)
        ds = create_empty_dataset(file, target, shape, dtype, dims, units, attrs, compression, chunk_rows)
        return RunArray(self, ds, f"{self.path}/{rel}")

    def write_attrs(self, path: str, attrs: Mapping[str, Any]) -> None:
        """Set attributes on the run (``path=""``), a group in it (created) or a dataset.

        Raises
        ------
        ValueError
            For the run's own attributes (:data:`RUN_ATTRS`) or a dataset's dims/units.
        """
        rel = self._rel(path, allow_root=True)
        file = self._file()
        target = f"{self._tmp}/{rel}" if rel else self._tmp
        where = f"'{self.path}/{rel}' in '{self._session.path}'"
        if not rel:
            reserved: Sequence[str] = RUN_ATTRS
        elif target in file and isinstance(file[target], h5py.Dataset):
            reserved = DATASET_ATTRS
        else:
            reserved = ()
        converted = convert_attrs(attrs, where, reserved)
        obj = file[target] if target in file else file.require_group(target)
        obj.attrs.update(converted)

    def read_array(self, path: str) -> LabeledArray:
        """Read back a dataset written into this run before it is committed."""
        rel = self._rel(path, allow_root=False)
        file = self._file()
        target = f"{self._tmp}/{rel}"
        if target not in file:
            raise MissingDataError(f"run '{self.path}' of '{self._session.path}' has no "
                                   f"{rel!r} yet")
        return read_labeled(file[target], self._session.path)

    def commit(self) -> None:
        """Rename the temporary group to ``/<kind>/<name>`` (replacing an old run) and flush.

        Raises
        ------
        RunExistsError
            If a run of that name was committed meanwhile and ``overwrite`` is false.
        """
        file = self._file()
        parent = file[self.kind]
        if self.name in parent and not self._overwrite:
            raise RunExistsError(f"session '{self._session.path}' already has the {self.kind} "
                                 f"run {self.name!r} ({self.path}); it was written while this "
                                 "run was open; pass overwrite=True to replace it")
        tmp = file[self._tmp]
        tmp.attrs.update({"created_utc": utc_now(), "lab_version": __version__,
                          "kind": self.kind})
        parked = None
        if self.name in parent:
            parked = f"/{self.kind}/{OLD_PREFIX}{self.name}-{uuid.uuid4().hex[:8]}"
            file.move(self.path, parked)
        try:
            file.move(self._tmp, self.path)
        except BaseException:
            if parked is not None:
                file.move(parked, self.path)
            raise
        if parked is not None:
            del file[parked]
        self._finish("committed")
        self._session._touch()
        self._session.flush()
        log.debug("committed run %s in %s", self.path, self._session.path)

    def abort(self) -> None:
        """Delete the temporary group and any group created for it; the session is unchanged."""
        if self.state != "open":
            return
        file = self._session._h5()
        if self._tmp in file:
            del file[self._tmp]
        for group in reversed(self._created):
            if group in file and len(file[group]) == 0:
                del file[group]
        self._finish("aborted")

    def _finish(self, state: str) -> None:
        self.state = state
        self._session._forget_run(self)

    def _file(self) -> h5py.File:
        if self.state != "open":
            raise SessionError(f"run '{self.path}' of '{self._session.path}' is {self.state}; "
                               "it can no longer be written")
        self._session._check_writable(f"run '{self.path}'")
        return self._session._h5()

    def _new_dataset(self, path: str) -> tuple[h5py.File, str, str]:
        """The file, the absolute target and the run-relative path of a dataset not yet written."""
        rel = self._rel(path, allow_root=False)
        file = self._file()
        target = f"{self._tmp}/{rel}"
        if target in file:
            raise SessionError(f"'{self.path}/{rel}' was already written in this run of "
                               f"'{self._session.path}'")
        return file, target, rel

    def _rel(self, path: str, *, allow_root: bool) -> str:
        if not isinstance(path, str) or path.startswith("/"):
            raise ValueError(f"paths inside run {self.path!r} are relative (e.g. 'uv'), "
                             f"got {path!r}")
        rel = abs_path(path).strip("/")
        if not rel and not allow_root:
            raise ValueError(f"a dataset path inside run {self.path!r} is needed, got {path!r}")
        if any(part.startswith(".") for part in rel.split("/") if part):
            raise ValueError(f"names inside run {self.path!r} must not start with '.': {path!r}")
        return rel


class RunArray:
    """A preallocated dataset of an open run; made by :meth:`Run.create_array`.

    Attributes
    ----------
    path : str
        The dataset's path once the run is committed.
    shape : tuple of int
        Its full shape.
    """

    def __init__(self, run: Run, dataset: h5py.Dataset, path: str) -> None:
        self._run = run
        self._ds = dataset
        self.path = path
        self.shape: tuple[int, ...] = tuple(dataset.shape)

    def __repr__(self) -> str:
        return f"RunArray({self.path!r}, shape={self.shape})"

    def write(self, start: int, rows: Any) -> int:
        """Write ``rows`` (shape ``(k, *shape[1:])``) at positions ``start .. start + k`` of axis 0.

        Returns
        -------
        int
            ``start + k``, where the next block goes.

        Raises
        ------
        ValueError
            If the rows have the wrong shape or do not fit.
        SessionError
            If the run is no longer open.
        """
        self._run._file()
        rows = np.asarray(rows)
        k = rows.shape[0] if rows.ndim else 0
        if rows.ndim != len(self.shape) or tuple(rows.shape[1:]) != self.shape[1:]:
            raise ValueError(f"{self.path}: rows must have shape (k, {', '.join(map(str, self.shape[1:]))}); "
                             f"got {rows.shape}")
        if start < 0 or start + k > self.shape[0]:
            raise ValueError(f"{self.path}: rows {start}..{start + k} do not fit its {self.shape[0]} rows")
        if k:
            self._ds[start:start + k] = rows
            self._run._session._touch()
        return start + k
