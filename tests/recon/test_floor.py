"""The floor (recon.floor): the feet's penetration, its place in h (compiled and torch), EM's
fixed pseudo-observations, and its effect on reconstruction, learning and the simulated truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from detect.session_io import read_detections, read_labels
from lab.cli.main import run
from lab.errors import ConfigError
from lab.session import Session
from recon.camera import CameraSet, look_at
from recon.em import observation_variance_update, relative_parameter_change
from recon.floor import FLOOR_PX_PER_MM, FloorConstraint
from recon.latent import PoseSpace
from recon.learn import LearningOptions, learn_skeleton
from recon.measurement import MarkerObservationModel
from recon.motion import simulate_motion
from recon.reconstruct import ReconstructionOptions, reconstruct
from recon.session_io import read_calibration
from recon.skeleton import Skeleton, load_skeleton
from recon.unscented import NoiseParameters, SmootherResult

ROOT = Path(__file__).resolve().parents[2]
F64 = torch.float64
FEET = ("paw", "finger", "toe")


@pytest.fixture(scope="module")
def rodent() -> Skeleton:
    return load_skeleton("acm-rodent")


def _with_floor_line(skeleton: Skeleton, line: str) -> str:
    """The skeleton's definition text with its ``floor_markers = [...]`` entry replaced by ``line``."""
    text = skeleton.definition_toml
    start = text.index("floor_markers")
    stop = text.index("]", start) + 1
    return text[:start] + line + text[stop:]


def _without_floor(skeleton: Skeleton) -> Skeleton:
    return Skeleton.from_toml(_with_floor_line(skeleton, ""))


def test_the_rodent_keeps_its_feet_on_the_floor(rodent) -> None:
    names = [rodent.marker_names[m] for m in rodent.floor_markers]
    assert len(names) == 16 and all(n.startswith(FEET) for n in names)
    assert {n for n in rodent.marker_names if n.startswith(FEET)} == set(names)
    assert len(_without_floor(rodent).floor_markers) == 0
    assert FloorConstraint.create(_without_floor(rodent)) is None


@pytest.mark.parametrize("listed, message", [('["paw_front_L", "nose"]', r"floor_markers\[1\].*unknown marker 'nose'"),
                                             ('["toe_L_001", "toe_L_001"]', r"floor_markers\[1\].*listed twice")])
def test_a_bad_floor_marker_list_is_refused_by_name(rodent, listed: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        Skeleton.from_toml(_with_floor_line(rodent, f"floor_markers = {listed}"))


def test_penetration_is_the_depth_below_the_floor_in_sds(rodent) -> None:
    floor = FloorConstraint.create(rodent, height_mm=2.0, sd_mm=4.0)
    assert floor is not None and floor.n_markers == 16
    markers = torch.zeros(3, rodent.n_markers, 3, dtype=F64)
    markers[..., 2] = 50.0                                         # every marker well above
    first, second = floor.markers[0], floor.markers[5]
    markers[1, first, 2] = -6.0                                    # 8 mm below a floor at +2 mm
    markers[2, second, 2] = 2.0                                    # exactly on it
    g = floor.penetration(markers)
    expected = np.zeros((3, 16))
    expected[1, 0] = -8.0 / 4.0
    np.testing.assert_array_equal(g.numpy(), expected)
    slots = floor.marker_slots(rodent.n_markers)
    assert slots[first] == 0 and slots[second] == 5 and (slots >= 0).sum() == 16
    for bad in ({"sd_mm": 0.0}, {"sd_mm": float("nan")}, {"height_mm": float("inf")}):
        with pytest.raises(ValueError, match="floor"):
            FloorConstraint.create(rodent, **bad)


@pytest.fixture(scope="module")
def model(rodent) -> MarkerObservationModel:
    cameras = CameraSet.create([
        look_at(f"cam{i}", (sx * 800.0, sy * 560.0, 1250.0), (sx * 100.0, sy * 70.0, 0.0), focal_px=1300.0,
                image_size=(1280, 1024), distortion=(-0.2, 0.1, 1e-3, -2e-3, -0.02))
        for i, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1)))])
    lengths = rodent.typical_lengths("rat", 300.0)
    offsets = np.zeros((rodent.n_markers, 3))
    return MarkerObservationModel.create(PoseSpace.create(rodent), cameras, lengths, offsets,
                                         FloorConstraint.create(rodent, height_mm=-5.0, sd_mm=2.0))


def test_h_appends_the_penetrations_in_both_paths(model) -> None:
    gen = torch.Generator().manual_seed(1)
    z = torch.randn(300, model.n_state, generator=gen, dtype=F64)
    z[:, :3] = 0.04 * torch.randn(300, 3, generator=gen, dtype=F64)      # near the floor: many feet below
    assert model.n_floor == 16
    entries = torch.cat([model.in_native_order(torch.arange(0, model.n_observations, 5)), model.floor_entries])
    with torch.no_grad():
        _, markers = model.geometry(z)
        expected = torch.clamp(markers[..., torch.tensor(model.floor.markers), 2] + 5.0, max=0.0) / 2.0
        slow = model.selected(entries, compiled=False)(z)
        np.testing.assert_allclose(slow[:, -16:].numpy(), expected.numpy(), rtol=0, atol=1e-12)
        assert 0.1 < float((expected < 0).float().mean()) < 0.9                  # both sides are tested
        # the projected entries are those of the model without a floor
        plain = MarkerObservationModel.create(model.space, model.cameras, model.group_lengths, model.marker_offsets)
        np.testing.assert_allclose(slow[:, :-16].nan_to_num().numpy(),
                                   plain.selected(entries[:-16], compiled=False)(z).nan_to_num().numpy(), atol=1e-12)
        pytest.importorskip("numba", reason="numba is not installed: no compiled path to compare")
        fast = model.selected(entries)
        assert fast.__class__.__name__ == "CompiledMeasurement"
        np.testing.assert_allclose(fast(z).nan_to_num().numpy(), slow.nan_to_num().numpy(), rtol=1e-12, atol=1e-12)
        # the compiled M-step statistic over the floor entries: mean over the points of g^2
        points = z[:200].reshape(20, 10, -1)
        y = torch.zeros(20, len(entries), dtype=F64)
        fused = fast.mean_squared_residuals(points, y)[:, -16:]
        np.testing.assert_allclose(fused.numpy(), (expected[:200].reshape(20, 10, 16) ** 2).mean(1).numpy(),
                                   atol=1e-12)
    for compiled in (True, False):                 # the same rule on both paths
        with pytest.raises(ValueError, match="after the projected"):
            model.selected(torch.flip(entries, (0,)), compiled=compiled)


def test_em_keeps_the_fixed_variances_and_leaves_them_out_of_the_change() -> None:
    gen = torch.Generator().manual_seed(2)
    n, d, T = 2, 3, 40
    mean = torch.randn(1, T + 1, n, generator=gen, dtype=F64)
    covariance = 0.01 * torch.eye(n, dtype=F64).expand(1, T + 1, n, n).clone()
    smoothed = SmootherResult(mean, covariance, torch.zeros(1, T, n, n, dtype=F64), 0.0)
    y = torch.randn(1, T, d, generator=gen, dtype=F64)
    observed = torch.ones(1, T, d, dtype=torch.bool)
    previous = torch.tensor([0.5, 0.5, 1.0], dtype=F64)
    fixed = torch.tensor([False, False, True])

    def measure(states: torch.Tensor) -> torch.Tensor:
        return torch.cat([states, states[..., :1] * 2.0], -1)

    free_update = observation_variance_update(measure, smoothed, y, observed, previous)
    kept = observation_variance_update(measure, smoothed, y, observed, previous, fixed=fixed)
    assert float(kept[2]) == 1.0 and float(free_update[2]) != 1.0
    np.testing.assert_array_equal(kept[:2].numpy(), free_update[:2].numpy())
    old = NoiseParameters.create(torch.zeros(n, dtype=F64) + 1, torch.eye(n, dtype=F64), torch.eye(n, dtype=F64),
                                 previous)
    new = NoiseParameters.create(torch.zeros(n, dtype=F64) + 1, torch.eye(n, dtype=F64), torch.eye(n, dtype=F64),
                                 torch.tensor([0.5, 0.5, 3.0], dtype=F64))
    assert relative_parameter_change(old, new) == pytest.approx(2.0 / 9.0)     # 9 entries, one changed by 2
    assert relative_parameter_change(old, new, fixed) == 0.0


def _simulate(tmp_path_factory: pytest.TempPathFactory, frames: int, labels: int, seed: int) -> Path:
    path = tmp_path_factory.mktemp("floor") / "session.h5"
    assert run(["-q", "simulate", "--rig", str(ROOT / "rigs" / "sim-4cam.toml"), "-n", str(frames), "--labels",
                str(labels), "--seed", str(seed), "--out", str(path)]) == 0
    return path


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory):
    with Session.open(_simulate(tmp_path_factory, 80, 0, 5)) as s:
        truth = {k: s.read_array(f"/ground_truth/sim/{k}").data for k in ("joints", "markers", "group_lengths",
                                                                           "marker_offsets")}
        return read_calibration(s, "truth"), read_detections(s, "sim"), truth


def _reconstruct(rodent, simulated, **options):
    cameras, det, truth = simulated
    return reconstruct(rodent, cameras, det.frames, det.uv, det.confidence, truth["group_lengths"],
                       truth["marker_offsets"], options=ReconstructionOptions(**options))


def test_a_floor_far_below_the_feet_changes_nothing(rodent, simulated) -> None:
    """Every sigma point's penetration is 0, so the pseudo-observations carry no information:
    the same EM path and posterior as without a floor (to round-off)."""
    deep = _reconstruct(rodent, simulated, floor_height_mm=-1000.0)
    none = _reconstruct(rodent, simulated, floor_sd_mm=None)
    assert deep.segments[0].iterations == none.segments[0].iterations
    np.testing.assert_allclose(deep.joints, none.joints, atol=1e-8)
    np.testing.assert_allclose(deep.state_covariance, none.state_covariance, atol=1e-10)
    np.testing.assert_allclose(deep.segments[0].noise.observation_variance,
                               none.segments[0].noise.observation_variance, rtol=1e-8)


def test_a_raised_floor_lifts_the_feet_onto_it(rodent, simulated) -> None:
    """The simulated feet stand on z = 0; a floor 8 mm higher with a 0.5 mm scale lifts them to
    it (the detections say 0), and without a floor they stay where the truth is."""
    _, _, truth = simulated
    feet = list(rodent.floor_markers)
    assert truth["markers"][:, feet, 2].min() >= -1e-9                  # the simulated truth obeys the floor
    raised = _reconstruct(rodent, simulated, floor_height_mm=8.0, floor_sd_mm=0.5)
    none = _reconstruct(rodent, simulated, floor_sd_mm=None)
    lowest_raised = raised.markers[:, feet, 2].min(axis=1)
    lowest_none = none.markers[:, feet, 2].min(axis=1)
    assert np.median(lowest_none) < 3.0                                  # on the true floor
    assert np.median(lowest_raised) > 6.0 and lowest_raised.min() > 4.0  # on the raised one, within a few sd
    # the floor entries are no part of the learned R that is stored
    assert raised.segments[0].noise.observation_variance.shape == none.segments[0].noise.observation_variance.shape


def test_the_torch_path_chains_and_per_frame_variants_with_a_raised_floor(rodent, simulated,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled smoother and the torch path give the same floored reconstruction; chains
    smoothed side by side get the floor too; the per-frame variants ignore it."""
    raised = dict(floor_height_mm=8.0, floor_sd_mm=0.5)
    compiled = _reconstruct(rodent, simulated, **raised)
    chains = _reconstruct(rodent, simulated, chain_frames=30, chain_overlap=10, **raised)
    feet = list(rodent.floor_markers)
    assert np.median(chains.markers[:, feet, 2].min(axis=1)) > 6.0
    cameras, det, truth = simulated
    few = slice(0, 12)
    per_frame = [reconstruct(rodent, cameras, det.frames[few], det.uv[few], det.confidence[few], truth["group_lengths"],
                             truth["marker_offsets"], options=ReconstructionOptions(variant="joint-angle", **floor))
                 for floor in (raised, {"floor_sd_mm": None})]
    np.testing.assert_array_equal(per_frame[0].joints, per_frame[1].joints)
    import recon.measurement

    monkeypatch.setattr(recon.measurement, "compiled_measurement", lambda tables, entries: None)
    torch_path = _reconstruct(rodent, simulated, **raised)
    assert torch_path.segments[0].iterations == compiled.segments[0].iterations
    np.testing.assert_allclose(torch_path.joints, compiled.joints, atol=1e-6)


def test_the_simulated_feet_never_go_below_the_floor(rodent) -> None:
    for species, weight, seed in (("rat", 500.0, 3), ("mouse", 30.0, 5)):
        motion = simulate_motion(rodent, n_frames=1500, rate_hz=100.0, species=species, weight_g=weight, seed=seed)
        feet = motion.markers[:, rodent.floor_markers, 2]
        assert feet.min() >= -1e-9
        assert np.median(feet.min(axis=1)) < 1.0              # and they stand on it, not above it


@pytest.fixture(scope="module")
def labelled(tmp_path_factory: pytest.TempPathFactory):
    with Session.open(_simulate(tmp_path_factory, 400, 25, 11)) as s:
        return read_calibration(s, "truth"), read_labels(s, "sim")


def test_learning_keeps_the_labelled_feet_above_a_floor(rodent, labelled) -> None:
    cameras, labels = labelled
    fast = dict(max_iterations=150, cycles=1)
    plain = learn_skeleton(rodent, cameras, labels.frames, labels.uv, species="rat", weight_g=300.0,
                           options=LearningOptions(floor_px_per_mm=None, **fast))
    raised = learn_skeleton(rodent, cameras, labels.frames, labels.uv, species="rat", weight_g=300.0,
                            options=LearningOptions(floor_height_mm=6.0, floor_px_per_mm=2.0, **fast))
    default = learn_skeleton(rodent, cameras, labels.frames, labels.uv, species="rat", weight_g=300.0,
                             options=LearningOptions(**fast))
    assert (plain.floor_px_per_mm, raised.floor_px_per_mm, raised.floor_height_mm) == (0.0, 2.0, 6.0)
    assert default.floor_px_per_mm == FLOOR_PX_PER_MM
    with pytest.raises(ValueError, match="floor_px_per_mm"):
        learn_skeleton(rodent, cameras, labels.frames, labels.uv, species="rat", weight_g=300.0,
                       options=LearningOptions(floor_px_per_mm=-1.0))

    def lowest_feet(learned) -> np.ndarray:
        from recon.kinematics import KinematicTree

        tree = KinematicTree(rodent)
        geometry = tree.forward(torch.tensor(learned.root_position), torch.tensor(learned.rotations),
                                tree.bone_lengths(torch.tensor(learned.group_lengths)))
        markers = tree.markers(geometry, torch.tensor(learned.marker_offsets)).numpy()
        return markers[:, rodent.floor_markers, 2].min(axis=1)

    assert np.median(lowest_feet(plain)) < 3.0                            # the labels stand on z = 0
    assert np.median(lowest_feet(raised)) > 4.0                          # the raised floor lifts them
    # the true floor is where the labels are: the default fit is as good as without it
    assert default.overall.median == pytest.approx(plain.overall.median, abs=0.05)
