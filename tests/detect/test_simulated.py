"""The simulated detector and labeller, and the observation types' validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from detect.observations import MarkerDetections, MarkerLabels
from detect.simulated import (
    DetectorNoise,
    LabelNoise,
    simulate_detections,
    simulate_labels,
    visibility,
)
from lab.errors import InputDataError

SIZE = np.array([[1280.0, 1024.0]])


def _scene(T: int = 4000, M: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.uniform(100, 1100, (T, 1, M)), rng.uniform(100, 900, (T, 1, M))], -1)
    return uv, np.ones((T, 1, M), dtype=bool)


def test_visibility_follows_the_facing_cosine() -> None:
    noise = DetectorNoise()
    rng = np.random.default_rng(1)
    facing = np.full((20000, 1, 1), noise.facing_threshold)
    assert visibility(facing, noise, rng).mean() == pytest.approx(0.5, abs=0.02)
    assert visibility(np.ones((2000, 1, 1)), noise, rng).mean() > 0.99
    assert visibility(-np.ones((2000, 1, 1)), noise, rng).mean() < 0.01


def test_noise_confidence_and_outliers() -> None:
    uv, front = _scene()
    mirror = np.array([1, 0, 2, 3])  # markers 0 and 1 are a left/right pair
    noise = DetectorNoise(dropout=0.0, heavy_tail_fraction=0.0, outlier_rate=0.01, swap_fraction=0.5)
    out = simulate_detections(uv, front, np.ones(uv.shape[:-1]), SIZE, mirror, np.random.default_rng(2), noise)
    good = out.visible & ~out.outlier
    error = out.uv - uv
    assert error[good].std() == pytest.approx(noise.sigma_px, rel=0.03)
    assert np.mean(out.confidence[good] > 0.8) > 0.999 and np.mean(out.confidence[good] > 0.9) > 0.9
    assert out.outlier.mean() == pytest.approx(0.01, abs=0.002)
    # half of the paired markers' outliers sit on the partner's true position
    swapped = out.outlier[..., :2] & (np.linalg.norm(out.uv[..., :2, :] - uv[..., ::-1, :][..., 2:, :], axis=-1)
                                      < 6 * noise.sigma_px)
    assert swapped.sum() / out.outlier[..., :2].sum() == pytest.approx(0.5, abs=0.12)
    far = out.outlier[..., 2:]
    dist = np.linalg.norm(error[..., 2:, :], axis=-1)[far]
    assert np.all(dist > 30.0)  # unpaired outliers are far off (40-150 px, clipped at the border)
    assert np.all(out.confidence[out.outlier] >= 0.92)


def test_occluded_markers_get_low_confidence_guesses_and_offimage_nan() -> None:
    uv, front = _scene(T=3000, M=2)
    uv[:, :, 1] = [5000.0, 300.0]  # outside the image
    out = simulate_detections(uv, front, -np.ones(uv.shape[:-1]), SIZE, np.arange(2),
                              np.random.default_rng(3))
    assert out.visible.mean() < 0.002  # facing away: almost never visible
    hidden = ~out.visible[:, :, 0]
    assert np.all(out.confidence[:, :, 0][hidden] < 0.8)
    assert np.all(np.isfinite(out.uv[:, :, 0]))
    assert np.all(np.isnan(out.uv[:, :, 1])) and np.all(out.confidence[:, :, 1] == 0.0)


def test_labels_have_the_labelling_noise() -> None:
    uv, front = _scene(T=5000, M=3)
    labels = simulate_labels(uv, front, np.random.default_rng(4), LabelNoise(sigma_px=0.8, omission=0.1))
    labelled = np.isfinite(labels[..., 0])
    assert labelled.mean() == pytest.approx(0.9, abs=0.01)
    distance = np.linalg.norm(labels - uv, axis=-1)[labelled]
    assert np.median(distance) == pytest.approx(0.8 * math.sqrt(2 * math.log(2)), rel=0.03)


def test_realistic_labeller_has_heavy_tails_and_wrong_spots() -> None:
    uv, front = _scene(T=20000, M=3)
    noise = LabelNoise.realistic()
    labels = simulate_labels(uv, front, np.random.default_rng(5), noise)
    labelled = np.isfinite(labels[..., 0])
    distance = np.linalg.norm(labels - uv, axis=-1)[labelled]
    wrong = (distance >= noise.mislabel_min_px) & (distance <= noise.mislabel_max_px)
    # a 6 px Gaussian label lands beyond 15 px with probability exp(-15^2 / 72) = 4.4 %
    expected_wrong = noise.mislabel_fraction + noise.heavy_tail_fraction * math.exp(-15 ** 2 / (2 * 6 ** 2))
    assert wrong.mean() == pytest.approx(expected_wrong, rel=0.15)
    assert distance.max() <= noise.mislabel_max_px + 6 * noise.heavy_tail_sigma_px
    # the bulk: a Rayleigh median of 1.5 px per axis, pulled up a little by the heavy tail
    assert 1.5 * math.sqrt(2 * math.log(2)) < np.median(distance) < 1.1 * 1.5 * math.sqrt(2 * math.log(2))
    assert LabelNoise.named("gaussian") == LabelNoise()
    with pytest.raises(ValueError, match="label noise"):
        LabelNoise.named("sloppy")
    for bad in ({"mislabel_fraction": 1.5}, {"sigma_px": -1.0}, {"mislabel_min_px": 50.0},
                {"omission": float("nan")}):
        with pytest.raises(ValueError, match="label noise: "):
            LabelNoise(**bad)


def test_default_labeller_is_the_plain_gaussian_one() -> None:
    """The default draws exactly what a 0.8 px Gaussian labeller with 5 % omissions draws from
    the same generator: sessions simulated before the realistic labeller existed do not change."""
    uv, front = _scene(T=200, M=3)
    labels = simulate_labels(uv, front, np.random.default_rng(9))
    rng = np.random.default_rng(9)
    labelled = front & (rng.random(front.shape) >= 0.05)
    expected = np.where(labelled[..., None], uv + rng.normal(size=uv.shape) * 0.8, np.nan)
    np.testing.assert_array_equal(labels, expected)


def test_observation_types_reject_bad_input() -> None:
    uv = np.zeros((3, 2, 4, 2))
    MarkerLabels.create([0, 5, 9], uv, ["a", "b"], ["m1", "m2", "m3", "m4"])
    with pytest.raises(InputDataError, match="uv: expected shape"):
        MarkerLabels.create([0, 5], uv, ["a", "b"], ["m1", "m2", "m3", "m4"])
    with pytest.raises(InputDataError, match="increasing"):
        MarkerLabels.create([0, 9, 5], uv, ["a", "b"], ["m1", "m2", "m3", "m4"])
    with pytest.raises(InputDataError, match="duplicates"):
        MarkerLabels.create([0, 5, 9], uv, ["a", "a"], ["m1", "m2", "m3", "m4"])
    half = uv.copy()
    half[0, 0, 0, 0] = np.nan
    with pytest.raises(InputDataError, match="one coordinate NaN"):
        MarkerLabels.create([0, 5, 9], half, ["a", "b"], ["m1", "m2", "m3", "m4"], source="x.h5:/labels/a")
    conf = np.full((3, 2, 4), 0.95)
    det = MarkerDetections.create([0, 1, 2], uv, conf, ["a", "b"], ["m1", "m2", "m3", "m4"], "sim")
    assert det.valid().all() and not det.valid(threshold=0.99).any()
    with pytest.raises(InputDataError, match=r"confidence: expected finite values in \[0, 1\]"):
        MarkerDetections.create([0, 1, 2], uv, conf * 2, ["a", "b"], ["m1", "m2", "m3", "m4"], "sim")
    gone = uv.copy()
    gone[1, 0, 2] = np.nan
    nan_conf = conf.copy()
    nan_conf[1, 0, 2] = np.nan
    det = MarkerDetections.create([0, 1, 2], gone, nan_conf, ["a", "b"], ["m1", "m2", "m3", "m4"], "sim")
    assert det.confidence[1, 0, 2] == 0.0 and not det.valid()[1, 0, 2] and det.valid().sum() == 23
