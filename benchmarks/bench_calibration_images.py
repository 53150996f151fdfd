"""End-to-end calibration from rendered board images: render -> detect -> solve -> arena frame,
compared with the true cameras of the simulated rig.

Run:
  .venv/bin/python benchmarks/bench_calibration_images.py --views 48 --seeds 0 1 2 3

Per seed: a session from `lab simulate`, a board recording from
`lab.workflows.board_recording.simulate_board_recording` (5 floor views, then held poses), the
steps of `lab calibrate run` (`lab.workflows.calibration.calibrate_session`, 2 detection
processes); one JSON line each with the render and solve times, the reprojection error, the worst
focal and centre errors and the worst error of a camera-to-camera distance (frame-free).
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RIG = ROOT / "rigs" / "sim-4cam.toml"


def _one(views: int, seed: int, work: Path) -> dict:
    from lab.rig import load_rig
    from lab.workflows.board_recording import FLOOR_VIEWS, simulate_board_recording
    from lab.workflows.calibration import calibrate_session
    from lab.workflows.simulation import cameras_from_rig

    rig = load_rig(RIG)
    truth = cameras_from_rig(rig)
    session = work / "session.h5"
    subprocess.run([sys.executable, "-m", "lab.cli.main", "-q", "simulate", "--rig", str(RIG), "-n", "20",
                    "--labels", "0", "--out", str(session)], check=True, stdout=subprocess.DEVNULL)
    started = time.perf_counter()
    folders = simulate_board_recording(rig, work / "recording", views=views, seed=seed)
    render = time.perf_counter() - started
    started = time.perf_counter()
    result = calibrate_session(session, sources=folders, floor_view=FLOOR_VIEWS, processes=2,
                               report_dir=work / "report").result
    solve = time.perf_counter() - started
    centre = [float(np.linalg.norm(c.centre_mm - t.centre_mm)) for c, t in zip(result.cameras, truth, strict=True)]
    focal = [abs(c.fx / t.fx - 1) * 100 for c, t in zip(result.cameras, truth, strict=True)]
    distance = [abs(np.linalg.norm(result.cameras[i].centre_mm - result.cameras[j].centre_mm)
                    - np.linalg.norm(truth[i].centre_mm - truth[j].centre_mm))
                for i, j in itertools.combinations(range(len(truth)), 2)]
    return {"seed": seed, "views": views, "render_s": render, "detect_and_solve_s": solve,
            "bundle_s": result.bundle_wall_s, "median_px": result.median_px, "rms_px": result.rms_px,
            "worst_focal_error_pct": max(focal), "worst_centre_error_mm": max(centre),
            "worst_distance_error_mm": float(max(distance))}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--views", type=int, default=48)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    args = parser.parse_args()
    for seed in args.seeds:
        with tempfile.TemporaryDirectory() as tmp:
            print(json.dumps(_one(args.views, seed, Path(tmp))), flush=True)


if __name__ == "__main__":
    main()
