"""Pose reconstruction: speed of the ACM smoother, accuracy of the five variants, real-rig figures.

Run:
  .venv/bin/python benchmarks/bench_reconstruction.py speed      [--frames 1000 --repeats 3] [--floors default none]
                                                                 [--final-passes linearised]
  .venv/bin/python benchmarks/bench_reconstruction.py accuracy   [--frames 600 --seeds 3 --step 1]
  .venv/bin/python benchmarks/bench_reconstruction.py real       [--variants acm naive]
                                                                 [--final-passes linearised unscented]
                                                                 (needs ../shared/data)
  .venv/bin/python benchmarks/bench_reconstruction.py sensitivity (needs ../shared/data)
  .venv/bin/python benchmarks/bench_reconstruction.py offset      (needs ../shared/data)
  .venv/bin/python benchmarks/bench_reconstruction.py phases      [--final-passes linearised unscented]
                                                                 (needs ../shared/data)

speed: full EM + final smoothing of a simulated recording (4 cameras x 43 markers) with the
true animal, median of several runs, each in its own process (peak RSS per run); the
baseline measured in the same run is the reference's update, the textbook unscented update
that forms and inverts the innovation covariance S (up to 344 x 344) at every step, timed
over the same frames with the same sigma points. A cProfile of one run lists where the time
goes.

accuracy: simulated rigs with ground truth (seeds x frames; detector noise, occlusions,
confident outliers), skeleton learned from 200 simulated labelled frames, each variant
reconstructed from the same detections; joint errors, errors where markers were undetected
and against time since the last detection, velocity/acceleration tails, bone-angle errors,
how often the truth lies within +-2 posterior SDs (overall and per joint group); and the ACM
once more with the true skeleton, to separate the learned skeleton's error.

real: the published rig's table_2 DeepLabCut sequences with the skeleton learned from
table_2's manual labels; reprojection error against confident detections, and the
leave-one-camera-out error of camera 0 (cam1), for the ACM and the naive skeleton; each
median and p95 with a 95 % interval from a moving-block bootstrap over the frames (blocks of
one second): a rough guide to how much the figure depends on which frames it pools.

sensitivity: the real figures of 81600-82400 at dt = 5 with several equally well fitting
learned skeletons, and after a fixed number of EM iterations.

offset: for 81600-82400 at dt = 5 and 1, each final pass's mean 3D offset from the markers
triangulated from >= 3 confident cameras, and its mean reprojection residual per camera.

phases: 81600-82400 at dt = 5 from each of the five possible first frames (81600 ... 81604;
the reference's figures are for 81600): the ACM's figures, all cameras and camera 0 left
out, for each final pass. Every phase is an equally valid dt = 5 sequence of the same
recording, so their spread is how much one such figure depends on which frames it happens
to take.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import pstats
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data" / "acm-rig-20210511"
LAB = [sys.executable, "-m", "lab.cli.main", "-q"]
VARIANTS = ("acm", "temporal", "joint-angle", "naive", "surface")
RATE_HZ = 100.0
#: joint groups for the calibration of the posterior SDs, by joint-name prefix
JOINT_GROUPS = {"head_spine": ("head", "spine"), "tail": ("tail",),
                "forelimbs": ("shoulder", "elbow", "wrist", "finger"),
                "hindlimbs": ("hip", "knee", "ankle", "paw", "toe")}
#: the ACM once more with the simulated animal's TRUE bone lengths and marker offsets: what the
#: learned skeleton's own error adds to the reconstruction error and to the SDs' miscalibration
TRUE_SKELETON_ROW = "acm-true-skeleton"
#: the ACM with the unscented pass itself reported (``--final-pass unscented``, acm-model.md as written)
UNSCENTED_ROW = "acm-unscented-final-pass"
#: the ACM without the floor in reconstruction (same learned skeleton), and without it anywhere
#: (skeleton learned with ``floor_px_per_mm=None`` too): the model before the floor (recon.floor)
NO_FLOOR_ROW = "acm-no-floor"
NO_FLOOR_ANYWHERE_ROW = "acm-no-floor-in-learning-or-reconstruction"
BOOTSTRAP_BLOCK_FRAMES = 100  # one second of the real rig's 100 Hz recording


# ------------------------------------------------------------------------------------- helpers
def _simulate(work: Path, frames: int, seed: int, labels: int) -> Path:
    path = work / f"sim-{seed}-{frames}.h5"
    if not path.exists():
        subprocess.run(LAB + ["simulate", "--rig", str(ROOT / "rigs" / "sim-4cam.toml"), "-n", str(frames),
                              "--labels", str(labels), "--seed", str(seed), "--out", str(path)], check=True,
                       stdout=subprocess.DEVNULL)
    return path


def _load_sim(path: Path):
    from detect.session_io import read_detections
    from lab.session import Session
    from recon.session_io import read_calibration

    with Session.open(path) as s:
        truth = {k: s.read_array(f"/ground_truth/sim/{k}").data
                 for k in ("joints", "markers", "group_lengths", "marker_offsets", "rotations")}
        return read_calibration(s, "truth"), read_detections(s, "sim"), truth


# ------------------------------------------------------------------------------------- speed
def _reference_update_seconds(model, y, observed, smoothed_mean, smoothed_cov, steps: int) -> float:
    """Seconds per step of the textbook update (explicit S and S^-1), at the same sigma points."""
    import torch

    n = model.n_state
    times = []
    with torch.no_grad():
        for t in range(steps):
            started = time.perf_counter()
            factor = torch.linalg.cholesky(smoothed_cov[t])
            spread = math.sqrt(n) * factor.T
            points = torch.cat([smoothed_mean[t] + spread, smoothed_mean[t] - spread])
            predicted = model(points)[:, observed[t]]
            y_hat = predicted.mean(0)
            dy = (predicted - y_hat) / math.sqrt(2 * n)
            dx = (points - smoothed_mean[t]) / math.sqrt(2 * n)
            S = dy.T @ dy + torch.diag(torch.full((dy.shape[1],), 1e-4, dtype=torch.float64))
            S_inv = torch.linalg.inv(S)
            C = dx.T @ dy
            K = C @ S_inv
            _ = smoothed_mean[t] + K @ (y[t, observed[t]] - y_hat)
            _ = smoothed_cov[t] - K @ S @ K.T
            _ = torch.logdet(S)
            times.append(time.perf_counter() - started)
    return statistics.median(times)


def _e_steps(variant: str, iterations: int, final_pass: str) -> int:
    """Filter + smoother passes over all frames of a temporal run: one per EM iteration, the
    unscented final one, and the linearised one if it ran (the unit of "per step-iteration")."""
    if variant not in ("acm", "temporal"):
        return 1
    return iterations + 1 + (final_pass == "linearised")


def _speed_one(frames: int, chain_frames: int, chain_overlap: int, profile: bool,
               final_pass: str = "linearised", floor: str = "default") -> dict:
    import torch

    from recon.em import EMOptions
    from recon.reconstruct import ReconstructionOptions, reconstruct
    from recon.skeleton import load_skeleton

    with tempfile.TemporaryDirectory() as tmp:
        path = _simulate(Path(tmp), frames, 21, 0)
        cameras, det, truth = _load_sim(path)
    skeleton = load_skeleton("acm-rodent")
    options = ReconstructionOptions(variant="acm", chain_frames=chain_frames, chain_overlap=chain_overlap,
                                    em=EMOptions(), final_pass=final_pass,
                                    **({} if floor == "default" else {"floor_sd_mm": None}))
    profiler = cProfile.Profile() if profile else None
    started = time.perf_counter()
    if profiler:
        profiler.enable()
    result = reconstruct(skeleton, cameras, det.frames, det.uv, det.confidence, truth["group_lengths"],
                         truth["marker_offsets"], options=options)
    if profiler:
        profiler.disable()
    wall = time.perf_counter() - started
    seg = result.segments[0]
    e_steps = _e_steps("acm", seg.iterations, final_pass)
    error = np.linalg.norm(result.joints - truth["joints"], axis=-1)
    out = {"frames": frames, "chain_frames": chain_frames, "chain_overlap": chain_overlap, "final_pass": final_pass,
           "floor": floor, "wall_s": wall, "em_iterations": seg.iterations,
           "e_steps": e_steps, "em_wall_s": wall,
           "ms_per_step_iteration": wall / (frames * e_steps) * 1e3,
           "joint_error_median_mm": float(np.median(error)),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if profiler:
        text = io.StringIO()
        pstats.Stats(profiler, stream=text).sort_stats("tottime").print_stats(15)
        out["profile"] = text.getvalue()
        # the baseline, in this process: the textbook update at the final posterior's sigma points
        from recon.latent import PoseSpace
        from recon.measurement import MarkerObservationModel

        model = MarkerObservationModel.create(PoseSpace.create(skeleton), cameras, truth["group_lengths"],
                                              truth["marker_offsets"])
        T = len(det.frames)
        y = model.normalise(det.uv).reshape(T, -1)
        valid = np.isfinite(det.uv[..., 0]) & (det.confidence > 0.9)
        observed = torch.as_tensor(np.repeat(valid[..., None], 2, -1).reshape(T, -1))
        mean = torch.tensor(result.state_mean)
        cov = torch.tensor(result.state_covariance) + 1e-4 * torch.eye(model.n_state, dtype=torch.float64)
        torch.set_num_threads(1)
        out["reference_update_ms_per_step"] = _reference_update_seconds(model, y, observed, mean, cov, 100) * 1e3
    return out


def speed(args: argparse.Namespace) -> None:
    runs = []
    for r in range(args.repeats):
        for floor in args.floors:                    # interleaved, so that both see the same machine
            spec = json.dumps({"frames": args.frames, "chain_frames": args.chain_frames,
                               "chain_overlap": args.chain_overlap, "profile": r == 0,
                               "final_pass": args.final_passes[0], "floor": floor})
            done = subprocess.run([sys.executable, __file__, "one-speed", spec], capture_output=True, text=True,
                                  check=False)
            if done.returncode != 0:
                print(done.stderr[-3000:])
                raise SystemExit(1)
            runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    profiles = {run["floor"]: run.pop("profile") for run in runs if "profile" in run}
    for run in runs:
        print(json.dumps(run))
    for floor in args.floors:
        mine = [r for r in runs if r["floor"] == floor]
        wall = statistics.median(r["wall_s"] for r in mine)
        per = statistics.median(r["ms_per_step_iteration"] for r in mine)
        print(f"floor {floor}: median of {len(mine)}: {wall:.1f} s for {args.frames} frames, {per:.3f} ms per "
              f"step-iteration (against the reference's 74 ms, measured on the Xeon of 2026-12-15: {74 / per:.0f}x; "
              f"compare machines with the in-run baseline below); peak RSS "
              f"{statistics.median(r['peak_rss_mb'] for r in mine):.0f} MB; baseline in the same run: textbook "
              f"update with explicit S^-1: {mine[0]['reference_update_ms_per_step']:.2f} ms per step (update only)")
    for floor, profile in profiles.items():
        print(f"profile (floor {floor}):")
        print(profile)


# ------------------------------------------------------------------------------------- accuracy
def _angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _metrics(skeleton, result, truth, valid, step: int = 1) -> dict:
    """Accuracy figures of one reconstruction against the simulated truth (every ``step``-th frame)."""
    dt_ms = 1000.0 * step / RATE_HZ
    out: dict[str, float] = {}
    markers = np.linalg.norm(result.markers - truth["markers"], axis=-1)                    # (T, M)
    detected = valid.sum(1) >= 2                                                             # (T, M) triangulable
    out["marker_median_mm"] = float(np.nanmedian(markers))
    out["marker_p95_mm"] = float(np.nanpercentile(markers, 95))
    out["marker_undetected_median_mm"] = float(np.nanmedian(markers[~detected])) if (~detected).any() else math.nan
    out["marker_undetected_p95_mm"] = float(np.nanpercentile(markers[~detected], 95)) if (~detected).any() else math.nan
    out["marker_missing_fraction"] = float(np.isnan(markers).mean())
    # time since the marker was last detected in >= 2 cameras
    since = np.zeros(detected.shape)
    for t in range(1, len(since)):
        since[t] = np.where(detected[t], 0, since[t - 1] + 1)
    for lo, hi in ((0, 0), (1, 5), (6, 20), (21, 10 ** 9)):
        sel = (since >= lo) & (since <= hi)
        key = f"marker_median_mm_since_{lo}_{hi if hi < 10 ** 9 else 'inf'}"
        out[key] = float(np.nanmedian(markers[sel])) if sel.any() and np.isfinite(markers[sel]).any() else math.nan
    if np.isfinite(result.joints).any():
        joints = np.linalg.norm(result.joints - truth["joints"], axis=-1)                    # (T, J)
        out["joint_median_mm"] = float(np.nanmedian(joints))
        out["joint_p95_mm"] = float(np.nanpercentile(joints, 95))
        out["joint_fraction_over_40mm"] = float(np.nanmean(joints > 40))
        velocity = np.linalg.norm(np.diff(result.joints, axis=0), axis=-1) / 10.0 / dt_ms      # cm/ms
        acceleration = np.linalg.norm(np.diff(result.joints, 2, axis=0), axis=-1) / 10.0 / dt_ms ** 2
        true_v = np.linalg.norm(np.diff(truth["joints"], axis=0), axis=-1) / 10.0 / dt_ms
        true_a = np.linalg.norm(np.diff(truth["joints"], 2, axis=0), axis=-1) / 10.0 / dt_ms ** 2
        out["velocity_fraction_over_0.08"] = float(np.mean(velocity > 0.08))
        out["acceleration_fraction_over_0.02"] = float(np.mean(acceleration > 0.02))
        out["truth_velocity_fraction_over_0.08"] = float(np.mean(true_v > 0.08))
        out["truth_acceleration_fraction_over_0.02"] = float(np.mean(true_a > 0.02))
        child = np.arange(1, skeleton.n_joints)              # joint b + 1 is the child of bone b
        parent = skeleton.bone_parent_joint
        est = result.joints[:, child] - result.joints[:, parent]
        tru = truth["joints"][:, child] - truth["joints"][:, parent]
        angle = _angle_between(est, tru)
        out["bone_angle_median_deg"] = float(np.nanmedian(angle))
        out["bone_angle_p95_deg"] = float(np.nanpercentile(angle, 95))
        if np.isfinite(result.joint_std).any():
            z = (result.joints - truth["joints"]) / result.joint_std
            for group, fraction in within_2sd_by_group(skeleton, z).items():
                out["joint_error_within_2sd_fraction" + ("" if group == "all" else f"_{group}")] = fraction
    return out


def within_2sd_by_group(skeleton, z: np.ndarray) -> dict[str, float]:
    """Share of ``|z| < 2`` over all joints ("all") and per ``JOINT_GROUPS`` group; ``z`` is
    (frame, joint, xyz) errors in posterior SDs (a NaN counts as outside)."""
    inside = np.abs(z) < 2
    out = {"all": float(inside.mean())}
    for group, prefixes in JOINT_GROUPS.items():
        index = [j for j, name in enumerate(skeleton.joint_names) if name.startswith(prefixes)]
        out[group] = float(inside[:, index].mean())
    return out


def _accuracy_one(frames: int, seed: int, step: int = 1, variants: tuple[str, ...] = VARIANTS) -> list[dict]:
    from detect.session_io import read_labels
    from lab.session import Session
    from recon.learn import LearningOptions, learn_skeleton
    from recon.reconstruct import ReconstructionOptions, reconstruct
    from recon.skeleton import load_skeleton

    skeleton = load_skeleton("acm-rodent")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = _simulate(Path(tmp), frames, seed, 200)
        cameras, det, truth = _load_sim(path)
        with Session.open(path) as s:
            labels = read_labels(s, "sim")
    learned = learn_skeleton(skeleton, cameras, labels.frames, labels.uv, species="rat", weight_g=300.0)
    learned_no_floor = learn_skeleton(skeleton, cameras, labels.frames, labels.uv, species="rat", weight_g=300.0,
                                      options=LearningOptions(floor_px_per_mm=None))
    if step > 1:                                   # every step-th frame, as the real rig's dt = 5
        pick = slice(None, None, step)
        det = type(det).create(det.frames[pick], det.uv[pick], det.confidence[pick], det.camera_names,
                               det.marker_names, model=det.model)
        truth = {k: (v[pick] if k in ("joints", "markers", "rotations") else v) for k, v in truth.items()}
    valid = np.isfinite(det.uv[..., 0]) & (det.confidence > 0.9)
    for variant in variants:
        started = time.perf_counter()
        result = reconstruct(skeleton, cameras, det.frames, det.uv, det.confidence, learned.group_lengths,
                             learned.marker_offsets, options=ReconstructionOptions(variant=variant))
        row = {"seed": seed, "frames": frames, "step": step, "variant": variant,
               "wall_s": time.perf_counter() - started, "em_iterations": result.segments[0].iterations}
        row.update(_metrics(skeleton, result, truth, valid, step))
        rows.append(row)
    default_floor = ReconstructionOptions().floor_sd_mm
    extra = [(UNSCENTED_ROW, learned.group_lengths, learned.marker_offsets, "unscented", default_floor),
             (TRUE_SKELETON_ROW, truth["group_lengths"], truth["marker_offsets"], "linearised", default_floor),
             (NO_FLOOR_ROW, learned.group_lengths, learned.marker_offsets, "linearised", None),
             (NO_FLOOR_ANYWHERE_ROW, learned_no_floor.group_lengths, learned_no_floor.marker_offsets, "linearised",
              None)]
    for name, lengths, offsets, final_pass, floor in extra:
        started = time.perf_counter()
        result = reconstruct(skeleton, cameras, det.frames, det.uv, det.confidence, lengths, offsets,
                             options=ReconstructionOptions(variant="acm", final_pass=final_pass, floor_sd_mm=floor))
        row = {"seed": seed, "frames": frames, "step": step, "variant": name,
               "wall_s": time.perf_counter() - started, "em_iterations": result.segments[0].iterations}
        row.update(_metrics(skeleton, result, truth, valid, step))
        rows.append(row)
    return rows


def accuracy(args: argparse.Namespace) -> None:
    rows = []
    for seed in range(1, args.seeds + 1):
        done = subprocess.run([sys.executable, __file__, "one-accuracy",
                               json.dumps({"frames": args.frames, "seed": seed, "step": args.step,
                                           "variants": args.variants or list(VARIANTS)})],
                              capture_output=True, text=True, check=False)
        if done.returncode != 0:
            print(done.stderr[-3000:])
            raise SystemExit(1)
        for line in done.stdout.strip().splitlines():
            if line.startswith("{"):
                rows.append(json.loads(line))
                print(line, flush=True)
    keys = [k for k in rows[0] if k not in ("seed", "frames", "step", "variant")]
    print("\nmedian over seeds:")
    for variant in (*(args.variants or VARIANTS), UNSCENTED_ROW, TRUE_SKELETON_ROW, NO_FLOOR_ROW,
                    NO_FLOOR_ANYWHERE_ROW):
        sel = [r for r in rows if r["variant"] == variant]
        summary = {k: statistics.median(r.get(k, math.nan) for r in sel) for k in keys
                   if all(isinstance(r.get(k), (int, float)) for r in sel)}
        print(variant, json.dumps({k: round(v, 4) for k, v in summary.items()}))


# ------------------------------------------------------------------------------------- real data
def _real_session(work: Path) -> Path:
    session = work / "table_2.h5"
    subprocess.run(LAB + ["import", "acm", str(session), "--rig", str(ROOT / "rigs" / "acm-table-2021.toml"),
                          "--calibration-dir", str(DATA), "--labels", str(DATA / "table_2" / "labels_manual.npz"),
                          "--detections", str(DATA / "table_2" / "labels_dlc_081600_082400.npy"),
                          "--detections", str(DATA / "table_2" / "labels_dlc_114800_115700.npy")],
                   check=True, stdout=subprocess.DEVNULL)
    from lab.workflows.learning import learn_session_skeleton

    learn_session_skeleton(session)
    return session


def load_real(session: Path, run: str, start: int, stop: int, step: int, skeleton_run: str = "learned"):
    """(skeleton, cameras, group lengths, offsets, frames, uv, confidence) of every ``step``-th
    frame of a real detections run in [start, stop), aligned to the learned skeleton."""
    from detect.session_io import read_detections
    from lab.session import Session
    from lab.workflows.alignment import align_detections
    from recon.session_io import read_calibration, read_learned_skeleton
    from recon.skeleton import Skeleton

    with Session.open(session) as s:
        det = read_detections(s, run)
        cameras = read_calibration(s, "acm")
        text, lengths, offsets = read_learned_skeleton(s, skeleton_run)
    skeleton = Skeleton.from_toml(text)
    uv, conf, cameras, _ = align_detections(det, cameras, skeleton, run)
    pick = (det.frames >= start) & (det.frames < stop) & ((det.frames - start) % step == 0)
    return skeleton, cameras, lengths, offsets, det.frames[pick], uv[pick], conf[pick]


def _real_one(session: Path, run: str, start: int, stop: int, step: int, variant: str, leave_out: int | None,
              em=None, skeleton_run: str = "learned", final_pass: str = "linearised",
              floor_sd_mm: float | None | str = "default") -> dict:
    """One reconstruction's figures (``floor_sd_mm``: "default" keeps ReconstructionOptions')."""
    from recon.em import EMOptions
    from recon.reconstruct import ReconstructionOptions, reconstruct

    skeleton, cameras, lengths, offsets, frames, uv, conf = load_real(session, run, start, stop, step, skeleton_run)
    used_conf = conf.copy()
    if leave_out is not None:
        used_conf[:, leave_out] = 0.0
    started = time.perf_counter()
    floor = {} if floor_sd_mm == "default" else {"floor_sd_mm": floor_sd_mm}
    options = ReconstructionOptions(variant=variant, final_pass=final_pass, em=EMOptions() if em is None else em,
                                    **floor)
    result = reconstruct(skeleton, cameras, frames, uv, used_conf, lengths, offsets, options=options)
    wall = time.perf_counter() - started
    confident = np.isfinite(uv[..., 0]) & (conf > 0.9)
    error = np.linalg.norm(result.reprojected_px - uv, axis=-1)                              # (T, C, M)
    cams = [leave_out] if leave_out is not None else list(range(len(cameras)))
    e = error[:, cams][confident[:, cams]]
    median_ci, p95_ci = _block_bootstrap([error[t, cams][confident[t, cams]] for t in range(len(frames))],
                                         block=max(1, round(BOOTSTRAP_BLOCK_FRAMES / step)))
    seg = result.segments[0]
    return {"run": run, "step": step, "frames": len(frames), "variant": variant,
            "final_pass": final_pass if variant in ("acm", "temporal") else None, "left_out": leave_out,
            "wall_s": wall, "em_iterations": seg.iterations,
            "ms_per_step_iteration": wall / (len(frames) * _e_steps(variant, seg.iterations, final_pass)) * 1e3,
            "median_px": float(np.nanmedian(e)), "p95_px": float(np.nanpercentile(e, 95)), "points": int(e.size),
            "median_ci95_px": median_ci, "p95_ci95_px": p95_ci}


def _block_bootstrap(per_frame: list[np.ndarray], block: int, draws: int = 2000, seed: int = 0
                     ) -> tuple[list[float], list[float]]:
    """95 % intervals of the median and p95 of the pooled errors under a circular moving-block
    bootstrap over the frames: runs of ``block`` consecutive frames are resampled with
    replacement, so errors that persist over nearby frames (a smoothed track, a bias held for
    a stride) stay together. NaN errors are ignored."""
    per_frame = [v[np.isfinite(v)] for v in per_frame]
    count = len(per_frame)
    sizes = np.array([len(v) for v in per_frame])
    if count == 0 or sizes.sum() == 0:
        return [math.nan, math.nan], [math.nan, math.nan]
    pooled = np.concatenate(per_frame)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    block = max(1, min(block, count))
    rng = np.random.default_rng(seed)
    resampled = np.empty((draws, 2))
    for k in range(draws):
        first = rng.integers(0, count, -(-count // block))
        frames = ((first[:, None] + np.arange(block)[None, :]) % count).reshape(-1)[:count]
        values = pooled[np.concatenate([np.arange(starts[i], starts[i] + sizes[i]) for i in frames])]
        resampled[k] = (np.median(values), np.percentile(values, 95)) if values.size else (math.nan, math.nan)
    low, high = np.nanpercentile(resampled, [2.5, 97.5], axis=0)
    return [float(low[0]), float(high[0])], [float(low[1]), float(high[1])]


def real(args: argparse.Namespace) -> None:
    if not DATA.exists():
        print(f"skipped: {DATA} not found")
        return
    with tempfile.TemporaryDirectory() as tmp:
        session = _real_session(Path(tmp))
        cases = [("labels_dlc_081600_082400", 81600, 82400), ("labels_dlc_114800_115700", 114800, 115700)]
        for run, start, stop in cases:
            for step in (5, 1):
                for variant in args.variants or ["acm", "naive"]:
                    passes = args.final_passes if variant in ("acm", "temporal") else ["linearised"]
                    for final_pass in passes:
                        for leave_out in (None, 0):
                            if run.startswith("labels_dlc_114800") and leave_out is not None:
                                continue
                            row = _real_one(session, run, start, stop, step, variant, leave_out,
                                            final_pass=final_pass)
                            print(json.dumps(row), flush=True)


def offset(args: argparse.Namespace) -> None:
    """The systematic offset of each final pass: the mean 3D difference between the reconstructed
    markers and the markers triangulated from the confident detections of >= 3 cameras (arena
    frame, mm), and the mean reprojection residual per camera (px), for 81600-82400."""
    if not DATA.exists():
        print(f"skipped: {DATA} not found")
        return
    from recon.reconstruct import ReconstructionOptions, reconstruct
    from recon.triangulation import triangulate

    with tempfile.TemporaryDirectory() as tmp:
        session = _real_session(Path(tmp))
        for step in (5, 1):
            skeleton, cameras, lengths, offsets, frames, uv, conf = load_real(
                session, "labels_dlc_081600_082400", 81600, 82400, step)
            confident = np.isfinite(uv[..., 0]) & (conf > 0.9)
            seen = np.where(confident[..., None], uv, np.nan)
            triangulated = triangulate(seen.transpose(0, 2, 1, 3), cameras, min_cameras=3)     # (T, M, 3)
            for final_pass in ("unscented", "linearised"):
                result = reconstruct(skeleton, cameras, frames, uv, conf, lengths, offsets,
                                     options=ReconstructionOptions(final_pass=final_pass))
                difference = result.markers - triangulated
                both = np.isfinite(difference[..., 0])
                residual = result.reprojected_px - uv
                error = np.linalg.norm(residual, axis=-1)[confident]
                print(json.dumps({
                    "step": step, "final_pass": final_pass, "points_3d": int(both.sum()),
                    "mean_offset_mm": np.round(difference[both].mean(0), 2).tolist(),
                    "mean_residual_px_per_camera": [np.round(residual[:, c][confident[:, c]].mean(0), 2).tolist()
                                                    for c in range(len(cameras))],
                    "median_px": round(float(np.median(error)), 3),
                    "p95_px": round(float(np.percentile(error, 95)), 2)}), flush=True)


def phases(args: argparse.Namespace) -> None:
    """81600-82400 at dt = 5 from each of its five first frames (see the module docstring)."""
    if not DATA.exists():
        print(f"skipped: {DATA} not found")
        return
    run, start, stop, step = "labels_dlc_081600_082400", 81600, 82400, 5
    with tempfile.TemporaryDirectory() as tmp:
        session = _real_session(Path(tmp))
        for final_pass in args.final_passes:
            for phase in range(step):
                rows = [_real_one(session, run, start + phase, stop, step, "acm", leave_out, final_pass=final_pass)
                        for leave_out in (None, 0)]
                print(json.dumps({"final_pass": final_pass, "first_frame": start + phase, "steps": rows[0]["frames"],
                                  "all_cameras": [round(rows[0]["median_px"], 3), round(rows[0]["p95_px"], 2)],
                                  "cam1_left_out": [round(rows[1]["median_px"], 3), round(rows[1]["p95_px"], 2)],
                                  "em_iterations": [rows[0]["em_iterations"], rows[1]["em_iterations"]]}),
                      flush=True)


def sensitivity(args: argparse.Namespace) -> None:
    """How much 81600-82400 at dt = 5 moves with equally good skeletons, and with the EM iterations.

    Skeletons: table_2's labels learned with the mean squared error (the reference's objective)
    from initial skeletons scaled by 0.8-1.1 (each fit converges to its own optimum of the same
    objective, RMS within 1 %); for each, the ACM's reprojection error against the confident
    detections and with camera 0 left out. Then, for the mean-squared-error skeleton from the
    typical start, the same figures after a fixed number of EM iterations.
    """
    if not DATA.exists():
        print(f"skipped: {DATA} not found")
        return
    from lab.workflows.learning import learn_session_skeleton
    from recon.em import EMOptions
    from recon.learn import LearningOptions

    run, start, stop = "labels_dlc_081600_082400", 81600, 82400
    with tempfile.TemporaryDirectory() as tmp:
        session = _real_session(Path(tmp))
        for scale in (1.0, 0.8, 0.9, 1.1):
            name = f"start-x{scale}"
            _, learned, _ = learn_session_skeleton(session, name=name,
                                                   options=LearningOptions(loss="mse", initial_length_scale=scale))
            o = learned.overall
            rows = [_real_one(session, run, start, stop, 5, "acm", leave_out, skeleton_run=name)
                    for leave_out in (None, 0)]
            print(json.dumps({"initial_length_scale": scale, "fit_mean_median_rmse_px": [o.mean, o.median, o.rmse],
                              "all_cameras": [rows[0]["median_px"], rows[0]["p95_px"]],
                              "cam1_left_out": [rows[1]["median_px"], rows[1]["p95_px"]]}), flush=True)
        for iterations in (1, 3, 5, 8, 10, 15, 20, 30):
            em = EMOptions(max_iterations=iterations, parameter_tolerance=0.0)
            rows = [_real_one(session, run, start, stop, 5, "acm", leave_out, em=em, skeleton_run="start-x1.0")
                    for leave_out in (None, 0)]
            print(json.dumps({"em_iterations": iterations, "all_cameras": [rows[0]["median_px"], rows[0]["p95_px"]],
                              "cam1_left_out": [rows[1]["median_px"], rows[1]["p95_px"]]}), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", choices=("speed", "accuracy", "real", "sensitivity", "offset", "phases",
                                         "one-speed", "one-accuracy"))
    parser.add_argument("spec", nargs="?")
    parser.add_argument("--frames", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--chain-frames", type=int, default=0)
    parser.add_argument("--step", type=int, default=1, help="accuracy: use every K-th simulated frame")
    parser.add_argument("--chain-overlap", type=int, default=30)
    parser.add_argument("--variants", nargs="+", default=None,
                        help="real (default acm naive), accuracy (default all): the variants to run")
    parser.add_argument("--floors", nargs="+", default=["default"], choices=("default", "none"),
                        help="speed: with the default floor and/or without it (interleaved)")
    parser.add_argument("--final-passes", nargs="+", default=["linearised", "unscented"],
                        help="real: the temporal variants' final passes to run; speed: the first is timed")
    args = parser.parse_args()
    if args.mode == "one-speed":
        spec = json.loads(args.spec)
        print(json.dumps(_speed_one(spec["frames"], spec["chain_frames"], spec["chain_overlap"], spec["profile"],
                                    spec["final_pass"], spec.get("floor", "default"))))
    elif args.mode == "one-accuracy":
        spec = json.loads(args.spec)
        for row in _accuracy_one(spec["frames"], spec["seed"], spec["step"], tuple(spec["variants"])):
            print(json.dumps(row), flush=True)
    elif args.mode == "speed":
        args.frames = args.frames or 1000
        speed(args)
    elif args.mode == "accuracy":
        args.frames = args.frames or 600
        accuracy(args)
    elif args.mode == "sensitivity":
        sensitivity(args)
    elif args.mode == "offset":
        offset(args)
    elif args.mode == "phases":
        phases(args)
    else:
        real(args)


if __name__ == "__main__":
    main()
