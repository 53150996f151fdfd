"""Forward kinematics and the latent pose mapping with known answers (acm-model.md sections 1, 2, 6)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from recon.kinematics import KinematicTree
from recon.latent import INVERSE_CLAMP, ROOT_SCALE_MM, PoseSpace
from recon.rotations import rotation_matrix_from_rvec_torch as rodrigues
from recon.skeleton import Skeleton, load_skeleton

F64 = torch.float64


@pytest.fixture(scope="module")
def rodent() -> Skeleton:
    return load_skeleton("acm-rodent")


@pytest.fixture(scope="module")
def tree(rodent: Skeleton) -> KinematicTree:
    return KinematicTree(rodent)


@pytest.fixture(scope="module")
def lengths(rodent: Skeleton) -> torch.Tensor:
    return torch.tensor(rodent.typical_lengths("rat", 300.0), dtype=F64)


def _random_rotations(rodent: Skeleton, batch: tuple[int, ...], seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    r = torch.randn(batch + (rodent.n_bones, 3), generator=gen, dtype=F64) * 0.8
    return r * torch.tensor(rodent.free, dtype=F64)


def _reference_fk(rodent: Skeleton, root: np.ndarray, rotations: np.ndarray,
                  bone_lengths: np.ndarray) -> np.ndarray:
    """An independent per-bone, per-pose implementation (scipy rotations, recursion by parent)."""
    joints = np.zeros((rodent.n_joints, 3))
    joints[0] = root
    chains: dict[int, np.ndarray] = {}

    def chain(b: int) -> np.ndarray:
        if b not in chains:
            parent = rodent.bone_parent_bone[b]
            own = Rotation.from_rotvec(rotations[b]).as_matrix()
            chains[b] = own if parent < 0 else chain(parent) @ own
        return chains[b]

    def position(j: int) -> np.ndarray:
        if j == 0:
            return joints[0]
        b = j - 1
        frame = chain(b) @ rodent.rest_rotation[b]
        return position(rodent.bone_parent_joint[b]) + bone_lengths[b] * frame[:, 2]

    for j in range(1, rodent.n_joints):
        joints[j] = position(j)
    return joints


def test_rodrigues_matches_scipy_and_is_exact_at_zero() -> None:
    gen = torch.Generator().manual_seed(0)
    r = torch.randn(200, 3, generator=gen, dtype=F64) * 2.0
    np.testing.assert_allclose(rodrigues(r).numpy(), Rotation.from_rotvec(r.numpy()).as_matrix(), atol=1e-14)
    np.testing.assert_array_equal(rodrigues(torch.zeros(3, dtype=F64)).numpy(), np.eye(3))
    tiny = torch.tensor([1e-9, -2e-9, 3e-9], dtype=F64)
    np.testing.assert_allclose(rodrigues(tiny).numpy(), Rotation.from_rotvec(tiny.numpy()).as_matrix(),
                               atol=1e-18)
    # finite gradients through zero (the 0/0 of the textbook formula)
    zero = torch.zeros(3, dtype=F64, requires_grad=True)
    rodrigues(zero).sum().backward()
    assert torch.isfinite(zero.grad).all()
    # d R / d r_x at 0 is the generator [e_x]_x
    jac = torch.autograd.functional.jacobian(lambda v: rodrigues(v), torch.zeros(3, dtype=F64))
    np.testing.assert_allclose(jac[..., 0].numpy(), [[0, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-15)


def test_rest_pose(rodent: Skeleton, tree: KinematicTree, lengths: torch.Tensor) -> None:
    root = torch.tensor([10.0, -20.0, 30.0], dtype=F64)
    geo = tree.forward(root, torch.zeros(rodent.n_bones, 3, dtype=F64), tree.bone_lengths(lengths))
    joints = geo.joints.numpy()
    L = dict(zip(rodent.length_groups, lengths.numpy()))
    j = {name: joints[i] - root.numpy() for i, name in enumerate(rodent.joint_names)}
    np.testing.assert_allclose(j["head_001"], [0, 0, 0])
    np.testing.assert_allclose(j["spine_005"], [0, 0, L["head"]], atol=1e-12)
    spine_004 = L["head"] + L["cervical"]
    np.testing.assert_allclose(j["spine_004"], [0, 0, spine_004], atol=1e-12)
    # girdles point sideways (left = -x), limbs then point along +z again
    np.testing.assert_allclose(j["shoulder_L"], [-L["clavicle"], 0, spine_004], atol=1e-12)
    np.testing.assert_allclose(j["shoulder_R"], [L["clavicle"], 0, spine_004], atol=1e-12)
    np.testing.assert_allclose(j["elbow_L"], [-L["clavicle"], 0, spine_004 + L["humerus"]], atol=1e-12)
    np.testing.assert_allclose(j["finger_002_R"], [L["clavicle"], 0, spine_004 + L["humerus"] + L["radius"]
                                                   + L["metacarpal"]], atol=1e-12)
    spine_002 = spine_004 + L["thoracic"] + L["lumbar"]
    np.testing.assert_allclose(j["hip_L"], [-L["pelvis"], 0, spine_002], atol=1e-12)
    tail_tip = spine_002 + L["sacrum"] + sum(L[f"tail_{i}"] for i in range(1, 6))
    np.testing.assert_allclose(j["tail_001"], [0, 0, tail_tip], atol=1e-12)
    # bone frames at rest: identity except the girdles
    frames = geo.bone_frames.numpy()
    np.testing.assert_allclose(frames, rodent.rest_rotation, atol=1e-15)


def test_single_joint_rotation_moves_only_its_subtree(rodent: Skeleton, tree: KinematicTree,
                                                      lengths: torch.Tensor) -> None:
    rest = tree.forward(torch.zeros(3, dtype=F64), torch.zeros(rodent.n_bones, 3, dtype=F64),
                        tree.bone_lengths(lengths)).joints.numpy()
    rotations = torch.zeros(rodent.n_bones, 3, dtype=F64)
    femur = rodent.bone_index("femur_L")
    rotations[femur, 0] = math.pi / 2  # flexion about the animal's right axis: the femur points ventrally
    joints = tree.forward(torch.zeros(3, dtype=F64), rotations, tree.bone_lengths(lengths)).joints.numpy()
    L = dict(zip(rodent.length_groups, lengths.numpy()))
    hip = rest[rodent.joint_index("hip_L")]
    knee = joints[rodent.joint_index("knee_L")]
    np.testing.assert_allclose(knee, hip + [0, -L["femur"], 0], atol=1e-12)
    np.testing.assert_allclose(joints[rodent.joint_index("ankle_L")],
                               knee + [0, -L["tibia"], 0], atol=1e-12)
    moved = {rodent.joint_index(n) for n in ("knee_L", "ankle_L", "paw_hind_L", "toe_002_L")}
    for j in range(rodent.n_joints):
        if j not in moved:
            np.testing.assert_allclose(joints[j], rest[j], atol=1e-12)
    # a z rotation of a bone about its own axis does not move its child joint
    twist = torch.zeros(rodent.n_bones, 3, dtype=F64)
    twist[rodent.bone_index("humerus_R"), 2] = 0.7
    twisted = tree.forward(torch.zeros(3, dtype=F64), twist, tree.bone_lengths(lengths)).joints.numpy()
    np.testing.assert_allclose(twisted[rodent.joint_index("elbow_R")], rest[rodent.joint_index("elbow_R")],
                               atol=1e-12)


def test_global_rotation_rotates_everything_about_the_root(rodent: Skeleton, tree: KinematicTree,
                                                           lengths: torch.Tensor) -> None:
    pose = _random_rotations(rodent, (), 1)
    pose[0] = 0.0
    root = torch.tensor([100.0, 50.0, 20.0], dtype=F64)
    base = tree.forward(root, pose, tree.bone_lengths(lengths)).joints.numpy()
    turned = pose.clone()
    turned[0] = torch.tensor([0.3, -1.1, 0.4], dtype=F64)
    joints = tree.forward(root, turned, tree.bone_lengths(lengths)).joints.numpy()
    R = Rotation.from_rotvec([0.3, -1.1, 0.4]).as_matrix()
    np.testing.assert_allclose(joints, root.numpy() + (base - root.numpy()) @ R.T, atol=1e-10)


def test_batched_equals_independent_reference(rodent: Skeleton, tree: KinematicTree,
                                              lengths: torch.Tensor) -> None:
    rotations = _random_rotations(rodent, (3, 4), 2)
    roots = torch.randn(3, 4, 3, dtype=F64) * 100
    geo = tree.forward(roots, rotations, tree.bone_lengths(lengths))
    assert geo.joints.shape == (3, 4, rodent.n_joints, 3)
    assert geo.bone_frames.shape == (3, 4, rodent.n_bones, 3, 3)
    bl = tree.bone_lengths(lengths).numpy()
    for i in range(3):
        for k in range(4):
            ref = _reference_fk(rodent, roots[i, k].numpy(), rotations[i, k].numpy(), bl)
            np.testing.assert_allclose(geo.joints[i, k].numpy(), ref, atol=1e-10)
    # per-pose bone lengths broadcast too
    per_pose = tree.bone_lengths(lengths).expand(3, 4, -1) * 1.5
    scaled = tree.forward(roots * 0, rotations, per_pose).joints
    unscaled = tree.forward(roots * 0, rotations, tree.bone_lengths(lengths)).joints
    np.testing.assert_allclose(scaled.numpy(), 1.5 * unscaled.numpy(), atol=1e-10)


def test_markers_follow_their_bone_frames(rodent: Skeleton, tree: KinematicTree,
                                          lengths: torch.Tensor) -> None:
    rotations = _random_rotations(rodent, (5,), 3)
    geo = tree.forward(torch.zeros(5, 3, dtype=F64), rotations, tree.bone_lengths(lengths))
    offsets = torch.zeros(rodent.n_markers, 3, dtype=F64)
    knee = rodent.marker_index("knee_L")
    offsets[knee] = torch.tensor([-4.0, 0.0, 0.0], dtype=F64)
    markers = tree.markers(geo, offsets)
    femur = rodent.bone_index("femur_L")
    expected = geo.joints[:, rodent.joint_index("knee_L")] + geo.bone_frames[:, femur, :, 0] * -4.0
    np.testing.assert_allclose(markers[:, knee].numpy(), expected.numpy(), atol=1e-12)
    snout = rodent.marker_index("head_003")
    np.testing.assert_allclose(markers[:, snout].numpy(), geo.joints[:, 0].numpy())
    # the girdle frame includes C0: the hip marker's +y offset points dorsally at rest
    rest = tree.forward(torch.zeros(3, dtype=F64), torch.zeros(rodent.n_bones, 3, dtype=F64),
                        tree.bone_lengths(lengths))
    hip_offsets = torch.zeros(rodent.n_markers, 3, dtype=F64)
    hip = rodent.marker_index("hip_L")
    hip_offsets[hip] = torch.tensor([0.0, 3.0, 2.0], dtype=F64)
    at_rest = tree.markers(rest, hip_offsets)[hip].numpy()
    # pelvis_L frame at rest: x -> +z (caudal), y -> y, z -> -x (left)
    np.testing.assert_allclose(at_rest, rest.joints[rodent.joint_index("hip_L")].numpy() + [-2.0, 3.0, 0.0],
                               atol=1e-12)


def test_mirror_symmetry(rodent: Skeleton, tree: KinematicTree, lengths: torch.Tensor) -> None:
    """Mirroring a pose through the y-z plane mirrors every joint and marker onto its partner."""
    rotations = _random_rotations(rodent, (4,), 4)
    roots = torch.randn(4, 3, dtype=F64) * 50
    offsets = torch.randn(rodent.n_markers, 3, dtype=F64) * 3
    mirror_vec = torch.tensor([1.0, -1.0, -1.0], dtype=F64)  # axial vector under x -> -x
    mirror_pos = torch.tensor([-1.0, 1.0, 1.0], dtype=F64)
    m_bone = torch.as_tensor(np.array(rodent.mirror_bone))
    m_marker = torch.as_tensor(np.array(rodent.mirror_marker))
    # central markers must be mirror-symmetric themselves for the identity to hold: zero their x
    central = torch.as_tensor(np.array(rodent.mirror_marker) == np.arange(rodent.n_markers))
    offsets[central, 0] = 0.0
    offsets_m = offsets[m_marker] * mirror_pos
    geo = tree.forward(roots, rotations, tree.bone_lengths(lengths))
    geo_m = tree.forward(roots * mirror_pos, rotations[:, m_bone] * mirror_vec, tree.bone_lengths(lengths))
    m_joint = torch.as_tensor(np.array(rodent.mirror_joint))
    np.testing.assert_allclose(geo_m.joints.numpy(), (geo.joints[:, m_joint] * mirror_pos).numpy(), atol=1e-10)
    markers = tree.markers(geo, offsets)
    markers_m = tree.markers(geo_m, offsets_m)
    np.testing.assert_allclose(markers_m.numpy(), (markers[:, m_marker] * mirror_pos).numpy(), atol=1e-10)


def test_gradients_are_exact(rodent: Skeleton, tree: KinematicTree, lengths: torch.Tensor) -> None:
    rotations = _random_rotations(rodent, (2,), 5).requires_grad_(True)
    root = torch.randn(2, 3, dtype=F64, requires_grad=True)
    group_lengths = lengths.clone().requires_grad_(True)
    offsets = (torch.randn(rodent.n_markers, 3, dtype=F64)).requires_grad_(True)

    def markers(root, rotations, group_lengths, offsets):
        geo = tree.forward(root, rotations, tree.bone_lengths(group_lengths))
        return tree.markers(geo, offsets)

    assert torch.autograd.gradcheck(markers, (root, rotations, group_lengths, offsets), eps=1e-6, atol=1e-6)
    # a rotation exactly at zero (the rest pose) has finite gradients too
    zero = torch.zeros(1, rodent.n_bones, 3, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda r: tree.forward(root[:1].detach(), r,
                                                           tree.bone_lengths(lengths)).joints, (zero,))


# ---------------------------------------------------------------------------------------------
# latent <-> pose
# ---------------------------------------------------------------------------------------------

def test_latent_scales_and_zero(rodent: Skeleton) -> None:
    space = PoseSpace.create(rodent)
    z = torch.zeros(space.n_state, dtype=F64)
    z[:3] = torch.tensor([0.1, -0.2, 0.3])
    root, rotations = space.to_pose(z)
    np.testing.assert_allclose(root.numpy(), [50.0, -100.0, 150.0])  # 50 cm per unit
    with np.errstate(invalid="ignore"):  # the unbounded head has inf + -inf
        centre = np.where(rodent.free, rodent.limits.mean(-1), 0.0)
    centre[0] = 0.0  # the unbounded global rotation is 0 at z = 0
    np.testing.assert_allclose(rotations.numpy(), centre, atol=1e-15)
    z_head = torch.zeros(space.n_state, dtype=F64)
    z_head[3:6] = torch.tensor([1.0, -0.5, 0.25])
    np.testing.assert_allclose(space.to_pose(z_head)[1][0].numpy(), np.array([1.0, -0.5, 0.25]) * math.pi / 2)
    assert space.state_names()[:7] == ["root.x", "root.y", "root.z", "head.x", "head.y", "head.z",
                                       "cervical.x"]
    assert ROOT_SCALE_MM == 500.0


def test_limits_saturate_and_are_never_exceeded(rodent: Skeleton) -> None:
    space = PoseSpace.create(rodent)
    gen = torch.Generator().manual_seed(6)
    z = torch.randn(2000, space.n_state, generator=gen, dtype=F64) * 5
    _, rotations = space.to_pose(z)
    lo = torch.tensor(rodent.limits[..., 0], dtype=F64)
    hi = torch.tensor(rodent.limits[..., 1], dtype=F64)
    bounded = torch.isfinite(lo)
    assert torch.all(rotations[:, bounded] >= lo[bounded] - 1e-12)
    assert torch.all(rotations[:, bounded] <= hi[bounded] + 1e-12)
    assert torch.all(rotations[:, ~torch.tensor(rodent.free)] == 0)
    big = torch.full((space.n_state,), 50.0, dtype=F64)
    _, at_upper = space.to_pose(big)
    _, at_lower = space.to_pose(-big)
    np.testing.assert_allclose(at_upper[bounded].numpy(), hi[bounded].numpy(), atol=1e-12)
    np.testing.assert_allclose(at_lower[bounded].numpy(), lo[bounded].numpy(), atol=1e-12)
    # slope h at z = 0: r = c + h erf(sqrt(pi)/2 z) has derivative h there
    femur_x = space.state_names().index("femur_L.x")
    jac = torch.autograd.functional.jacobian(lambda v: space.to_pose(v)[1][rodent.bone_index("femur_L"), 0],
                                             torch.zeros(space.n_state, dtype=F64))
    assert float(jac[femur_x]) == pytest.approx(math.radians(195 - 35) / 2, rel=1e-12)


def test_latent_round_trips(rodent: Skeleton) -> None:
    space = PoseSpace.create(rodent)
    gen = torch.Generator().manual_seed(7)
    z = torch.randn(50, space.n_state, generator=gen, dtype=F64) * 0.5
    root, rotations = space.to_pose(z)
    back = space.from_pose(root, rotations)
    # inside the 0.9 clamp the inverse is exact
    inside = torch.ones_like(z, dtype=torch.bool)
    ratio = (space.free_values(rotations) - torch.tensor(space.centre)) / torch.tensor(
        np.where(space.bounded, space.half_range, 1.0))
    inside[:, 3:] = ~torch.tensor(space.bounded) | (ratio.abs() < INVERSE_CLAMP)
    np.testing.assert_allclose(back[inside].numpy(), z[inside].numpy(), atol=1e-9)
    # a pose at a limit maps to a finite latent value (the clamp) and back inside the limits
    at_limit = torch.tensor(np.where(rodent.free & np.isfinite(rodent.limits[..., 1]),
                                     rodent.limits[..., 1], 0.0), dtype=F64)
    z_limit = space.from_pose(torch.zeros(3, dtype=F64), at_limit)
    assert torch.isfinite(z_limit).all()
    _, again = space.to_pose(z_limit)
    ratio = (space.free_values(again) - torch.tensor(space.centre))[torch.tensor(space.bounded)]
    np.testing.assert_allclose(ratio.numpy(), space.half_range[space.bounded] * INVERSE_CLAMP, rtol=1e-12)


def test_replaced_limits_for_ablations(rodent: Skeleton) -> None:
    relaxed = np.where(np.isfinite(rodent.limits) & rodent.free[..., None],
                       np.array([-math.pi, math.pi]), rodent.limits)
    space = PoseSpace.create(rodent, limits=relaxed)
    _, rotations = space.to_pose(torch.full((space.n_state,), 50.0, dtype=F64))
    tibia = rodent.bone_index("tibia_L")
    assert float(rotations[tibia, 0]) == pytest.approx(math.pi)
    with pytest.raises(ValueError, match="shape"):
        PoseSpace.create(rodent, limits=np.zeros((3, 3, 2)))
