"""The floor (recon.floor) on the published rig's table_2 sequences: with and without it, in
skeleton learning and in reconstruction, every camera left out in turn, and its scale.

Run:
  .venv/bin/python benchmarks/bench_floor.py            (needs ../shared/data)

One session: table_2's manual labels and DeepLabCut sequences imported as in
``bench_reconstruction.py real``; two skeletons learned from the labels, the default (the
floor in the polish) and ``--floor-px-per-mm 0``. Prints JSON lines:

- ``label_fit``: each skeleton's fit of the labels, its bones, and how far its labelled poses'
  feet reach below the floor (percentiles of the lowest foot marker's height, mm), beside the
  same percentiles of the labels themselves, triangulated from >= 2 cameras;
- ``figures``: for each skeleton and with/without the floor in reconstruction, both sequences at
  dt = 5 and dt = 1, the ACM's reprojection error against the confident detections (all
  cameras) and each camera left out in turn (reconstructed from the other three, measured in
  it); median and p95 px; EM iterations and wall time;
- ``scale``: the default skeleton, 81600 and 114800 at dt = 5, all cameras and cam1 left out,
  for floor scales 1, 2, 3, 4 mm.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_reconstruction as br  # noqa: E402

SEQUENCES = (("labels_dlc_081600_082400", 81600, 82400), ("labels_dlc_114800_115700", 114800, 115700))


def _feet_heights(session: Path, run: str) -> dict:
    """Percentiles (1, 5, 25, 50) of the lowest foot marker's height in the labelled poses, mm,
    and the run's label fit."""
    import torch

    from lab.session import Session
    from recon.kinematics import KinematicTree
    from recon.learn import ResidualStatistics
    from recon.session_io import read_learned_skeleton
    from recon.skeleton import Skeleton

    with Session.open(session) as s:
        text, lengths, offsets = read_learned_skeleton(s, run)
        root, rotations, errors = (s.read_array(f"/skeleton/{run}/{k}").data
                                   for k in ("root_position", "rotations", "errors"))
    skeleton = Skeleton.from_toml(text)
    tree = KinematicTree(skeleton)
    geometry = tree.forward(torch.tensor(root), torch.tensor(rotations), tree.bone_lengths(torch.tensor(lengths)))
    markers = tree.markers(geometry, torch.tensor(offsets)).numpy()
    lowest = markers[:, skeleton.floor_markers, 2].min(axis=1)
    fit = ResidualStatistics.of(errors)
    return {"lowest_foot_mm_q01_q05_q25_q50": np.round(np.percentile(lowest, [1, 5, 25, 50]), 1).tolist(),
            "fit_mean_median_rmse_px": [round(fit.mean, 3), round(fit.median, 3), round(fit.rmse, 3)]}


def _labels_lowest_foot(session: Path) -> list[float]:
    from detect.session_io import read_labels
    from lab.session import Session
    from recon.session_io import read_calibration
    from recon.skeleton import load_skeleton
    from recon.triangulation import triangulate

    skeleton = load_skeleton("acm-rodent")
    with Session.open(session) as s:
        labels = read_labels(s)
        cameras = read_calibration(s, "acm")
    index = [labels.marker_names.index(skeleton.marker_names[m]) for m in skeleton.floor_markers]
    points = triangulate(labels.uv.transpose(0, 2, 1, 3), cameras, min_cameras=2)[:, index, 2]
    seen = np.isfinite(points).any(axis=1)
    lowest = np.nanmin(points[seen], axis=1)
    return np.round(np.percentile(lowest, [1, 5, 25, 50]), 1).tolist()


def main() -> None:
    if not br.DATA.exists():
        print(f"skipped: {br.DATA} not found")
        return
    from lab.workflows.learning import learn_session_skeleton
    from recon.learn import LearningOptions

    with tempfile.TemporaryDirectory() as tmp:
        session = br._real_session(Path(tmp))            # learns "learned" with the defaults
        started = time.perf_counter()
        learn_session_skeleton(session, name="no-floor", options=LearningOptions(floor_px_per_mm=None))
        print(json.dumps({"labels_triangulated_lowest_foot_mm_q01_q05_q25_q50": _labels_lowest_foot(session)}),
              flush=True)
        for run in ("learned", "no-floor"):
            print(json.dumps({"label_fit": run, **_feet_heights(session, run)}), flush=True)
        print(json.dumps({"no_floor_learning_s": round(time.perf_counter() - started, 1)}), flush=True)
        for skeleton_run in ("learned", "no-floor"):
            for floor in ("default", None):
                for run, start, stop in SEQUENCES:
                    for step in (5, 1):
                        for leave_out in (None, 0, 1, 2, 3):
                            row = br._real_one(session, run, start, stop, step, "acm", leave_out,
                                               skeleton_run=skeleton_run, floor_sd_mm=floor)
                            print(json.dumps({"figures": skeleton_run, "floor": "default" if floor else "none",
                                              "first_frame": start, "step": step, "left_out": leave_out,
                                              "median_px": round(row["median_px"], 3),
                                              "p95_px": round(row["p95_px"], 2),
                                              "em_iterations": row["em_iterations"],
                                              "wall_s": round(row["wall_s"], 1)}), flush=True)
        for sd in (1.0, 2.0, 3.0, 4.0):
            for run, start, stop in SEQUENCES:
                for leave_out in (None, 0):
                    row = br._real_one(session, run, start, stop, 5, "acm", leave_out, floor_sd_mm=sd)
                    print(json.dumps({"scale": sd, "first_frame": start, "left_out": leave_out,
                                      "median_px": round(row["median_px"], 3), "p95_px": round(row["p95_px"], 2)}),
                          flush=True)


if __name__ == "__main__":
    main()
