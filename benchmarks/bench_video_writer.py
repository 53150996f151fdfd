"""Throughput of :class:`acq.video_writer.VideoWriter` for 1280x1024 Mono8 frames per codec.

Run:  .venv/bin/python benchmarks/bench_video_writer.py [--frames 200] [--repeats 3]
          [--codecs ffv1,magicyuv,x264] [--dir /tmp]

Frames imitate a camera image: a smooth scene (gradients and a few bright blobs that move
one pixel per frame) plus Gaussian sensor noise of 2 DN, 16 distinct frames cycled
(generated before timing). Each repeat writes ``--frames`` frames to a new file in
``--dir`` and times from constructing the writer to :meth:`VideoWriter.close` returning
(ffmpeg start-up and the final flush included). Printed per codec: the median frames/s
of the repeats, the min and max, MB/s of raw input, and the compression ratio (raw bytes /
file bytes). ffmpeg uses every CPU (``-threads``; ffv1 with slices).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from acq.video_writer import CODECS, VideoWriter, find_ffmpeg

WIDTH, HEIGHT = 1280, 1024


def make_frames(n: int = 16, seed: int = 0) -> np.ndarray:
    """(n, 1024, 1280) uint8 camera-like frames."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
    base = 40 + 60 * rows / HEIGHT + 40 * np.sin(cols / 90.0)
    frames = np.empty((n, HEIGHT, WIDTH), dtype=np.uint8)
    for i in range(n):
        img = base.copy()
        for k, (r, c) in enumerate(((300, 400), (600, 900), (800, 200))):
            img += 120 * np.exp(-((rows - r - i) ** 2 + (cols - c - 2 * i * (k + 1)) ** 2) / 800.0)
        img += rng.normal(0, 2.0, img.shape)
        frames[i] = np.clip(img, 0, 255).astype(np.uint8)
    return frames


def run_once(path: Path, codec: str, frames: np.ndarray, n: int) -> tuple[float, int]:
    start = time.perf_counter()
    with VideoWriter(path, WIDTH, HEIGHT, codec=codec, fps=100.0) as video:
        for i in range(n):
            video.write(frames[i % len(frames)])
    written = video.close()
    elapsed = time.perf_counter() - start
    assert written == n
    size = path.stat().st_size
    path.unlink()
    return n / elapsed, size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--codecs", default=",".join(CODECS))
    parser.add_argument("--dir", default=tempfile.gettempdir())
    args = parser.parse_args()
    frames = make_frames()
    print(f"ffmpeg {find_ffmpeg()}; {os.cpu_count()} CPUs; {args.frames} frames of "
          f"{WIDTH}x{HEIGHT} Mono8 per run, {args.repeats} runs, files in {args.dir}")
    raw_mb = WIDTH * HEIGHT / 1e6
    for codec in args.codecs.split(","):
        path = Path(args.dir) / f"bench-video{CODECS[codec].suffix}"
        rates, sizes = zip(*(run_once(path, codec, frames, args.frames)
                             for _ in range(args.repeats)))
        median = statistics.median(rates)
        ratio = args.frames * WIDTH * HEIGHT / statistics.median(sizes)
        print(f"{codec:9s} median {median:7.1f} frames/s (min {min(rates):.1f}, max "
              f"{max(rates):.1f}) = {median * raw_mb:6.1f} MB/s raw input; ratio {ratio:5.2f}")


if __name__ == "__main__":
    main()
