"""Benchmark: a long recording through ``lab reconstruct``: is the memory bounded, and how fast?

For each length (default 10,000 and 100,000 frames at 100 Hz) a simulated session is written
(``lab simulate``, 200 labelled frames, seed 21) and its skeleton learned from those labels
(``lab learn-skeleton``); then, in a fresh process, the session is reconstructed with the
defaults of ``lab reconstruct`` (the ACM, segments of 5,000 frames with their overlaps, EM per
segment) through the same workflow function the command calls. A sampler thread reads the
process's resident memory every 0.2 s, so the benchmark reports the peak RSS of the whole run
and of each segment: if the memory is bounded, the peak does not grow with the length of the
recording or from the first segment to the last. Also reported: wall time, ms per frame, EM
iterations, the progress callbacks seen, the joint error against the simulated truth, and the
size of the reconstruction in the session file. With ``--workers 1 2`` each length is also
reconstructed with the segments side by side in worker processes (``lab reconstruct
--workers``); the RSS sampled then includes the workers'. The per-segment peak is of the
process alone when the segments run in it, and of the process and its workers otherwise.

Run:  .venv/bin/python benchmarks/bench_long_recording.py [--lengths 10000 100000] [--workers 1 2]
                                                          [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
LAB = [sys.executable, "-m", "lab.cli.main", "-q"]
PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 2**20


def _rss_mb() -> float:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * PAGE_MB


def _prepare(work: Path, frames: int) -> Path:
    path = work / f"long-{frames}.h5"
    if not path.exists():
        subprocess.run(LAB + ["simulate", "--rig", str(ROOT / "rigs" / "sim-4cam.toml"), "-n", str(frames),
                              "--labels", "200", "--seed", "21", "--out", str(path)], check=True,
                       stdout=subprocess.DEVNULL)
        subprocess.run(LAB + ["learn-skeleton", str(path)], check=True, stdout=subprocess.DEVNULL)
    return path


def _rss_of_children_mb() -> float:
    """Resident memory of this process's worker processes, now."""
    total = 0.0
    for task in Path("/proc/self/task").iterdir():
        children = task / "children"
        if not children.exists():
            continue
        for pid in children.read_text().split():
            try:
                total += int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE_MB
            except (OSError, IndexError, ValueError):
                pass
    return total


def _one(path: Path, workers: int) -> dict:
    """Reconstruct ``path`` in this process (and ``workers`` processes) while sampling the RSS."""
    from lab.workflows.reconstruction import read_truth_errors, reconstruct_session
    from recon.reconstruct import ReconstructionOptions

    samples: list[tuple[float, float]] = []
    segment_starts: list[float] = []
    stages: dict[str, int] = {}
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            samples.append((time.perf_counter(), _rss_mb() + _rss_of_children_mb()))
            stop.wait(0.2)

    def progress(stage: str, done: int, total: int) -> None:
        key = "EM" if stage.endswith("EM") else stage
        stages[key] = stages.get(key, 0) + 1
        if stage == "segment" and done < total:
            segment_starts.append(time.perf_counter())

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    started = time.perf_counter()
    outcome = reconstruct_session(path, name="long", overwrite=True, progress=progress,
                                  options=ReconstructionOptions(workers=workers))
    wall = time.perf_counter() - started
    stop.set()
    sampler.join()
    times = np.array([t for t, _ in samples])
    rss = np.array([r for _, r in samples])
    bounds = segment_starts + [time.perf_counter()]
    per_segment = [float(rss[(times >= a) & (times < b)].max(initial=0.0)) for a, b in zip(bounds[:-1], bounds[1:])]
    error = read_truth_errors(path, outcome.run)
    import h5py

    with h5py.File(path, "r") as f:
        stored = 0

        def add(_name: str, item) -> None:
            nonlocal stored
            if isinstance(item, h5py.Dataset):
                stored += item.id.get_storage_size()

        f[outcome.run].visititems(add)
    frames = len(outcome.frames)
    return {"frames": frames, "workers": workers, "segments": len(outcome.segments),
            "failed_segments": len(outcome.failed),
            "wall_s": round(wall, 1), "ms_per_frame": round(wall / frames * 1e3, 2),
            "em_iterations": [s.iterations for s in outcome.segments],
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
            "peak_rss_with_workers_mb": round(float(rss.max())),
            "peak_rss_per_segment_mb": [round(r) for r in per_segment],
            "progress_calls": stages,
            "joint_error_median_mm": round(float(np.nanmedian(error)), 2),
            "joint_error_p95_mm": round(float(np.nanpercentile(error, 95)), 2),
            "reprojection_median_p95_px": [round(float(v), 2) for v in outcome.reprojection_px],
            "stored_mb": round(stored / 2**20)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", nargs="?", default="run", choices=("run", "one"))
    parser.add_argument("path", nargs="?")
    parser.add_argument("--lengths", type=int, nargs="+", default=[10000, 100000])
    parser.add_argument("--workers", type=int, nargs="+", default=[1],
                        help="reconstruct each length with each of these worker counts")
    parser.add_argument("--work", type=Path, default=None, help="keep the sessions here (default: a temp dir)")
    args = parser.parse_args()
    if args.mode == "one":
        print(json.dumps(_one(Path(args.path), args.workers[0])))
        return
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for frames in args.lengths:
            path = _prepare(work, frames)
            for workers in args.workers:
                done = subprocess.run([sys.executable, __file__, "one", str(path), "--workers", str(workers)],
                                      capture_output=True, text=True, check=False)
                if done.returncode != 0:
                    print(done.stderr[-3000:])
                    raise SystemExit(1)
                print(done.stdout.strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    main()
