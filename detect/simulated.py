"""The simulated twin of the 2D detector and of a human labeller.

Given the exact projections of the markers and how squarely each marker faces each
camera, it produces what a trained heatmap detector produces on real video: small pixel
noise with heavier tails, high confidence on visible markers, low-confidence guesses on
occluded ones, random dropouts, and a few CONFIDENT outliers (left/right swaps with the
marker's mirror partner and far-off false positives) - the errors that break naive
triangulation. Labels are the visible markers with a labeller's noise and a few omissions;
the ``realistic`` labeller also has heavier tails and clicks a few points on the wrong spot,
as the residuals of real manual labels show.
Everything is a deterministic function of the random generator passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DetectorNoise:
    """Parameters of the simulated detector (pixels and probabilities).

    Attributes
    ----------
    sigma_px
        Standard deviation of the pixel noise of a good detection.
    heavy_tail_fraction, heavy_tail_sigma_px
        Fraction of detections with a larger noise, and its standard deviation.
    facing_threshold, facing_softness
        A marker is visible with probability ``sigmoid((cos - threshold) / softness)``,
        where ``cos`` is the cosine between the marker's outward normal and the direction
        to the camera.
    dropout
        Probability that a visible marker is missed anyway (motion blur, bad lighting).
    outlier_rate
        Probability that a visible observation is a confident outlier.
    swap_fraction
        Fraction of outliers that are left/right swaps (the rest are far-off detections).
    occluded_sigma_px
        Spread of the detector's guess for an occluded marker.
    """

    sigma_px: float = 1.5
    heavy_tail_fraction: float = 0.1
    heavy_tail_sigma_px: float = 5.0
    facing_threshold: float = -0.15
    facing_softness: float = 0.12
    dropout: float = 0.03
    outlier_rate: float = 0.004
    swap_fraction: float = 0.5
    occluded_sigma_px: float = 25.0


@dataclass(frozen=True)
class SimulatedObservations:
    """Simulated detections and the truth about each observation.

    Attributes
    ----------
    uv
        (T, C, M, 2) px, NaN outside the image.
    confidence
        (T, C, M) in [0, 1].
    visible
        (T, C, M) bool: the marker really was visible and inside the image.
    outlier
        (T, C, M) bool: a confident detection at a wrong place.
    """

    uv: np.ndarray
    confidence: np.ndarray
    visible: np.ndarray
    outlier: np.ndarray


def _inside(uv: np.ndarray, in_front: np.ndarray, image_size: np.ndarray) -> np.ndarray:
    """On the sensor: pixel centres are integers, so the image spans -0.5 .. size - 0.5."""
    w = image_size[:, 0][None, :, None]
    h = image_size[:, 1][None, :, None]
    with np.errstate(invalid="ignore"):
        return (in_front & np.isfinite(uv[..., 0]) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= w - 0.5)
                & (uv[..., 1] >= -0.5) & (uv[..., 1] <= h - 0.5))


def visibility(facing_cosine: np.ndarray, noise: DetectorNoise, rng: np.random.Generator) -> np.ndarray:
    """Draw which observations are visible from how squarely the markers face the cameras.

    Parameters
    ----------
    facing_cosine
        (T, C, M) cosine between each marker's outward normal and the direction to the camera.

    Returns
    -------
    numpy.ndarray
        (T, C, M) bool.
    """
    probability = 1.0 / (1.0 + np.exp(-(facing_cosine - noise.facing_threshold) / noise.facing_softness))
    return rng.random(facing_cosine.shape) < probability


def simulate_detections(true_uv: np.ndarray, in_front: np.ndarray, facing_cosine: np.ndarray,
                        image_size: np.ndarray, mirror_marker: np.ndarray, rng: np.random.Generator,
                        noise: DetectorNoise = DetectorNoise()) -> SimulatedObservations:
    """Simulate a heatmap detector's output.

    Parameters
    ----------
    true_uv
        (T, C, M, 2) px exact projections of the markers.
    in_front
        (T, C, M) bool, the marker is in front of the camera.
    facing_cosine
        (T, C, M) see :func:`visibility`.
    image_size
        (C, 2) width, height in px.
    mirror_marker
        (M,) index of each marker's left/right partner (itself for central markers).
    rng
        Random generator.
    noise
        Detector parameters.

    Returns
    -------
    SimulatedObservations
    """
    T, C, M, _ = true_uv.shape
    inside = _inside(true_uv, in_front, image_size)
    visible = visibility(facing_cosine, noise, rng) & inside
    detected = visible & (rng.random((T, C, M)) >= noise.dropout)
    sigma = np.where(rng.random((T, C, M)) < noise.heavy_tail_fraction, noise.heavy_tail_sigma_px,
                     noise.sigma_px)
    uv = true_uv + rng.normal(size=true_uv.shape) * sigma[..., None]
    # good detections: confident
    confidence = np.where(detected, 1.0 - rng.beta(1.0, 40.0, size=(T, C, M)), 0.0)
    # occluded or missed: a low-confidence guess somewhere near
    guess = inside & ~detected
    uv = np.where(guess[..., None], true_uv + rng.normal(size=true_uv.shape) * noise.occluded_sigma_px, uv)
    confidence = np.where(guess, rng.uniform(0.0, 0.75, size=(T, C, M)), confidence)
    # confident outliers among the visible ones
    outlier = detected & (rng.random((T, C, M)) < noise.outlier_rate)
    partner = true_uv[:, :, mirror_marker]
    has_partner = (np.asarray(mirror_marker) != np.arange(M))[None, None, :] & _inside(
        partner, in_front[:, :, mirror_marker], image_size)
    swap = outlier & has_partner & (rng.random((T, C, M)) < noise.swap_fraction)
    angle = rng.uniform(0, 2 * np.pi, size=(T, C, M))
    radius = rng.uniform(40.0, 150.0, size=(T, C, M))
    far = true_uv + np.stack([np.cos(angle), np.sin(angle)], -1) * radius[..., None]
    uv = np.where(swap[..., None], partner + rng.normal(size=true_uv.shape) * noise.sigma_px, uv)
    uv = np.where((outlier & ~swap)[..., None], far, uv)
    confidence = np.where(outlier, rng.uniform(0.92, 1.0, size=(T, C, M)), confidence)
    # nothing outside the image
    off = ~inside
    uv = np.where(off[..., None], np.nan, uv)
    confidence = np.where(off, 0.0, np.clip(confidence, 0.0, 1.0))
    upper = np.concatenate([image_size[:, 0][None, :, None, None], image_size[:, 1][None, :, None, None]],
                           axis=-1) - 0.5
    uv = np.clip(uv, -0.5, upper)  # detections stay on the sensor; NaN stays NaN
    return SimulatedObservations(uv=uv, confidence=confidence, visible=visible, outlier=outlier)


@dataclass(frozen=True)
class LabelNoise:
    """Parameters of the simulated human labeller (pixels and probabilities).

    Attributes
    ----------
    sigma_px
        Standard deviation, per axis, of an ordinary label's error.
    omission
        Probability that a visible marker is left unlabelled.
    heavy_tail_fraction, heavy_tail_sigma_px
        Fraction of labels with a larger Gaussian error, and its standard deviation per axis
        (a spot seen at a slant, fur moving over the joint).
    mislabel_fraction, mislabel_min_px, mislabel_max_px
        Fraction of labels clicked on the wrong spot, moved in a uniformly random direction
        by a distance uniform in [min, max].
    """

    sigma_px: float = 0.8
    omission: float = 0.05
    heavy_tail_fraction: float = 0.0
    heavy_tail_sigma_px: float = 6.0
    mislabel_fraction: float = 0.0
    mislabel_min_px: float = 15.0
    mislabel_max_px: float = 40.0

    def __post_init__(self) -> None:
        for name in ("omission", "heavy_tail_fraction", "mislabel_fraction"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"label noise: {name} must be a probability in [0, 1], got {value!r}")
        for name in ("sigma_px", "heavy_tail_sigma_px", "mislabel_min_px"):
            value = getattr(self, name)
            if not value >= 0.0:
                raise ValueError(f"label noise: {name} must be >= 0 px, got {value!r}")
        if not self.mislabel_max_px >= self.mislabel_min_px:
            raise ValueError(f"label noise: mislabel_max_px ({self.mislabel_max_px!r}) must be >= "
                             f"mislabel_min_px ({self.mislabel_min_px!r})")

    @classmethod
    def realistic(cls) -> LabelNoise:
        """A labeller whose errors look like the residuals of real manual labels.

        Modelled on the published rig's table_2 labels (72 g rat, 27,297 labels), whose
        mean-squared-error fit leaves 2.69 / 2.00 / 3.73 px (mean / median / RMSE) and a
        p95 of 7.5 px: 1.5 px ordinary error, 7 % of labels at 6 px, 1 % on a wrong spot
        15-40 px away. Simulated animals labelled like this leave 2.42-2.49 / 1.84-1.89 /
        3.62-3.79 px and a p95 of 6.0-6.2 px under the same fit (``benchmarks/RESULTS.md``):
        the real labels' RMSE, with a somewhat lighter bulk. The real residuals also hold the
        skin's motion over the skeleton, which this folds into the label error.
        """
        return cls(sigma_px=1.5, heavy_tail_fraction=0.07, mislabel_fraction=0.01)

    @classmethod
    def named(cls, name: str) -> LabelNoise:
        """``"gaussian"`` (the defaults) or ``"realistic"``."""
        if name == "gaussian":
            return cls()
        if name == "realistic":
            return cls.realistic()
        raise ValueError(f"label noise: expected 'gaussian' or 'realistic', got {name!r}")


def simulate_labels(true_uv: np.ndarray, visible: np.ndarray, rng: np.random.Generator,
                    noise: LabelNoise = LabelNoise()) -> np.ndarray:
    """Simulate manual labels of some frames.

    Parameters
    ----------
    true_uv
        (F, C, M, 2) px exact projections in the labelled frames.
    visible
        (F, C, M) bool, what a person can see.
    rng
        Random generator.
    noise
        The labeller.

    Returns
    -------
    numpy.ndarray
        (F, C, M, 2) px, NaN where unlabelled.
    """
    labelled = visible & (rng.random(visible.shape) >= noise.omission)
    sigma = noise.sigma_px
    if noise.heavy_tail_fraction > 0:
        heavy = rng.random(visible.shape) < noise.heavy_tail_fraction
        sigma = np.where(heavy, noise.heavy_tail_sigma_px, noise.sigma_px)[..., None]
    uv = true_uv + rng.normal(size=true_uv.shape) * sigma
    if noise.mislabel_fraction > 0:
        wrong = rng.random(visible.shape) < noise.mislabel_fraction
        angle = rng.uniform(0.0, 2.0 * np.pi, visible.shape)
        far = rng.uniform(noise.mislabel_min_px, noise.mislabel_max_px, visible.shape)
        distance = np.where(wrong, far, 0.0)
        uv = uv + np.stack([distance * np.cos(angle), distance * np.sin(angle)], axis=-1)
    return np.where(labelled[..., None], uv, np.nan)
