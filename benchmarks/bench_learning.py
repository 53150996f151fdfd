"""Skeleton learning: accuracy on simulated animals, residuals and time on the real rig's labels.

Run:  .venv/bin/python benchmarks/bench_learning.py [--quick]

Each case runs in its own process (peak memory is per case). Simulated cases: a rat of
150 g and of 500 g and a 30 g mouse, two seeds each, 200 labelled frames (labels with
0.8 px noise, occlusions as the simulated detector sees them) plus one 600-frame case for
timing; learned lengths are compared with the truth. Real cases (when ../shared/data is
present): table_2 (275 frames) and table_1 (188 frames) of the published rig, 72 g rat.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "acm-rig-20210511"
SIM_CASES = [("rat", 150.0, 1, 200), ("rat", 150.0, 2, 200), ("rat", 500.0, 3, 200), ("rat", 500.0, 4, 200),
             ("mouse", 30.0, 5, 200), ("mouse", 30.0, 6, 200), ("rat", 300.0, 7, 600)]
LAB = [sys.executable, "-m", "lab.cli.main", "-q"]


def _sim_case(species: str, weight: float, seed: int, labelled: int, work: Path) -> dict:
    import numpy as np

    from detect.session_io import read_labels
    from lab.session import Session
    from recon.learn import learn_skeleton
    from recon.session_io import read_calibration
    from recon.skeleton import load_skeleton

    rig = (ROOT / "rigs" / "sim-4cam.toml").read_text()
    rig = rig.replace('species = "rat"', f'species = "{species}"').replace("weight_g = 300", f"weight_g = {weight}")
    (work / "rig.toml").write_text(rig)
    session = work / "session.h5"
    subprocess.run(LAB + ["simulate", "--rig", str(work / "rig.toml"), "-n", str(labelled * 10), "--labels",
                          str(labelled), "--seed", str(seed), "--out", str(session)], check=True)
    skeleton = load_skeleton("acm-rodent")
    with Session.open(session) as s:
        cameras = read_calibration(s, "truth")
        labels = read_labels(s, "sim")
        truth = s.read_array("/ground_truth/sim/group_lengths").data
    started = time.perf_counter()
    learned = learn_skeleton(skeleton, cameras, labels.frames, labels.uv, species=species, weight_g=weight)
    wall = time.perf_counter() - started
    error = np.abs(learned.group_lengths - truth)
    o = learned.overall
    return {"case": f"sim {species} {weight:g} g seed {seed}", "frames": len(labels.frames), "labels": o.count,
            "wall_s": wall, "iterations": learned.iterations, "mean_px": o.mean, "median_px": o.median,
            "rmse_px": o.rmse, "p95_px": o.p95, "length_error_mean_mm": float(error.mean()),
            "length_error_median_mm": float(np.median(error)), "length_error_max_mm": float(error.max()),
            "worst_group": skeleton.length_groups[int(np.argmax(error))],
            "length_error_mean_without_tail_mm": float(error[[not g.startswith("tail") for g in
                                                               skeleton.length_groups]].mean()),
            "errors_mm": dict(zip(skeleton.length_groups, [round(float(v), 2) for v in error]))}


def _real_case(table: str, work: Path) -> dict:
    session = work / "session.h5"
    subprocess.run(LAB + ["import", "acm", str(session), "--rig", str(ROOT / "rigs" / "acm-table-2021.toml"),
                          "--calibration-dir", str(DATA), "--labels", str(DATA / table / "labels_manual.npz")],
                   check=True, stdout=subprocess.DEVNULL)
    from recon.learn import LearningOptions
    from lab.workflows.learning import learn_session_skeleton

    started = time.perf_counter()
    _, learned, skeleton = learn_session_skeleton(session, options=LearningOptions())
    wall = time.perf_counter() - started
    o = learned.overall
    binding = [g for g, b in zip(skeleton.length_groups, learned.length_binding()) if b]
    return {"case": f"real {table}", "frames": len(learned.frames), "labels": o.count, "wall_s": wall,
            "iterations": learned.iterations, "mean_px": o.mean, "median_px": o.median, "rmse_px": o.rmse,
            "p95_px": o.p95, "binding_upper": binding,
            "lengths_mm": dict(zip(skeleton.length_groups, [round(float(v), 2) for v in learned.group_lengths]))}


def _run_one(spec: str) -> None:
    import torch

    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        kind, *rest = spec.split(":")
        if kind == "sim":
            species, weight, seed, labelled = rest[0], float(rest[1]), int(rest[2]), int(rest[3])
            result = _sim_case(species, weight, seed, labelled, work)
        else:
            result = _real_case(rest[0], work)
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(result))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--one", help=argparse.SUPPRESS)
    parser.add_argument("--quick", action="store_true", help="one simulated case and table_2 only")
    args = parser.parse_args()
    if args.one:
        _run_one(args.one)
        return
    specs = [f"sim:{s}:{w}:{seed}:{n}" for s, w, seed, n in SIM_CASES]
    if args.quick:
        specs = specs[:1]
    if DATA.exists():
        specs += ["real:table_2"] + ([] if args.quick else ["real:table_1"])
    for spec in specs:
        done = subprocess.run([sys.executable, __file__, "--one", spec], capture_output=True, text=True)
        if done.returncode != 0:
            print(json.dumps({"case": spec, "error": done.stderr[-2000:]}), flush=True)
            continue
        print(done.stdout.strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    main()
