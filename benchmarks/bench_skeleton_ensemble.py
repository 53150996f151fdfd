"""Benchmark: does pooling a bootstrap ensemble of skeletons make the ACM's SDs honest?

``simulated``: a simulated recording (ground truth known) is reconstructed with the skeleton
learned from its labels, alone and pooled with K more skeletons learned on bootstrap
resamples of those labels (``lab learn-skeleton --ensemble K``, :mod:`recon.skeleton_ensemble`).
It reports the joint errors and the share of true joint coordinates inside +-2 posterior SDs
(95 % would be exact), overall and per joint group.

``real``: table_2 of the published rig (skeleton from its manual labels, K more on resamples),
81600-82400 at dt = 5 and dt = 1, all cameras and cam1 (camera 0) left out, and 114800-115700
at dt = 5 and dt = 1 with all cameras: the reprojection
errors of the pooled reconstruction against those of the run's skeleton alone, through the
same workflow as ``lab reconstruct`` (``--skeleton-ensemble`` / ``--no-skeleton-ensemble``).

``members``: 81600-82400 at dt = 5 with cam1 (camera 0) left out, reconstructed with the run's
skeleton and with each bootstrap member ALONE (``recon.reconstruct.reconstruct``, the default
options), then pooled: for each, the left-out p95, the median left-out error of the right
fingers (the markers that only cam2 sees once cam1 is gone) and the member's metacarpal length.
It shows whether the pooled tail comes from members that each place the one-camera hand better
or from averaging members that disagree.

``cameras``: every camera left out in turn, 81600-82400 and 114800-115700 at dt = 5 and dt = 1,
for the run's skeleton, each bootstrap member alone and the members pooled (mean reprojection),
and for skeletons learned with the front paw's marker held within ``--paw-depths-mm`` of the
wrist (acm-model.md lets it lie anywhere ventral of it). It shows how much one left-out figure
depends on which of several equally good skeletons is used. The labelled frames' wrist posture
(metacarpal flexion, the share of frames on its +35 degree limit) is printed for each skeleton.

Run:  .venv/bin/python benchmarks/bench_skeleton_ensemble.py simulated [--seeds 3] [--members 4]
      .venv/bin/python benchmarks/bench_skeleton_ensemble.py real [--members 4] [--phases]
      .venv/bin/python benchmarks/bench_skeleton_ensemble.py members [--members 8]
      .venv/bin/python benchmarks/bench_skeleton_ensemble.py cameras [--members 8] [--paw-depths-mm 0 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_reconstruction as bench


def _coverage(skeleton, joints: np.ndarray, sd: np.ndarray, truth: np.ndarray) -> dict:
    error = np.linalg.norm(joints - truth, axis=-1)
    out = {"joint_median_mm": float(np.nanmedian(error)), "joint_p95_mm": float(np.nanpercentile(error, 95))}
    for group, fraction in bench.within_2sd_by_group(skeleton, (joints - truth) / sd).items():
        out["inside_2sd" + ("" if group == "all" else f"_{group}")] = fraction
    return out


def simulated(args: argparse.Namespace) -> None:
    from detect.session_io import read_labels
    from lab.session import Session
    from recon.detection_stretches import InMemoryDetections
    from recon.learn import learn_skeleton
    from recon.reconstruct import ReconstructionOptions, reconstruct
    from recon.skeleton import load_skeleton
    from recon.skeleton_ensemble import iter_pooled_segments, learn_skeleton_ensemble

    skeleton = load_skeleton("acm-rodent")
    for seed in range(1, args.seeds + 1):
        with tempfile.TemporaryDirectory() as tmp:
            path = bench._simulate(Path(tmp), args.frames, seed, 200)
            cameras, det, truth = bench._load_sim(path)
            with Session.open(path) as s:
                labels = read_labels(s, "sim")
        started = time.perf_counter()
        main = learn_skeleton(skeleton, cameras, labels.frames, labels.uv, species="rat", weight_g=300.0)
        ensemble = learn_skeleton_ensemble(skeleton, cameras, labels.frames, labels.uv, members=args.members,
                                           seed=seed, species="rat", weight_g=300.0)
        learn_s = time.perf_counter() - started
        options = ReconstructionOptions(variant="acm")
        alone = reconstruct(skeleton, cameras, det.frames, det.uv, det.confidence, main.group_lengths,
                            main.marker_offsets, options=options)
        started = time.perf_counter()
        lengths = np.concatenate([main.group_lengths[None], ensemble.group_lengths])
        offsets = np.concatenate([main.marker_offsets[None], ensemble.marker_offsets])
        detections = InMemoryDetections.create(det.uv, det.confidence)
        pooled = list(iter_pooled_segments(skeleton, cameras, det.frames, detections, lengths, offsets,
                                           options=options))
        pooled_s = time.perf_counter() - started
        joints = np.concatenate([p.joints for p in pooled])
        sd = np.concatenate([p.joint_std for p in pooled])
        for name, (j, s) in {"run's skeleton alone": (alone.joints, alone.joint_std),
                             f"pooled with {args.members} bootstrap skeletons": (joints, sd)}.items():
            row = {"seed": seed, "estimate": name, **_coverage(skeleton, j, s, truth["joints"])}
            print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
        print(json.dumps({"seed": seed, "all_fits_s": round(learn_s, 1), "pooled_reconstruction_s": round(pooled_s, 1),
                          "alone_reconstruction_s": round(alone.wall_time_s, 1)}), flush=True)


def real(args: argparse.Namespace) -> None:
    if not bench.DATA.exists():
        print(f"skipped: {bench.DATA} not found")
        return
    from lab.session import Session
    from lab.workflows.learning import learn_session_skeleton
    from lab.workflows.reconstruction import reconstruct_session
    from recon.reconstruction_io import read_reconstruction

    cases = [("labels_dlc_081600_082400", 81600, 82400, (None, 0)),
             ("labels_dlc_114800_115700", 114800, 115700, (None,))]
    steps: tuple[int, ...] = (5, 1)
    if args.phases:       # 81600-82400 at dt = 5 from each of its five first frames
        cases = [("labels_dlc_081600_082400", 81600 + phase, 82400, (None, 0)) for phase in range(5)]
        steps = (5,)
    with tempfile.TemporaryDirectory() as tmp:
        session = bench._real_session(Path(tmp))          # also learns 'learned' (no ensemble)
        started = time.perf_counter()
        learn_session_skeleton(session, name="ensemble", ensemble_members=args.members, ensemble_seed=0)
        print(json.dumps({"members": args.members, "all_fits_s": round(time.perf_counter() - started, 1)}),
              flush=True)
        for (run, start, stop, left_out), step in ((case, step) for case in cases for step in steps):
            skeleton, cameras, _, _, frames, uv, conf = bench.load_real(session, run, start, stop, step, "ensemble")
            confident = np.isfinite(uv[..., 0]) & (conf > 0.9)
            for pooled in (False, True):
                for leave_out in left_out:
                    name = f"{start}-s{step}-{'pooled' if pooled else 'alone'}-{leave_out}"
                    source = run
                    if leave_out is not None:                 # a copy of the detections without camera 0
                        source = _without_camera(session, run, cameras.names[leave_out])
                    outcome = reconstruct_session(session, detections_run=source, skeleton_run="ensemble",
                                                  name=name, start=start, stop=stop, step=step,
                                                  skeleton_ensemble=pooled)
                    with Session.open(session) as s:
                        uv_hat = read_reconstruction(s, name).uv
                    cams = [leave_out] if leave_out is not None else list(range(len(cameras)))
                    e = np.linalg.norm(uv_hat - uv, axis=-1)[:, cams][confident[:, cams]]
                    print(json.dumps({"run": run, "first_frame": start, "step": step, "pooled": pooled,
                                      "left_out": leave_out,
                                      "skeletons": outcome.skeleton_members, "median_px": round(float(np.median(e)), 3),
                                      "p95_px": round(float(np.percentile(e, 95)), 2),
                                      "wall_s": round(outcome.wall_time_s, 1)}), flush=True)


RIGHT_FINGERS = ("finger_R_001", "finger_R_002", "finger_R_003")


def members(args: argparse.Namespace) -> None:
    if not bench.DATA.exists():
        print(f"skipped: {bench.DATA} not found")
        return
    from lab.session import Session
    from lab.workflows.learning import learn_session_skeleton
    from recon.reconstruct import reconstruct
    from recon.session_io import read_skeleton_ensemble

    run, start, stop, step, leave_out = "labels_dlc_081600_082400", 81600, 82400, 5, 0
    with tempfile.TemporaryDirectory() as tmp:
        session = bench._real_session(Path(tmp))
        learn_session_skeleton(session, name="ensemble", ensemble_members=args.members, ensemble_seed=0)
        skeleton, cameras, lengths, offsets, frames, uv, conf = bench.load_real(session, run, start, stop, step,
                                                                                "ensemble")
        with Session.open(session) as s:
            ensemble = read_skeleton_ensemble(s, "ensemble")
    confident = (np.isfinite(uv[..., 0]) & (conf > 0.9))[:, leave_out]
    used = conf.copy()
    used[:, leave_out] = 0.0
    fingers = [skeleton.marker_names.index(m) for m in RIGHT_FINGERS]
    metacarpal = list(skeleton.length_groups).index("metacarpal")
    skeletons = [("run", lengths, offsets)] + [(k, ensemble.group_lengths[k], ensemble.marker_offsets[k])
                                                for k in range(ensemble.members)]
    uv_hats = []
    for who, group_lengths, marker_offsets in skeletons:
        started = time.perf_counter()
        result = reconstruct(skeleton, cameras, frames, uv, used, group_lengths, marker_offsets)
        wall = time.perf_counter() - started
        uv_hats.append(result.reprojected_px)
        error = np.linalg.norm(result.reprojected_px - uv, axis=-1)[:, leave_out]      # (T, M)
        print(json.dumps({"skeleton": who, "metacarpal_mm": round(float(group_lengths[metacarpal]), 2),
                          "em_iterations": result.segments[0].iterations,
                          "log_likelihood": round(float(result.segments[0].log_likelihood[-1]), 1),
                          "left_out_p95_px": round(float(np.percentile(error[confident], 95)), 2),
                          "right_fingers_median_px": round(float(np.median(error[:, fingers][confident[:, fingers]])), 1),
                          "wall_s": round(wall, 1)}), flush=True)
    # the pooled reprojection: the mean over skeletons of the projected markers (the workflow pools
    # the 3D markers first; the two differ by far less than the figures here)
    error = np.linalg.norm(np.mean(uv_hats, axis=0) - uv, axis=-1)[:, leave_out]
    print(json.dumps({"skeleton": "pooled (mean reprojection)", "skeletons": len(skeletons),
                      "left_out_p95_px": round(float(np.percentile(error[confident], 95)), 2),
                      "right_fingers_median_px": round(float(np.median(error[:, fingers][confident[:, fingers]])), 1)}),
          flush=True)


def _paw_depth_definition(text: str, depth_mm: float) -> str:
    """The skeleton definition with the left front paw marker's dorsal offset bounded to
    [-depth_mm, 0] (the right one mirrors it)."""
    head = 'name = "paw_front_L"'
    start = text.index(head)
    line = text.index("offset = ", start)
    end = text.index("\n", line)
    if text[line:end] != 'offset = [0, "<=0", 0]':
        raise ValueError(f"unexpected paw_front_L offset line: {text[line:end]!r}")
    bound = "0" if depth_mm == 0 else f"[{-float(depth_mm)}, 0]"
    return text[:line] + f"offset = [0, {bound}, 0]" + text[end:]


def _wrist_posture(session: Path, skeleton_run: str) -> dict:
    """Metacarpal flexion (x) of the labelled frames' fitted poses, both sides, degrees."""
    from lab.session import Session

    with Session.open(session) as s:
        base = s.run_path("skeleton", skeleton_run)
        rotations = s.read_array(base + "/rotations").data
        bones = [str(b) for b in s.read_array(base + "/bone_names").data]
        markers = [str(m) for m in s.read_array(base + "/marker_names").data]
        offsets = s.read_array(base + "/marker_offsets").data
        errors = np.asarray(s.read_array(base + "/errors").data)
    flexion = np.degrees(np.concatenate([rotations[:, bones.index(b), 0] for b in ("metacarpal_L", "metacarpal_R")]))
    errors = errors[np.isfinite(errors)]
    return {"skeleton": skeleton_run, "paw_front_offset_y_mm": round(float(offsets[markers.index("paw_front_L"), 1]), 2),
            "wrist_flexion_median_deg": round(float(np.median(flexion)), 1),
            "wrist_on_35deg_limit": round(float(np.mean(flexion > 34.9)), 2),
            "label_fit_mean_median_rmse_px": [round(float(errors.mean()), 3), round(float(np.median(errors)), 3),
                                              round(float(np.sqrt(np.mean(errors ** 2))), 3)]}


def cameras(args: argparse.Namespace) -> None:
    if not bench.DATA.exists():
        print(f"skipped: {bench.DATA} not found")
        return
    from lab.session import Session
    from lab.workflows.learning import learn_session_skeleton
    from recon.reconstruct import reconstruct
    from recon.session_io import read_learned_skeleton, read_skeleton_ensemble

    cases = [("labels_dlc_081600_082400", 81600, 82400), ("labels_dlc_114800_115700", 114800, 115700)]
    with tempfile.TemporaryDirectory() as tmp:
        session = bench._real_session(Path(tmp))
        learn_session_skeleton(session, name="ensemble", ensemble_members=args.members, ensemble_seed=0)
        with Session.open(session) as s:
            ensemble = read_skeleton_ensemble(s, "ensemble")
            definition = read_learned_skeleton(s, "ensemble")[0]
        variants = []
        for depth in args.paw_depths_mm:
            path = Path(tmp) / f"paw-{depth:g}.toml"
            path.write_text(_paw_depth_definition(definition, depth))
            name = f"paw-{depth:g}mm"
            learn_session_skeleton(session, name=name, skeleton_override=str(path))
            variants.append(name)
        with Session.open(session) as s:            # (lengths, offsets) of each bounded skeleton
            others = [read_learned_skeleton(s, name)[1:] for name in variants]
        for run in ["ensemble"] + variants:
            print(json.dumps(_wrist_posture(session, run)), flush=True)
        member_skeletons = [(ensemble.group_lengths[k], ensemble.marker_offsets[k]) for k in range(ensemble.members)]
        for (run, start, stop), step in ((case, step) for case in cases for step in (5, 1)):
            skeleton, cams, lengths, offsets, frames, uv, conf = bench.load_real(session, run, start, stop, step,
                                                                                 "ensemble")
            confident = np.isfinite(uv[..., 0]) & (conf > 0.9)
            for leave_out in range(len(cams)):
                used = conf.copy()
                used[:, leave_out] = 0.0
                ok = confident[:, leave_out]

                def left_out_error(uv_hat: np.ndarray) -> np.ndarray:
                    return np.linalg.norm(uv_hat - uv, axis=-1)[:, leave_out][ok]

                uv_hats = [reconstruct(skeleton, cams, frames, uv, used, g, o).reprojected_px
                           for g, o in [(lengths, offsets)] + member_skeletons]
                alone = [float(np.percentile(left_out_error(u), 95)) for u in uv_hats]
                pooled = left_out_error(np.mean(uv_hats, axis=0))
                row = {"first_frame": start, "step": step, "left_out": cams.names[leave_out],
                       "run_skeleton_p95_px": round(alone[0], 2),
                       "members_p95_px": [round(a, 2) for a in alone[1:]],
                       "pooled_median_p95_px": [round(float(np.median(pooled)), 3),
                                                round(float(np.percentile(pooled, 95)), 2)]}
                for name, (g, o) in zip(variants, others):
                    e = left_out_error(reconstruct(skeleton, cams, frames, uv, used, g, o).reprojected_px)
                    row[f"{name}_p95_px"] = round(float(np.percentile(e, 95)), 2)
                print(json.dumps(row), flush=True)


def _without_camera(session: Path, run: str, camera: str) -> str:
    from detect.observations import MarkerDetections
    from detect.session_io import read_detections, write_detections
    from lab.session import Session

    name = f"{run}-without-{camera}"
    with Session.open(session, "r+") as s:
        if name not in s.runs("detection"):
            d = read_detections(s, run)
            confidence = d.confidence.copy()
            confidence[:, list(d.camera_names).index(camera)] = 0.0
            write_detections(s, name, MarkerDetections.create(d.frames, d.uv, confidence, list(d.camera_names),
                                                              list(d.marker_names), model=f"{run} without camera "
                                                              f"{camera}"))
    return name


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", choices=("simulated", "real", "members", "cameras"))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--members", type=int, default=4)
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--phases", action="store_true",
                        help="real: only 81600-82400 at dt = 5, from each of its five first frames")
    parser.add_argument("--paw-depths-mm", type=float, nargs="*", default=[0.0, 2.0],
                        help="cameras: also learn skeletons with the front paw marker within this depth, mm")
    args = parser.parse_args()
    {"simulated": simulated, "real": real, "members": members, "cameras": cameras}[args.mode](args)


if __name__ == "__main__":
    main()
