"""Sustained capture of the simulated rig, and the writer options' throughput.

Capture: ``lab capture``'s path (``lab.workflows.capture.capture_session``) on the built-in
4-camera rig (1280 x 1024 Mono8 at 100 Hz: 524 MB/s of pixels), cameras rendering the
simulated animal in real time, the Teensy firmware simulator (or the Python twin), two IMUs
at 1 kHz. Reports per run: frames stored of those expected, losses (camera-side and writer
queue), CPU use of the whole process tree (cores), the rate written to disk, and the
latency from a frame's arrival on the host to the flush that made it durable.

Writers: frames/s of the SWMR ``FrameWriter`` alone (synchronous / threaded, raw / LZF / Blosc) on
rendered frames, as fast as it goes, median of ``--repeats``.

    .venv/bin/python benchmarks/bench_capture.py capture --video lzf --duration 60 --repeats 3
    .venv/bin/python benchmarks/bench_capture.py writers --frames 400 --repeats 3
    .venv/bin/python benchmarks/bench_capture.py writers --frames 400 --repeats 3 --scene board
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "rigs" / "sim-4cam.toml"


def _cpu_s() -> float:
    self_ = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return self_.ru_utime + self_.ru_stime + kids.ru_utime + kids.ru_stime


def capture_once(video: str, duration: float, folder: Path, firmware_sim: bool) -> dict[str, float]:
    from lab.rig import parse_rig
    from lab.workflows.capture import CaptureOptions, capture_session

    text = re.sub(r'^video = "[a-z0-9]+"', f'video = "{video}"', RIG.read_text(), count=1, flags=re.M)
    rig = parse_rig(text, source=str(RIG), base_dir=RIG.parent)
    out = folder / f"bench-{video}.h5"
    flushes: list[tuple[int, dict[str, int]]] = []
    cpu0, t0 = _cpu_s(), time.monotonic()
    summary = capture_session(rig, out, CaptureOptions(duration_s=duration, overwrite=True,
                                                       use_firmware_sim=firmware_sim, check_disk=True),
                              on_flush=lambda written: flushes.append((time.monotonic_ns(), dict(written))))
    wall, cpu = time.monotonic() - t0, _cpu_s() - cpu0
    raw, rec = summary.raw, summary.analysis.reconciliation
    expected = rec.triggers_sent * len(rec.cameras)
    stored = sum(raw.stored.values())
    import h5py

    latencies = []
    flushed_at = np.array([t for t, _ in flushes])
    with h5py.File(out, "r") as f:
        for name in raw.cameras:
            host = f[f"/acquisition/cameras/{name}/host_ns"][:]  # stored frames, in order
            counts = np.array([w[name] for _, w in flushes])
            # stored frame k was made durable by the first flush whose count exceeds k
            first = np.searchsorted(counts, np.arange(len(host)), side="right")
            ok = first < len(flushes)
            latencies.append((flushed_at[first[ok]] - host[ok]) / 1e6)
    gaps = np.diff(flushed_at) / 1e9 if len(flushed_at) > 1 else np.array([np.nan])
    lat = np.concatenate(latencies) if latencies else np.array([np.nan])
    size = out.stat().st_size
    result = {"expected": expected, "stored": stored,
              "camera_lost": sum(c.dropped for c in rec.cameras), "flush_gap_max_s": float(gaps.max()),
              "writer_dropped": sum(raw.writer_dropped.values()), "cpu_cores": cpu / wall,
              "file_mb_s": size / 1e6 / raw.wall_s, "pixels_mb_s": stored * 1280 * 1024 / 1e6 / raw.wall_s,
              "latency_median_ms": float(np.median(lat)), "latency_p99_ms": float(np.percentile(lat, 99)),
              "latency_max_ms": float(np.max(lat)), "wall_s": raw.wall_s, "ok": float(summary.ok),
              "imu_lost": rec.imu_packets_lost, "triggers_lost": rec.triggers_lost}
    out.unlink()
    return result


def writers(frames: int, repeats: int, folder: Path, scene_kind: str = "animal") -> None:
    from acq.frame_writer import FrameWriter
    from acq.rig_devices import sim_scenes
    from lab.rig import load_rig
    from lab.session import Session

    # "animal": noise-free renders (they compress ~100x); "board": the ChArUco views of
    # `lab capture --board`, with 2 DN sensor noise, a view every 10 frames
    scene = sim_scenes(load_rig(RIG), scene_kind, frames=frames, board_hold_frames=10)["cam0"]
    images = [scene.render(k) for k in range(frames)]
    print(f"FrameWriter, {frames} rendered 1280x1024 Mono8 frames ({scene_kind}), one camera, median of {repeats}")
    for label, compression, chunk in (("raw", None, None), ("raw-slab32", None, 32), ("lzf", "lzf", None),
                                     ("blosc", "blosc", None)):
        for threaded in (False, True):
            rates = []
            for _ in range(repeats):
                path = folder / "w.h5"
                Session.create(path, overwrite=True).close()
                t = time.perf_counter()
                with FrameWriter(path, {"cam0": (1024, 1280)}, threaded=threaded, queue_frames=frames,
                                 compression=compression, chunk_frames=chunk) as writer:
                    for k, image in enumerate(images):
                        writer.append("cam0", image, k + 1, k, k)
                rates.append(frames / (time.perf_counter() - t))
                size = path.stat().st_size
                path.unlink()
            print(f"  {label:10s} {'threaded' if threaded else 'synchronous':11s} "
                  f"{statistics.median(rates):7.0f} frames/s  (runs {', '.join(f'{r:.0f}' for r in rates)}; "
                  f"file {size / 1e6:.0f} MB, ratio {frames * 1280 * 1024 / size:.1f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    cap = sub.add_parser("capture")
    cap.add_argument("--video", default="lzf", choices=["raw", "lzf", "blosc"])
    cap.add_argument("--duration", type=float, default=60.0)
    cap.add_argument("--repeats", type=int, default=3)
    cap.add_argument("--python-sim", action="store_true", help="the Python twin instead of the firmware simulator")
    cap.add_argument("--dir", type=Path, default=None, help="where to record (default: a temporary folder)")
    wr = sub.add_parser("writers")
    wr.add_argument("--frames", type=int, default=400)
    wr.add_argument("--repeats", type=int, default=3)
    wr.add_argument("--scene", default="animal", choices=["animal", "board"])
    args = parser.parse_args()
    folder = Path(args.dir) if getattr(args, "dir", None) else Path(tempfile.mkdtemp(prefix="kinelab-bench-"))
    try:
        if args.what == "writers":
            writers(args.frames, args.repeats, folder, args.scene)
            return
        print(f"capture: sim-4cam, 4 x 1280x1024 Mono8 at 100 Hz, video {args.video}, {args.duration:g} s, "
              f"{'Python twin' if args.python_sim else 'firmware simulator'}; {os.cpu_count()} CPUs")
        runs = []
        for i in range(args.repeats):
            r = capture_once(args.video, args.duration, folder, not args.python_sim)
            runs.append(r)
            print(f"  run {i + 1}: stored {r['stored']:.0f}/{r['expected']:.0f}, camera-side lost "
                  f"{r['camera_lost']:.0f}, writer dropped {r['writer_dropped']:.0f}, triggers lost "
                  f"{r['triggers_lost']:.0f}, IMU lost {r['imu_lost']:.0f}; CPU {r['cpu_cores']:.2f} cores; "
                  f"pixels {r['pixels_mb_s']:.0f} MB/s, file {r['file_mb_s']:.1f} MB/s; arrival->durable "
                  f"median {r['latency_median_ms']:.0f} ms, p99 {r['latency_p99_ms']:.0f} ms, "
                  f"max {r['latency_max_ms']:.0f} ms; longest gap between flushes {r['flush_gap_max_s']:.2f} s",
                  flush=True)
        keys = ("stored", "camera_lost", "writer_dropped", "cpu_cores", "file_mb_s", "latency_median_ms",
                "latency_p99_ms")
        print("  median: " + ", ".join(f"{k} {statistics.median(r[k] for r in runs):.2f}" for k in keys))
    finally:
        if not getattr(args, "dir", None):
            shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
