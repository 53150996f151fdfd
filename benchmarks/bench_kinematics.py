"""Forward kinematics + marker positions + projection: batched throughput vs a per-pose loop.

Run:  .venv/bin/python benchmarks/bench_kinematics.py [--repeats 7]

The reconstruction pushes 2n+1 = 101 sigma points per frame (201 for the pair step of the
M-step) through FK and the cameras; skeleton learning pushes every labelled frame at once.
The baseline is the same code called once per pose in a Python loop, measured in the same run.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from recon.camera import CameraSet, look_at, project_torch
from recon.kinematics import KinematicTree
from recon.latent import PoseSpace
from recon.skeleton import load_skeleton


def _cameras() -> CameraSet:
    return CameraSet.create([
        look_at(f"cam{i}", (sx * 800.0, sy * 560.0, 1250.0), (sx * 100.0, sy * 70.0, 0.0),
                focal_px=1300.0, image_size=(1280, 1024), distortion=(-0.2, 0.1, 0.0, 0.0, 0.0))
        for i, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1)))])


def _time(fn, repeats: int) -> float:
    fn()  # warm-up
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    torch.set_num_threads(2)
    skeleton = load_skeleton("acm-rodent")
    tree = KinematicTree(skeleton)
    space = PoseSpace.create(skeleton)
    cameras = _cameras().to_torch(torch.float64)
    lengths = tree.bone_lengths(torch.tensor(skeleton.typical_lengths("rat", 300.0), dtype=torch.float64))
    offsets = torch.zeros(skeleton.n_markers, 3, dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)

    def pipeline(z: torch.Tensor) -> torch.Tensor:
        root, rotations = space.to_pose(z)
        geo = tree.forward(root, rotations, lengths)
        return project_torch(tree.markers(geo, offsets), cameras).uv_px

    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, median of {args.repeats} runs")
    print(f"{'poses':>7} {'batched ms':>11} {'poses/s':>10} {'loop ms':>9} {'speed-up':>9}")
    for n in (101, 201, 1000, 10000):
        z = torch.randn(n, space.n_state, generator=gen, dtype=torch.float64) * 0.3
        batched = _time(lambda: pipeline(z), args.repeats)
        loop_n = min(n, 201)
        looped = _time(lambda: [pipeline(z[i:i + 1]) for i in range(loop_n)], max(3, args.repeats // 2))
        looped *= n / loop_n
        print(f"{n:>7} {batched * 1e3:>11.2f} {n / batched:>10.0f} {looped * 1e3:>9.1f} "
              f"{looped / batched:>8.0f}x")
    z = torch.randn(600, space.n_state, generator=gen, dtype=torch.float64, requires_grad=True)
    def with_gradient() -> None:
        pipeline(z).nan_to_num().square().sum().backward()
    grad = _time(with_gradient, args.repeats)
    print(f"forward + backward for 600 poses x 43 markers x 4 cameras: {grad * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
