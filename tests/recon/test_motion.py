"""The ground-truth motion generator: representable by the model, anatomically valid, rodent-like."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from recon.kinematics import KinematicTree
from recon.motion import BEHAVIOURS, PAWS, facing_cosine, sample_animal, simulate_motion
from recon.skeleton import Skeleton, load_skeleton

RATE = 100.0


@pytest.fixture(scope="module")
def rodent() -> Skeleton:
    return load_skeleton("acm-rodent")


@pytest.fixture(scope="module")
def rat(rodent: Skeleton):
    return simulate_motion(rodent, n_frames=6000, rate_hz=RATE, species="rat", weight_g=300.0, seed=11)


def test_deterministic_by_seed(rodent: Skeleton) -> None:
    a = simulate_motion(rodent, n_frames=300, rate_hz=RATE, species="rat", weight_g=300.0, seed=5)
    b = simulate_motion(rodent, n_frames=300, rate_hz=RATE, species="rat", weight_g=300.0, seed=5)
    c = simulate_motion(rodent, n_frames=300, rate_hz=RATE, species="rat", weight_g=300.0, seed=6)
    np.testing.assert_array_equal(a.joints, b.joints)
    np.testing.assert_array_equal(a.marker_offsets, b.marker_offsets)
    assert not np.allclose(a.joints, c.joints)


def test_truth_is_exactly_what_the_model_computes(rodent: Skeleton, rat) -> None:
    tree = KinematicTree(rodent)
    f64 = torch.float64
    geo = tree.forward(torch.as_tensor(rat.root_position, dtype=f64), torch.as_tensor(rat.rotations, dtype=f64),
                       tree.bone_lengths(torch.as_tensor(rat.group_lengths, dtype=f64)))
    np.testing.assert_allclose(geo.joints.numpy(), rat.joints, atol=1e-9)
    markers = tree.markers(geo, torch.as_tensor(rat.marker_offsets, dtype=f64))
    np.testing.assert_allclose(markers.numpy(), rat.markers, atol=1e-9)
    np.testing.assert_allclose(rat.root_position, rat.joints[:, 0])


def test_poses_respect_the_joint_limits(rodent: Skeleton, rat) -> None:
    assert np.all(rat.rotations[:, ~rodent.free] == 0.0)
    lo, hi = rodent.limits[..., 0], rodent.limits[..., 1]
    bounded = rodent.free & np.isfinite(lo)
    r = rat.rotations
    assert np.all(r[:, bounded] >= lo[bounded]) and np.all(r[:, bounded] <= hi[bounded])


def test_animal_within_allometry_and_marker_boxes(rodent: Skeleton) -> None:
    for species, weight in (("rat", 72.0), ("rat", 600.0), ("mouse", 30.0)):
        lengths, offsets = sample_animal(rodent, species, weight, np.random.default_rng(1))
        bounds = rodent.length_bounds(species, weight)
        assert np.all(lengths > bounds[:, 0]) and np.all(lengths < bounds[:, 1])
        box = rodent.offset_bounds(weight)
        assert np.all(offsets >= box[..., 0]) and np.all(offsets <= box[..., 1])
        mirror = rodent.mirror_marker
        np.testing.assert_allclose(offsets[mirror] * [-1, 1, 1], offsets)


def test_paws_support_the_body_on_the_floor(rodent: Skeleton, rat) -> None:
    tips = [rodent.joint_index(j) for j in ("finger_002_L", "finger_002_R", "toe_002_L", "toe_002_R")]
    z = rat.joints[:, tips, 2]
    supporting = np.where(rat.stance, z, np.inf).min(axis=1)
    feet = rat.markers[:, rodent.floor_markers, 2].min(axis=1)
    # the lowest foot marker (a point of the skin) is on the floor, the supporting paw's tip
    # joint just above it
    np.testing.assert_allclose(feet, 0.0, atol=1e-9)
    assert np.all(supporting >= -1e-9) and np.percentile(supporting, 95) < 12.0
    hind_toe = rodent.joint_index("toe_002_L")
    walking = rat.behaviour == BEHAVIOURS.index("walk")
    stance = rat.stance[:, PAWS.index("hind_L")]
    lifted = np.median(rat.joints[walking & ~stance, hind_toe, 2])
    planted = np.median(rat.joints[walking & stance, hind_toe, 2])
    assert lifted > planted + 3.0  # the foot clears the floor in swing
    # the body is above its paws: the back (spine_003) stands 5-15 cm high for a 300 g rat
    back = rat.joints[~(rat.behaviour == BEHAVIOURS.index("rear")), rodent.joint_index("spine_003"), 2]
    assert 50.0 < np.median(back) < 150.0


def test_walking_speed_stride_frequency_and_planted_feet(rodent: Skeleton, rat) -> None:
    body = rat.joints[:, rodent.joint_index("spine_002"), :2]
    speed = np.linalg.norm(np.diff(body, axis=0), axis=1) * RATE
    walking = (rat.behaviour[1:] == BEHAVIOURS.index("walk"))
    assert 100.0 < np.median(speed[walking]) < 500.0  # mm/s, rats walk at 10-50 cm/s
    pausing = rat.behaviour[1:] == BEHAVIOURS.index("pause")
    assert np.median(speed[pausing]) < 0.2 * np.median(speed[walking])
    # dominant frequency of the hind limb's protraction while walking: a realistic stride rate
    femur = rat.rotations[:, rodent.bone_index("femur_L"), 0]
    runs = np.flatnonzero(np.diff(np.concatenate([[0], (rat.behaviour == 0).astype(int), [0]])))
    starts, ends = runs[::2], runs[1::2]
    longest = int(np.argmax(ends - starts))
    segment = femur[starts[longest]:ends[longest]]
    assert len(segment) >= 100
    spectrum = np.abs(np.fft.rfft(segment - segment.mean(), n=4096))
    peak_hz = np.fft.rfftfreq(4096, 1.0 / RATE)[np.argmax(spectrum)]
    assert 1.5 < peak_hz < 5.0
    # stance feet barely move forward relative to the ground (no skating)
    toe = rat.joints[:, rodent.joint_index("toe_002_L"), :2]
    heading = rat.joints[:, rodent.joint_index("spine_004"), :2] - body
    heading /= np.linalg.norm(heading, axis=1, keepdims=True)
    planted = rat.stance[1:, PAWS.index("hind_L")] & rat.stance[:-1, PAWS.index("hind_L")] & walking
    toe_forward = (np.diff(toe, axis=0) * heading[1:]).sum(1) * RATE
    body_forward = (np.diff(body, axis=0) * heading[1:]).sum(1) * RATE
    assert abs(np.median(toe_forward[planted])) < 0.15 * np.median(body_forward[planted])


def test_every_behaviour_occurs_and_rearing_lifts_the_head(rodent: Skeleton, rat) -> None:
    counts = np.bincount(rat.behaviour, minlength=len(BEHAVIOURS))
    assert np.all(counts > 0), dict(zip(BEHAVIOURS, counts))
    snout_z = rat.joints[:, 0, 2]
    rearing = rat.behaviour == BEHAVIOURS.index("rear")
    walking = rat.behaviour == BEHAVIOURS.index("walk")
    assert np.percentile(snout_z[rearing], 90) > 2.5 * np.median(snout_z[walking])
    heading = np.unwrap(np.arctan2(*(rat.joints[:, rodent.joint_index("spine_004"), 1::-1]
                                     - rat.joints[:, rodent.joint_index("spine_002"), 1::-1]).T))
    turning = rat.behaviour[1:] == BEHAVIOURS.index("turn")
    rate = np.abs(np.diff(heading)) * RATE
    assert np.median(rate[turning]) > 2.0 * np.median(rate[walking[1:]])


def test_the_animal_stays_in_the_arena(rodent: Skeleton, rat) -> None:
    body = [rodent.joint_index(j) for j in ("head_001", "spine_004", "spine_002", "spine_001")]
    xy = rat.joints[:, body, :2]
    assert np.all(np.abs(xy[..., 0]) < 525.0) and np.all(np.abs(xy[..., 1]) < 400.0)


def test_mouse_is_smaller_and_slower(rodent: Skeleton, rat) -> None:
    mouse = simulate_motion(rodent, n_frames=2000, rate_hz=RATE, species="mouse", weight_g=30.0, seed=3)
    length = lambda m: np.linalg.norm(m.joints[:, 0] - m.joints[:, rodent.joint_index("spine_001")], axis=1)
    assert np.median(length(mouse)) < 0.8 * np.median(length(rat))
    assert mouse.stride_frequency_hz < rat.stride_frequency_hz


def test_facing_cosine_sees_left_markers_from_the_left(rodent: Skeleton, rat) -> None:
    cams = np.array([[0.0, 2000.0, 300.0], [0.0, -2000.0, 300.0]])  # far to +y and -y
    cos = facing_cosine(rodent, rat, cams)
    assert cos.shape == (rat.n_frames, 2, rodent.n_markers)
    assert np.all(np.abs(cos) <= 1.0 + 1e-12)
    # the animal's left is +y when it faces +x; use frames heading roughly along +x
    body = rat.joints[:, rodent.joint_index("spine_004"), :2] - rat.joints[:, rodent.joint_index("spine_002"), :2]
    facing_x = (body[:, 0] / np.linalg.norm(body, axis=1)) > 0.9
    side_l, side_r = rodent.marker_index("side_L"), rodent.marker_index("side_R")
    assert np.median(cos[facing_x, 0, side_l]) > np.median(cos[facing_x, 0, side_r]) + 0.5
    spine = rodent.marker_index("spine_003")
    overhead = facing_cosine(rodent, rat, np.array([[0.0, 0.0, 3000.0]]))
    assert np.median(overhead[~(rat.behaviour == 3), 0, spine]) > 0.5  # dorsal spots face up
