"""Skeleton learning: accuracy on simulated animals, residuals and time on the real rig's labels.

Run:  .venv/bin/python benchmarks/bench_learning.py [--quick | --polish-reference]

Each case runs in its own process (peak memory is per case). Simulated cases: a rat of
150 g and of 500 g and a 30 g mouse, two seeds each, 200 labelled frames (labels with
0.8 px Gaussian noise, occlusions as the simulated detector sees them) plus one 600-frame
case for timing, learned with the default objective; then the 200-frame cases again with
labels like real ones (``LabelNoise.realistic``: heavier tails, 1 % on a wrong spot),
learned with each objective. Learned lengths are compared with the truth. Real cases (when
../shared/data is present): table_2 (275 frames) and table_1 (188 frames) of the published
rig, 72 g rat, with each objective.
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


def _sim_case(species: str, weight: float, seed: int, labelled: int, label_noise: str, loss: str,
              work: Path) -> dict:
    import numpy as np

    from detect.session_io import read_labels
    from lab.session import Session
    from recon.learn import LearningOptions, learn_skeleton
    from recon.session_io import read_calibration
    from recon.skeleton import load_skeleton

    rig = (ROOT / "rigs" / "sim-4cam.toml").read_text()
    rig = rig.replace('species = "rat"', f'species = "{species}"').replace("weight_g = 300", f"weight_g = {weight}")
    (work / "rig.toml").write_text(rig)
    session = work / "session.h5"
    subprocess.run(LAB + ["simulate", "--rig", str(work / "rig.toml"), "-n", str(labelled * 10), "--labels",
                          str(labelled), "--seed", str(seed), "--label-noise", label_noise, "--out", str(session)],
                   check=True)
    skeleton = load_skeleton("acm-rodent")
    with Session.open(session) as s:
        cameras = read_calibration(s, "truth")
        labels = read_labels(s, "sim")
        truth = s.read_array("/ground_truth/sim/group_lengths").data
    started = time.perf_counter()
    learned = learn_skeleton(skeleton, cameras, labels.frames, labels.uv, species=species, weight_g=weight,
                             options=LearningOptions(loss=loss))
    wall = time.perf_counter() - started
    error = np.abs(learned.group_lengths - truth)
    o = learned.overall
    return {"case": f"sim {species} {weight:g} g seed {seed}", "label_noise": label_noise, "loss": loss,
            "frames": len(labels.frames), "labels": o.count,
            "wall_s": wall, "iterations": learned.iterations, "mean_px": o.mean, "median_px": o.median,
            "rmse_px": o.rmse, "p95_px": o.p95, "length_error_mean_mm": float(error.mean()),
            "length_error_median_mm": float(np.median(error)), "length_error_max_mm": float(error.max()),
            "worst_group": skeleton.length_groups[int(np.argmax(error))],
            "length_error_mean_without_tail_mm": float(error[[not g.startswith("tail") for g in
                                                               skeleton.length_groups]].mean()),
            "errors_mm": dict(zip(skeleton.length_groups, [round(float(v), 2) for v in error]))}


def _real_case(table: str, loss: str, work: Path) -> dict:
    session = work / "session.h5"
    subprocess.run(LAB + ["import", "acm", str(session), "--rig", str(ROOT / "rigs" / "acm-table-2021.toml"),
                          "--calibration-dir", str(DATA), "--labels", str(DATA / table / "labels_manual.npz")],
                   check=True, stdout=subprocess.DEVNULL)
    from lab.workflows.learning import learn_session_skeleton
    from recon.learn import LearningOptions

    started = time.perf_counter()
    _, learned, skeleton = learn_session_skeleton(session, options=LearningOptions(loss=loss))
    wall = time.perf_counter() - started
    o = learned.overall
    binding = [g for g, b in zip(skeleton.length_groups, learned.length_binding()) if b]
    return {"case": f"real {table}", "loss": loss, "frames": len(learned.frames), "labels": o.count, "wall_s": wall,
            "iterations": learned.iterations, "mean_px": o.mean, "median_px": o.median, "rmse_px": o.rmse,
            "p95_px": o.p95, "binding_upper": binding,
            "lengths_mm": dict(zip(skeleton.length_groups, [round(float(v), 2) for v in learned.group_lengths]))}


def _polish_reference(work: Path) -> dict:
    """The reference's own table_1 fit (x_calib) polished by our final stage on the same objective.

    Shows whether a lower mean squared error goes with a lower median: our optimiser continues
    from the reference's optimum (L-BFGS-B, Jacobi-preconditioned, ftol 2^-23), without the
    fresh starts. Uses recon.learn's internals: a benchmark, not an API.
    """
    import math

    import numpy as np
    import scipy.optimize
    import torch
    from threadpoolctl import threadpool_limits

    from detect.session_io import read_labels
    from lab.session import Session
    from recon import learn
    from recon.formats.acm import read_acm_skeleton_fit
    from recon.gauss_newton import ReprojectionProblem, Scales
    from recon.session_io import read_calibration
    from recon.skeleton import load_skeleton

    session = work / "session.h5"
    subprocess.run(LAB + ["import", "acm", str(session), "--rig", str(ROOT / "rigs" / "acm-table-2021.toml"),
                          "--calibration-dir", str(DATA), "--labels", str(DATA / "table_1" / "labels_manual.npz")],
                   check=True, stdout=subprocess.DEVNULL)
    with Session.open(session) as s:
        cameras = read_calibration(s, "acm")
        labels = read_labels(s, "acm-manual")
    skeleton = load_skeleton("acm-rodent")
    fit = read_acm_skeleton_fit(DATA / "table_1" / "x_calib.npy", skeleton)
    uv = np.asarray(labels.uv, dtype=float)
    offset_bounds = skeleton.offset_bounds(72.0)
    layout = learn._Layout(skeleton, uv.shape[0], offset_bounds)
    problem = ReprojectionProblem(skeleton, cameras, uv, None, layout.A, layout.b, layout.free_rotation,
                                  Scales(learn.LENGTH_SCALE_MM, learn.ROOT_SCALE_MM, learn.ROTATION_SCALE))
    objective = learn._Objective(problem, layout)
    bounds = learn._bounds(layout, skeleton, skeleton.length_bounds("rat", 72.0), offset_bounds)
    rotations = fit.rotations.reshape(layout.F, -1)
    x0 = np.concatenate([fit.group_lengths_mm / learn.LENGTH_SCALE_MM,
                         [fit.marker_offsets_mm[m, a] / learn.LENGTH_SCALE_MM for m, a in layout.offset_columns],
                         np.concatenate([fit.root_position_mm / learn.ROOT_SCALE_MM,
                                         rotations[:, layout.free_rotation] / learn.ROTATION_SCALE], 1).ravel()])
    lower = np.array([-np.inf if lo is None else lo for lo, _ in bounds])
    upper = np.array([np.inf if hi is None else hi for _, hi in bounds])
    x0 = np.clip(x0, lower, upper)

    def statistics(x: np.ndarray) -> list[float]:
        with torch.no_grad():
            e = torch.sqrt(objective.squared_errors(torch.as_tensor(x))).numpy()[objective.mask.numpy()]
        return [float(e.mean()), float(np.median(e)), float(np.sqrt((e ** 2).mean()))]

    scale = learn.jacobi_scale(problem, layout, x0)
    y_bounds = [(None if lo is None else lo / scale[k], None if hi is None else hi / scale[k])
                for k, (lo, hi) in enumerate(bounds)]

    def fun(y: np.ndarray) -> tuple[float, np.ndarray]:
        value, grad = objective(y * scale)
        return value, grad * scale

    with threadpool_limits(limits=1, user_api="blas"):
        result = scipy.optimize.minimize(fun, x0 / scale, jac=True, method="L-BFGS-B", bounds=y_bounds,
                                         options={"ftol": 2.0 ** -23, "gtol": 0.0, "maxcor": 20, "maxls": 200,
                                                  "maxiter": 5000})
    return {"case": "real table_1, the reference's x_calib polished", "labels": int(objective.count),
            "reference_mean_median_rmse_px": statistics(x0),
            "polished_mean_median_rmse_px": statistics(result.x * scale), "iterations": int(result.nit),
            "message": str(result.message), "final_objective_finite": math.isfinite(result.fun)}


def _run_one(spec: str) -> None:
    import torch

    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        kind, *rest = spec.split(":")
        if kind == "polish-reference":
            result = _polish_reference(work)
        elif kind == "sim":
            species, weight, seed, labelled = rest[0], float(rest[1]), int(rest[2]), int(rest[3])
            result = _sim_case(species, weight, seed, labelled, rest[4], rest[5], work)
        else:
            result = _real_case(rest[0], rest[1], work)
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(result))


def main() -> None:
    from recon.learn import LearningOptions

    parser = argparse.ArgumentParser()
    parser.add_argument("--one", help=argparse.SUPPRESS)
    parser.add_argument("--quick", action="store_true", help="one simulated case and table_2 only")
    parser.add_argument("--polish-reference", action="store_true",
                        help="only: continue the reference's table_1 fit with our final stage")
    args = parser.parse_args()
    if args.one:
        _run_one(args.one)
        return
    default = LearningOptions().loss
    specs = [f"sim:{s}:{w}:{seed}:{n}:gaussian:{default}" for s, w, seed, n in SIM_CASES]
    if args.quick:
        specs = specs[:1]
    else:
        specs += [f"sim:{s}:{w}:{seed}:{n}:realistic:{loss}" for s, w, seed, n in SIM_CASES if n == 200
                  for loss in ("mse", "soft_l1")]
    if args.polish_reference:
        specs = []
    if DATA.exists():
        if args.polish_reference:
            specs = ["polish-reference"]
        else:
            tables = ["table_2"] + ([] if args.quick else ["table_1"])
            specs += [f"real:{table}:{loss}" for table in tables for loss in ("soft_l1", "mse")]
    for spec in specs:
        done = subprocess.run([sys.executable, __file__, "--one", spec], capture_output=True, text=True)
        if done.returncode != 0:
            print(json.dumps({"case": spec, "error": done.stderr[-2000:]}), flush=True)
            continue
        print(done.stdout.strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    main()
