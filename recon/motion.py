"""Ground-truth rodent motion for the simulated rig: walking, turning, pausing and rearing.

The generator produces poses in the skeleton's own parameterisation (root = snout
position, one Rodrigues vector per bone), so the truth is exactly representable by the
model that later reconstructs it, and every rotation lies inside the joint limits.

How a trajectory is made (all deterministic given the seed):

1. A behaviour sequence is drawn from a Markov chain over ``walk``, ``turn``, ``pause``
   and ``rear`` bouts with species-typical durations.
2. Per-frame control signals follow from it and are smoothed (speed, heading rate,
   rearing amount, head scanning). The body's floor position is integrated along the
   heading; near the arena walls the heading is steered back towards the centre.
3. The gait phase advances at the stride frequency (rat 3.1 Hz, mouse 2.2 Hz at the
   reference speed, the gait-cycle frequencies of Monsees et al. 2022) scaled with speed;
   legs follow a lateral-sequence walk (LH 0, LF 1/4, RH 1/2, RF 3/4, duty factor 0.6)
   with protraction/retraction of the proximal bones and flexion of the distal ones in swing.
4. The neutral posture is the median posture of the published rig's real rat (relative
   joint angles of the reference's learned poses), left/right symmetrised.
5. Poses are clipped into the joint limits, pushed through forward kinematics, and
   translated so the body point sits on the trajectory and the lowest supporting paw
   touches the floor (z = 0), lifted further where that would put one of the skeleton's
   floor markers (the feet, :mod:`recon.floor`) below it: with the ACM rodent's markers the
   lowest foot marker, a point of the skin, is the one on the floor.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from recon.initialise import RODENT_POSTURE_DEG
from recon.kinematics import KinematicTree, PoseGeometry
from recon.rotations import MIRROR_ROTATION_VECTOR
from recon.skeleton import Skeleton

log = logging.getLogger(__name__)

BEHAVIOURS = ("walk", "turn", "pause", "rear")
PAWS = ("front_L", "front_R", "hind_L", "hind_R")
#: Lateral-sequence walk: phase offsets of LF, RF, LH, RH (fractions of a stride).
PHASE_OFFSET = {"hind_L": 0.0, "front_L": 0.25, "hind_R": 0.5, "front_R": 0.75}
DUTY_FACTOR = 0.6
#: Stride frequency at the reference speed, Hz (gait cycles in Monsees et al. 2022).
STRIDE_FREQUENCY_HZ = {"rat": 3.14, "mouse": 2.24}

_NEUTRAL_DEG = RODENT_POSTURE_DEG
_HEAD_ELEVATION_DEG = 11.0  # snout -> skull rises by this much in the neutral posture

#: What a skeleton must have for this generator to animate it.
REQUIRED_BONES: tuple[str, ...] = tuple(_NEUTRAL_DEG) + tuple(
    f"{bone}_R" for bone in ("humerus", "radius", "metacarpal", "femur", "tibia", "metatarsus", "toe")
) + ("head",)
REQUIRED_LENGTH_GROUPS: tuple[str, ...] = ("head", "cervical", "thoracic", "lumbar", "sacrum", "humerus",
                                           "radius", "femur", "tibia", "metatarsus")
_REQUIRED_JOINTS = ("spine_002", "spine_004", "finger_002_L", "finger_002_R", "toe_002_L", "toe_002_R")


@dataclass(frozen=True)
class BehaviourParameters:
    """Durations (s) and magnitudes of the behaviour bouts for one species."""

    speed_mm_s: tuple[float, float]
    walk_s: tuple[float, float] = (1.0, 3.0)
    turn_s: tuple[float, float] = (0.5, 1.5)
    pause_s: tuple[float, float] = (0.5, 2.0)
    rear_s: tuple[float, float] = (1.0, 2.5)
    turn_rate_rad_s: tuple[float, float] = (1.5, 3.5)
    #: Transition probabilities from each behaviour, in BEHAVIOURS order.
    transitions: tuple[tuple[float, ...], ...] = (
        (0.0, 0.45, 0.35, 0.20),  # from walk
        (0.60, 0.0, 0.25, 0.15),  # from turn
        (0.50, 0.30, 0.0, 0.20),  # from pause
        (0.40, 0.20, 0.40, 0.0),  # from rear
    )


def missing_for_motion(skeleton: Skeleton) -> list[str]:
    """The bones, length groups and joints of the ACM rodent that ``skeleton`` lacks.

    The generator animates exactly those; an empty list means it can animate ``skeleton``
    (extra bones stay at rest, any marker set works).
    """
    missing = [b for b in REQUIRED_BONES if b not in skeleton.bone_names]
    missing += [g for g in REQUIRED_LENGTH_GROUPS if g not in skeleton.length_groups]
    missing += [j for j in _REQUIRED_JOINTS if j not in skeleton.joint_names]
    return missing


def behaviour_parameters(species: str, hind_limb_mm: float) -> BehaviourParameters:
    """Species-typical behaviour parameters scaled with the hind-limb length (mm)."""
    stride_mm = 1.4 * hind_limb_mm
    frequency = STRIDE_FREQUENCY_HZ.get(species, 3.0)
    reference = stride_mm * frequency
    return BehaviourParameters(speed_mm_s=(0.6 * reference, 1.1 * reference))


@dataclass(frozen=True)
class SimulatedMotion:
    """Ground truth of a simulated recording.

    Attributes
    ----------
    rate_hz
        Frame rate, Hz.
    group_lengths
        (G,) mm bone length of each length group.
    marker_offsets
        (M, 3) mm marker offsets in their bone frames.
    root_position
        (T, 3) mm, the root joint (snout) in the arena frame.
    rotations
        (T, B, 3) rad, Rodrigues vector per bone (inside the joint limits).
    joints
        (T, J, 3) mm joint positions.
    markers
        (T, M, 3) mm marker positions.
    bone_frames
        (T, B, 3, 3) bone frames (columns: bone x, y, z axes in the arena frame).
    behaviour
        (T,) int index into :data:`BEHAVIOURS`.
    stance
        (T, 4) bool, paw on the ground, paws in :data:`PAWS` order.
    stride_frequency_hz
        Stride frequency at the reference speed.
    """

    rate_hz: float
    group_lengths: np.ndarray
    marker_offsets: np.ndarray
    root_position: np.ndarray
    rotations: np.ndarray
    joints: np.ndarray
    markers: np.ndarray
    bone_frames: np.ndarray
    behaviour: np.ndarray
    stance: np.ndarray
    stride_frequency_hz: float

    @property
    def n_frames(self) -> int:
        return int(self.root_position.shape[0])


def sample_animal(skeleton: Skeleton, species: str, weight_g: float,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Draw an individual: bone lengths near the typical ones and marker offsets in their boxes.

    Parameters
    ----------
    skeleton
        The skeleton definition.
    species, weight_g
        The animal (the allometry boxes bound the lengths).
    rng
        Random generator.

    Returns
    -------
    group_lengths : numpy.ndarray
        (G,) mm: typical lengths times a log-normal factor (s.d. 6 %), inside the boxes.
    marker_offsets : numpy.ndarray
        (M, 3) mm: fixed components as defined; free and one-sided components drawn with a
        scale of 4 mm for a 300 g rat, scaled isometrically with weight.
    """
    typical = skeleton.typical_lengths(species, weight_g)
    bounds = skeleton.length_bounds(species, weight_g)
    lengths = typical * np.exp(rng.normal(0.0, 0.06, size=typical.shape))
    lengths = np.clip(lengths, bounds[:, 0] + 1e-6, bounds[:, 1] - 1e-6)
    scale = 4.0 * (weight_g / 300.0) ** (1.0 / 3.0)
    box = skeleton.offset_bounds(weight_g)
    low, high = box[..., 0], box[..., 1]
    draw = np.abs(rng.normal(0.0, scale, size=low.shape)) + 0.2 * scale
    with np.errstate(invalid="ignore"):  # inf + -inf in unused branches
        offsets = np.where(np.isfinite(low) & np.isfinite(high), 0.5 * (low + high), 0.0)
    offsets = np.where(np.isinf(low) & np.isfinite(high), high - draw, offsets)
    offsets = np.where(np.isfinite(low) & np.isinf(high), low + draw, offsets)
    both = np.isinf(low) & np.isinf(high)
    offsets = np.where(both, rng.normal(0.0, scale, size=low.shape), offsets)
    # mirrored markers share the left side's offset with x negated (symmetry of painting)
    mirror = skeleton.mirror_marker
    for m in range(skeleton.n_markers):
        if mirror[m] < m:
            offsets[m] = offsets[mirror[m]] * np.array([-1.0, 1.0, 1.0])
    return lengths, offsets


def _behaviour_sequence(n_frames: int, rate_hz: float, params: BehaviourParameters,
                        rng: np.random.Generator) -> np.ndarray:
    durations = (params.walk_s, params.turn_s, params.pause_s, params.rear_s)
    sequence = np.zeros(n_frames, dtype=np.int64)
    t, state = 0, 0  # start walking
    while t < n_frames:
        low, high = durations[state]
        length = max(1, int(round(rng.uniform(low, high) * rate_hz)))
        sequence[t:t + length] = state
        t += length
        state = int(rng.choice(len(BEHAVIOURS), p=params.transitions[state]))
    return sequence


def _smooth(signal: np.ndarray, rate_hz: float, seconds: float) -> np.ndarray:
    return gaussian_filter1d(signal, sigma=max(seconds * rate_hz, 1e-3), mode="nearest")


def _limb_profiles(phase: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Protraction (-1 retracted .. +1 protracted), swing lift (0..1) and stance flag."""
    stance = phase < DUTY_FACTOR
    in_stance = phase / DUTY_FACTOR
    in_swing = (phase - DUTY_FACTOR) / (1.0 - DUTY_FACTOR)
    protraction = np.where(stance, 1.0 - 2.0 * in_stance, -np.cos(np.pi * in_swing))
    lift = np.where(stance, 0.0, np.sin(np.pi * np.clip(in_swing, 0.0, 1.0)))
    return protraction, lift, stance


def _heading_frame(heading: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotation taking body axes (x right, y up, z caudal) to the arena for a heading."""
    c, s = np.cos(heading), np.sin(heading)
    zero, one = np.zeros_like(c), np.ones_like(c)
    right = np.stack([s, -c, zero], -1)
    up = np.stack([zero, zero, one], -1)
    caudal = np.stack([-c, -s, zero], -1)
    return np.stack([right, up, caudal], -1)


def simulate_motion(skeleton: Skeleton, *, n_frames: int, rate_hz: float, species: str,
                    weight_g: float, seed: int, arena_mm: tuple[float, float] = (1050.0, 800.0),
                    ) -> SimulatedMotion:
    """Generate ground-truth motion of one simulated animal.

    Parameters
    ----------
    skeleton
        Must have the ACM rodent's bones (``acm-rodent`` or a definition with the same
        bone names); other markers are fine.
    n_frames, rate_hz
        Length and frame rate of the recording.
    species, weight_g
        The animal; sets bone lengths, speeds and stride frequency.
    seed
        Everything is a deterministic function of the seed.
    arena_mm
        (length along x, width along y) of the arena centred on the origin, mm.

    Returns
    -------
    SimulatedMotion
    """
    if n_frames < 1:
        raise ValueError("n_frames must be at least 1")
    missing = missing_for_motion(skeleton)
    if missing:
        raise ValueError(f"the motion generator needs the ACM rodent bones; {skeleton.name} lacks "
                         f"{', '.join(missing)}")
    rng = np.random.default_rng(seed)
    lengths, offsets = sample_animal(skeleton, species, weight_g, rng)
    group = dict(zip(skeleton.length_groups, lengths))
    hind_limb = group["femur"] + group["tibia"] + group["metatarsus"]
    params = behaviour_parameters(species, hind_limb)
    dt = 1.0 / rate_hz
    T = n_frames
    behaviour = _behaviour_sequence(T, rate_hz, params, rng)

    # --- control signals per frame ---
    speed = np.zeros(T)
    rear = np.zeros(T)
    starts = np.flatnonzero(np.diff(np.concatenate([[-1], behaviour])) != 0)
    for start, end in zip(starts, np.concatenate([starts[1:], [T]])):
        kind = BEHAVIOURS[behaviour[start]]
        if kind == "walk":
            speed[start:end] = rng.uniform(*params.speed_mm_s)
        elif kind == "turn":
            speed[start:end] = 0.4 * rng.uniform(*params.speed_mm_s)
        elif kind == "rear":
            rear[start:end] = rng.uniform(0.7, 1.0)
    speed = np.clip(_smooth(speed, rate_hz, 0.15), 0.0, None)
    rear = np.clip(_smooth(rear, rate_hz, 0.2), 0.0, 1.0)
    t = np.arange(T) * dt
    scan_amp = np.where(behaviour == BEHAVIOURS.index("pause"), 1.0, 0.35)
    scan_amp = _smooth(scan_amp, rate_hz, 0.2)
    scan_yaw = scan_amp * sum(a * np.sin(2 * np.pi * f * t + p) for a, f, p in
                              zip(np.radians([14.0, 6.0]), [0.7, 1.9], rng.uniform(0, 2 * np.pi, 2)))
    scan_pitch = scan_amp * sum(a * np.sin(2 * np.pi * f * t + p) for a, f, p in
                                zip(np.radians([8.0, 4.0]), [0.5, 2.3], rng.uniform(0, 2 * np.pi, 2)))

    # --- trajectory of the body point: a heading controller towards waypoints in a safe area ---
    half = np.array(arena_mm) / 2.0
    body_mm = float(sum(group[g] for g in ("head", "cervical", "thoracic", "lumbar", "sacrum")))
    # the body point (spine_002) trails the snout by ~0.75 body lengths: keep the snout inside
    safe = np.maximum(half - 0.8 * body_mm, 0.05 * half)
    position = np.zeros((T, 2))
    heading = np.zeros(T)
    turn_rate = np.zeros(T)
    achieved = np.zeros(T)
    p = rng.uniform(-0.5, 0.5, size=2) * safe
    h = rng.uniform(-np.pi, np.pi)
    target = rng.uniform(-1.0, 1.0, size=2) * safe
    bout_start = set(starts.tolist())
    turn_limit = {"walk": 0.6, "turn": float(rng.uniform(*params.turn_rate_rad_s))}

    def wrap(angle: float) -> float:
        return (angle + np.pi) % (2 * np.pi) - np.pi

    for i in range(T):
        kind = BEHAVIOURS[behaviour[i]]
        reached = np.hypot(*(target - p)) < 0.2 * body_mm
        if kind == "turn" and i in bout_start:
            # a sharp turn: a new waypoint well off the current heading
            for _ in range(20):
                target = rng.uniform(-1.0, 1.0, size=2) * safe
                if abs(wrap(math.atan2(*(target - p)[::-1]) - h)) > np.pi / 2:
                    break
            turn_limit["turn"] = float(rng.uniform(*params.turn_rate_rad_s))
        elif reached:
            target = rng.uniform(-1.0, 1.0, size=2) * safe
        direction = np.array([np.cos(h), np.sin(h)])
        # room left along the heading before the edge of the safe area
        with np.errstate(divide="ignore", invalid="ignore"):
            room = float(np.min(np.where(direction > 0, (safe - p) / direction,
                                         np.where(direction < 0, (-safe - p) / direction, np.inf))))
        crowding = float(np.clip(1.0 - room / (0.4 * body_mm), 0.0, 1.0))
        omega = 0.0
        if kind in turn_limit:
            # turn harder when heading into an edge, as a rat turning away from a wall
            limit = max(turn_limit[kind], 2.5 * crowding)
            omega = float(np.clip(1.5 * wrap(math.atan2(*(target - p)[::-1]) - h), -limit, limit))
        h += omega * dt
        direction = np.array([np.cos(h), np.sin(h)])
        step = speed[i] * (1.0 - crowding)
        new_p = np.clip(p + step * dt * direction, -safe, safe)
        achieved[i] = np.hypot(*(new_p - p)) / dt
        p = new_p
        position[i], heading[i], turn_rate[i] = p, h, omega
    turn_rate = _smooth(turn_rate, rate_hz, 0.1)
    speed = achieved  # the gait follows the speed actually walked

    # --- gait ---
    reference_speed = float(np.mean(params.speed_mm_s))
    frequency = STRIDE_FREQUENCY_HZ.get(species, 3.0)
    relative = np.clip(speed / reference_speed, 0.0, 1.3)
    stride_hz = frequency * (0.6 + 0.4 * relative) * (relative > 0.05)
    gait_phase = np.cumsum(stride_hz) * dt
    amplitude = np.clip(relative, 0.0, 1.2) * (1.0 - rear)
    # protraction amplitude (rad) that carries the paw back by the stride's stance length
    stride_length = np.where(stride_hz > 0, speed / np.maximum(stride_hz, 1e-9), 0.0)
    front_limb = group["humerus"] + group["radius"]
    # the flexed limb's girdle-to-paw lever is about 0.74 of the summed bone lengths (measured
    # on this generator: it makes the paw's forward slip in stance < 2 % of the body speed)
    lever = {"front": 0.74 * front_limb, "hind": 0.74 * hind_limb}
    swing_angle = {k: np.clip(DUTY_FACTOR * stride_length / (2.0 * v), 0.0, 0.7) for k, v in lever.items()}
    swing_angle = {k: np.degrees(v) * (1.0 - rear) for k, v in swing_angle.items()}

    # --- relative joint angles (deg) ---
    B = skeleton.n_bones
    rotations = np.zeros((T, B, 3))
    mirror = MIRROR_ROTATION_VECTOR
    for name, angles in _NEUTRAL_DEG.items():
        b = skeleton.bone_index(name)
        rotations[:, b] = np.radians(angles)
        if name.endswith("_L"):
            rotations[:, skeleton.bone_index(name[:-2] + "_R")] = np.radians(angles) * mirror
    bend = np.clip(0.25 * turn_rate, -0.6, 0.6)  # rad of head yaw into the turn
    head_yaw = bend + scan_yaw
    # the neck absorbs the head's scanning; neck, back and loins share the bend, so the
    # lumbar segment keeps the trajectory's heading
    rotations[:, skeleton.bone_index("cervical"), 1] -= 0.45 * bend + scan_yaw
    rotations[:, skeleton.bone_index("thoracic"), 1] -= 0.30 * bend
    rotations[:, skeleton.bone_index("lumbar"), 1] -= 0.25 * bend
    for i, share in enumerate((0.25, 0.2, 0.15, 0.1, 0.1)):
        rotations[:, skeleton.bone_index(f"tail_{i + 1}"), 1] -= 1.5 * share * bend
    # rearing: straighten the back, tuck the front limbs, keep the tail on the floor
    rotations[:, skeleton.bone_index("thoracic"), 0] += np.radians(20.0) * rear
    rotations[:, skeleton.bone_index("lumbar"), 0] -= np.radians(45.0) * rear
    rotations[:, skeleton.bone_index("tail_1"), 0] -= np.radians(60.0) * rear
    rotations[:, skeleton.bone_index("tail_2"), 0] -= np.radians(15.0) * rear
    stance = np.zeros((T, 4), dtype=bool)
    for k, paw in enumerate(PAWS):
        phase = (gait_phase + PHASE_OFFSET[paw]) % 1.0
        protraction, lift, on_ground = _limb_profiles(phase)
        stance[:, k] = on_ground | (amplitude < 0.05)
        side = paw[-1]
        sign = mirror if side == "R" else np.ones(3)
        a = amplitude
        zero = np.zeros(T)
        if paw.startswith("front"):
            deltas = {"humerus": (swing_angle["front"] * protraction + 15.0 * rear, zero),
                      "radius": (35.0 * a * lift + 30.0 * rear, zero),
                      "metacarpal": (-25.0 * a * lift, zero)}
        else:
            deltas = {"femur": (swing_angle["hind"] * protraction, zero),
                      "tibia": (-30.0 * a * lift, zero),
                      "metatarsus": (20.0 * a * lift, zero),
                      "toe": (zero, 10.0 * a * lift)}
        for bone, (dx, dz) in deltas.items():
            b = skeleton.bone_index(f"{bone}_{side}")
            rotations[:, b] += np.radians(np.stack([dx, zero, dz], -1)) * sign

    # global rotation: heading, head yaw, head pitch (scan), body pitch when rearing
    pitch = np.radians(-_HEAD_ELEVATION_DEG) + scan_pitch + np.radians(70.0) * rear
    global_rotation = (Rotation.from_matrix(_heading_frame(heading))
                       * Rotation.from_rotvec(np.stack([np.zeros(T), head_yaw, np.zeros(T)], -1))
                       * Rotation.from_rotvec(np.stack([pitch, np.zeros(T), np.zeros(T)], -1)))
    rotations[:, skeleton.bone_index("head")] = global_rotation.as_rotvec()

    # every rotation inside its limits (1 degree margin), fixed components exactly 0
    free = skeleton.free[None]
    low = np.where(np.isfinite(skeleton.limits[..., 0]), skeleton.limits[..., 0] + np.radians(1.0), -np.inf)
    high = np.where(np.isfinite(skeleton.limits[..., 1]), skeleton.limits[..., 1] - np.radians(1.0), np.inf)
    clipped = np.clip(rotations, low[None], high[None])
    n_clipped = int(np.sum(np.abs(clipped - rotations) > 1e-9))
    if n_clipped:
        log.debug("motion: %d rotation components clipped into the joint limits", n_clipped)
    rotations = np.where(free, clipped, 0.0)

    # --- forward kinematics at the origin, then place on the trajectory and the floor ---
    tree = KinematicTree(skeleton)
    body_joint = skeleton.joint_index("spine_002")
    paw_joints = [skeleton.joint_index(j) for j in ("finger_002_L", "finger_002_R", "toe_002_L", "toe_002_R")]
    root = np.zeros((T, 3))
    joints = np.zeros((T, skeleton.n_joints, 3))
    markers = np.zeros((T, skeleton.n_markers, 3))
    frames = np.zeros((T, B, 3, 3))
    bone_lengths = tree.bone_lengths(torch.as_tensor(lengths, dtype=torch.float64))
    offsets_t = torch.as_tensor(offsets, dtype=torch.float64)
    for start in range(0, T, 20000):
        stop = min(T, start + 20000)
        rot = torch.as_tensor(rotations[start:stop], dtype=torch.float64)
        geo = tree.forward(torch.zeros(stop - start, 3, dtype=torch.float64), rot, bone_lengths)
        j = geo.joints.numpy()
        m = tree.markers(geo, offsets_t).numpy()
        paw_z = j[:, paw_joints, 2]
        supporting = np.where(stance[start:stop], paw_z, np.inf)
        floor = np.min(supporting, axis=1)
        floor = np.where(np.isfinite(floor), floor, paw_z.min(axis=1))
        if len(skeleton.floor_markers):            # and no foot marker below the floor
            floor = np.minimum(floor, m[:, skeleton.floor_markers, 2].min(axis=1))
        shift = np.concatenate([position[start:stop] - j[:, body_joint, :2], -floor[:, None]], axis=1)
        root[start:stop] = shift
        joints[start:stop] = j + shift[:, None, :]
        markers[start:stop] = m + shift[:, None, :]
        frames[start:stop] = geo.bone_frames.numpy()
    return SimulatedMotion(rate_hz=rate_hz, group_lengths=lengths, marker_offsets=offsets,
                           root_position=root, rotations=rotations, joints=joints, markers=markers,
                           bone_frames=frames, behaviour=behaviour, stance=stance,
                           stride_frequency_hz=frequency)


def marker_normals(skeleton: Skeleton, motion: SimulatedMotion) -> np.ndarray:
    """Outward surface normals of the markers, for the simulator's visibility model.

    A marker offset from its joint by more than 1 mm faces along its offset; otherwise a
    lateral marker faces sideways (left markers to the animal's left) and a central marker
    dorsally, all in its bone frame.

    Returns
    -------
    numpy.ndarray
        (T, M, 3) unit vectors in the arena frame.
    """
    tree = KinematicTree(skeleton)
    f64 = torch.float64
    lengths = tree.bone_lengths(torch.as_tensor(motion.group_lengths, dtype=f64))
    rest = tree.forward(torch.zeros(3, dtype=f64), torch.zeros(skeleton.n_bones, 3, dtype=f64), lengths)
    rest_x = rest.joints.numpy()[skeleton.marker_joint, 0]
    offsets = motion.marker_offsets
    norm = np.linalg.norm(offsets, axis=1)
    lateral = np.where(rest_x < -1e-6, -1.0, np.where(rest_x > 1e-6, 1.0, 0.0))
    default = np.where(lateral[:, None] != 0, lateral[:, None] * np.array([1.0, 0.0, 0.0]),
                       np.array([0.0, 1.0, 0.0]))
    local = np.where(norm[:, None] > 1.0, offsets / np.maximum(norm, 1e-12)[:, None], default)
    geometry = PoseGeometry(joints=torch.as_tensor(motion.joints, dtype=f64),
                            bone_frames=torch.as_tensor(motion.bone_frames, dtype=f64))
    frames = tree.marker_frames(geometry).numpy()
    return np.einsum("tmij,mj->tmi", frames, local)


def facing_cosine(skeleton: Skeleton, motion: SimulatedMotion, camera_centres_mm: np.ndarray) -> np.ndarray:
    """Cosine between each marker's outward normal and the direction to each camera.

    Parameters
    ----------
    camera_centres_mm
        (C, 3) camera centres in the arena frame, mm.

    Returns
    -------
    numpy.ndarray
        (T, C, M) in [-1, 1]; 1 when the marker faces the camera squarely.
    """
    normals = marker_normals(skeleton, motion)
    to_camera = camera_centres_mm[None, :, None, :] - motion.markers[:, None, :, :]
    to_camera /= np.linalg.norm(to_camera, axis=-1, keepdims=True)
    return np.einsum("tmi,tcmi->tcm", normals, to_camera)
