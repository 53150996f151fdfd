"""Latent state -> pose -> forward kinematics -> markers -> projection: batched timings.

Run:  .venv/bin/python benchmarks/bench_kinematics.py [--repeats 15] [--threads 1,2]

The reconstruction pushes 2n+1 = 101 sigma points per frame (201 for the pair step of the
M-step) through the whole pipeline, and whole recordings (10^4 to 10^5 poses) at once;
skeleton learning pushes every labelled frame at once with gradients. For each torch thread
count and batch size this prints the median time of each stage (``PoseSpace.to_pose``,
``KinematicTree.forward``, the same with its ``joints`` and ``bone_frames`` outputs read (they
are made on first access, and the pipeline does not need them), ``KinematicTree.markers``,
``project_torch`` into 4 cameras) and of the pipeline, then the pipeline called once per pose
in a Python loop (the speed-up of batching, measured in the same run), then forward +
backward for 600 poses.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from recon.camera import CameraSet, look_at
from recon.kinematics import KinematicTree, PoseGeometry
from recon.latent import PoseSpace
from recon.projection import project_torch
from recon.skeleton import load_skeleton

SIZES = (100, 200, 1000, 10000)


def _cameras() -> CameraSet:
    return CameraSet.create([
        look_at(f"cam{i}", (sx * 800.0, sy * 560.0, 1250.0), (sx * 100.0, sy * 70.0, 0.0),
                focal_px=1300.0, image_size=(1280, 1024), distortion=(-0.2, 0.1, 0.0, 0.0, 0.0))
        for i, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1)))])


def _outputs(geometry: PoseGeometry) -> tuple[torch.Tensor, torch.Tensor]:
    return geometry.joints, geometry.bone_frames


def _time(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn`` in seconds, after one warm-up call."""
    fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", default="1,2", help="comma-separated torch thread counts")
    args = parser.parse_args()
    skeleton = load_skeleton("acm-rodent")
    tree = KinematicTree(skeleton)
    space = PoseSpace.create(skeleton)
    cameras = _cameras().to_torch(torch.float64)
    lengths = tree.bone_lengths(torch.tensor(skeleton.typical_lengths("rat", 300.0), dtype=torch.float64))
    offsets = torch.zeros(skeleton.n_markers, 3, dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    states = {n: torch.randn(n, space.n_state, generator=gen, dtype=torch.float64) * 0.3 for n in SIZES}

    def pipeline(z: torch.Tensor) -> torch.Tensor:
        root, rotations = space.to_pose(z)
        geo = tree.forward(root, rotations, lengths)
        return project_torch(tree.markers(geo, offsets), cameras).uv_px

    print(f"torch {torch.__version__}, float64, {skeleton.n_bones} bones, {skeleton.n_markers} markers, "
          f"{len(_cameras())} cameras; median of {args.repeats} runs (ms)")
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        print(f"\nthreads {torch.get_num_threads()}")
        print(f"{'poses':>7} {'to_pose':>8} {'forward':>8} {'+outputs':>8} {'markers':>8} {'project':>8} "
              f"{'pipeline':>9} {'poses/s':>9} {'loop':>9} {'speed-up':>8}")
        for n, z in states.items():
            repeats = args.repeats if n <= 1000 else max(3, args.repeats // 3)
            root, rotations = space.to_pose(z)
            geo = tree.forward(root, rotations, lengths)
            markers = tree.markers(geo, offsets)
            stages = [_time(lambda z=z: space.to_pose(z), repeats),
                      _time(lambda r=root, q=rotations: tree.forward(r, q, lengths), repeats),
                      _time(lambda r=root, q=rotations: _outputs(tree.forward(r, q, lengths)), repeats),
                      _time(lambda g=geo: tree.markers(g, offsets), repeats),
                      _time(lambda m=markers: project_torch(m, cameras), repeats)]
            batched = _time(lambda z=z: pipeline(z), repeats)
            loop_n = min(n, 201)
            looped = _time(lambda z=z, k=loop_n: [pipeline(z[i:i + 1]) for i in range(k)],
                           max(3, repeats // 3)) * n / loop_n
            print(f"{n:>7} " + " ".join(f"{s * 1e3:>8.3f}" for s in stages)
                  + f" {batched * 1e3:>9.3f} {n / batched:>9.0f} {looped * 1e3:>9.1f} {looped / batched:>7.0f}x")
        z = torch.randn(600, space.n_state, generator=gen, dtype=torch.float64, requires_grad=True)

        def with_gradient(z: torch.Tensor = z) -> None:
            pipeline(z).nan_to_num().square().sum().backward()

        grad = _time(with_gradient, args.repeats)
        print(f"forward + backward for 600 poses x {skeleton.n_markers} markers x 4 cameras: "
              f"{grad * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
