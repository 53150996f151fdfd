"""The batched fast paths of kinematics, rotations, latent mapping and projection agree with
their plain formulas: chunked vs whole, graph-free vs autograd, fast path vs generic fallback."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import recon.kinematics as kinematics_module
import recon.latent as latent_module
import recon.projection as projection_module
from recon.camera import Camera, CameraSet, look_at
from recon.kinematics import KinematicTree, PoseGeometry
from recon.latent import PoseSpace
from recon.projection import distort_normalised_torch, project_torch
from recon.rotations import rotation_matrix_along, rotation_matrix_from_rvec_torch
from recon.skeleton import Skeleton, load_skeleton

F64 = torch.float64


@pytest.fixture(scope="module")
def rodent() -> Skeleton:
    return load_skeleton("acm-rodent")


@pytest.fixture(scope="module")
def cameras() -> CameraSet:
    return CameraSet.create([
        look_at(f"cam{i}", (sx * 800.0, sy * 560.0, 1250.0), (sx * 100.0, sy * 70.0, 0.0),
                focal_px=1300.0, image_size=(1280, 1024), distortion=(-0.2, 0.1, 1e-3, -2e-3, -0.02))
        for i, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1)))])


def _poses(rodent: Skeleton, count: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    rotations = torch.randn(count, rodent.n_bones, 3, generator=gen, dtype=F64) * 0.8
    return torch.randn(count, 3, generator=gen, dtype=F64) * 100, rotations


def test_rotation_axis_and_graph_free_path_agree_with_the_series() -> None:
    gen = torch.Generator().manual_seed(0)
    for scale in (2.0, 1e-3, 1e-4, 3e-5, 1e-9, 0.0):
        rvec = torch.randn(6, 5, 3, generator=gen, dtype=F64) * scale
        exact = rotation_matrix_from_rvec_torch(rvec.clone().requires_grad_(True)).detach()
        fast = rotation_matrix_from_rvec_torch(rvec)
        np.testing.assert_allclose(fast.numpy(), exact.numpy(), rtol=0, atol=1e-15)
        along = rotation_matrix_along(rvec.permute(1, 2, 0), 1)  # (5, 3, 3, 6)
        np.testing.assert_allclose(along.permute(3, 0, 1, 2).numpy(), fast.numpy(), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(rotation_matrix_from_rvec_torch(torch.zeros(3, dtype=F64)).numpy(),
                                  np.eye(3))


def test_chunked_forward_and_markers_equal_one_chunk(rodent: Skeleton, monkeypatch) -> None:
    tree = KinematicTree(rodent)
    root, rotations = _poses(rodent, 7, 1)
    gen = torch.Generator().manual_seed(2)
    lengths = torch.rand(7, rodent.n_bones, generator=gen, dtype=F64) * 20 + 5
    offsets = torch.randn(7, rodent.n_markers, 3, generator=gen, dtype=F64)
    whole = tree.forward(root, rotations, lengths)
    markers, shared = tree.markers(whole, offsets), tree.markers(whole, offsets[0])
    frames = tree.marker_frames(whole)
    monkeypatch.setattr(kinematics_module, "_CHUNK_POSES", 3)
    chunked = tree.forward(root, rotations, lengths)
    torch.testing.assert_close(chunked.joints, whole.joints, rtol=0, atol=0)
    torch.testing.assert_close(chunked.bone_frames, whole.bone_frames, rtol=0, atol=0)
    torch.testing.assert_close(tree.markers(chunked, offsets), markers, rtol=0, atol=0)
    torch.testing.assert_close(tree.markers(chunked, offsets[0]), shared, rtol=0, atol=0)
    torch.testing.assert_close(tree.marker_frames(chunked), frames, rtol=0, atol=0)
    # a geometry built by hand takes the generic path and gives the same answers
    plain = PoseGeometry(joints=whole.joints, bone_frames=whole.bone_frames)
    torch.testing.assert_close(tree.markers(plain, offsets), markers, rtol=1e-13, atol=1e-12)
    torch.testing.assert_close(tree.marker_frames(plain), frames, rtol=0, atol=0)
    # per-pose and shared lengths, broadcast batch shapes
    one = tree.forward(root[:1], rotations[0], lengths[0])
    torch.testing.assert_close(one.joints[0], tree.forward(root[0], rotations[0], lengths[0]).joints)
    grid = tree.forward(root.view(7, 1, 3), rotations[:2], lengths[0])
    assert grid.joints.shape == (7, 2, rodent.n_joints, 3)
    torch.testing.assert_close(grid.joints[3, 1], tree.forward(root[3], rotations[1], lengths[0]).joints,
                               rtol=1e-14, atol=1e-12)


def test_nan_rotations_stay_in_their_subtree(rodent: Skeleton) -> None:
    tree = KinematicTree(rodent)
    root, rotations = _poses(rodent, 2, 3)
    femur = rodent.bone_index("femur_L")
    rotations[1, femur, 0] = float("nan")
    joints = tree.forward(root, rotations, torch.full((rodent.n_bones,), 10.0, dtype=F64)).joints
    broken = {rodent.joint_index(name) for name in ("knee_L", "ankle_L", "paw_hind_L", "toe_002_L")}
    assert torch.isfinite(joints[0]).all()
    for j in range(rodent.n_joints):
        assert bool(torch.isnan(joints[1, j]).all()) == (j in broken)


def test_chunked_gradients_are_exact(rodent: Skeleton, monkeypatch) -> None:
    monkeypatch.setattr(kinematics_module, "_CHUNK_POSES", 2)
    tree = KinematicTree(rodent)
    root, rotations = _poses(rodent, 3, 4)
    lengths = torch.rand(3, rodent.n_bones, dtype=F64) * 20 + 5
    offsets = torch.randn(rodent.n_markers, 3, dtype=F64)
    inputs = tuple(x.clone().requires_grad_(True) for x in (root, rotations, lengths, offsets))

    def markers(root, rotations, lengths, offsets):
        return tree.markers(tree.forward(root, rotations, lengths), offsets)

    assert torch.autograd.gradcheck(markers, inputs, eps=1e-6, atol=1e-6)


def test_to_pose_chunks_and_gradient(rodent: Skeleton, monkeypatch) -> None:
    space = PoseSpace.create(rodent)
    z = torch.randn(3, 4, space.n_state, generator=torch.Generator().manual_seed(5), dtype=F64)
    root, rotations = space.to_pose(z)
    monkeypatch.setattr(latent_module, "_CHUNK_STATES", 5)
    chunked_root, chunked = space.to_pose(z)
    torch.testing.assert_close(chunked, rotations, rtol=0, atol=0)
    torch.testing.assert_close(chunked_root, root, rtol=0, atol=0)
    assert torch.autograd.gradcheck(lambda v: space.to_pose(v)[1], (z[0].clone().requires_grad_(True),))


def test_projection_chunks_and_masks(cameras: CameraSet, monkeypatch) -> None:
    gen = torch.Generator().manual_seed(6)
    points = torch.randn(5, 4, 3, generator=gen, dtype=F64) * 300
    centre = torch.tensor(cameras.centres_mm[0])
    axis = torch.tensor(cameras.rotation[0, 2])
    points[0, 0] = centre - 10 * axis  # behind camera 0
    # on camera 0's image plane, a micron behind it (exactly 0 is only exact with an axis-aligned camera:
    # see below; here round-off decides the sign on some CPUs)
    points[0, 1] = centre + torch.tensor(cameras.rotation[0, 0]) * 5.0 - 1e-3 * axis
    points[1, 2] = float("nan")
    whole = project_torch(points, cameras)
    graph = project_torch(points.clone().requires_grad_(True), cameras)
    behind = ~(whole.depth_mm > 0)
    assert behind[0, 0, 0] and behind[0, 1, 0] and behind[1, 2].all() and not behind[2].any()
    for result in (whole, graph):
        assert torch.equal(torch.isnan(result.uv_px), behind[..., None].expand(-1, -1, -1, 2))
    torch.testing.assert_close(graph.uv_px.detach(), whole.uv_px, rtol=1e-15, atol=1e-12, equal_nan=True)
    monkeypatch.setattr(projection_module, "_PROJECTION_CHUNK", 3)
    chunked = project_torch(points, cameras)
    # the same arithmetic in other batch sizes: equal up to the round-off of the CPU's batched kernels
    torch.testing.assert_close(chunked.uv_px, whole.uv_px, rtol=1e-13, atol=1e-9, equal_nan=True)
    torch.testing.assert_close(chunked.depth_mm, whole.depth_mm, rtol=1e-13, atol=1e-9, equal_nan=True)
    in_front = project_torch(points[2:], cameras)  # no point behind: the unmasked path
    torch.testing.assert_close(in_front.uv_px, whole.uv_px[2:], rtol=1e-13, atol=1e-9)
    single = project_torch(points, cameras[1])
    torch.testing.assert_close(single.uv_px, whole.uv_px[..., 1, :], rtol=1e-14, atol=1e-12, equal_nan=True)
    # depth exactly 0 (a camera at the origin looking along +z, the point beside it) is behind too
    at_origin = CameraSet.create([Camera.create("plane", fx=800.0, fy=800.0, cx=640.0, cy=512.0,
                                                image_size=(1280, 1024), translation_mm=(0.0, 0.0, 0.0),
                                                rotation=np.eye(3))])
    on_plane = project_torch(torch.tensor([[[5.0, 0.0, 0.0], [0.0, 0.0, 100.0]]], dtype=F64), at_origin)
    assert on_plane.depth_mm[0, 0, 0] == 0.0 and torch.isnan(on_plane.uv_px[0, 0, 0]).all()
    assert torch.isfinite(on_plane.uv_px[0, 1, 0]).all()


def test_projection_gradients_behind_a_camera_are_zero(cameras: CameraSet, monkeypatch) -> None:
    monkeypatch.setattr(projection_module, "_PROJECTION_CHUNK", 2)
    tensors = cameras.to_torch()
    points = torch.randn(5, 3, generator=torch.Generator().manual_seed(7), dtype=F64) * 200
    points[1] = torch.tensor(cameras.centres_mm[2]) - 50 * torch.tensor(cameras.rotation[2, 2])
    points.requires_grad_(True)
    uv = project_torch(points, tensors).uv_px
    torch.where(torch.isnan(uv), 0.0, uv).sum().backward()
    assert torch.isfinite(points.grad).all()
    distortion = tensors.distortion.clone().requires_grad_(True)

    def visible(points_, distortion_):
        uv = project_torch(points_, dataclasses.replace(tensors, distortion=distortion_)).uv_px
        return torch.where(torch.isnan(uv), 0.0, uv)

    assert torch.autograd.gradcheck(visible, (points.detach().clone().requires_grad_(True), distortion),
                                    eps=1e-6, atol=1e-5)


def test_distortion_broadcasts_like_before() -> None:
    gen = torch.Generator().manual_seed(8)
    xy = torch.rand(6, 3, 2, generator=gen, dtype=F64) - 0.5
    distortion = torch.tensor([[-0.4, 0.2, 3e-2, -2e-2, -0.05], [0.1, 0.0, 0.0, 1e-3, 0.0],
                               [0.0, 0.0, 0.0, 0.0, 0.0]], dtype=F64)
    x, y = xy[..., 0], xy[..., 1]
    k1, k2, p1, p2, k3 = distortion.unbind(-1)
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    expected = torch.stack([x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], -1)
    torch.testing.assert_close(distort_normalised_torch(xy, distortion), expected, rtol=1e-15, atol=1e-16)
    torch.testing.assert_close(distort_normalised_torch(xy[0, 0], distortion[0]), expected[0, 0],
                               rtol=1e-15, atol=1e-16)


def test_empty_batches(rodent: Skeleton, cameras: CameraSet) -> None:
    space, tree = PoseSpace.create(rodent), KinematicTree(rodent)
    for batch in ((0,), (2, 0)):
        root, rotations = space.to_pose(torch.zeros(batch + (space.n_state,), dtype=F64))
        geometry = tree.forward(root, rotations, torch.ones(rodent.n_bones, dtype=F64))
        markers = tree.markers(geometry, torch.zeros(rodent.n_markers, 3, dtype=F64))
        projection = project_torch(markers, cameras)
        assert geometry.joints.shape == batch + (rodent.n_joints, 3)
        assert geometry.bone_frames.shape == batch + (rodent.n_bones, 3, 3)
        assert projection.uv_px.shape == batch + (rodent.n_markers, len(cameras), 2)
        assert projection.depth_mm.shape == batch + (rodent.n_markers, len(cameras))


def test_lazy_outputs_behave_like_fields(rodent: Skeleton) -> None:
    tree = KinematicTree(rodent)
    root, rotations = _poses(rodent, 2, 9)
    rotations.requires_grad_(True)
    lengths = torch.full((rodent.n_bones,), 10.0, dtype=F64)
    geometry = tree.forward(root, rotations, lengths)
    with torch.no_grad():  # made under the autograd mode of the forward call
        joints = geometry.joints
    assert joints.requires_grad and geometry.joints is joints
    joints.sum().backward()
    assert torch.isfinite(rotations.grad).all()
    with torch.no_grad():
        quiet = tree.forward(root, rotations, lengths)
    assert not quiet.bone_frames.requires_grad
    moved = dataclasses.replace(quiet, joints=quiet.joints + 1.0)
    torch.testing.assert_close(moved.joints, quiet.joints + 1.0)
    torch.testing.assert_close(moved.bone_frames, quiet.bone_frames)
    assert "PoseGeometry(joints=" in repr(quiet)
    with pytest.raises(dataclasses.FrozenInstanceError):
        quiet.joints = moved.joints  # type: ignore[misc]
    with pytest.raises(AttributeError):
        _ = quiet.no_such_attribute
