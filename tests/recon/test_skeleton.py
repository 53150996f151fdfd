"""The skeleton definition format and the built-in ACM rodent skeleton (acm-model.md sections 1-3)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from lab.errors import ConfigError, SkeletonDefinitionError
from recon.kinematics import KinematicTree
from recon.latent import PoseSpace
from recon.skeleton import Skeleton, builtin_skeletons, load_skeleton

BUILTIN = Path(__file__).resolve().parents[2] / "recon" / "skeletons" / "acm-rodent.toml"


@pytest.fixture(scope="module")
def rodent() -> Skeleton:
    return load_skeleton("acm-rodent")


def test_builtin_sizes_match_the_specification(rodent: Skeleton) -> None:
    assert "acm-rodent" in builtin_skeletons()
    assert rodent.n_joints == 29
    assert rodent.n_bones == 28
    assert rodent.n_markers == 43
    assert rodent.n_length_groups == 19
    assert 3 + rodent.n_free == 50
    assert PoseSpace.create(rodent).n_state == 50
    assert rodent.root_joint == "head_001"


def test_tree_structure(rodent: Skeleton) -> None:
    parent_of = {rodent.joint_names[b + 1]: rodent.joint_names[rodent.bone_parent_joint[b]]
                 for b in range(rodent.n_bones)}
    assert parent_of["spine_005"] == "head_001"
    assert parent_of["shoulder_L"] == "spine_004" and parent_of["shoulder_R"] == "spine_004"
    assert parent_of["hip_L"] == "spine_002"
    assert parent_of["toe_002_R"] == "paw_hind_R"
    assert parent_of["finger_002_L"] == "wrist_L"
    chain, joint = [], "tail_001"
    while joint != "head_001":
        chain.append(joint)
        joint = parent_of[joint]
    assert chain[::-1] == ["spine_005", "spine_004", "spine_003", "spine_002", "spine_001",
                           "tail_005", "tail_004", "tail_003", "tail_002", "tail_001"]


def test_free_components_and_limits_in_degrees(rodent: Skeleton) -> None:
    deg = np.degrees(rodent.limits)

    def lim(bone: str) -> np.ndarray:
        return deg[rodent.bone_index(bone)]

    assert rodent.free[rodent.bone_index("head")].tolist() == [True, True, True]
    assert np.all(np.isinf(lim("head")))
    for bone in ("clavicle_L", "clavicle_R", "pelvis_L", "pelvis_R"):
        assert not rodent.free[rodent.bone_index(bone)].any()
    for bone in ("cervical", "thoracic", "lumbar", "sacrum", "tail_1", "tail_5"):
        assert rodent.free[rodent.bone_index(bone)].tolist() == [True, True, False]
        np.testing.assert_allclose(lim(bone)[:2], [[-90, 90], [-90, 90]])
    np.testing.assert_allclose(lim("humerus_L"), [[25, 205], [-85, 25], [-35, 35]])
    np.testing.assert_allclose(lim("radius_L")[[0, 2]], [[2.5, 145], [-100, 45]])
    np.testing.assert_allclose(lim("metacarpal_L")[:2], [[-135, 35], [-12.5, 37.5]])
    np.testing.assert_allclose(lim("femur_L"), [[35, 195], [-65, 25], [-85, 40]])
    np.testing.assert_allclose(lim("tibia_L")[0], [-145, 15])
    np.testing.assert_allclose(lim("metatarsus_L")[0], [-10, 145])
    np.testing.assert_allclose(lim("toe_L")[2], [-15, 35])
    # right side: x identical, y and z negated and swapped
    np.testing.assert_allclose(lim("humerus_R"), [[25, 205], [-25, 85], [-35, 35]])
    np.testing.assert_allclose(lim("radius_R")[2], [-45, 100])
    np.testing.assert_allclose(lim("toe_R")[2], [-35, 15])
    np.testing.assert_allclose(lim("femur_R"), [[35, 195], [-25, 65], [-40, 85]])


def test_girdle_rest_rotations(rodent: Skeleton) -> None:
    z = np.array([0.0, 0.0, 1.0])
    for bone, expected in (("clavicle_L", [-1, 0, 0]), ("pelvis_L", [-1, 0, 0]),
                           ("clavicle_R", [1, 0, 0]), ("pelvis_R", [1, 0, 0])):
        np.testing.assert_allclose(rodent.rest_rotation[rodent.bone_index(bone)] @ z, expected, atol=1e-15)
    np.testing.assert_allclose(rodent.rest_rotation[rodent.bone_index("humerus_L")], np.eye(3))


def test_rat_allometry_boxes(rodent: Skeleton) -> None:
    bounds = rodent.length_bounds("rat", 72.0) / 10.0  # cm, as the paper states them
    g = rodent.length_groups.index
    # mean +- 10 sd, linear in weight (cm): humerus 0.0075W +- 0.0005W ...
    np.testing.assert_allclose(bounds[g("humerus")], [0.0075 * 72 - 10 * 0.0005 * 72, 0.0125 * 72])
    np.testing.assert_allclose(bounds[g("radius")], [0.0029 * 72, 0.0109 * 72])
    np.testing.assert_allclose(bounds[g("femur")], [0.0042 * 72, 0.0162 * 72])
    np.testing.assert_allclose(bounds[g("tibia")], [0.0054 * 72, 0.0174 * 72])
    np.testing.assert_allclose(bounds[g("metatarsus")], [0.0023 * 72, 0.0083 * 72])
    for unconstrained in ("head", "thoracic", "tail_3", "clavicle"):
        assert bounds[g(unconstrained)].tolist() == [0.0, math.inf]


def test_mouse_allometry_clips_at_zero(rodent: Skeleton) -> None:
    bounds = rodent.length_bounds("mouse", 30.0)
    g = rodent.length_groups.index
    np.testing.assert_allclose(bounds[g("femur")], [16.68 - 2.9, 16.68 + 2.9])
    np.testing.assert_allclose(bounds[g("humerus")], [11.62 - 3.9, 11.62 + 3.9])
    np.testing.assert_allclose(bounds[g("tibia")], [18.09 - 5.2, 18.09 + 5.2])
    # radius: 15.31 - 10 * 0.46 = 10.71 ; metatarsus 6.39 - 2.0 = 4.39
    np.testing.assert_allclose(bounds[g("metatarsus")], [4.39, 8.39])
    with pytest.raises(ConfigError, match="gerbil"):
        rodent.length_bounds("gerbil", 60.0)


def test_typical_lengths_are_within_the_boxes(rodent: Skeleton) -> None:
    for species, weight in (("rat", 72.0), ("rat", 500.0), ("mouse", 30.0)):
        lengths = rodent.typical_lengths(species, weight)
        bounds = rodent.length_bounds(species, weight)
        assert np.all(lengths > 0)
        assert np.all((lengths >= bounds[:, 0]) & (lengths <= bounds[:, 1]))
    small, large = rodent.typical_lengths("rat", 100.0), rodent.typical_lengths("rat", 800.0)
    assert small[rodent.length_groups.index("head")] * 2 == pytest.approx(
        large[rodent.length_groups.index("head")])  # isometric: (800/100)^(1/3) = 2


def test_marker_attachments_and_boxes(rodent: Skeleton) -> None:
    def joint(marker: str) -> str:
        return rodent.joint_names[rodent.marker_joint[rodent.marker_index(marker)]]

    assert joint("paw_front_L") == "wrist_L"
    assert joint("finger_R_003") == "finger_002_R"
    assert joint("head_003") == "head_001"
    assert joint("spine_004") == "spine_003"
    assert joint("spine_005") == "spine_004"
    assert joint("tail_006") == "spine_001"
    assert joint("side_R") == "spine_003"
    b = rodent.offset_bounds(72.0)

    def box(marker: str) -> list[list[float]]:
        return b[rodent.marker_index(marker)].tolist()

    inf = math.inf
    assert box("knee_L") == [[-inf, 0], [0, 0], [0, 0]]
    assert box("knee_R") == [[0, inf], [0, 0], [0, 0]]  # x mirrored
    assert box("hip_L") == [[0, 0], [0, inf], [0, inf]]
    assert box("side_L") == [[-inf, 0], [-inf, inf], [-inf, inf]]
    assert box("side_R") == [[0, inf], [-inf, inf], [-inf, inf]]
    assert box("spine_006") == [[0, 0], [0, inf], [0, 0]]
    assert box("head_003") == [[0, 0], [0, 0], [0, 0]]
    assert box("shoulder_L") == [[0, 0], [0, inf], [0, 0]]
    heavy = rodent.offset_bounds(500.0)
    assert heavy[rodent.marker_index("shoulder_L")].tolist() == [[0, 0], [0, inf], [0, inf]]
    assert heavy[rodent.marker_index("shoulder_R")].tolist() == [[0, 0], [0, inf], [0, inf]]
    # aliases from the reference's naming
    assert rodent.marker_index("spot_knee_left") == rodent.marker_index("knee_L")
    assert rodent.marker_index("spot_finger_right_002") == rodent.marker_index("finger_R_002")
    assert rodent.find_marker("spot_nonexistent") is None


def test_mirror_tables_are_involutions(rodent: Skeleton) -> None:
    for table in (rodent.mirror_bone, rodent.mirror_joint, rodent.mirror_marker):
        np.testing.assert_array_equal(table[table], np.arange(len(table)))
    assert rodent.joint_names[rodent.mirror_joint[rodent.joint_index("knee_L")]] == "knee_R"
    assert rodent.marker_names[rodent.mirror_marker[rodent.marker_index("toe_L_003")]] == "toe_R_003"
    assert rodent.mirror_marker[rodent.marker_index("spine_003")] == rodent.marker_index("spine_003")


# ---------------------------------------------------------------------------------------------
# a user's own definition: another species, other markers
# ---------------------------------------------------------------------------------------------

GERBIL = """
[skeleton]
name = "gerbil-mini"
root = "nose"
species = ["gerbil"]

[[bones]]
name = "head"
parent = "nose"
child = "neck"
length = "head"
free = "xyz"

[[bones]]
name = "back"
parent = "neck"
child = "rump"
length = "back"
free = "x"
limits_deg = { x = [-30, 30] }

[[bones]]
name = "leg_L"
parent = "rump"
child = "foot_L"
length = "leg"
free = "xz"
limits_deg = { x = [0, 120], z = [-10, 40] }
rest_rotation_deg = [0, -90, 0]

[[bones]]
name = "leg_R"
parent = "rump"
child = "foot_R"
mirror = "leg_L"

[lengths]
reference_weight_g = 60
typical_mm = { head = 20, back = 50, leg = 25 }

[allometry]
sd_factor = 5
[allometry.gerbil]
leg = { mean_mm = 25, sd_mm = 1 }

[[markers]]
name = "dot_back"
joint = "rump"
offset = [0, ">=0", [-5, 5]]

[[markers]]
name = "foot_L"
joint = "foot_L"
offset = ["<=0", 0, 0]

[[markers]]
name = "foot_R"
joint = "foot_R"
mirror = "foot_L"
"""


def test_a_user_written_definition_loads_and_moves(tmp_path: Path) -> None:
    path = tmp_path / "gerbil.toml"
    path.write_text(GERBIL)
    skeleton = load_skeleton(path)
    assert skeleton.joint_names == ("nose", "neck", "rump", "foot_L", "foot_R")
    assert skeleton.n_free == 3 + 1 + 2 + 2
    np.testing.assert_allclose(np.degrees(skeleton.limits[3, 2]), [-40, 10])
    np.testing.assert_allclose(skeleton.length_bounds("gerbil", 60)[2], [20, 30])
    assert skeleton.offset_bounds(60)[2].tolist() == [[0, math.inf], [0, 0], [0, 0]]
    import torch

    tree = KinematicTree(skeleton)
    geo = tree.forward(torch.zeros(3, dtype=torch.float64), torch.zeros(4, 3, dtype=torch.float64),
                       tree.bone_lengths(torch.tensor([20.0, 50.0, 25.0], dtype=torch.float64)))
    np.testing.assert_allclose(geo.joints.numpy(), [[0, 0, 0], [0, 0, 20], [0, 0, 70],
                                                     [-25, 0, 70], [25, 0, 70]], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# wrong definitions are rejected with a message naming the file, the key and the expectation
# ---------------------------------------------------------------------------------------------

def _edited(old: str, new: str, count: int = 1) -> str:
    assert old in GERBIL
    return GERBIL.replace(old, new, count)


BAD_DEFINITIONS = [
    ("malformed", GERBIL.replace('name = "gerbil-mini"', 'name = "gerbil'), ["invalid TOML"]),
    ("unknown key", _edited('free = "x"\n', 'free = "x"\nlimit_deg = 3\n'),
     ["bones[1].limit_deg", "unknown key", "did you mean 'limits_deg'"]),
    ("bad free letters", _edited('free = "x"\n', 'free = "xw"\n'), ["bones[1].free", "'xyz'"]),
    ("unknown parent", _edited('parent = "neck"', 'parent = "nek"'),
     ["bones[1].parent", "'nek'", "neither the root"]),
    ("joint ends two bones", _edited('child = "foot_R"', 'child = "foot_L"'),
     ["bones[3].child", "foot_L", "exactly one bone"]),
    ("root as child", _edited('child = "neck"', 'child = "nose"'), ["bones[0].child", "root joint"]),
    ("cycle", _edited('parent = "neck"\nchild = "rump"', 'parent = "foot_L"\nchild = "rump"'),
     ["cycle"]),
    ("limit on fixed component", _edited("limits_deg = { x = [-30, 30] }",
                                         "limits_deg = { x = [-30, 30], y = [0, 1] }"),
     ["bones[1].limits_deg.y", "not free"]),
    ("inverted limit", _edited("limits_deg = { x = [-30, 30] }", "limits_deg = { x = [30, -30] }"),
     ["bones[1].limits_deg.x", "low < high"]),
    ("mirror with own data", _edited('mirror = "leg_L"', 'mirror = "leg_L"\nfree = "x"'),
     ["bones[3]", "mirrored bone", "free"]),
    ("mirror of unknown", _edited('mirror = "leg_L"', 'mirror = "leg_X"'), ["bones[3].mirror", "leg_X"]),
    ("missing typical length", _edited("typical_mm = { head = 20, back = 50, leg = 25 }",
                                       "typical_mm = { head = 20, back = 50 }"),
     ["lengths.typical_mm", "missing: leg"]),
    ("negative typical length", _edited("back = 50", "back = -50"), ["lengths.typical_mm.back", "greater than 0"]),
    ("marker on unknown joint", _edited('joint = "rump"', 'joint = "rum"'), ["markers[0].joint", "rum"]),
    ("bad offset component", _edited('offset = [0, ">=0", [-5, 5]]', 'offset = [0, ">0", [-5, 5]]'),
     ["markers[0].offset"]),
    ("inverted offset box", _edited("[-5, 5]", "[5, -5]"), ["markers[0].offset[2]", "low <= high"]),
    ("allometry for unknown group", _edited("leg = { mean_mm", "arm = { mean_mm"),
     ["allometry.gerbil.arm", "unknown length group"]),
    ("missing length", _edited('length = "back"\n', ""), ["bones[1]", "expected length"]),
    ("mirror starting elsewhere", _edited('parent = "rump"\nchild = "foot_R"', 'parent = "neck"\nchild = "foot_R"'),
     ["bones[3].parent", "mirror image of its parent joint 'rump'"]),
    ("bone mirrored twice", GERBIL.replace('[lengths]', '[[bones]]\nname = "leg_X"\nparent = "rump"\n'
                                            'child = "foot_X"\nmirror = "leg_L"\n\n[lengths]'),
     ["bones[4].mirror", "already mirrored by 'leg_R'"]),
    ("marker mirror on the wrong joint", _edited('joint = "foot_R"\nmirror = "foot_L"',
                                                 'joint = "rump"\nmirror = "foot_L"'),
     ["markers[2].joint", "on 'foot_R'"]),
]


@pytest.mark.parametrize("label,text,fragments", BAD_DEFINITIONS, ids=[b[0] for b in BAD_DEFINITIONS])
def test_bad_definitions_are_rejected_clearly(tmp_path: Path, label: str, text: str,
                                              fragments: list[str]) -> None:
    path = tmp_path / "bad-skeleton.toml"
    path.write_text(text)
    before = path.read_bytes()
    with pytest.raises(SkeletonDefinitionError) as info:
        load_skeleton(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    assert path.read_bytes() == before  # nothing written


def test_root_marker_must_have_zero_offset(tmp_path: Path) -> None:
    path = tmp_path / "root-marker.toml"
    path.write_text(GERBIL + '\n[[markers]]\nname = "tip"\njoint = "nose"\noffset = [1, 0, 0]\n')
    with pytest.raises(SkeletonDefinitionError, match=r"markers\[3\].offset.*root joint"):
        load_skeleton(path)


def test_missing_file_and_unknown_builtin() -> None:
    with pytest.raises(SkeletonDefinitionError, match="not found"):
        load_skeleton(Path("/nonexistent/skeleton.toml"))
    with pytest.raises(SkeletonDefinitionError, match="acm-rodent"):
        load_skeleton("no-such-skeleton")


def test_builtin_file_is_the_packaged_one() -> None:
    assert load_skeleton(BUILTIN).definition_toml == load_skeleton("acm-rodent").definition_toml
