"""VideoWriter (ffmpeg pipe): pixel-exact round trips of the lossless codecs, x264 within a
tolerance, exact decoded frame counts, input checks and missing ffmpeg / encoders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import acq.video_writer as vw
from acq.video_writer import (
    CODECS,
    VideoWriter,
    count_video_frames,
    probe_video,
    read_video_frames,
)
from lab.errors import DependencyError, HardwareError, InputDataError


def structured(n: int, shape: tuple[int, int], dtype: type = np.uint8) -> np.ndarray:
    """Smooth gradients with a bright square moving one pixel per frame, frame id in row 0."""
    height, width = shape
    top = 255 if dtype is np.uint8 else 65535
    rows, cols = np.mgrid[0:height, 0:width]
    frames = np.empty((n, height, width), dtype=dtype)
    for i in range(n):
        img = (rows * (top * 0.6) / height + cols * (top * 0.3) / width).astype(np.float64)
        r, c = 4 + i % (height - 12), 4 + (2 * i) % (width - 12)
        img[r:r + 8, c:c + 8] = top
        frames[i] = img.astype(dtype)
    return frames


def noise(n: int, shape: tuple[int, int], dtype: type = np.uint8, seed: int = 0) -> np.ndarray:
    top = np.iinfo(dtype).max
    return np.random.default_rng(seed).integers(0, top, (n, *shape), endpoint=True, dtype=dtype)


def write(path: Path, frames: np.ndarray, codec: str, pixel_format: str = "Mono8") -> int:
    _, height, width = frames.shape
    with VideoWriter(path, width, height, codec=codec, pixel_format=pixel_format, fps=200.0) as video:
        for frame in frames:
            video.write(frame)
    return video.close()


@pytest.mark.parametrize("codec", ["ffv1", "magicyuv"])
@pytest.mark.parametrize("kind", ["noise", "structured"])
def test_lossless_round_trip_is_pixel_exact(tmp_path: Path, codec: str, kind: str) -> None:
    shape = (48, 70)
    frames = noise(23, shape) if kind == "noise" else structured(23, shape)
    path = tmp_path / f"v{CODECS[codec].suffix}"
    assert write(path, frames, codec) == 23
    assert count_video_frames(path) == 23
    back = read_video_frames(path)
    assert back.dtype == np.uint8 and back.shape == frames.shape
    np.testing.assert_array_equal(back, frames)
    info = probe_video(path)
    assert (info["width"], info["height"], info["pix_fmt"]) == (70, 48, "gray")


def test_ffv1_odd_size_and_blocks(tmp_path: Path) -> None:
    frames = noise(10, (31, 45), seed=3)
    path = tmp_path / "odd.mkv"
    with VideoWriter(path, 45, 31, codec="ffv1") as video:
        video.write_frames(frames[:7])
        video.write(frames[7])
        video.write_frames(frames[8:])
    assert video.frames_written == 10
    np.testing.assert_array_equal(read_video_frames(path), frames)
    np.testing.assert_array_equal(read_video_frames(path, [9, 0, 4, 4]), frames[[9, 0, 4, 4]])
    with pytest.raises(InputDataError, match="has 10 frame"):
        read_video_frames(path, [10])


def test_ffv1_mono16_round_trip(tmp_path: Path) -> None:
    frames = np.concatenate([noise(6, (40, 64), np.uint16), structured(6, (40, 64), np.uint16)])
    path = tmp_path / "deep.mkv"
    assert write(path, frames, "ffv1", "Mono16") == 12
    back = read_video_frames(path)
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, frames)


@pytest.mark.parametrize("codec", ["magicyuv", "x264"])
def test_16_bit_only_with_ffv1(tmp_path: Path, codec: str) -> None:
    with pytest.raises(InputDataError, match="ffv1"):
        VideoWriter(tmp_path / "v", 64, 48, codec=codec, pixel_format="Mono16")


def test_x264_is_close_and_keeps_every_frame(tmp_path: Path) -> None:
    frames = structured(41, (64, 96))
    path = tmp_path / "view.mp4"
    assert write(path, frames, "x264") == 41
    assert count_video_frames(path) == 41
    back = read_video_frames(path)
    assert back.shape == frames.shape
    error = np.abs(back.astype(np.int16) - frames.astype(np.int16))
    assert error.mean() < 1.5, error.mean()
    assert np.percentile(error, 99) <= 8
    # frame order is kept: each decoded frame is closest to its own original
    dist = np.abs(back[:, None].astype(np.int16) - frames[None].astype(np.int16)).mean(axis=(2, 3))
    np.testing.assert_array_equal(dist.argmin(axis=1), np.arange(41))


@pytest.mark.parametrize("n", [1, 2, 57])
def test_count_video_frames_is_exact(tmp_path: Path, n: int) -> None:
    path = tmp_path / "n.mkv"
    write(path, structured(n, (32, 32)), "magicyuv")
    assert count_video_frames(path) == n


def test_bad_frames_are_refused(tmp_path: Path) -> None:
    video = VideoWriter(tmp_path / "v.mkv", 64, 48, codec="ffv1")
    with pytest.raises(HardwareError, match=r"shape \(48, 64\)"):
        video.write(np.zeros((64, 48), np.uint8))
    with pytest.raises(HardwareError, match="uint16"):
        video.write(np.zeros((48, 64), np.uint16))
    with pytest.raises(HardwareError, match="list"):
        video.write([[0] * 64] * 48)  # type: ignore[arg-type]
    video.write(np.zeros((48, 64), np.uint8))
    assert video.close() == 1
    assert video.close() == 1  # twice is harmless
    with pytest.raises(InputDataError, match="closed"):
        video.write(np.zeros((48, 64), np.uint8))


def test_bad_settings_are_refused(tmp_path: Path) -> None:
    with pytest.raises(InputDataError, match="unknown video codec 'h265'"):
        VideoWriter(tmp_path / "v", 64, 48, codec="h265")
    with pytest.raises(InputDataError, match="even width and height"):
        VideoWriter(tmp_path / "v.mp4", 63, 48, codec="x264")
    with pytest.raises(InputDataError, match="pixel format"):
        VideoWriter(tmp_path / "v.mkv", 64, 48, codec="ffv1", pixel_format="RGB8")
    with pytest.raises(InputDataError, match="positive"):
        VideoWriter(tmp_path / "v.mkv", 0, 48, codec="ffv1")


def test_ffmpeg_failure_reports_its_stderr(tmp_path: Path) -> None:
    path = tmp_path / "missing-folder" / "v.mkv"
    with pytest.raises(HardwareError, match=r"(?s)ffmpeg .*v\.mkv.*No such file or directory"):
        with VideoWriter(path, 64, 48, codec="ffv1") as video:
            for _ in range(50):
                video.write(np.zeros((48, 64), np.uint8))
        video.close()


def test_abort_removes_the_file(tmp_path: Path) -> None:
    path = tmp_path / "v.mkv"
    video = VideoWriter(path, 64, 48, codec="ffv1")
    video.write(np.zeros((48, 64), np.uint8))
    video.abort()
    assert video.closed and not path.exists()


def test_missing_ffmpeg_is_a_dependency_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import imageio_ffmpeg

    def no_binary() -> str:
        raise RuntimeError("no ffmpeg exe could be found")

    monkeypatch.setattr(imageio_ffmpeg, "get_ffmpeg_exe", no_binary)
    monkeypatch.setattr(vw.shutil, "which", lambda name: None)
    with pytest.raises(DependencyError, match="imageio-ffmpeg"):
        VideoWriter(tmp_path / "v.mkv", 64, 48, codec="ffv1")
    with pytest.raises(DependencyError):
        count_video_frames(__file__)


def test_missing_encoder_is_a_dependency_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(vw, "available_encoders", lambda exe: frozenset({"ffv1"}))
    with pytest.raises(DependencyError, match="'libx264' encoder"):
        VideoWriter(tmp_path / "v.mp4", 64, 48, codec="x264")
    assert not (tmp_path / "v.mp4").exists()


def test_the_static_ffmpeg_has_every_encoder() -> None:
    encoders = vw.available_encoders(vw.find_ffmpeg())
    assert {spec.encoder for spec in CODECS.values()} <= encoders


def test_a_file_that_is_no_video(tmp_path: Path) -> None:
    path = tmp_path / "x.mkv"
    path.write_bytes(b"not a video at all" * 10)
    with pytest.raises(InputDataError, match="not a video"):
        read_video_frames(path)
    with pytest.raises(InputDataError):
        count_video_frames(path)
    with pytest.raises(InputDataError, match="does not exist"):
        count_video_frames(tmp_path / "none.mkv")
