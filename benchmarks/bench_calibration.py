"""Multi-camera calibration (recon.calibration.solve): bundle adjustment and whole-solve timings.

Run:  .venv/bin/python benchmarks/bench_calibration.py [--runs 3] [--views 200]

A synthetic rig like the paper's (4 cameras, 1280x1024, focal ~1300 px, k1 -0.2, k2 0.1, 1.25 m
above the arena corners) sees a 7x5-square ChArUco-like board (40 mm squares, 24 inner corners)
in ``--views`` random poses (4 of them flat on the floor); corners inside the images are kept,
with 0.3 px Gaussian noise per axis and 25 gross outliers (8-30 px). Each run is a fresh
process with fresh data (seed = run number); the figures are medians over the runs of

* ``bundle_s``: the joint bundle adjustment alone (all outlier-rejection rounds),
* ``total_s``: the whole :func:`recon.calibration.solve.calibrate` (pre-flight, per-camera
  ``cv2.calibrateCamera`` + PnP, pose-graph initialisation, bundle adjustment),

and the accuracy against the truth: focal lengths, camera centres in the gauge frame (the
reference camera's) and in the arena frame fitted to the 4 floor views.

If this OpenCV has ``cv2.calibrateMultiview`` (OpenCV 5), each run also calibrates the same
detections with it (and once more without the gross outliers), as a cross-check reported
beside ours (not asserted). Its intrinsics
stage cannot take partial boards (it treats the ``(-1, -1)`` placeholders as points), so it
gets only the detections of the whole board; it fails on mm-sized object points (its
collinearity test divides by the squared board size), so the board is given in metres.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

import cv2
import numpy as np
import scipy

from recon.calibration.extrinsics import ArenaFrame
from recon.calibration.solve import BoardObservations, arena_frame_for_floor_view, calibrate
from recon.camera import Camera, CameraSet, look_at
from recon.projection import project
from recon.rotations import rotation_matrix_from_rvec

IMAGE_SIZE = (1280, 1024)
FACE_UP = np.diag([1.0, -1.0, -1.0])  # board z into the board: face up means board z down
FLOOR = (((-100.0, 80.0), 0.0), ((150.0, 300.0), 0.7), ((-450.0, -200.0), -1.2),
         ((300.0, -350.0), 2.5))


def _rig() -> CameraSet:
    corners = ((1, 1), (-1, 1), (-1, -1), (1, -1))
    return CameraSet.create(
        look_at(f"cam{i}", (sx * 800.0, sy * 560.0, 1250.0), (sx * 100.0, sy * 70.0, 0.0),
                focal_px=(1300.0 + 10 * i, 1302.0 + 10 * i), image_size=IMAGE_SIZE,
                distortion=(-0.2, 0.1, 0.0, 0.0, 0.0),
                principal_point_px=(639.5 + 6 * i, 511.5 - 5 * i))
        for i, (sx, sy) in enumerate(corners))


def _board() -> np.ndarray:
    i, j = np.meshgrid(np.arange(1, 7), np.arange(1, 5), indexing="xy")
    return np.stack([i.ravel() * 40.0, j.ravel() * 40.0, np.zeros(i.size)], axis=1)


def _synthesize(seed: int, cameras: CameraSet, views: int
                ) -> tuple[BoardObservations, np.ndarray, np.ndarray]:
    """Observations, their dense uv ``(camera, view, corner, 2)`` (NaN = missing), and the
    same before the gross outliers were added."""
    rng = np.random.default_rng(seed)
    board = _board()
    poses = [(rotation_matrix_from_rvec(np.array([0.0, 0.0, yaw])) @ FACE_UP,
              np.array([x, y, 0.0])) for (x, y), yaw in FLOOR]
    for _ in range(views - len(poses)):
        axis = np.array([*rng.normal(size=2), 0.0])
        tilt = rotation_matrix_from_rvec(axis / np.linalg.norm(axis) * rng.uniform(0, 0.87))
        yaw = rotation_matrix_from_rvec(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]))
        rotation = tilt @ yaw @ FACE_UP
        centre = rng.uniform((-600, -500, 0), (600, 500, 400))
        poses.append((rotation, centre - rotation @ board.mean(axis=0)))
    uv = np.full((len(cameras), views, len(board), 2), np.nan)
    for v, (rotation, translation) in enumerate(poses):
        world = board @ rotation.T + translation
        projected, depth = project(world, cameras, return_depth=True)
        for c, camera in enumerate(cameras):
            towards = camera.centre_mm - world.mean(axis=0)
            if towards @ -rotation[:, 2] <= 0.3 * np.linalg.norm(towards):
                continue
            inside = camera.is_inside_image(projected[:, c]) & (depth[:, c] > 0)
            if inside.sum() >= 4:
                uv[c, v, inside] = projected[inside, c]
    uv += rng.normal(0.0, 0.3, uv.shape)
    without_outliers = uv.copy()
    seen = np.argwhere(np.all(np.isfinite(uv), axis=-1))
    picked = seen[rng.choice(len(seen), 25, replace=False)]
    angle = rng.uniform(0, 2 * np.pi, len(picked))
    uv[tuple(picked.T)] += rng.uniform(8, 30, (len(picked), 1)) * np.stack(
        [np.cos(angle), np.sin(angle)], axis=1)
    uv[~cameras[0].is_inside_image(uv)] = np.nan
    observations = BoardObservations.from_dense(cameras.names, [IMAGE_SIZE] * 4, board, uv)
    return observations, uv, without_outliers


def _gauge(cameras: CameraSet, name: str) -> CameraSet:
    frame = ArenaFrame(rotation=cameras[name].rotation, translation_mm=cameras[name].translation_mm)
    return frame.cameras(cameras)


def _accuracy(cameras: CameraSet, truth: CameraSet) -> dict[str, float]:
    """Worst focal-length error (relative) and camera-centre error (mm), same frame."""
    return {"focal_rel_err_max": float(np.max(np.abs(cameras.focal_px / truth.focal_px - 1))),
            "centre_err_mm_max": float(np.max(np.linalg.norm(
                cameras.centres_mm - truth.centres_mm, axis=1)))}


def _opencv_multiview(observations: BoardObservations, dense_uv: np.ndarray,
                      truth: CameraSet) -> dict[str, object]:
    count, views = dense_uv.shape[:2]
    mask = np.all(np.isfinite(dense_uv), axis=(2, 3)).astype(np.uint8)  # whole boards only
    image_points = np.where(np.isfinite(dense_uv), dense_uv, -1.0).astype(np.float32)
    flags = np.full(count, cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST, dtype=np.int32)
    start = time.perf_counter()
    try:
        rms, ks, _, rvecs, tvecs = cv2.calibrateMultiview(
            [(observations.board_points_mm / 1000.0).astype(np.float32)] * views,
            [[image_points[c, v] for v in range(views)] for c in range(count)],
            [IMAGE_SIZE] * count, mask, np.full(count, cv2.CALIB_MODEL_PINHOLE, np.uint8),
            None, None, None, None, flagsForIntrinsics=flags)
    except cv2.error as error:
        return {"error": str(error).strip().splitlines()[-1]}
    seconds = time.perf_counter() - start
    # Their gauge is camera 0: X_c = R_c X_0 + T_c (T in the board's units, m).
    rotations = [cv2.Rodrigues(np.asarray(r, dtype=np.float64).reshape(3, 1))[0]
                 if np.size(r) == 3 else np.asarray(r, dtype=np.float64) for r in rvecs]
    solved = CameraSet.create(
        Camera.create(truth[c].name, fx=ks[c][0, 0], fy=ks[c][1, 1], cx=ks[c][0, 2],
                      cy=ks[c][1, 2], image_size=IMAGE_SIZE, rotation=rotations[c],
                      translation_mm=np.ravel(tvecs[c]) * 1000.0)
        for c in range(count))
    return {"seconds": seconds, "rms_px": float(rms), "full_board_detections": int(mask.sum()),
            **_accuracy(solved, _gauge(truth, truth.names[0]))}


def child(seed: int, views: int) -> dict[str, object]:
    """One run: fresh data, our solve and (if available) OpenCV's calibrateMultiview."""
    truth = _rig()
    observations, dense, without_outliers = _synthesize(seed, truth, views)
    start = time.perf_counter()
    result = calibrate(observations)
    total = time.perf_counter() - start
    arena = result.in_arena_frame(arena_frame_for_floor_view(result, 0, more_floor_views=(1, 2, 3)))
    (x0, y0), _ = FLOOR[0]
    truth_arena = ArenaFrame(np.eye(3), np.array([-x0, -y0, 0.0])).cameras(truth)
    ours_in_cam0 = _gauge(result.cameras, truth.names[0])
    record: dict[str, object] = {
        "seed": seed, "views": views, "corners": int(result.considered.sum()),
        "bundle_s": result.bundle_wall_s, "total_s": total, "nfev": result.nfev,
        "njev": result.njev, "rounds": result.rounds, "rms_px": result.rms_px,
        "median_px": result.median_px, "rejected": int(result.rejected_corners.sum()),
        **_accuracy(result.cameras, _gauge(truth, result.reference_camera)),
        "arena_centre_err_mm_max": _accuracy(arena.cameras, truth_arena)["centre_err_mm_max"],
        "cam0_gauge": _accuracy(ours_in_cam0, _gauge(truth, truth.names[0])),
    }
    if hasattr(cv2, "calibrateMultiview"):
        record["opencv_calibrateMultiview"] = _opencv_multiview(observations, dense, truth)
        record["opencv_calibrateMultiview_without_outliers"] = _opencv_multiview(
            observations, without_outliers, truth)
    return record


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--views", type=int, default=200)
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.child, args.views)))
        return
    records = []
    for seed in range(1, args.runs + 1):
        output = subprocess.run([sys.executable, __file__, "--child", str(seed), "--views",
                                 str(args.views)], check=True, capture_output=True, text=True,
                                env={**os.environ, "OPENCV_LOG_LEVEL": "ERROR"})
        records.append(json.loads(output.stdout.strip().splitlines()[-1]))
    median = {key: statistics.median(float(r[key]) for r in records)
              for key in ("bundle_s", "total_s", "nfev", "rms_px", "median_px",
                          "focal_rel_err_max", "centre_err_mm_max", "arena_centre_err_mm_max")}
    summary = {"benchmark": "calibration", "cameras": 4, "views": args.views, "runs": args.runs,
               "median": median, "runs_detail": records,
               "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                           "numpy": np.__version__, "scipy": scipy.__version__,
                           "opencv": cv2.__version__}}
    opencv = [r["opencv_calibrateMultiview"] for r in records if "opencv_calibrateMultiview" in r]
    clean = [r["opencv_calibrateMultiview_without_outliers"] for r in records
             if "opencv_calibrateMultiview_without_outliers" in r]
    cross = ""
    if opencv and all("seconds" in o for o in opencv + clean):
        cross = (f"; cv2.calibrateMultiview (whole boards only, gauge camera 0): "
                 f"{statistics.median(o['seconds'] for o in opencv):.2f} s, focal err "
                 f"{100 * statistics.median(o['focal_rel_err_max'] for o in opencv):.2f} %, "
                 f"centre err {statistics.median(o['centre_err_mm_max'] for o in opencv):.1f} mm "
                 f"(without the outliers {100 * statistics.median(o['focal_rel_err_max'] for o in clean):.2f} %, "
                 f"{statistics.median(o['centre_err_mm_max'] for o in clean):.1f} mm); ours in "
                 f"the same gauge: centre err "
                 f"{statistics.median(r['cam0_gauge']['centre_err_mm_max'] for r in records):.2f} mm")
    print(f"calibration 4 cameras x {args.views} views, median of {args.runs} fresh processes: "
          f"bundle adjustment {median['bundle_s']:.2f} s, whole solve {median['total_s']:.2f} s, "
          f"RMS {median['rms_px']:.3f} px, focal err {100 * median['focal_rel_err_max']:.3f} %, "
          f"centre err {median['centre_err_mm_max']:.2f} mm (gauge), "
          f"{median['arena_centre_err_mm_max']:.2f} mm (arena){cross}")
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
