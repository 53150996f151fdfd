"""2D marker files of the reference ACM implementation (bbo-lab/ACM, ACM-dlcdetect).

Both are pickled numpy files, read with the restricted loader :mod:`lab.safe_pickle`.

``labels_manual.npz`` (manual labels)
    ``arr_0`` holds a dict ``{frame_index: {"spot_<name>": (C, 2) px array}}``, NaN where a
    marker is not labelled in a camera. The dict's insertion order is not frame order; frames
    are sorted ascending here. Marker names are ACM's (``spot_knee_left``), mapped by name to
    the skeleton's markers through its aliases.
``labels_dlc_<first>_<last>.npy`` (DeepLabCut detections exported by ACM-dlcdetect)
    A dict with ``frame_list`` (N,) frame indices and ``labels_all`` (N, C, K, 3) holding
    ``[u, v, confidence]`` per frame, camera and marker, NaN where not processed. The K
    markers are unnamed in the file: they are the ``spot_*`` names in ALPHABETICAL order.

Pixel coordinates are px with the origin at the centre of the top-left pixel (OpenCV), as
ACM writes them; they are stored unchanged.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence

import numpy as np

from detect.formats import ImportResult, MarkerNaming, check_camera_count
from detect.observations import MarkerDetections, MarkerLabels
from lab.errors import InputDataError
from lab.safe_pickle import describe_keys, load_npy, load_npz

__all__ = ["ACM_DETECTION_MODEL", "ACM_SPOT_PREFIX", "read_acm_detections", "read_acm_labels"]

log = logging.getLogger(__name__)

#: ``model`` of detections imported from an ACM ``labels_dlc_*.npy``.
ACM_DETECTION_MODEL = "DeepLabCut (ACM export)"
#: Prefix of ACM's marker names (``spot_knee_left``).
ACM_SPOT_PREFIX = "spot_"


def _frame_index(key: object, source: str) -> int:
    """A frame key of the labels dict as an int (ints, integral floats, digit strings)."""
    if isinstance(key, (bool, np.bool_)):
        raise InputDataError(f"{source}: key 'arr_0': expected integer frame indices as keys, "
                             f"got {key!r}")
    integral_float = isinstance(key, (float, np.floating)) and float(key).is_integer()
    if isinstance(key, (int, np.integer)) or integral_float:
        value = int(key)
    elif isinstance(key, str) and key.strip().isdigit():
        value = int(key.strip())
    else:
        raise InputDataError(f"{source}: key 'arr_0': expected integer frame indices as keys, "
                             f"got {key!r}")
    if value < 0:
        raise InputDataError(f"{source}: key 'arr_0': expected frame indices >= 0, got {value}")
    return value


def read_acm_labels(path: str | os.PathLike[str], naming: MarkerNaming,
                    camera_names: Sequence[str]) -> ImportResult[MarkerLabels]:
    """Read ACM manual labels (``labels_manual.npz``).

    Parameters
    ----------
    path
        The ``.npz`` file.
    naming
        The skeleton's markers and aliases (``MarkerNaming.of(skeleton)``).
    camera_names
        (C,) names for the file's camera axis, in the file's camera order.

    Returns
    -------
    ImportResult[MarkerLabels]
        Labels with frames sorted ascending, uv (F, C, M, 2) px in the skeleton's marker
        order, NaN where unlabelled or where the file lacks the marker; names the skeleton
        does not know are reported in ``unknown_names`` and ignored.

    Raises
    ------
    InputDataError
        If the file is not a restricted-loadable ``.npz``, lacks ``arr_0``, ``arr_0`` is not
        a dict of dicts, an entry is not a (C, 2) array, the camera count differs from
        ``camera_names``, a frame repeats, or two names mean the same marker.
    """
    source = str(path)
    archive = load_npz(path)
    if "arr_0" not in archive:
        raise InputDataError(f"{source}: expected the key 'arr_0' (the labels dict), found keys: "
                             f"{describe_keys(archive)}")
    table = archive["arr_0"]
    if not isinstance(table, dict):
        raise InputDataError(f"{source}: key 'arr_0': expected a dict {{frame: {{marker: (C, 2) "
                             f"array}}}}, got {type(table).__name__}")
    if not table:
        raise InputDataError(f"{source}: key 'arr_0': expected at least one labelled frame, "
                             "got an empty dict")
    entries: dict[int, dict[str, object]] = {}
    for key, frame_labels in table.items():
        frame = _frame_index(key, source)
        if frame in entries:
            raise InputDataError(f"{source}: key 'arr_0': frame {frame} appears twice")
        if not isinstance(frame_labels, dict):
            raise InputDataError(f"{source}: key 'arr_0': frame {frame}: expected a dict "
                                 "{marker name: (C, 2) array}, got "
                                 f"{type(frame_labels).__name__}")
        entries[frame] = frame_labels
    frames = np.array(sorted(entries), dtype=np.int64)
    names = [str(n) for labels in entries.values() for n in labels]
    name_map = naming.map_names(names, source)
    n_cameras = len(camera_names)
    uv = np.full((len(frames), n_cameras, len(naming.marker_names), 2), np.nan)
    for f, frame in enumerate(frames):
        for name, value in entries[int(frame)].items():
            try:
                point = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputDataError(f"{source}: key 'arr_0': frame {frame}, marker {name!r}: "
                                     f"expected a numeric (C, 2) array, got {value!r}") from None
            if point.ndim != 2 or point.shape[1] != 2:
                raise InputDataError(f"{source}: key 'arr_0': frame {frame}, marker {name!r}: "
                                     f"expected shape (C, 2), got {point.shape}")
            check_camera_count(point.shape[0], camera_names, source,
                               f"key 'arr_0', frame {frame}, marker {name!r}")
            marker = name_map.index.get(str(name))
            if marker is not None:
                uv[f, :, marker] = point
    labels = MarkerLabels.create(frames, uv, camera_names, naming.marker_names, source=source)
    log.debug("%s: %d labelled frames, %d points, %d markers mapped", source, len(frames),
             labels.n_labels, len(name_map.index))
    return ImportResult(labels, source,
                        {n: naming.marker_names[i] for n, i in name_map.index.items()},
                        name_map.unknown, name_map.missing)


def read_acm_detections(path: str | os.PathLike[str], naming: MarkerNaming,
                        camera_names: Sequence[str], *,
                        spot_names: Sequence[str] | None = None,
                        model: str = ACM_DETECTION_MODEL) -> ImportResult[MarkerDetections]:
    """Read DeepLabCut detections exported by ACM-dlcdetect (``labels_dlc_*.npy``).

    Parameters
    ----------
    path
        The ``.npy`` file.
    naming
        The skeleton's markers and aliases.
    camera_names
        (C,) names for the file's camera axis, in the file's camera order.
    spot_names
        The names of the file's K markers. By default the skeleton's aliases starting with
        ``spot_``, sorted alphabetically (ACM's order); there must be exactly K of them.
    model
        Stored as the detections' ``model``.

    Returns
    -------
    ImportResult[MarkerDetections]
        Detections with frames ascending, uv (T, C, M, 2) px and confidence (T, C, M) in
        [0, 1] in the skeleton's marker order; confidence is 0 where uv is NaN.

    Raises
    ------
    InputDataError
        If the file is not a dict with ``frame_list`` (N,) integers and ``labels_all``
        (N, C, K, 3), C differs from ``camera_names``, K differs from the number of spot
        names, frames repeat, or values are out of range (e.g. confidence outside [0, 1]).
    """
    source = str(path)
    content = load_npy(path)
    if not isinstance(content, dict):
        raise InputDataError(f"{source}: expected a dict with keys 'frame_list' and 'labels_all', "
                             f"got {type(content).__name__}")
    for key in ("frame_list", "labels_all"):
        if key not in content:
            raise InputDataError(f"{source}: expected the key {key!r}, found keys: "
                                 f"{describe_keys(content)}")
    frames = _integer_frames(content["frame_list"], source)
    try:
        values = np.asarray(content["labels_all"], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputDataError(f"{source}: key 'labels_all': expected a numeric array "
                             "(N, C, K, 3)") from None
    if values.ndim != 4 or values.shape[0] != len(frames) or values.shape[3] != 3:
        raise InputDataError(f"{source}: key 'labels_all': expected shape (N, C, K, 3) = "
                             f"({len(frames)}, C, K, 3) [u, v, confidence] with "
                             f"N = len(frame_list), got {values.shape}")
    check_camera_count(values.shape[1], camera_names, source, "key 'labels_all'")
    names = list(spot_names) if spot_names is not None else naming.aliases_with_prefix(
        ACM_SPOT_PREFIX)
    if len(names) != values.shape[2]:
        raise InputDataError(f"{source}: key 'labels_all': the file has {values.shape[2]} markers "
                             f"(axis 2) but {len(names)} ACM marker names are known "
                             f"(the skeleton's '{ACM_SPOT_PREFIX}*' aliases, sorted); expected "
                             "as many names as markers: use a skeleton with the file's markers "
                             "or give spot_names")
    order = np.argsort(frames, kind="stable")
    frames, values = frames[order], values[order]
    if np.any(np.diff(frames) == 0):
        repeated = sorted(set(frames[1:][np.diff(frames) == 0].tolist()))
        raise InputDataError(f"{source}: key 'frame_list': frames repeat: {repeated[:10]}")
    name_map = naming.map_names(names, source)
    n_markers = len(naming.marker_names)
    uv = np.full((len(frames), values.shape[1], n_markers, 2), np.nan)
    confidence = np.zeros((len(frames), values.shape[1], n_markers))
    for k, name in enumerate(names):
        marker = name_map.index.get(name)
        if marker is not None:
            uv[:, :, marker] = values[:, :, k, :2]
            confidence[:, :, marker] = values[:, :, k, 2]
    detections = MarkerDetections.create(frames, uv, confidence, camera_names, naming.marker_names,
                                         model, source=source)
    log.debug("%s: %d frames, %d cameras, %d markers mapped", source, len(frames),
             len(camera_names), len(name_map.index))
    return ImportResult(detections, source,
                        {n: naming.marker_names[i] for n, i in name_map.index.items()},
                        name_map.unknown, name_map.missing)


def _integer_frames(value: object, source: str) -> np.ndarray:
    try:
        array = np.asarray(value)
    except (TypeError, ValueError):  # pragma: no cover - asarray rarely fails
        raise InputDataError(f"{source}: key 'frame_list': expected a 1-D array of frame "
                             "indices") from None
    if array.ndim != 1 or array.dtype.kind not in "iuf":
        raise InputDataError(f"{source}: key 'frame_list': expected a 1-D array of integer frame "
                             f"indices, got dtype {array.dtype} and shape {array.shape}")
    if array.dtype.kind == "f" and (not np.all(np.isfinite(array))
                                    or np.any(array != np.round(array))):
        raise InputDataError(f"{source}: key 'frame_list': expected integer frame indices, "
                             "got non-integral values")
    frames = array.astype(np.int64)
    if np.any(frames < 0):
        raise InputDataError(f"{source}: key 'frame_list': expected frame indices >= 0")
    return frames
