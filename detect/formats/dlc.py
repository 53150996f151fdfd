"""DeepLabCut's own files: labelled frames (``CollectedData_<scorer>``) and video analyses.

DeepLabCut works per video, so a multi-camera recording has one file per camera; the
readers take a mapping camera name -> file and merge them onto one camera axis.

Layout (single-animal projects; multi-animal files, which have an ``individuals`` header
row or column level, are refused):

Labels, ``labeled-data/<video>/CollectedData_<scorer>.csv`` (or ``.h5``)
    Header rows ``scorer``, ``bodyparts``, ``coords`` (``x``, ``y``); then one row per
    labelled image. The image is named by the first column(s): DeepLabCut < 2.2 writes one
    column ``labeled-data/<video>/img0123.png``, newer versions three (``labeled-data``,
    ``<video>``, ``img0123.png``). The frame index is the image name's number
    (``img0123.png`` -> 123). Empty cells are unlabelled (NaN).
Detections, ``<video>DLC_<network>_<project>shuffle<N>_<iterations>.csv`` (or ``.h5``)
    Header rows ``scorer``, ``bodyparts``, ``coords`` (``x``, ``y``, ``likelihood``), then
    one row per frame whose first column is the integer frame index.
``.h5`` variants
    The same table as a pandas DataFrame written with ``to_hdf`` (key ``df_with_missing``,
    MultiIndex columns scorer/bodyparts/coords). Reading them needs pandas and PyTables
    (``pip install 'kinelab[dlc]'``); the ``.csv`` files need neither.

Coordinates are px as DeepLabCut writes them (origin at the top-left pixel's centre for
the network output); they are stored unchanged. Body parts map BY NAME onto the skeleton's
markers (exact marker names such as ``knee_L`` or any alias); unknown ones are reported and
ignored.
"""

from __future__ import annotations

import csv
import logging
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePath

import numpy as np

from detect.formats import ImportResult, MarkerNaming, NameMap
from detect.observations import MarkerDetections, MarkerLabels
from lab.errors import DependencyError, InputDataError

__all__ = ["DlcTable", "read_dlc_detections", "read_dlc_labels", "read_dlc_table"]

log = logging.getLogger(__name__)

_HEADER_ROWS = ("scorer", "individuals", "bodyparts", "coords")
_H5_KEY = "df_with_missing"
_MULTI_ANIMAL = "multi-animal DeepLabCut projects are not supported yet"
_IMAGE_NUMBER = re.compile(r"img(\d+)", re.IGNORECASE)
_DIGITS = re.compile(r"\d+")
_PANDAS_MISSING = ("reading DeepLabCut .h5 files needs pandas and PyTables: "
                   "pip install 'kinelab[dlc]' (or use the .csv files)")


@dataclass(frozen=True, eq=False)
class DlcTable:
    """One DeepLabCut file as read, before any name mapping.

    Attributes
    ----------
    source
        The file.
    rows
        (N,) the row labels: the image path (parts joined with ``/``) or the frame index text.
    scorers, bodyparts, coords
        (K,) the three header levels of each data column.
    values
        (N, K) float, NaN for empty cells.
    """

    source: str
    rows: tuple[str, ...]
    scorers: tuple[str, ...]
    bodyparts: tuple[str, ...]
    coords: tuple[str, ...]
    values: np.ndarray

    def bodypart_names(self) -> list[str]:
        """The body parts, in first-column order, each once."""
        return list(dict.fromkeys(self.bodyparts))

    def columns(self, coords: Sequence[str]) -> dict[str, list[int]]:
        """Body part -> the column of each of ``coords``.

        Raises
        ------
        InputDataError
            If a (body part, coordinate) column repeats (e.g. two scorers) or is missing.
        """
        where: dict[tuple[str, str], int] = {}
        for k, key in enumerate(zip(self.bodyparts, self.coords)):
            if key in where:
                raise InputDataError(f"{self.source}: body part {key[0]!r}, coordinate "
                                     f"{key[1]!r} appears in more than one column; expected "
                                     "one column each (a single scorer)")
            where[key] = k
        result: dict[str, list[int]] = {}
        for part in self.bodypart_names():
            lacking = [c for c in coords if (part, c) not in where]
            if lacking:
                raise InputDataError(f"{self.source}: body part {part!r}: expected the "
                                     f"coordinates {', '.join(coords)} in the 'coords' header, "
                                     f"missing {', '.join(lacking)}")
            result[part] = [where[(part, c)] for c in coords]
        return result


# ---------------------------------------------------------------------------- file readers


def _number(cell: str, source: str, line: int, column: str) -> float:
    text = cell.strip()
    if not text:
        return float("nan")
    try:
        return float(text)
    except ValueError:
        raise InputDataError(f"{source}: line {line}, column {column}: expected a number or an "
                             f"empty cell, got {cell!r}") from None


def _read_csv(path: Path) -> DlcTable:
    source = str(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            lines = [row for row in csv.reader(fh)]
    except FileNotFoundError:
        raise InputDataError(f"{source}: file not found") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputDataError(f"{source}: cannot read the DeepLabCut CSV file: {exc}") from None
    numbered = [(i + 1, row) for i, row in enumerate(lines) if any(c.strip() for c in row)]
    if not numbered or numbered[0][1][0].strip().lower() != "scorer":
        first = repr(",".join(numbered[0][1])[:60]) if numbered else "an empty file"
        raise InputDataError(f"{source}: expected a DeepLabCut table whose first row starts "
                             f"with 'scorer', got {first}")
    header: dict[str, list[str]] = {}
    body_start = 0
    for body_start, (_line, row) in enumerate(numbered):
        label = row[0].strip().lower()
        if label not in _HEADER_ROWS:
            break
        header[label] = row
    else:
        body_start = len(numbered)
    if "individuals" in header:
        raise InputDataError(f"{source}: {_MULTI_ANIMAL} (the file has an 'individuals' header "
                             "row); export one animal or use a single-animal project")
    for label in ("bodyparts", "coords"):
        if label not in header:
            raise InputDataError(f"{source}: expected the header rows scorer, bodyparts and "
                                 f"coords; missing {label!r}")
    scorer_row = header["scorer"]
    n_index = next((i for i in range(1, len(scorer_row)) if scorer_row[i].strip()), 0)
    width = len(scorer_row)
    if n_index == 0 or any(len(header[k]) != width for k in header):
        raise InputDataError(f"{source}: expected header rows of equal length with the column "
                             "names after the index column(s), got a malformed header")
    scorers = tuple(c.strip() for c in scorer_row[n_index:])
    bodyparts = tuple(c.strip() for c in header["bodyparts"][n_index:])
    coords = tuple(c.strip().lower() for c in header["coords"][n_index:])
    rows: list[str] = []
    values = np.full((len(numbered) - body_start, width - n_index), np.nan)
    for r, (line, row) in enumerate(numbered[body_start:]):
        if len(row) > width:
            raise InputDataError(f"{source}: line {line}: expected {width} columns as in the "
                                 f"header, got {len(row)}")
        row = row + [""] * (width - len(row))
        rows.append("/".join(c.strip() for c in row[:n_index] if c.strip()))
        for k, cell in enumerate(row[n_index:]):
            values[r, k] = _number(cell, source, line, f"{bodyparts[k]}/{coords[k]}")
    return DlcTable(source, tuple(rows), scorers, bodyparts, coords, values)


def _read_h5(path: Path) -> DlcTable:
    source = str(path)
    try:
        import pandas as pd
    except ImportError:
        raise DependencyError(_PANDAS_MISSING) from None
    if not path.is_file():
        raise InputDataError(f"{source}: file not found")
    try:
        try:
            frame = pd.read_hdf(path, key=_H5_KEY)
        except KeyError:
            frame = pd.read_hdf(path)
    except ImportError:
        raise DependencyError(_PANDAS_MISSING) from None
    except (OSError, ValueError, KeyError, TypeError, RuntimeError, AttributeError) as exc:
        raise InputDataError(f"{source}: cannot read a DeepLabCut table (pandas DataFrame under "
                             f"the key {_H5_KEY!r}): {exc}") from None
    if not isinstance(frame, pd.DataFrame):
        raise InputDataError(f"{source}: expected a pandas DataFrame, got {type(frame).__name__}")
    columns = frame.columns
    names = [str(n).lower() if n is not None else "" for n in columns.names]
    if "individuals" in names or columns.nlevels == 4:
        raise InputDataError(f"{source}: {_MULTI_ANIMAL} (the columns have an 'individuals' "
                             "level); export one animal or use a single-animal project")
    if columns.nlevels != 3:
        raise InputDataError(f"{source}: expected MultiIndex columns scorer/bodyparts/coords, "
                             f"got {columns.nlevels} column level(s) {columns.names}")
    levels = [names.index(n) if n in names else i
              for i, n in enumerate(("scorer", "bodyparts", "coords"))]
    tuples = list(columns)
    scorers = tuple(str(t[levels[0]]) for t in tuples)
    bodyparts = tuple(str(t[levels[1]]) for t in tuples)
    coords = tuple(str(t[levels[2]]).lower() for t in tuples)
    try:
        values = frame.to_numpy(dtype=np.float64, na_value=np.nan)
    except (TypeError, ValueError) as exc:
        raise InputDataError(f"{source}: expected numeric coordinates, got {exc}") from None
    rows = tuple("/".join(str(p) for p in label) if isinstance(label, tuple) else str(label)
                 for label in frame.index)
    return DlcTable(source, rows, scorers, bodyparts, coords, values)


def read_dlc_table(path: str | os.PathLike[str]) -> DlcTable:
    """Read one DeepLabCut ``.csv`` or ``.h5`` table as it is (no name mapping).

    Raises
    ------
    InputDataError
        If the file is missing or malformed, or from a multi-animal project.
    DependencyError
        For ``.h5`` files when pandas or PyTables is not installed.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        table = _read_csv(path)
    elif suffix in (".h5", ".hdf5", ".hdf"):
        table = _read_h5(path)
    else:
        raise InputDataError(f"{path}: expected a DeepLabCut .csv or .h5 file, got the "
                             f"suffix {path.suffix!r}")
    log.debug("%s: %d rows, %d body parts", path, len(table.rows), len(table.bodypart_names()))
    return table


# ---------------------------------------------------------------------------- frames


def _image_frame(label: str, source: str) -> int:
    name = PurePath(label.replace("\\", "/")).name
    stem = name.rsplit(".", 1)[0]
    match = _IMAGE_NUMBER.search(stem)
    digits = match.group(1) if match else (_DIGITS.findall(stem) or [None])[-1]
    if digits is None:
        raise InputDataError(f"{source}: image {label!r}: expected a frame number in the image "
                             "name (DeepLabCut's img0123.png)")
    return int(digits)


def _index_frame(label: str, source: str) -> int:
    text = label.strip()
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not np.isfinite(value) or value < 0 or not value.is_integer():
        raise InputDataError(f"{source}: row {text!r}: expected an integer frame index >= 0 in "
                             "the first column")
    return int(value)


def _sorted_frames(frames: list[int], source: str) -> np.ndarray:
    array = np.array(frames, dtype=np.int64)
    unique, counts = np.unique(array, return_counts=True)
    if np.any(counts > 1):
        raise InputDataError(f"{source}: frames appear more than once: "
                             f"{unique[counts > 1][:10].tolist()}; expected one row per frame")
    return array


# ---------------------------------------------------------------------------- merging


def _camera_axis(files: Mapping[str, str | os.PathLike[str]],
                 camera_names: Sequence[str] | None) -> tuple[tuple[str, ...], tuple[str, ...]]:
    if not files:
        raise InputDataError("DeepLabCut import: expected at least one camera=file, got none")
    names = tuple(camera_names) if camera_names is not None else tuple(files)
    stray = [c for c in files if c not in names]
    if stray:
        raise InputDataError(f"DeepLabCut import: camera(s) {', '.join(map(repr, stray))} of the "
                             f"files are not among the cameras {', '.join(names)}")
    missing = tuple(c for c in names if c not in files)
    if missing:
        log.warning("DeepLabCut import: no file for camera(s) %s; their points are NaN",
                    ", ".join(missing))
    return names, missing


def _map_tables(tables: dict[str, DlcTable], naming: MarkerNaming) -> tuple[
        dict[str, NameMap], dict[str, str], tuple[str, ...], tuple[str, ...]]:
    maps = {cam: naming.map_names(t.bodypart_names(), t.source) for cam, t in tables.items()}
    mapping: dict[str, str] = {}
    unknown: list[str] = []
    for name_map in maps.values():
        for name, index in name_map.index.items():
            mapping[name] = naming.marker_names[index]
        unknown.extend(n for n in name_map.unknown if n not in unknown)
    seen = set(mapping.values())
    missing = tuple(m for m in naming.marker_names if m not in seen)
    return maps, mapping, tuple(unknown), missing


def read_dlc_labels(files: Mapping[str, str | os.PathLike[str]], naming: MarkerNaming, *,
                    camera_names: Sequence[str] | None = None) -> ImportResult[MarkerLabels]:
    """Read DeepLabCut labelled frames, one file per camera, into one set of labels.

    Parameters
    ----------
    files
        Camera name -> ``CollectedData_<scorer>.csv`` or ``.h5`` of that camera's video.
    naming
        The skeleton's markers and aliases.
    camera_names
        The camera axis (e.g. the rig's cameras); by default the keys of ``files``. Cameras
        without a file are NaN and reported in ``missing_cameras``.

    Returns
    -------
    ImportResult[MarkerLabels]
        Over the UNION of the labelled frames of all cameras, ascending; NaN where a camera
        has no label for a frame or marker.

    Raises
    ------
    InputDataError
        If a file is malformed or multi-animal, an image name has no frame number, a frame
        repeats within a file, two body parts mean one marker, or a camera is not on the axis.
    DependencyError
        For ``.h5`` files without pandas/PyTables.
    """
    cameras, missing_cameras = _camera_axis(files, camera_names)
    tables = {cam: read_dlc_table(path) for cam, path in files.items()}
    per_camera = {cam: _sorted_frames([_image_frame(r, t.source) for r in t.rows], t.source)
                  for cam, t in tables.items()}
    maps, mapping, unknown, missing = _map_tables(tables, naming)
    frames = np.unique(np.concatenate(list(per_camera.values())))
    uv = np.full((len(frames), len(cameras), len(naming.marker_names), 2), np.nan)
    for cam, table in tables.items():
        c = cameras.index(cam)
        rows = np.searchsorted(frames, per_camera[cam])
        for part, (cx, cy) in table.columns(("x", "y")).items():
            marker = maps[cam].index.get(part)
            if marker is not None:
                uv[rows, c, marker, 0] = table.values[:, cx]
                uv[rows, c, marker, 1] = table.values[:, cy]
    sources = ", ".join(f"{cam}={tables[cam].source}" for cam in tables)
    labels = MarkerLabels.create(frames, uv, cameras, naming.marker_names, source=sources)
    log.debug("DeepLabCut labels: %d frames, %d points from %d camera file(s)", len(frames),
             labels.n_labels, len(tables))
    return ImportResult(labels, sources, mapping, unknown, missing, missing_cameras)


def read_dlc_detections(files: Mapping[str, str | os.PathLike[str]], naming: MarkerNaming, *,
                        camera_names: Sequence[str] | None = None,
                        model: str | None = None) -> ImportResult[MarkerDetections]:
    """Read DeepLabCut video analyses, one file per camera, into one set of detections.

    The cameras must cover the SAME frames: synchronised videos analysed whole give equal
    frame indices, and pairing rows of videos that differ would silently pair the wrong
    images, so differing frames are refused (the message lists each camera's range) rather
    than intersected.

    Parameters
    ----------
    files
        Camera name -> ``<video>DLC_<scorer>.csv`` or ``.h5``.
    naming
        The skeleton's markers and aliases.
    camera_names
        The camera axis; by default the keys of ``files``. Cameras without a file have NaN
        points and confidence 0, reported in ``missing_cameras``.
    model
        The detections' ``model``; by default ``"DeepLabCut (<scorer>)"`` from the files.

    Returns
    -------
    ImportResult[MarkerDetections]
        uv (T, C, M, 2) px and confidence (T, C, M) = DeepLabCut's likelihood, frames
        ascending.

    Raises
    ------
    InputDataError
        If a file is malformed or multi-animal, lacks a ``likelihood`` coordinate, the frame
        column is not integers, the cameras' frames differ, or likelihoods are outside [0, 1].
    DependencyError
        For ``.h5`` files without pandas/PyTables.
    """
    cameras, missing_cameras = _camera_axis(files, camera_names)
    tables = {cam: read_dlc_table(path) for cam, path in files.items()}
    per_camera = {cam: [_index_frame(r, t.source) for r in t.rows] for cam, t in tables.items()}
    sorted_frames = {cam: _sorted_frames(f, tables[cam].source) for cam, f in per_camera.items()}
    reference = next(iter(sorted_frames.values()))
    if any(not np.array_equal(np.sort(f), np.sort(reference)) for f in sorted_frames.values()):
        ranges = "; ".join(f"{cam} ({tables[cam].source}): {len(f)} frames "
                           + (f"{f.min()}..{f.max()}" if len(f) else "none")
                           for cam, f in sorted_frames.items())
        raise InputDataError("DeepLabCut detections: expected the same frames in every camera's "
                             f"file, got {ranges}")
    frames = np.sort(reference)
    maps, mapping, unknown, missing = _map_tables(tables, naming)
    shape = (len(frames), len(cameras), len(naming.marker_names))
    uv = np.full(shape + (2,), np.nan)
    confidence = np.zeros(shape)
    for cam, table in tables.items():
        c = cameras.index(cam)
        rows = np.searchsorted(frames, sorted_frames[cam])
        for part, (cx, cy, cl) in table.columns(("x", "y", "likelihood")).items():
            marker = maps[cam].index.get(part)
            if marker is not None:
                uv[rows, c, marker, 0] = table.values[:, cx]
                uv[rows, c, marker, 1] = table.values[:, cy]
                confidence[rows, c, marker] = table.values[:, cl]
    if model is None:
        scorers = sorted({s for t in tables.values() for s in t.scorers if s})
        model = f"DeepLabCut ({', '.join(scorers) or 'unknown scorer'})"
    sources = ", ".join(f"{cam}={tables[cam].source}" for cam in tables)
    detections = MarkerDetections.create(frames, uv, confidence, cameras, naming.marker_names,
                                         model, source=sources)
    log.debug("DeepLabCut detections: %d frames from %d camera file(s)", len(frames), len(tables))
    return ImportResult(detections, sources, mapping, unknown, missing, missing_cameras)
