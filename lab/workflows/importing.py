"""Import data a lab already has (ACM, DeepLabCut) into a session file.

Composes the format readers of ``recon.formats`` (calibrations) and ``detect.formats``
(labels, detections) with the thin session writers. Every input is read and validated in
memory BEFORE the session is touched, so a bad file leaves an existing session unchanged and
creates no new one; a session created here is removed again if writing fails. Each command
is one provenance step whose outputs are the runs written.

Runs written (names configurable):

``/calibration/acm``        from ``multicalibration.npy`` + ``origin_coord.npy``
``/labels/acm-manual``      from ACM ``labels_manual.npz``
``/detection/<file stem>``  from ACM ``labels_dlc_*.npy``
``/labels/dlc``, ``/detection/dlc``   from DeepLabCut's per-camera files
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from detect.formats import ImportResult, MarkerNaming
from detect.formats.acm import read_acm_detections, read_acm_labels
from detect.formats.dlc import read_dlc_detections, read_dlc_labels
from detect.observations import MarkerDetections, MarkerLabels
from detect.session_io import write_detections, write_labels
from lab.errors import MissingDataError, RigFileError, RunExistsError, SessionError
from lab.rig import Rig, load_rig, parse_rig
from lab.session import Session, check_run_name
from recon.camera import CameraSet
from recon.formats.acm import read_acm_calibration
from recon.session_io import write_calibration
from recon.skeleton import Skeleton, load_rig_skeleton, load_skeleton

__all__ = ["ImportContext", "ImportSummary", "ImportedRun", "import_acm", "import_dlc",
           "resolve_context"]

log = logging.getLogger(__name__)

#: Default run names.
ACM_CALIBRATION_RUN = "acm"
ACM_LABELS_RUN = "acm-manual"
DLC_RUN = "dlc"
#: Confidence above which a detection counts as confident in the summary (the ACM's rule).
CONFIDENT = 0.9


@dataclass(frozen=True)
class ImportContext:
    """Where an import goes and what it maps onto.

    Attributes
    ----------
    session_path
        The session file.
    exists
        Whether it existed before the import.
    rig
        The rig: the session's stored rig text, or ``--rig`` for a new session.
    skeleton
        The skeleton whose marker names the 2D data map onto.
    """

    session_path: Path
    exists: bool
    rig: Rig
    skeleton: Skeleton

    @property
    def camera_names(self) -> tuple[str, ...]:
        """The rig's cameras, the camera axis of everything imported."""
        return self.rig.camera_names

    @property
    def naming(self) -> MarkerNaming:
        """The skeleton's marker names and aliases as plain data for ``detect``."""
        return MarkerNaming.of(self.skeleton)


@dataclass(frozen=True)
class ImportedRun:
    """One run an import wrote, for the summary.

    Attributes
    ----------
    kind, run
        Run kind and its session path (``/labels/acm-manual``).
    source
        The file(s) it came from.
    frames, cameras
        Number of frames (0 for a calibration) and the camera names.
    points
        Labelled points, or detections with a position.
    confident
        Detections with confidence > :data:`CONFIDENT` (detections only).
    markers_mapped
        Names of the file that became skeleton markers.
    unknown_names, missing_markers, missing_cameras
        See :class:`detect.formats.ImportResult`.
    details
        A short free text (e.g. the calibration's square size and image size).
    """

    kind: str
    run: str
    source: str
    frames: int
    cameras: tuple[str, ...]
    points: int = 0
    confident: int = 0
    markers_mapped: int = 0
    unknown_names: tuple[str, ...] = ()
    missing_markers: tuple[str, ...] = ()
    missing_cameras: tuple[str, ...] = ()
    details: str = ""


@dataclass(frozen=True)
class ImportSummary:
    """What an import did: the session, whether it was created, and the runs written."""

    session_path: Path
    created: bool
    rig_name: str
    skeleton_name: str
    runs: tuple[ImportedRun, ...] = field(default_factory=tuple)


@dataclass(frozen=True)
class _Pending:
    kind: str
    name: str
    write: Callable[[Session], str]
    describe: Callable[[str], ImportedRun]


# ---------------------------------------------------------------------------- context


def resolve_context(session_path: str | os.PathLike[str], *, rig_path: str | os.PathLike[str]
                    | None = None, skeleton: str | os.PathLike[str] | None = None
                    ) -> ImportContext:
    """Find the rig and skeleton of an import without writing anything.

    Parameters
    ----------
    session_path
        The session file; when it does not exist ``rig_path`` is required (it is created
        with that rig's text).
    rig_path
        A rig file. For an existing session it may only repeat the stored rig.
    skeleton
        A built-in skeleton name or a definition file, overriding the rig's
        ``animal.skeleton`` (needed when a stored rig names a relative skeleton path).

    Raises
    ------
    SessionError
        If the session is missing and no rig is given, or ``rig_path`` differs from the
        session's stored rig.
    MissingDataError
        If an existing session stores no rig and none is given.
    RigFileError, SkeletonDefinitionError
        If the rig or skeleton cannot be loaded.
    """
    path = Path(session_path)
    exists = path.exists()
    given = load_rig(rig_path) if rig_path is not None else None
    if not exists:
        if given is None:
            raise SessionError(f"session '{path}' does not exist; give --rig RIG to create it "
                               "(its cameras name the imported camera axis)")
        rig = given
    else:
        with Session.open(path, "r") as session:
            stored = session.rig_toml
        if stored is None:
            if given is None:
                raise MissingDataError(f"session '{path}' stores no rig (/rig/rig_toml); give "
                                       "--rig RIG for its cameras")
            rig = given
        else:
            if given is not None and given.toml_text != stored:
                raise SessionError(f"session '{path}' was created with another rig than "
                                   f"'{rig_path}'; omit --rig to use the session's own rig")
            rig = given if given is not None else parse_rig(stored, source=f"{path}:/rig")
    if skeleton is not None:
        chosen = load_skeleton(skeleton)
    else:
        try:
            chosen = load_rig_skeleton(rig)
        except RigFileError as exc:
            raise RigFileError(f"{exc.message}; give --skeleton (a built-in name such as "
                               "'acm-rodent' or a .toml file)") from None
    return ImportContext(path, exists, rig, chosen)


# ---------------------------------------------------------------------------- writing


def _check_runs(context: ImportContext, runs: Sequence[tuple[str, str]], overwrite: bool) -> None:
    """Refuse invalid, repeated or (without ``overwrite``) existing run names up front."""
    seen: set[tuple[str, str]] = set()
    for kind, name in runs:
        check_run_name(name, kind=kind, file=context.session_path)
        if (kind, name) in seen:
            raise SessionError(f"two inputs would both be written to the {kind} run {name!r}; "
                               "give them different run names")
        seen.add((kind, name))
    if not context.exists or overwrite:
        return
    with Session.open(context.session_path, "r") as session:
        for kind, name in runs:
            if name in session.runs(kind):
                raise RunExistsError(f"session '{context.session_path}' already has the {kind} "
                                     f"run {name!r} (/{kind}/{name}); choose another name or "
                                     "pass --overwrite to replace it")


def _write_all(context: ImportContext, command: str, parameters: Mapping[str, Any],
               pending: Sequence[_Pending], overwrite: bool) -> ImportSummary:
    _check_runs(context, [(p.kind, p.name) for p in pending], overwrite)
    created = not context.exists
    path = context.session_path
    session = (Session.create(path, rig_toml=context.rig.toml_text) if created
               else Session.open(path, "r+"))
    runs: list[ImportedRun] = []
    try:
        with session, session.step(command, dict(parameters)) as step:
            for item in pending:
                run_path = item.write(session)
                step.add_output(run_path)
                runs.append(item.describe(run_path))
    except BaseException:
        if created:
            log.warning("import failed; removing the session %s it had created", path)
            path.unlink(missing_ok=True)
        raise
    log.debug("%s: imported %d run(s) into %s", command, len(runs), path)
    return ImportSummary(path, created, context.rig.name, context.skeleton.name, tuple(runs))


def _labels_run(name: str, result: ImportResult[MarkerLabels], overwrite: bool,
                source: str) -> _Pending:
    labels = result.observations

    def write(session: Session) -> str:
        return write_labels(session, name, labels, source=source, overwrite=overwrite)

    def describe(run: str) -> ImportedRun:
        return ImportedRun("labels", run, result.source, len(labels.frames), labels.camera_names,
                           points=labels.n_labels, markers_mapped=len(result.mapping),
                           unknown_names=result.unknown_names,
                           missing_markers=result.missing_markers,
                           missing_cameras=result.missing_cameras)

    return _Pending("labels", name, write, describe)


def _detections_run(name: str, result: ImportResult[MarkerDetections], overwrite: bool
                    ) -> _Pending:
    detections = result.observations

    def write(session: Session) -> str:
        return write_detections(session, name, detections, overwrite=overwrite)

    def describe(run: str) -> ImportedRun:
        return ImportedRun("detection", run, result.source, len(detections.frames),
                           detections.camera_names,
                           points=int(np.isfinite(detections.uv[..., 0]).sum()),
                           confident=int(detections.valid(CONFIDENT).sum()),
                           markers_mapped=len(result.mapping),
                           unknown_names=result.unknown_names,
                           missing_markers=result.missing_markers,
                           missing_cameras=result.missing_cameras,
                           details=f"model {detections.model!r}")

    return _Pending("detection", name, write, describe)


def _calibration_run(name: str, cameras: CameraSet, source: str, details: str,
                     overwrite: bool) -> _Pending:
    def write(session: Session) -> str:
        return write_calibration(session, name, cameras, source=source, overwrite=overwrite)

    def describe(run: str) -> ImportedRun:
        return ImportedRun("calibration", run, source, 0, cameras.names, details=details)

    return _Pending("calibration", name, write, describe)


# ---------------------------------------------------------------------------- commands


def import_acm(context: ImportContext, *, multicalibration: Path | None = None,
               origin_coord: Path | None = None, square_mm: float | None = None,
               labels: Path | None = None, detections: Sequence[Path] = (),
               calibration_name: str = ACM_CALIBRATION_RUN, labels_name: str = ACM_LABELS_RUN,
               detection_name: str | None = None, overwrite: bool = False) -> ImportSummary:
    """Import ACM files (calibration, manual labels, DeepLabCut exports) into a session.

    Parameters
    ----------
    context
        From :func:`resolve_context`.
    multicalibration, origin_coord
        ``multicalibration.npy`` and ``origin_coord.npy`` (both or neither).
    square_mm
        Board square size, mm; by default the rig's ``calibration_board.square_mm``.
    labels
        ``labels_manual.npz``.
    detections
        ``labels_dlc_*.npy`` files, one detection run each.
    calibration_name, labels_name
        Run names of the calibration and the labels.
    detection_name
        Run name of the detections (one file only); by default each file's stem.
    overwrite
        Replace runs of the same names.

    Raises
    ------
    InputDataError
        If an input is malformed or disagrees with the rig (camera count, image size).
    RunExistsError
        If a run exists and ``overwrite`` is false (nothing is written then).
    """
    if (multicalibration is None) != (origin_coord is None):
        raise ValueError("an ACM calibration needs both multicalibration.npy and "
                         "origin_coord.npy")
    if detection_name is not None and len(detections) != 1:
        raise ValueError(f"a detection run name applies to one detections file, got "
                         f"{len(detections)}")
    rig = context.rig
    planned = ([("calibration", calibration_name)] if multicalibration is not None else []) \
        + ([("labels", labels_name)] if labels is not None else []) \
        + [("detection", detection_name or Path(p).stem) for p in detections]
    _check_runs(context, planned, overwrite)  # before the (slow) reading
    pending: list[_Pending] = []
    parameters: dict[str, Any] = {"skeleton": context.skeleton.name, "overwrite": overwrite}
    if multicalibration is not None and origin_coord is not None:
        square = float(square_mm if square_mm is not None else rig.calibration_board.square_mm)
        cameras = read_acm_calibration(multicalibration, origin_coord, square_mm=square,
                                       camera_names=rig.camera_names,
                                       image_size=[(c.width, c.height) for c in rig.cameras])
        source = f"ACM calibration {multicalibration} + {origin_coord}"
        sizes = sorted({f"{c.image_size[0]}x{c.image_size[1]}" for c in cameras})
        pending.append(_calibration_run(calibration_name, cameras, source,
                                        f"{square:g} mm per board square, images "
                                        f"{', '.join(sizes)} px", overwrite))
        parameters.update(multicalibration=str(multicalibration), origin_coord=str(origin_coord),
                          square_mm=square, calibration_run=calibration_name)
    if labels is not None:
        result = read_acm_labels(labels, context.naming, rig.camera_names)
        pending.append(_labels_run(labels_name, result, overwrite, f"ACM {labels}"))
        parameters.update(labels=str(labels), labels_run=labels_name)
    for path in detections:
        result_d = read_acm_detections(path, context.naming, rig.camera_names)
        pending.append(_detections_run(detection_name or Path(path).stem, result_d, overwrite))
    if detections:
        parameters["detections"] = [str(p) for p in detections]
        parameters["detection_runs"] = [p.name for p in pending if p.kind == "detection"]
    if not pending:
        raise ValueError("nothing to import: give a calibration, labels or detections")
    return _write_all(context, "import acm", parameters, pending, overwrite)


def import_dlc(context: ImportContext, *, labels: Mapping[str, Path] | None = None,
               detections: Mapping[str, Path] | None = None, name: str = DLC_RUN,
               overwrite: bool = False) -> ImportSummary:
    """Import DeepLabCut labels and/or detections (one file per camera) into a session.

    Parameters
    ----------
    context
        From :func:`resolve_context`; its rig's cameras are the camera axis.
    labels, detections
        Camera name -> ``CollectedData_*.csv/.h5`` or ``<video>DLC_*.csv/.h5``.
    name
        Run name of both the labels and the detections.
    overwrite
        Replace runs of that name.

    Raises
    ------
    InputDataError
        If a file is malformed, multi-animal, or names a camera the rig lacks.
    DependencyError
        For ``.h5`` files without pandas/PyTables.
    """
    _check_runs(context, ([("labels", name)] if labels else [])
                + ([("detection", name)] if detections else []), overwrite)
    pending: list[_Pending] = []
    parameters: dict[str, Any] = {"skeleton": context.skeleton.name, "run": name,
                                  "overwrite": overwrite}
    cameras = context.camera_names
    if labels:
        result = read_dlc_labels(labels, context.naming, camera_names=cameras)
        pending.append(_labels_run(name, result, overwrite, f"DeepLabCut {result.source}"))
        parameters["labels"] = {cam: str(p) for cam, p in labels.items()}
    if detections:
        result_d = read_dlc_detections(detections, context.naming, camera_names=cameras)
        pending.append(_detections_run(name, result_d, overwrite))
        parameters["detections"] = {cam: str(p) for cam, p in detections.items()}
    if not pending:
        raise ValueError("nothing to import: give labels or detections")
    return _write_all(context, "import dlc", parameters, pending, overwrite)
