"""Write camera frames to video files through an ffmpeg subprocess, and read them back.

Frames go to ffmpeg's stdin as raw pixels (``gray`` for Mono8, ``gray16le`` for Mono16);
ffmpeg encodes them with one of the codecs of :data:`CODECS`:

============  =========  ==========  ==================================================
codec         container  lossless    encoder settings
============  =========  ==========  ==================================================
``ffv1``      ``.mkv``   yes         FFV1 level 3, intra only, slices (sliced threads),
                                     slice CRCs; Mono8 and Mono16
``magicyuv``  ``.mkv``   yes         MagicYUV, gray; Mono8 only
``x264``      ``.mp4``   no          libx264, ``-preset ultrafast -crf 17``, yuv420p
                                     (for viewing); Mono8 only, even width and height
============  =========  ==========  ==================================================

Videos are frame-indexed at a constant frame rate (``fps``, only for players): the
hardware timestamps of every frame live in the session file and container timestamps
are never trusted. Readers here therefore count and return *decoded* frames in order
(ffmpeg with ``-fps_mode passthrough``, so no frame is duplicated or dropped to fit a
frame rate), never the container's metadata.

The ffmpeg binary is the static one shipped by ``imageio-ffmpeg``, else ``ffmpeg`` on
``PATH`` (:func:`find_ffmpeg`); a missing binary or encoder raises
:class:`~lab.errors.DependencyError`.

Examples
--------
>>> with VideoWriter("cam0.mkv", 1280, 1024, codec="ffv1") as video:  # doctest: +SKIP
...     for image in images:                                           # (1024, 1280) uint8
...         video.write(image)
>>> count_video_frames("cam0.mkv")                                      # doctest: +SKIP
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import logging
import os
import re
import shutil
import subprocess
import threading
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Self

import numpy as np

from lab.errors import DependencyError, HardwareError, InputDataError

__all__ = [
    "CODECS", "PIXEL_FORMATS", "CodecSpec", "VideoWriter", "check_encoder",
    "count_video_frames", "find_ffmpeg", "iter_video_frames", "probe_video",
    "read_video_frames",
]

log = logging.getLogger(__name__)

#: Camera pixel format -> (numpy dtype, ffmpeg raw pixel format).
PIXEL_FORMATS: dict[str, tuple[np.dtype, str]] = {
    "Mono8": (np.dtype(np.uint8), "gray"),
    "Mono16": (np.dtype("<u2"), "gray16le"),
}
#: FFV1 level 3 accepts these slice counts.
_FFV1_SLICES = (4, 6, 9, 12, 16, 24)
#: Lines of ffmpeg's stderr kept for error messages.
_STDERR_LINES = 40


@dataclasses.dataclass(frozen=True)
class CodecSpec:
    """How one codec of :data:`CODECS` is written."""

    name: str  #: kinelab's name of the codec ("ffv1", ...)
    encoder: str  #: the ffmpeg encoder it needs
    suffix: str  #: file name suffix of its container
    muxer: str  #: ffmpeg's name of that container format
    lossless: bool  #: whether decoded frames equal the written ones exactly
    pixel_formats: tuple[str, ...]  #: camera pixel formats it takes (:data:`PIXEL_FORMATS`)


#: The codecs a :class:`VideoWriter` can write.
CODECS: dict[str, CodecSpec] = {
    "ffv1": CodecSpec("ffv1", "ffv1", ".mkv", "matroska", True, ("Mono8", "Mono16")),
    "magicyuv": CodecSpec("magicyuv", "magicyuv", ".mkv", "matroska", True, ("Mono8",)),
    "x264": CodecSpec("x264", "libx264", ".mp4", "mp4", False, ("Mono8",)),
}


# ---------------------------------------------------------------------- the ffmpeg binary


def find_ffmpeg() -> str:
    """Path of the ffmpeg binary: imageio-ffmpeg's static build, else ``ffmpeg`` on PATH.

    Raises
    ------
    DependencyError
        If neither is available.
    """
    try:
        import imageio_ffmpeg
    except ImportError:
        imageio_ffmpeg = None
    if imageio_ffmpeg is not None:
        try:
            return str(imageio_ffmpeg.get_ffmpeg_exe())
        except RuntimeError as exc:  # package installed without a binary for this platform
            log.debug("imageio-ffmpeg has no binary: %s", exc)
    exe = shutil.which("ffmpeg")
    if exe is None:
        raise DependencyError("ffmpeg is needed to write and read videos but was not found: "
                              "install imageio-ffmpeg (pip install 'imageio-ffmpeg>=0.5', it "
                              "ships a static ffmpeg) or put an ffmpeg binary on PATH")
    return exe


@functools.lru_cache(maxsize=8)
def available_encoders(exe: str) -> frozenset[str]:
    """Names of the video encoders the ffmpeg binary ``exe`` was built with."""
    try:
        out = subprocess.run([exe, "-hide_banner", "-encoders"], capture_output=True,
                             text=True, timeout=30, check=False).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        raise DependencyError(f"cannot run ffmpeg '{exe}': {exc}") from exc
    names = set()
    for line in out.splitlines():
        parts = line.split()
        # lines look like " V....D ffv1   FFmpeg video codec #1"
        if len(parts) >= 2 and len(parts[0]) == 6 and parts[0][0] == "V":
            names.add(parts[1])
    return frozenset(names)


def check_encoder(codec: str) -> tuple[str, CodecSpec]:
    """Find ffmpeg and check it has the encoder that ``codec`` needs.

    Parameters
    ----------
    codec
        A key of :data:`CODECS`.

    Returns
    -------
    exe : str
        The ffmpeg binary.
    spec : CodecSpec
        The codec's settings.

    Raises
    ------
    InputDataError
        If ``codec`` is not one of :data:`CODECS`.
    DependencyError
        If ffmpeg is missing or lacks the encoder.
    """
    spec = CODECS.get(codec)
    if spec is None:
        raise InputDataError(f"unknown video codec {codec!r}; choose one of {sorted(CODECS)}")
    exe = find_ffmpeg()
    if spec.encoder not in available_encoders(exe):
        raise DependencyError(f"the ffmpeg at '{exe}' has no '{spec.encoder}' encoder, which "
                              f"codec {codec!r} needs; install imageio-ffmpeg (its static "
                              "ffmpeg has ffv1, magicyuv and libx264) or another ffmpeg build")
    return exe, spec


def _encoder_args(spec: CodecSpec, pix_fmt: str) -> list[str]:
    threads = max(1, os.cpu_count() or 1)
    if spec.name == "ffv1":
        slices = max(s for s in _FFV1_SLICES if s <= max(4, threads))
        return ["-c:v", "ffv1", "-level", "3", "-g", "1", "-slices", str(slices),
                "-slicecrc", "1", "-threads", str(threads), "-pix_fmt", pix_fmt]
    if spec.name == "magicyuv":
        return ["-c:v", "magicyuv", "-pix_fmt", "gray", "-threads", str(threads)]
    return ["-c:v", "libx264", "-preset", "ultrafast", "-crf", "17", "-pix_fmt", "yuv420p",
            "-threads", str(threads)]


class _StderrTail:
    """Reads a subprocess's stderr in a thread (so the pipe never fills) and keeps its tail."""

    def __init__(self, stream: IO[bytes]) -> None:
        self.lines: collections.deque[str] = collections.deque(maxlen=_STDERR_LINES)
        self._thread = threading.Thread(target=self._run, args=(stream,), daemon=True,
                                        name="ffmpeg-stderr")
        self._thread.start()

    def _run(self, stream: IO[bytes]) -> None:
        for raw in iter(stream.readline, b""):
            line = raw.decode("utf-8", "replace").rstrip()
            if line:
                self.lines.append(line)
        stream.close()

    def text(self, timeout: float = 5.0) -> str:
        self._thread.join(timeout)
        return "\n".join(self.lines) or "(ffmpeg printed nothing)"


# ---------------------------------------------------------------------- writing


class VideoWriter:
    """Encode frames into a video file with ffmpeg, frame by frame, at a constant frame rate.

    Parameters
    ----------
    path
        The video file to write (replaced if it exists). Its suffix is not used to pick
        the container: that is :attr:`CodecSpec.muxer` of ``codec``.
    width, height
        Image size, px.
    codec
        ``"ffv1"``, ``"magicyuv"`` or ``"x264"`` (:data:`CODECS`).
    pixel_format
        ``"Mono8"`` (uint8 frames) or ``"Mono16"`` (uint16 frames, ffv1 only).
    fps
        Frame rate stored in the container, Hz (for players only; frames are indexed).

    Raises
    ------
    InputDataError
        If the codec, pixel format or size is invalid or the codec cannot store it.
    DependencyError
        If ffmpeg or the codec's encoder is missing.
    HardwareError
        If ffmpeg cannot be started.
    """

    def __init__(self, path: str | os.PathLike[str], width: int, height: int, *, codec: str,
                 pixel_format: str = "Mono8", fps: float = 100.0) -> None:
        self.path = Path(path)
        self.width, self.height = int(width), int(height)
        if self.width < 1 or self.height < 1:
            raise InputDataError(f"video '{self.path}': width and height must be positive, "
                                 f"got {width} x {height}")
        if pixel_format not in PIXEL_FORMATS:
            raise InputDataError(f"video '{self.path}': unknown pixel format "
                                 f"{pixel_format!r}; expected one of {sorted(PIXEL_FORMATS)}")
        if not fps > 0:
            raise InputDataError(f"video '{self.path}': fps must be positive, got {fps}")
        exe, spec = check_encoder(codec)
        if pixel_format not in spec.pixel_formats:
            raise InputDataError(f"codec {codec!r} cannot store {pixel_format} frames "
                                 f"losslessly here; it takes {list(spec.pixel_formats)} "
                                 "(use codec 'ffv1' for 16-bit frames)")
        if spec.name == "x264" and (self.width % 2 or self.height % 2):
            raise InputDataError(f"codec 'x264' (yuv420p) needs an even width and height, got "
                                 f"{self.width} x {self.height}; use 'ffv1' or 'magicyuv'")
        self.codec = spec.name
        self.pixel_format = pixel_format
        self.fps = float(fps)
        self.lossless = spec.lossless
        self._dtype, pix_fmt = PIXEL_FORMATS[pixel_format]
        self._frames = 0
        self._closed = False
        cmd = [exe, "-hide_banner", "-loglevel", "warning", "-nostats", "-y",
               "-f", "rawvideo", "-pix_fmt", pix_fmt, "-s", f"{self.width}x{self.height}",
               "-framerate", f"{self.fps:.6g}", "-i", "pipe:0", "-an", "-map_metadata", "-1",
               *_encoder_args(spec, pix_fmt), "-fps_mode", "passthrough",
               "-f", spec.muxer, str(self.path)]
        log.debug("starting %s", " ".join(cmd))
        try:
            self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.PIPE, bufsize=0)
        except OSError as exc:
            raise HardwareError(f"cannot start ffmpeg '{exe}' to write '{self.path}': "
                                f"{exc}") from exc
        assert self._proc.stdin is not None and self._proc.stderr is not None
        self._stdin = self._proc.stdin
        self._stderr = _StderrTail(self._proc.stderr)

    # ------------------------------------------------------------------ API

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
            return
        try:  # finish what was written, but do not hide the error that ended the block
            self.close()
        except Exception as error:  # noqa: BLE001 - the original exception propagates
            log.error("closing video %s after an error also failed: %s", self.path, error)

    @property
    def frames_written(self) -> int:
        """Frames handed to ffmpeg so far."""
        return self._frames

    @property
    def closed(self) -> bool:
        """True after :meth:`close` or :meth:`abort`."""
        return self._closed

    def write(self, image: np.ndarray) -> None:
        """Encode one frame: (height, width) pixels, uint8 for Mono8 or uint16 for Mono16.

        Raises
        ------
        HardwareError
            If the image has the wrong shape or dtype (the camera delivers something
            other than it was configured for), or ffmpeg stopped.
        InputDataError
            If the writer is closed.
        """
        self._check(image, (self.height, self.width), "(height, width)")
        self._send(image[np.newaxis])

    def write_frames(self, images: np.ndarray) -> None:
        """Encode a block of frames, (frame, row, col) pixels; raises as :meth:`write`."""
        self._check(images, (-1, self.height, self.width), "(n, height, width)")
        self._send(images)

    def _check(self, data: object, shape: tuple[int, ...], dims: str) -> None:
        if self._closed:
            raise InputDataError(f"video writer for '{self.path}' is closed")
        if isinstance(data, np.ndarray) and data.ndim == len(shape) \
                and all(s in (-1, n) for s, n in zip(shape, data.shape)) \
                and data.dtype.kind == "u" and data.dtype.itemsize == self._dtype.itemsize:
            return
        got = (f"{data.dtype} array of shape {data.shape}" if isinstance(data, np.ndarray)
               else type(data).__name__)
        want = str(shape).replace("-1", "n")
        raise HardwareError(f"video '{self.path}' got a {got}; expected {self._dtype.name} of "
                            f"shape {want} {dims} ({self.pixel_format})")

    def _send(self, images: np.ndarray) -> None:
        data = np.ascontiguousarray(images, dtype=self._dtype)
        try:
            self._stdin.write(memoryview(data).cast("B"))
        except (BrokenPipeError, ValueError, OSError) as exc:
            self._proc.wait()
            raise HardwareError(f"ffmpeg stopped while writing '{self.path}' (exit code "
                                f"{self._proc.returncode}) after {self._frames} frame(s):\n"
                                f"{self._stderr.text()}") from exc
        self._frames += data.shape[0]

    def close(self, timeout_s: float = 600.0) -> int:
        """Finish the file: close ffmpeg's input and wait for it; twice is harmless.

        Parameters
        ----------
        timeout_s
            Longest wait for ffmpeg to encode what it still holds, s.

        Returns
        -------
        int
            Frames written.

        Raises
        ------
        HardwareError
            If ffmpeg failed or did not finish in time; the message ends with the tail
            of its stderr.
        """
        if self._closed:
            return self._frames
        self._closed = True
        try:
            self._stdin.close()
        except OSError:
            pass  # ffmpeg already gone: its exit code tells
        try:
            code = self._proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired as exc:
            self._proc.kill()
            self._proc.wait()
            raise HardwareError(f"ffmpeg did not finish '{self.path}' within {timeout_s:g} s; "
                                f"killed it:\n{self._stderr.text()}") from exc
        tail = self._stderr.text()
        if code != 0:
            raise HardwareError(f"ffmpeg failed writing '{self.path}' (exit code {code}) after "
                                f"{self._frames} frame(s):\n{tail}")
        log.info("wrote %d frame(s) to %s (%s)", self._frames, self.path, self.codec)
        return self._frames

    def abort(self) -> None:
        """Stop ffmpeg at once and delete the partial file (for a failed transcode)."""
        if not self._closed:
            self._closed = True
            self._proc.kill()
            try:
                self._stdin.close()
            except OSError:
                pass
            self._proc.wait()
        self.path.unlink(missing_ok=True)


# ---------------------------------------------------------------------- reading


_STREAM_RE = re.compile(r"Stream #\d+:\d+.*?: Video: (?P<codec>\w+).*?, (?P<pix>[a-z0-9]+)"
                        r"(?:\([^)]*\))?, (?P<w>\d+)x(?P<h>\d+)")


def probe_video(path: str | os.PathLike[str]) -> dict[str, object]:
    """Codec, pixel format and size of a video's first video stream (from ffmpeg's header dump).

    Returns
    -------
    dict
        ``codec`` (str, ffmpeg's decoder name), ``pix_fmt`` (str), ``width`` and
        ``height`` (int, px).

    Raises
    ------
    InputDataError
        If the file is missing or ffmpeg finds no video stream in it.
    DependencyError
        If ffmpeg is missing.
    """
    path, exe = _video_and_ffmpeg(path)
    proc = subprocess.run([exe, "-hide_banner", "-nostdin", "-i", str(path)],
                          capture_output=True, text=True, errors="replace", timeout=60,
                          check=False)
    match = _STREAM_RE.search(proc.stderr)
    if match is None:
        tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
        raise InputDataError(f"'{path}' is not a video ffmpeg can read:\n{tail}")
    return {"codec": match["codec"], "pix_fmt": match["pix"], "width": int(match["w"]),
            "height": int(match["h"])}


def _video_and_ffmpeg(path: str | os.PathLike[str]) -> tuple[Path, str]:
    """An existing video file and the ffmpeg to read it with (InputDataError, DependencyError)."""
    path = Path(path)
    if not path.is_file():
        raise InputDataError(f"video file '{path}' does not exist")
    return path, find_ffmpeg()


def _decode_cmd(exe: str, path: Path, out: Sequence[str]) -> list[str]:
    return [exe, "-hide_banner", "-nostdin", "-loglevel", "error", "-threads", "0",
            "-i", str(path), "-map", "0:v:0", "-an", "-fps_mode", "passthrough", *out]


def count_video_frames(path: str | os.PathLike[str]) -> int:
    """Number of frames in a video, by decoding every frame (not the container's metadata).

    Raises
    ------
    InputDataError
        If ffmpeg cannot decode the file.
    DependencyError
        If ffmpeg is missing.
    """
    path, exe = _video_and_ffmpeg(path)
    cmd = _decode_cmd(exe, path, ["-f", "null", "-progress", "pipe:1", "-nostats", "-"])
    proc = subprocess.run(cmd, capture_output=True, text=True, errors="replace", check=False)
    if proc.returncode != 0:
        raise InputDataError(f"ffmpeg cannot decode '{path}':\n{proc.stderr.strip()[-2000:]}")
    counts = re.findall(r"^frame=(\d+)$", proc.stdout, flags=re.MULTILINE)
    if not counts:
        raise InputDataError(f"ffmpeg reported no frame count for '{path}'")
    return int(counts[-1])


def iter_video_frames(path: str | os.PathLike[str], *, block_frames: int = 1
                      ) -> Iterator[np.ndarray]:
    """Decode a video in order, yielding blocks of gray frames (bounded memory).

    Parameters
    ----------
    path
        A video file (one video stream).
    block_frames
        Frames per yielded block; the last block may be shorter.

    Yields
    ------
    numpy.ndarray
        (frame, row, col) uint8, or uint16 for 16-bit videos (gray16le, ffv1).

    Raises
    ------
    InputDataError
        If ffmpeg cannot decode the file or it ends inside a frame.
    DependencyError
        If ffmpeg is missing.
    """
    info = probe_video(path)
    width, height = int(info["width"]), int(info["height"])  # type: ignore[call-overload]
    deep = "16" in str(info["pix_fmt"])
    dtype, pix_fmt = PIXEL_FORMATS["Mono16" if deep else "Mono8"]
    frame_bytes = width * height * dtype.itemsize
    exe = find_ffmpeg()
    cmd = _decode_cmd(exe, Path(path), ["-f", "rawvideo", "-pix_fmt", pix_fmt, "pipe:1"])
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    stderr = _StderrTail(proc.stderr)
    try:
        while True:
            buf = np.empty((block_frames, height, width), dtype=dtype)
            view = memoryview(buf).cast("B")
            got = 0
            while got < len(view):
                n = proc.stdout.readinto(view[got:])
                if not n:
                    break
                got += n
            if got % frame_bytes:
                proc.wait()
                raise InputDataError(f"decoding '{path}' ended inside a frame "
                                     f"({got % frame_bytes} of {frame_bytes} bytes):\n"
                                     f"{stderr.text()}")
            if got:
                yield buf[:got // frame_bytes]
            if got < len(view):
                break
        code = proc.wait()
        if code != 0:
            raise InputDataError(f"ffmpeg cannot decode '{path}' (exit code {code}):\n"
                                 f"{stderr.text()}")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()


def read_video_frames(path: str | os.PathLike[str], indices: Iterable[int] | None = None
                      ) -> np.ndarray:
    """Decode a video and return all of its frames, or those at ``indices`` (for checks).

    Parameters
    ----------
    path
        A video file.
    indices
        0-based frame indices (any order, repeats allowed); all frames if None.

    Returns
    -------
    numpy.ndarray
        (frame, row, col) gray pixels, uint8 (uint16 for 16-bit videos), in the order
        of ``indices``.

    Raises
    ------
    InputDataError
        If an index is past the end of the video, or it cannot be decoded.
    """
    if indices is None:
        blocks = list(iter_video_frames(path, block_frames=32))
        if not blocks:
            raise InputDataError(f"video '{path}' has no frames")
        return np.concatenate(blocks)
    wanted = [int(i) for i in indices]
    if any(i < 0 for i in wanted):
        raise InputDataError(f"frame indices must be >= 0, got {min(wanted)}")
    needed = set(wanted)
    found: dict[int, np.ndarray] = {}
    last = max(needed, default=-1)
    n = 0
    blocks = iter_video_frames(path, block_frames=16)
    try:
        for block in blocks:
            for frame in block:
                if n in needed:
                    found[n] = frame.copy()
                n += 1
            if n > last:
                break
    finally:
        blocks.close()  # stops ffmpeg when the last wanted frame came before the end
    if len(found) < len(needed):
        raise InputDataError(f"video '{path}' has {n} frame(s); frame {last} was asked for")
    if not wanted:
        raise InputDataError("no frame indices given")
    return np.stack([found[i] for i in wanted])
