"""Record raw camera frames into a session file while it stays readable (HDF5 SWMR).

Layout written per camera, under ``/acquisition/cameras/<camera>``:

==================  ====================  =====  ========================================
dataset             dims                  units  content
==================  ====================  =====  ========================================
``frames``          (frame, row, col)     ``1``  uint8 raw pixel values (digital numbers)
``frame_id``        (frame,)              ``1``  int64, the camera's hardware id as given
``timestamp_ns``    (frame,)              ``ns`` int64, camera clock (attr ``clock``)
``host_ns``         (frame,)              ``ns`` int64, host monotonic clock
==================  ====================  =====  ========================================

Pixel values are dimensionless, hence units ``"1"`` (``"px"`` in :data:`lab.axes.UNITS`
is a pixel *coordinate*). The four datasets are appended in that order and ``host_ns``
last, so after a crash the number of complete frames of a camera is the smallest of
their lengths (:func:`complete_frames`).

Why h5py directly, not :class:`lab.session.Session`: ``Session`` opens files with
h5py's defaults (superblock version 0, no ``libver``), and HDF5 refuses
``start_swmr_write`` on such files ("superblock version - should be at least 3").
:class:`FrameWriter` therefore takes a file made by :meth:`Session.create`, rewrites
it once with ``libver="latest"`` if needed (:func:`make_swmr_capable`, same content and
attributes), and writes ``/acquisition/cameras`` with h5py using the session's
conventions (``dims``/``units`` through :func:`lab.session_io.set_labels`).

A file whose writer was killed keeps HDF5's "open for SWMR write" flag: it opens with
``h5py.File(path, "r", swmr=True)`` but not with :meth:`Session.open`.
:func:`recover_recording` copies it into a clean file (truncating each camera to its
complete frames) so that the usual tools read it.

Examples
--------
>>> Session.create("s.h5", rig_toml=text).close()                         # doctest: +SKIP
>>> with FrameWriter("s.h5", {"cam0": (480, 640)}) as writer:           # doctest: +SKIP
...     writer.append("cam0", image, frame_id, timestamp_ns, time.monotonic_ns())
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import h5py
import numpy as np

from lab.axes import COL, FRAME, ROW
from lab.errors import DataLossError, HardwareError, InputDataError, SessionError
from lab.hdf5_filters import FRAME_COMPRESSIONS, frame_filter, register_filters
from lab.provenance import utc_now
from lab.session_io import set_labels

__all__ = [
    "CAMERAS_GROUP", "FrameWriter", "StreamSpec", "complete_frames", "make_swmr_capable",
    "recover_recording",
]

log = logging.getLogger(__name__)

#: Group holding one subgroup per camera.
CAMERAS_GROUP = "/acquisition/cameras"
#: Metadata datasets: name -> (units, extra attributes); appended after ``frames``.
_META: dict[str, tuple[str, dict[str, str]]] = {
    "frame_id": ("1", {}),
    "timestamp_ns": ("ns", {"clock": "camera"}),
    "host_ns": ("ns", {"clock": "host_monotonic"}),
}
_SENTINEL = object()


def _superblock_version(path: Path) -> int:
    with h5py.File(path, "r") as file:
        return int(file.id.get_create_plist().get_version()[0])


def _copy_file(src: h5py.File, dst_path: Path, lengths: Mapping[str, int] | None = None) -> None:
    """Copy ``src`` into a new ``libver="latest"`` file; ``lengths`` truncates cameras."""
    register_filters()   # the frames may be Blosc-compressed
    with h5py.File(dst_path, "w", libver="latest") as dst:
        for key, value in src.attrs.items():
            dst.attrs[key] = value
        for name in src:
            src.copy(src[name], dst, name=name)
        for cam, n in (lengths or {}).items():
            group = dst[f"{CAMERAS_GROUP}/{cam}"]
            for ds_name in ("frames", *_META):
                if ds_name in group and group[ds_name].shape[0] > n:
                    group[ds_name].resize(n, axis=0)


def make_swmr_capable(path: str | os.PathLike[str]) -> None:
    """Rewrite a session file with ``libver="latest"`` so it can be written in SWMR mode.

    Nothing happens if the file already has superblock version 3 or later. Otherwise its
    content and attributes are copied into a new file, which replaces the old one with
    :func:`os.replace` (the old one survives a failure).

    Raises
    ------
    SessionError
        If the file does not exist or cannot be rewritten.
    """
    path = Path(path)
    if not path.is_file():
        raise SessionError(f"session file '{path}' does not exist; create it with "
                           "Session.create first")
    if _superblock_version(path) >= 3:
        return
    tmp = path.with_name(f".{path.name}.swmr-{uuid.uuid4().hex[:12]}")
    try:
        with h5py.File(path, "r") as src:
            _copy_file(src, tmp)
        os.replace(tmp, path)
    except OSError as exc:
        raise SessionError(f"cannot prepare '{path}' for SWMR recording: {exc}") from exc
    finally:
        tmp.unlink(missing_ok=True)
    log.info("rewrote %s with HDF5 libver 'latest' for SWMR recording", path)


def complete_frames(group: h5py.Group) -> int:
    """Number of frames of one camera group whose pixels and metadata were all written.

    Parameters
    ----------
    group
        ``/acquisition/cameras/<camera>`` (refreshed first when opened with SWMR).

    Returns
    -------
    int
        The smallest length of ``frames``, ``frame_id``, ``timestamp_ns``, ``host_ns``.
    """
    lengths = []
    for name in ("frames", *_META):
        ds = group[name]
        if group.file.swmr_mode:
            ds.refresh()
        lengths.append(int(ds.shape[0]))
    return min(lengths)


def recover_recording(path: str | os.PathLike[str]) -> dict[str, int]:
    """Make the file of a killed recording readable by ordinary HDF5 readers again.

    The file is opened with ``swmr=True`` (which works despite HDF5's "open for write"
    flag), copied into a new file with every camera truncated to its complete frames,
    and the copy replaces the original (:func:`os.replace`).

    Returns
    -------
    dict of str to int
        Complete frames kept per camera.

    Raises
    ------
    SessionError
        If the file cannot be read even in SWMR mode, or cannot be rewritten.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.recover-{uuid.uuid4().hex[:12]}")
    try:
        with h5py.File(path, "r", libver="latest", swmr=True) as src:
            cams = src.get(CAMERAS_GROUP, {})
            lengths = {name: complete_frames(cams[name]) for name in cams}
            _copy_file(src, tmp, lengths)
        with h5py.File(tmp, "r+") as dst:
            dst.attrs["modified_utc"] = utc_now()
            for cam in lengths:
                dst[f"{CAMERAS_GROUP}/{cam}"].attrs["recovered"] = True
        os.replace(tmp, path)
    except OSError as exc:
        raise SessionError(f"cannot recover recording '{path}': {exc}") from exc
    finally:
        tmp.unlink(missing_ok=True)
    log.warning("recovered %s after an interrupted recording: %s", path, lengths)
    return lengths


@dataclass(frozen=True)
class StreamSpec:
    """A growable dataset recorded alongside the frames (see ``FrameWriter(streams=...)``).

    Attributes
    ----------
    dtype
        NumPy dtype of the values.
    row_shape
        Shape of one row (``()`` for a 1-D stream).
    dims
        Axis names, the first being the growing one.
    units
        Units (``lab.axes`` vocabulary).
    attrs
        Extra attributes.
    chunk_rows
        Rows per HDF5 chunk.
    """

    dtype: Any
    row_shape: tuple[int, ...]
    dims: tuple[str, ...]
    units: str
    attrs: Mapping[str, Any] = field(default_factory=dict)
    chunk_rows: int = 4096


class _Stream:
    def __init__(self, ds: h5py.Dataset) -> None:
        self.ds = ds
        self.pending: list[np.ndarray] = []
        self.lock = threading.Lock()

    def write(self) -> None:
        with self.lock:
            pending, self.pending = self.pending, []
        if pending:
            rows = np.concatenate(pending)
            start = self.ds.shape[0]
            self.ds.resize(start + len(rows), axis=0)
            self.ds[start:] = rows
        self.ds.flush()


class _CameraBuffer:
    """Frames of one camera waiting to be written as one block (the arrays themselves, not
    copies: each was copied once, or handed over, when it was appended)."""

    def __init__(self, shape: tuple[int, int], capacity: int) -> None:
        self.shape = shape
        self.capacity = capacity
        self.images: list[np.ndarray] = []
        self.meta = {name: np.empty(capacity, dtype=np.int64) for name in _META}
        self.n = 0
        self.written = 0  # frames in the file
        self.dropped = 0  # frames lost to a full queue


class FrameWriter:
    """Write raw frames of several cameras into one session file, readable while recording.

    Parameters
    ----------
    path
        A session file made by :meth:`lab.session.Session.create` (rewritten once with
        ``libver="latest"`` if needed, see :func:`make_swmr_capable`); no other program
        may hold it open for writing.
    cameras
        Camera name -> image shape ``(height, width)`` in px. Each gets a new group
        ``/acquisition/cameras/<name>``, which must not exist yet.
    flush_interval_s
        The file is flushed (data and metadata made visible to SWMR readers and durable
        against a crash of this process) at least this often while frames arrive, s.
    buffer_frames
        Frames held in memory per camera before they are written as one block.
    chunk_frames
        Frames per HDF5 chunk of ``frames``. The default, one frame per chunk, is written
        with ``write_direct_chunk`` (raw) or through the filter (``compression``).
    threaded
        Write from a background thread fed by a bounded queue; :meth:`append` then
        never blocks on the disk and a full queue drops the frame (counted in
        :attr:`dropped`). Otherwise :meth:`append` writes synchronously.
    queue_frames
        Capacity of that queue, frames (all cameras together).
    camera_queue_frames
        With ``threaded``: at most this many frames of one camera wait in the queue (a
        bounded queue per camera, so one camera's burst cannot starve the others); the
        default is ``queue_frames``.
    allow_drops
        With ``threaded``, whether :meth:`close` accepts dropped frames; if not it
        raises :class:`~lab.errors.DataLossError` (after closing the file).
    camera_attrs
        Optional camera name -> attributes for its group (serial, model, ...).
    on_flush
        Called after every flush with the frames written per camera (in the writer's
        thread), e.g. to update a status display.
    compression
        ``None`` (raw pixels, ``chunk_frames`` frames per chunk), ``"lzf"`` (HDF5's
        built-in lossless LZF filter) or ``"blosc"`` (Blosc-LZ4 with byte shuffle, from
        ``hdf5plugin``: about 4x faster than LZF and smaller; :mod:`lab.hdf5_filters`);
        compressed frames take one frame per chunk.
    streams
        Other growable datasets recorded alongside the frames (trigger and IMU packets):
        absolute path -> :class:`StreamSpec`. They are created before SWMR writing starts
        (HDF5 cannot create datasets afterwards), filled with :meth:`append_rows` and
        flushed with the frames, so a crash keeps them up to the last flush as well.

    Raises
    ------
    SessionError
        If the file is missing, locked, not prepared for SWMR, or a camera group exists.
    InputDataError
        If a camera name or shape is invalid.
    """

    def __init__(self, path: str | os.PathLike[str], cameras: Mapping[str, tuple[int, int]], *,
                 flush_interval_s: float = 1.0, buffer_frames: int = 32,
                 chunk_frames: int | None = None, threaded: bool = False,
                 queue_frames: int = 256, allow_drops: bool = False,
                 camera_queue_frames: int | None = None,
                 camera_attrs: Mapping[str, Mapping[str, Any]] | None = None,
                 on_flush: Callable[[dict[str, int]], None] | None = None,
                 compression: str | None = None,
                 streams: Mapping[str, StreamSpec] | None = None) -> None:
        self.path = Path(path)
        if compression not in FRAME_COMPRESSIONS:
            raise InputDataError(f"frame compression must be one of {FRAME_COMPRESSIONS}, got {compression!r}")
        self.compression = compression
        self._frame_filter = frame_filter(compression)   # DependencyError without hdf5plugin
        if not cameras:
            raise InputDataError("FrameWriter needs at least one camera")
        shapes: dict[str, tuple[int, int]] = {}
        for name, shape in cameras.items():
            if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
                raise InputDataError(f"camera name {name!r} must be a non-empty str without '/' "
                                     "that does not start with '.'")
            shape_t = tuple(int(n) for n in shape)
            if len(shape_t) != 2 or min(shape_t) < 1:
                raise InputDataError(f"camera {name!r}: image shape must be (height, width) "
                                     f"with positive sizes, got {tuple(shape)}")
            shapes[name] = (shape_t[0], shape_t[1])
        if flush_interval_s <= 0 or buffer_frames < 1 or queue_frames < 1:
            raise ValueError("flush_interval_s, buffer_frames and queue_frames must be positive")
        self.flush_interval_s = float(flush_interval_s)
        self._allow_drops = allow_drops
        self._on_flush = on_flush
        self._buffers = {name: _CameraBuffer(s, buffer_frames) for name, s in shapes.items()}
        self._lock = threading.Lock()  # guards the h5py objects and buffers
        self._count_lock = threading.Lock()  # guards the per-camera queue counts
        self._closed = False
        self._error: BaseException | None = None
        self.flush_count = 0

        make_swmr_capable(self.path)
        try:
            self._file = h5py.File(self.path, "r+", libver="latest")
        except OSError as exc:
            raise SessionError(f"cannot open session '{self.path}' for recording: {exc}") from exc
        try:
            chunk = 1 if compression or chunk_frames is None else chunk_frames
            self._ds = self._create_datasets(shapes, chunk, camera_attrs or {})
            self._streams = self._create_streams(streams or {})
            self._file.attrs["modified_utc"] = utc_now()
            self._file.flush()
            self._file.swmr_mode = True
        except BaseException:
            self._file.close()
            raise
        self._last_flush = time.monotonic()
        self._flush_cost = 0.0  # duration of the last flush, s: the next one starts that much earlier
        self._queue: queue.Queue[Any] | None = None
        self._thread: threading.Thread | None = None
        if threaded:
            self._queue = queue.Queue(maxsize=queue_frames)
            self._camera_limit = int(camera_queue_frames or queue_frames)
            self._queued = dict.fromkeys(shapes, 0)  # frames of each camera in the queue
            self._thread = threading.Thread(target=self._run, name="frame-writer", daemon=True)
            self._thread.start()
        log.info("recording %d camera(s) into %s (SWMR, %s)", len(shapes), self.path,
                 "threaded" if threaded else "synchronous")

    def _create_datasets(self, shapes: Mapping[str, tuple[int, int]], chunk: int,
                         camera_attrs: Mapping[str, Mapping[str, Any]]
                         ) -> dict[str, dict[str, h5py.Dataset]]:
        out: dict[str, dict[str, h5py.Dataset]] = {}
        for name, (height, width) in shapes.items():
            where = f"{CAMERAS_GROUP}/{name}"
            if where in self._file:
                raise SessionError(f"'{where}' already exists in '{self.path}'; raw "
                                   "acquisition data are never rewritten (use a new session)")
            group = self._file.create_group(where)
            group.attrs.update({"height": height, "width": width, "pixel_format": "Mono8"})
            group.attrs.update(dict(camera_attrs.get(name, {})))
            frames = group.create_dataset("frames", shape=(0, height, width),
                                          maxshape=(None, height, width), dtype=np.uint8,
                                          chunks=(chunk, height, width),
                                          **self._frame_filter)
            set_labels(frames, (FRAME, ROW, COL), "1")
            out[name] = {"frames": frames}
            for meta, (units, attrs) in _META.items():
                ds = group.create_dataset(meta, shape=(0,), maxshape=(None,), dtype=np.int64,
                                          chunks=(max(chunk, 1024),))
                set_labels(ds, (FRAME,), units)
                ds.attrs.update(attrs)
                out[name][meta] = ds
        return out

    def _create_streams(self, specs: Mapping[str, StreamSpec]) -> dict[str, _Stream]:
        out: dict[str, _Stream] = {}
        for where, spec in specs.items():
            if not where.startswith("/acquisition/") or where in self._file:
                raise SessionError(f"stream '{where}' in '{self.path}' must be a new dataset "
                                   "under /acquisition")
            ds = self._file.create_dataset(where, shape=(0, *spec.row_shape),
                                           maxshape=(None, *spec.row_shape), dtype=spec.dtype,
                                           chunks=(spec.chunk_rows, *spec.row_shape))
            set_labels(ds, spec.dims, spec.units)
            ds.attrs.update(dict(spec.attrs))
            out[where] = _Stream(ds)
        return out

    # ------------------------------------------------------------------ public API

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    @property
    def cameras(self) -> dict[str, tuple[int, int]]:
        """Camera name -> image shape (height, width), px."""
        return {name: buf.shape for name, buf in self._buffers.items()}

    @property
    def dropped(self) -> dict[str, int]:
        """Frames lost per camera because the writer queue was full (threaded mode)."""
        return {name: buf.dropped for name, buf in self._buffers.items()}

    @property
    def queue_fill(self) -> float:
        """Fraction of the threaded writer's queue in use (0 when synchronous)."""
        if self._queue is None:
            return 0.0
        return self._queue.qsize() / max(self._queue.maxsize, 1)

    @property
    def camera_queue_fill(self) -> dict[str, float]:
        """Camera name -> fraction of its own share of the queue in use, 0..1 (0 when
        synchronous); a camera at 1 loses its next frames."""
        if self._queue is None:
            return dict.fromkeys(self._buffers, 0.0)
        with self._count_lock:
            return {name: count / max(self._camera_limit, 1) for name, count in self._queued.items()}

    @property
    def written(self) -> dict[str, int]:
        """Frames in the file per camera (written, not necessarily flushed yet)."""
        return {name: buf.written for name, buf in self._buffers.items()}

    def append(self, camera: str, image: np.ndarray, frame_id: int, timestamp_ns: int,
               host_ns: int, *, copy: bool = True) -> None:
        """Add one frame.

        Parameters
        ----------
        camera
            One of the names given at construction.
        image
            (height, width) uint8 pixels of that camera.
        frame_id
            The camera's hardware frame id, stored as int64 unchanged (not unwrapped).
        timestamp_ns
            Camera clock at exposure, ns.
        host_ns
            Host monotonic clock when the frame was received, ns.
        copy
            Threaded mode: queue a copy of ``image`` (``False``: the caller hands the
            array over and must not change it afterwards, which saves a copy per frame).

        Raises
        ------
        SessionError
            If the writer is closed.
        InputDataError
            If ``camera`` is unknown.
        HardwareError
            If the image has the wrong shape or dtype (the camera delivers something
            other than it was configured for).
        DataLossError
            If the background writer failed (the error it met is chained).
        """
        if self._closed:
            raise SessionError(f"FrameWriter for '{self.path}' is closed; cannot append a "
                               f"frame of camera {camera!r}")
        self._raise_thread_error()
        buf = self._buffers.get(camera)
        if buf is None:
            raise InputDataError(f"unknown camera {camera!r}; this recording has "
                                 f"{sorted(self._buffers)}")
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 \
                or image.shape != buf.shape:
            got = (f"{image.dtype} array of shape {image.shape}"
                   if isinstance(image, np.ndarray) else type(image).__name__)
            raise HardwareError(f"camera {camera!r} delivered a {got}; expected uint8 of shape "
                                f"{buf.shape} (height, width) as configured")
        meta = (int(frame_id), int(timestamp_ns), int(host_ns))
        if self._queue is None:
            with self._lock:
                self._put(camera, image.copy(), meta)  # the caller may reuse its array
                self._maybe_flush()
            return
        with self._count_lock:
            room = self._queued[camera] < self._camera_limit
            if room:
                self._queued[camera] += 1
        try:
            if not room:
                raise queue.Full
            self._queue.put_nowait((camera, image.copy() if copy else image, meta))
        except queue.Full:
            if room:
                with self._count_lock:
                    self._queued[camera] -= 1
            buf.dropped += 1
            if buf.dropped == 1 or buf.dropped % 100 == 0:
                log.warning("writer queue full: dropped frame %d of camera %s (%d dropped)",
                            meta[0], camera, buf.dropped)

    def append_rows(self, stream: str, rows: np.ndarray) -> None:
        """Add rows to one of the ``streams`` (written at the next flush; thread-safe).

        Parameters
        ----------
        stream
            Its absolute path as given at construction.
        rows
            (n, *row_shape) values of the stream's dtype (converted).
        """
        if self._closed:
            raise SessionError(f"FrameWriter for '{self.path}' is closed; cannot append to {stream}")
        target = self._streams.get(stream)
        if target is None:
            raise InputDataError(f"unknown stream {stream!r}; this recording has {sorted(self._streams)}")
        rows = np.asarray(rows, dtype=target.ds.dtype)
        if rows.shape[1:] != target.ds.shape[1:]:
            raise InputDataError(f"rows for {stream} must have shape (n, *{target.ds.shape[1:]}), "
                                 f"got {rows.shape}")
        with target.lock:  # not the writer's lock: the serial reader must never wait on the disk
            target.pending.append(rows)

    def flush(self) -> None:
        """Write all buffered frames and flush the file now (synchronous mode, or in the
        threaded mode the frames the thread has already taken from the queue)."""
        if self._closed:
            raise SessionError(f"FrameWriter for '{self.path}' is closed; cannot flush")
        with self._lock:
            self._flush()

    def close(self) -> None:
        """Write everything still buffered or queued, flush and close; twice is harmless.

        Afterwards the file is reopened once without SWMR to set ``modified_utc`` and
        the per-camera attributes ``frame_count`` and ``writer_dropped_frames``.

        Raises
        ------
        DataLossError
            If frames were dropped (threaded, ``allow_drops=False``) or the background
            writer failed; the file is closed first.
        """
        if self._closed:
            return
        self._closed = True
        if self._thread is not None and self._queue is not None:
            self._queue.put(_SENTINEL)
            self._thread.join()
        try:
            if self._error is None:
                with self._lock:
                    self._flush()
        except (OSError, RuntimeError) as exc:
            self._error = exc
        finally:
            try:
                self._file.close()
            except (OSError, RuntimeError) as exc:
                self._error = self._error or exc
        try:
            with h5py.File(self.path, "r+") as file:
                file.attrs["modified_utc"] = utc_now()
                for name, buf in self._buffers.items():
                    group = file[f"{CAMERAS_GROUP}/{name}"]
                    group.attrs["frame_count"] = buf.written
                    group.attrs["writer_dropped_frames"] = buf.dropped
        except (OSError, RuntimeError) as exc:  # e.g. the disk filled up
            self._raise_thread_error()
            raise DataLossError(f"closing recording '{self.path}' failed: {exc}; frames after the "
                                "last flush may be lost (acq.frame_writer.recover_recording "
                                "keeps every complete frame)") from exc
        log.info("closed recording %s: frames %s, dropped %s", self.path, self.written,
                 self.dropped)
        self._raise_thread_error()
        lost = {k: v for k, v in self.dropped.items() if v}
        if lost and not self._allow_drops:
            raise DataLossError(f"recording '{self.path}' dropped frames because the writer "
                                f"could not keep up (per camera: {lost}); use a faster disk "
                                "(see acq.disk_check) or a larger queue")

    # ------------------------------------------------------------------ internals

    def _raise_thread_error(self) -> None:
        if self._error is not None:
            raise DataLossError(f"writing frames to '{self.path}' failed: {self._error}; "
                                "frames after the last flush are lost") from self._error

    def _put(self, camera: str, image: np.ndarray, meta: tuple[int, int, int]) -> None:
        buf = self._buffers[camera]
        buf.images.append(image)
        for name, value in zip(_META, meta):
            buf.meta[name][buf.n] = value
        buf.n += 1
        if buf.n == buf.capacity:
            self._write(camera)

    def _write(self, camera: str) -> None:
        """Append the buffer of one camera to its datasets (pixels first, host_ns last)."""
        buf = self._buffers[camera]
        if not buf.n:
            return
        start, stop = buf.written, buf.written + buf.n
        ds = self._ds[camera]
        frames = ds["frames"]
        frames.resize(stop, axis=0)
        if frames.chunks[0] == 1 and self.compression is None:
            # one raw chunk per frame, handed to HDF5 as is: ~10x faster than a slab write
            for i, image in enumerate(buf.images):
                frames.id.write_direct_chunk((start + i, 0, 0), np.ascontiguousarray(image))
        else:
            frames[start:stop] = np.stack(buf.images)
        buf.images.clear()
        for name in _META:
            ds[name].resize(stop, axis=0)
            ds[name][start:stop] = buf.meta[name][:buf.n]
        buf.written, buf.n = stop, 0

    def _flush_due_in(self) -> float:
        """Seconds until the next flush must start so that it completes within the interval."""
        return self.flush_interval_s - self._flush_cost - (time.monotonic() - self._last_flush)

    def _maybe_flush(self) -> None:
        if self._flush_due_in() <= 0:
            self._flush()

    def _flush(self) -> None:
        started = time.monotonic()
        for camera in self._buffers:
            self._write(camera)
        for datasets in self._ds.values():
            for name in ("frames", *_META):
                datasets[name].flush()
        for stream in self._streams.values():
            stream.write()
        self._file.flush()
        self._last_flush = time.monotonic()
        # a slow flush (much to write, a busy disk) starts the next one earlier, at most by
        # half the interval
        self._flush_cost = min(max(self._last_flush - started, 0.8 * self._flush_cost),
                               0.5 * self.flush_interval_s)  # a slowly decaying maximum
        self.flush_count += 1
        if self._on_flush is not None:
            self._on_flush(self.written)

    def _run(self) -> None:
        assert self._queue is not None
        try:
            while True:
                timeout = max(0.0, self._flush_due_in())
                try:
                    item = self._queue.get(timeout=timeout)
                except queue.Empty:
                    item = None
                if item is _SENTINEL:
                    return
                with self._lock:
                    if item is not None:
                        with self._count_lock:
                            self._queued[item[0]] -= 1
                        self._put(*item)
                    self._maybe_flush()
        except BaseException as exc:  # noqa: BLE001 - reported by append/close
            log.error("frame writer thread failed: %s", exc)
            self._error = exc
            # keep draining so producers never block on a dead writer
            while True:
                try:
                    if self._queue.get(timeout=0.1) is _SENTINEL:
                        return
                except queue.Empty:
                    if self._closed:
                        return
