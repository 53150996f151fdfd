"""Transcode the raw frames of a session's cameras into video files beside the session.

For every chosen camera with a ``frames`` dataset under ``/acquisition/cameras/<cam>``
(see :mod:`acq.frame_writer`), :func:`transcode_session`

1. streams the frames in blocks of ``block_frames`` (memory stays bounded) into a
   :class:`~acq.video_writer.VideoWriter` writing a hidden temporary file in the
   output folder;
2. verifies it (unless ``verify=False``) by decoding **every** frame once: the
   decoded count must equal the stored count, and for the lossless codecs (ffv1,
   magicyuv) every decoded frame must equal the stored one pixel for pixel; for x264
   the mean absolute error over all pixels is measured and recorded;
3. computes its SHA-256 and renames it to ``<session stem>.<cam>.<codec>.<mkv|mp4>``
   (an existing file of that name is replaced only then, with ``overwrite``);
4. records on the camera group the attributes of the session contract
   (``video_file``, relative to the session's folder with ``/`` separators,
   ``video_sha256``, ``codec``) and ``video_frames``, ``video_verified`` and for lossy
   codecs ``video_mean_abs_error`` (digital numbers), then logs a ``transcode`` step.

Only attributes of the camera groups are written: the raw datasets (``frames``,
``frame_id``, ...) are never touched. A camera has one video record; replacing it
(another codec or the same) needs ``overwrite``, and the file it named is left on disk.

A session whose recording writer was killed still carries HDF5's "open for SWMR
write" flag. It is **not** recovered automatically: the flag looks the same while a
recording is still running, and :func:`acq.frame_writer.recover_recording` rewrites the
whole file (truncating incomplete frames), which the user should decide to do.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import logging
import os
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path

import h5py
import numpy as np

from acq.frame_writer import CAMERAS_GROUP
from acq.video_writer import CODECS, VideoWriter, check_encoder, iter_video_frames
from lab.errors import (
    DataLossError,
    InputDataError,
    LabError,
    MissingDataError,
    RunExistsError,
    SessionError,
)
from lab.hdf5_filters import require_filters
from lab.provenance import utc_now
from lab.session import Session

__all__ = ["DEFAULT_FPS", "TranscodeResult", "output_path", "transcode_session"]

log = logging.getLogger(__name__)

#: Container frame rate when the camera timestamps do not give one, Hz.
DEFAULT_FPS = 100.0
#: Callback ``progress(camera, frames_done, frames_total, stage)``; stage is
#: ``"encoding"`` or ``"verifying"``.
Progress = Callable[[str, int, int, str], None]


@dataclasses.dataclass(frozen=True)
class TranscodeResult:
    """One camera's video.

    Attributes
    ----------
    camera : str
        Camera name.
    path : pathlib.Path
        The video file.
    video_file : str
        Its path relative to the session's folder (as recorded).
    codec : str
        Codec name (:data:`acq.video_writer.CODECS`).
    frames : int
        Frames in the video (equal to the stored frames).
    sha256 : str
        Hex SHA-256 of the file.
    verified : bool
        Whether it was decoded and compared with the stored frames.
    mean_abs_error : float or None
        Mean absolute pixel error of a lossy codec, digital numbers (None if lossless
        or not verified).
    """

    camera: str
    path: Path
    video_file: str
    codec: str
    frames: int
    sha256: str
    verified: bool
    mean_abs_error: float | None


def output_path(session_path: Path, camera: str, codec: str, out_dir: Path | None = None) -> Path:
    """The video file of ``camera``: ``<out_dir or session folder>/<stem>.<camera>.<codec><ext>``."""
    folder = out_dir if out_dir is not None else session_path.parent
    return folder / f"{session_path.stem}.{camera}.{codec}{CODECS[codec].suffix}"


def _swmr_flag_set(path: Path) -> bool:
    """True if the file opens only in SWMR-read mode (a writer has it open or was killed)."""
    try:
        with h5py.File(path, "r", libver="latest", swmr=True):
            return True
    except OSError:
        return False


def _open_session(path: Path, mode: str) -> Session:
    try:
        return Session.open(path, mode)
    except SessionError as exc:
        if path.is_file() and "already open for write" in str(exc) and _swmr_flag_set(path):
            raise SessionError(
                f"session '{path}' is still marked as being recorded (HDF5's 'open for SWMR "
                "write' flag is set): either a recording is still writing it, or its writer "
                "was killed. If no recording is running, recover it first (this keeps every "
                "complete frame): python -c \"from acq.frame_writer import recover_recording; "
                f"recover_recording('{path}')\"") from exc
        raise


def _camera_frames(session: Session) -> dict[str, int]:
    """Camera name -> stored frames (0 when the group has no ``frames`` dataset)."""
    if not session.has(CAMERAS_GROUP):
        return {}
    out = {}
    for cam in session.children(CAMERAS_GROUP):
        frames = f"{CAMERAS_GROUP}/{cam}/frames"
        out[cam] = session.describe(frames).shape[0] if session.has(frames) else 0
    return out


def _choose_cameras(session: Session, requested: Sequence[str] | None) -> dict[str, int]:
    counts = _camera_frames(session)
    empty = sorted(cam for cam, n in counts.items() if n == 0)
    if requested:
        unknown = [cam for cam in requested if cam not in counts]
        if unknown:
            raise MissingDataError(f"session '{session.path}' has no camera "
                                   f"{', '.join(map(repr, unknown))}; its cameras are "
                                   f"{sorted(counts) or 'none'}")
        chosen = {cam: counts[cam] for cam in dict.fromkeys(requested)}
        without = [cam for cam, n in chosen.items() if n == 0]
        if without:
            raise MissingDataError(f"session '{session.path}': camera(s) {without} have no "
                                   "stored frames to transcode")
        return chosen
    chosen = {cam: n for cam, n in counts.items() if n > 0}
    if not chosen:
        detail = (f"camera(s) {empty} have no stored frames" if empty
                  else f"it has no cameras under {CAMERAS_GROUP}")
        raise MissingDataError(f"session '{session.path}' has no frames to transcode: {detail}")
    if empty:
        log.warning("%s: camera(s) %s have no stored frames; skipping them", session.path, empty)
    return chosen


def _fps(group: h5py.Group) -> float:
    """Frame rate from the median camera timestamp step, else :data:`DEFAULT_FPS`."""
    if "timestamp_ns" in group:
        ds = group["timestamp_ns"]
        stamps = np.asarray(ds[:min(len(ds), 1001)], dtype=np.int64)
        steps = np.diff(stamps)
        steps = steps[steps > 0]
        if steps.size:
            fps = 1e9 / float(np.median(steps))
            if 0.01 <= fps <= 100_000:
                return round(fps, 3)
    return DEFAULT_FPS


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _check_frames(session: Session, cam: str, codec: str) -> str:
    """Pixel format of a camera's stored frames, checked against what ``codec`` can store."""
    info = session.describe(f"{CAMERAS_GROUP}/{cam}/frames")
    shape = info.shape or ()
    where = f"'{info.path}' in '{session.path}'"
    if len(shape) != 3:
        raise InputDataError(f"{where} has shape {shape}; expected (frame, row, col)")
    formats = {"uint8": "Mono8", "uint16": "Mono16"}
    if info.dtype not in formats:
        raise InputDataError(f"{where} stores {info.dtype} pixels; only uint8 (Mono8) and "
                             "uint16 (Mono16) frames can be transcoded")
    pixel_format = formats[info.dtype]
    spec = CODECS[codec]
    if pixel_format not in spec.pixel_formats:
        raise InputDataError(f"camera {cam!r} of '{session.path}' has {pixel_format} frames, "
                             f"which codec {codec!r} cannot store; use 'ffv1'")
    if codec == "x264" and (shape[1] % 2 or shape[2] % 2):
        raise InputDataError(f"camera {cam!r} of '{session.path}' has {shape[2]} x {shape[1]} "
                             "px frames; codec 'x264' (yuv420p) needs an even width and height; "
                             "use 'ffv1' or 'magicyuv'")
    return pixel_format


def _encode(frames: h5py.Dataset, tmp: Path, codec: str, pixel_format: str, fps: float,
            block_frames: int, report: Callable[[int, str], None]) -> int:
    total, height, width = frames.shape
    writer = VideoWriter(tmp, width, height, codec=codec, pixel_format=pixel_format, fps=fps)
    try:
        for start in range(0, total, block_frames):
            writer.write_frames(frames[start:start + block_frames])
            report(min(start + block_frames, total), "encoding")
        return writer.close()
    except BaseException:
        writer.abort()
        raise


def _verify(frames: h5py.Dataset, tmp: Path, label: str, lossless: bool, block_frames: int,
            report: Callable[[int, str], None]) -> float | None:
    """Decode ``tmp`` once; check count (and pixels if lossless); return lossy MAE."""
    total = frames.shape[0]
    n = 0
    abs_err = 0.0
    with contextlib.closing(iter_video_frames(tmp, block_frames=block_frames)) as blocks:
        for block in blocks:  # closing stops ffmpeg when a check fails
            if block.shape[1:] != frames.shape[1:]:
                raise DataLossError(f"{label} decodes to frames of {block.shape[1:]} px, "
                                    f"expected {frames.shape[1:]}")
            if n + len(block) > total:
                raise DataLossError(f"{label} decodes to more than the {total} stored frames")
            stored = frames[n:n + len(block)]
            if lossless:
                bad = np.flatnonzero((block != stored).reshape(len(block), -1).any(axis=1))
                if bad.size:
                    raise DataLossError(f"{label}: decoded frame {n + int(bad[0])} differs from "
                                        "the stored one although the codec is lossless")
            else:
                diff = np.maximum(block, stored) - np.minimum(block, stored)  # |a - b|, no overflow
                abs_err += float(diff.sum(dtype=np.uint64))
            n += len(block)
            report(n, "verifying")
    if n != total:
        raise DataLossError(f"{label} decodes to {n} frame(s) but {total} are stored")
    if lossless:
        return None
    return abs_err / max(1, total * frames.shape[1] * frames.shape[2])


def transcode_session(session_path: str | os.PathLike[str], *,
                      cameras: Sequence[str] | None = None, codec: str = "ffv1",
                      out_dir: str | os.PathLike[str] | None = None, overwrite: bool = False,
                      verify: bool = True, block_frames: int = 64,
                      progress: Progress | None = None) -> list[TranscodeResult]:
    """Transcode stored camera frames into video files and record them in the session.

    Parameters
    ----------
    session_path
        The session file (must be closed by its recorder; see the module docstring).
    cameras
        Cameras to transcode; default: every camera with stored frames.
    codec
        ``"ffv1"``, ``"magicyuv"`` or ``"x264"``.
    out_dir
        Folder of the videos (created if missing); default: the session's folder.
    overwrite
        Replace existing video files and video records of these cameras.
    verify
        Decode every frame of each new video and compare with the stored frames.
    block_frames
        Frames read from the session and written to ffmpeg at a time.
    progress
        Optional ``progress(camera, done, total, stage)`` callback.

    Returns
    -------
    list of TranscodeResult
        One per camera, in the order transcoded.

    Raises
    ------
    MissingDataError
        If a camera is unknown (the message lists the cameras) or nothing has frames.
    RunExistsError
        If a video file or record exists and ``overwrite`` is false (nothing changed).
    SessionError
        If the session cannot be opened, e.g. its recording was not closed.
    DependencyError
        If ffmpeg or the codec's encoder is missing.
    DataLossError
        If a video fails verification: it is deleted; the videos of the cameras done
        before it are kept and recorded (the provenance record has status "failed").
    InputDataError
        If stored frames are neither uint8 nor uint16, or the codec cannot store them.
    """
    session_path = Path(session_path)
    if block_frames < 1:
        raise ValueError(f"block_frames must be positive, got {block_frames}")
    _, spec = check_encoder(codec)  # before any work: a missing encoder changes nothing
    folder = Path(out_dir) if out_dir is not None else session_path.parent
    started = utc_now()
    with _open_session(session_path, "r") as session:  # checks only: nothing written yet
        chosen = _choose_cameras(session, cameras)
        formats = {cam: _check_frames(session, cam, spec.name) for cam in chosen}
        targets = {cam: output_path(session_path, cam, codec, folder) for cam in chosen}
        for cam, target in targets.items():
            record = session.read_attrs(f"{CAMERAS_GROUP}/{cam}").get("video_file")
            if not overwrite and target.exists():
                raise RunExistsError(f"video file '{target}' already exists; pass "
                                     "--overwrite (overwrite=True) to replace it")
            if not overwrite and record is not None:
                raise RunExistsError(f"camera {cam!r} of '{session_path}' already records "
                                     f"video_file '{record}'; pass --overwrite "
                                     "(overwrite=True) to replace that record")
            if record is not None and \
                    (session_path.parent / str(record)).resolve() != target.resolve():
                log.warning("camera %s: the record of video '%s' will be replaced; that file "
                            "is left on disk", cam, record)
    if folder.exists() and not folder.is_dir():
        raise InputDataError(f"output folder '{folder}' is not a directory")
    folder.mkdir(parents=True, exist_ok=True)
    results: list[TranscodeResult] = []
    try:
        # Frames are read block by block with h5py (Session reads whole datasets), read-only.
        with h5py.File(session_path, "r") as file:
            for cam, total in chosen.items():
                results.append(_transcode_camera(
                    file[f"{CAMERAS_GROUP}/{cam}"], session_path, cam, total, formats[cam],
                    targets[cam], spec.name, verify, block_frames, progress))
    finally:  # the videos completed are recorded even when a later camera fails
        if results:
            _record(session_path, results, {
                "cameras": list(chosen), "codec": codec, "out_dir": str(folder),
                "overwrite": overwrite, "verify": verify}, started)
    return results


def _record(session_path: Path, results: Sequence[TranscodeResult], params: dict[str, object],
            started: str) -> None:
    """Write the video attributes of the cameras done and log the ``transcode`` step."""
    with _open_session(session_path, "r+") as session:
        outputs = []
        for result in results:
            where = f"{CAMERAS_GROUP}/{result.camera}"
            attrs: dict[str, object] = {
                "video_file": result.video_file, "video_sha256": result.sha256,
                "codec": result.codec, "video_frames": result.frames,
                "video_verified": result.verified}
            if result.mean_abs_error is not None:
                attrs["video_mean_abs_error"] = result.mean_abs_error
            session.write_attrs(where, attrs)
            outputs.append(where)
        done = {r.camera: r.video_file for r in results}
        status = "ok" if len(done) == len(params["cameras"]) else "failed"  # type: ignore[arg-type]
        session.log_step("transcode", {**params, "videos": done}, started, utc_now(), outputs,
                         status)


def _transcode_camera(group: h5py.Group, session_path: Path, cam: str, total: int,
                      pixel_format: str, target: Path, codec: str, verify: bool,
                      block_frames: int, progress: Progress | None) -> TranscodeResult:
    frames = group["frames"]
    require_filters(frames, str(session_path))
    fps = _fps(group)

    def report(done: int, stage: str) -> None:
        if progress is not None:
            progress(cam, done, total, stage)

    tmp = target.with_name(f".{target.name}.tmp-{uuid.uuid4().hex[:12]}")
    log.info("transcoding %s camera %s: %d frame(s) %s -> %s (%s, %g fps)", session_path, cam,
             total, frames.shape[1:], target, codec, fps)
    try:
        written = _encode(frames, tmp, codec, pixel_format, fps, block_frames, report)
        label = f"the {codec} video of camera {cam!r} (for '{target}')"
        mae = _verify(frames, tmp, label, CODECS[codec].lossless, block_frames, report) \
            if verify else None
        if written != total:  # VideoWriter counts what it sent: a bug if this ever differs
            raise DataLossError(f"wrote {written} of {total} frames of camera {cam!r}")
        sha = _sha256(tmp)
        os.replace(tmp, target)
    except (LabError, OSError, KeyboardInterrupt):
        tmp.unlink(missing_ok=True)
        raise
    rel = Path(os.path.relpath(target.resolve(), session_path.resolve().parent)).as_posix()
    log.info("camera %s: %s, %d frame(s), sha256 %s%s", cam, target, written, sha,
             f", mean abs error {mae:.3f} DN" if mae is not None else "")
    return TranscodeResult(cam, target, rel, codec, written, sha, verify, mae)
