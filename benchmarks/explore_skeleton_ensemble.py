"""Exploration, not part of kinelab: do skeletons learned on resampled labels make the SDs honest?

The ACM's posterior SDs are given the learned skeleton, so the skeleton's own error is not in
them (RESULTS: 79 % of true joint coordinates inside +-2 SD with a learned skeleton, 91 % with
the true one). This script learns the skeleton once on all labelled frames and K more times on
labelled frames resampled with replacement (a bootstrap over frames), reconstructs the same
simulated recording with each, and widens the SDs by the spread between the members:
sd^2 = sd_given_skeleton^2 + variance of the members' joint positions. It reports the joint
errors and the share of true coordinates inside +-2 SD, overall and per joint group.

Run:  .venv/bin/python benchmarks/explore_skeleton_ensemble.py [--seed 1] [--members 4]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_reconstruction as bench


def _coverage(skeleton, mean: np.ndarray, sd: np.ndarray, truth: np.ndarray) -> dict:
    z = (mean - truth) / sd
    error = np.linalg.norm(mean - truth, axis=-1)
    out = {"joint_median_mm": float(np.nanmedian(error)), "joint_p95_mm": float(np.nanpercentile(error, 95))}
    for group, fraction in bench.within_2sd_by_group(skeleton, z).items():
        out["inside_2sd" + ("" if group == "all" else f"_{group}")] = fraction
    return out


def main() -> None:
    from detect.session_io import read_labels
    from lab.session import Session
    from recon.learn import learn_skeleton
    from recon.reconstruct import ReconstructionOptions, reconstruct
    from recon.skeleton import load_skeleton

    parser = argparse.ArgumentParser()
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--members", type=int, default=4)
    parser.add_argument("--frames", type=int, default=600)
    args = parser.parse_args()
    skeleton = load_skeleton("acm-rodent")
    with tempfile.TemporaryDirectory() as tmp:
        path = bench._simulate(Path(tmp), args.frames, args.seed, 200)
        cameras, det, truth = bench._load_sim(path)
        with Session.open(path) as s:
            labels = read_labels(s, "sim")
    rng = np.random.default_rng(args.seed)
    count = len(labels.frames)
    joints, sds = [], []
    for member in range(args.members + 1):
        pick = np.arange(count) if member == 0 else np.sort(rng.integers(0, count, count))
        # resampled frames repeat: give them distinct frame numbers, the labels are what counts
        learned = learn_skeleton(skeleton, cameras, np.arange(count), labels.uv[pick], species="rat", weight_g=300.0)
        result = reconstruct(skeleton, cameras, det.frames, det.uv, det.confidence, learned.group_lengths,
                             learned.marker_offsets, options=ReconstructionOptions(variant="acm"))
        joints.append(result.joints)
        sds.append(result.joint_std)
        body = [not g.startswith("tail") for g in skeleton.length_groups]
        print(json.dumps({"member": member, "length_error_without_tail_mm": float(
            np.abs(learned.group_lengths - truth["group_lengths"])[body].mean())}), flush=True)
    members, member_sd = np.stack(joints[1:]), np.stack(sds[1:])
    rows = {"one skeleton (all frames)": _coverage(skeleton, joints[0], sds[0], truth["joints"]),
            "one skeleton, SD widened by the members' spread": _coverage(
                skeleton, joints[0], np.sqrt(sds[0] ** 2 + members.var(axis=0)), truth["joints"]),
            "mean of the members, SD of the mixture": _coverage(
                skeleton, members.mean(axis=0), np.sqrt((member_sd ** 2).mean(axis=0) + members.var(axis=0)),
                truth["joints"])}
    for name, row in rows.items():
        print(json.dumps({"estimate": name, **{k: round(v, 3) for k, v in row.items()}}), flush=True)


if __name__ == "__main__":
    main()
