"""What the simulated cameras see: the simulated rodent with painted markers, or a ChArUco board.

A scene answers ``render(trigger_index) -> image`` for one camera. Everything expensive
(motion, projections, board images) is computed when the scene is built, so rendering a
frame costs one copy of a background and a few dozen drawing calls (well under a
millisecond at 1280 x 1024), fast enough for four cameras at 100 Hz in real time.

The images are noise-free and mostly uniform, so they compress well (the demo stores
them with LZF); a scene is a pure function of the trigger index: frame k of a camera is the
same image in every run.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Protocol

import cv2
import numpy as np

from recon.camera import Camera, CameraSet
from recon.projection import project

log = logging.getLogger(__name__)

#: Grey level of the arena floor, the animal's fur and the painted markers (0..255).
FLOOR_GREY = 96
FUR_GREY = 40
MARKER_GREY = 230


class Scene(Protocol):
    """The images one simulated camera takes, by trigger index."""

    shape: tuple[int, int]

    def render(self, trigger_index: int) -> np.ndarray:
        """(height, width) uint8 image exposed by trigger ``trigger_index`` (>= 0)."""


class FlatScene:
    """A uniform grey image with the trigger index written in its top-left corner.

    Parameters
    ----------
    shape
        (height, width) px.
    grey
        Grey level 0..255.
    """

    def __init__(self, shape: tuple[int, int], grey: int = FLOOR_GREY) -> None:
        self.shape = (int(shape[0]), int(shape[1]))
        self._background = np.full(self.shape, grey, dtype=np.uint8)

    def render(self, trigger_index: int) -> np.ndarray:
        image = self._background.copy()
        stamp_index(image, trigger_index)
        return image


def stamp_index(image: np.ndarray, trigger_index: int) -> None:
    """Write ``trigger_index`` as 32 binary squares (8 x 8 px each) along the top-left edge.

    A reader recovers it with :func:`read_index`; it makes every stored frame self-describing,
    so tests can check that frame k really is the image of trigger k.
    """
    value = int(trigger_index) & 0xFFFFFFFF
    for bit in range(32):
        level = 255 if (value >> bit) & 1 else 0
        image[0:8, bit * 8:(bit + 1) * 8] = level


def read_index(image: np.ndarray) -> int:
    """The trigger index stamped by :func:`stamp_index` into ``image`` ((H, W) uint8)."""
    bits = image[2:6, :256].reshape(4, 32, 8)[:, :, 2:6].mean(axis=(0, 2)) > 127
    return int(sum(1 << i for i, b in enumerate(bits) if b))


class AnimalScene:
    """The simulated animal seen by one camera: dark body segments with light painted markers.

    Parameters
    ----------
    camera
        The true camera (its image size sets the shape).
    joints_uv, markers_uv
        (T, J, 2) and (T, M, 2) px projections of the joints and markers per frame (NaN or
        behind the camera: not drawn); frame k is used for trigger ``k % T``.
    bone_joints
        (B, 2) joint index pairs (parent, child) drawn as body segments.
    body_px, marker_px
        Segment thickness and marker radius, px.
    """

    def __init__(self, camera: Camera, joints_uv: np.ndarray, markers_uv: np.ndarray,
                 bone_joints: np.ndarray, *, body_px: int = 14, marker_px: int = 4) -> None:
        width, height = camera.image_size
        self.shape = (int(height), int(width))
        self._background = np.full(self.shape, FLOOR_GREY, dtype=np.uint8)
        # fixed-point coordinates (4 fractional bits) for sub-pixel anti-aliased drawing
        self._joints = _fixed_point(joints_uv)
        self._markers = _fixed_point(markers_uv)
        self._bones = np.asarray(bone_joints, dtype=np.int64)
        self._body_px = int(body_px)
        self._marker_px = int(marker_px)

    @property
    def n_frames(self) -> int:
        """Frames of motion before the scene repeats."""
        return len(self._joints)

    def render(self, trigger_index: int) -> np.ndarray:
        k = int(trigger_index) % len(self._joints)
        image = self._background.copy()
        joints, markers = self._joints[k], self._markers[k]
        for parent, child in self._bones:
            a, b = joints[parent], joints[child]
            if a[0] >= 0 and b[0] >= 0:
                cv2.line(image, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), FUR_GREY,
                         self._body_px, cv2.LINE_AA, 4)
        for m in markers:
            if m[0] >= 0:
                cv2.circle(image, (int(m[0]), int(m[1])), self._marker_px * 16, MARKER_GREY, -1,
                           cv2.LINE_AA, 4)
        stamp_index(image, trigger_index)
        return image


def _fixed_point(uv: np.ndarray) -> np.ndarray:
    """(..., 2) px -> int64 in 1/16 px; -1 where not finite or far outside the image."""
    uv = np.asarray(uv, dtype=np.float64)
    ok = np.all(np.isfinite(uv), axis=-1) & np.all(np.abs(uv) < 1e5, axis=-1)
    out = np.where(ok[..., None], np.round(np.nan_to_num(uv) * 16), -1).astype(np.int64)
    out[~ok] = -1
    return out


def animal_scenes(cameras: CameraSet, joints_mm: np.ndarray, markers_mm: np.ndarray,
                  bone_parent_joint: np.ndarray) -> dict[str, AnimalScene]:
    """One :class:`AnimalScene` per camera from world motion.

    Parameters
    ----------
    cameras
        The true cameras.
    joints_mm, markers_mm
        (T, J, 3) and (T, M, 3) mm, arena frame.
    bone_parent_joint
        (B,) parent joint of each bone; the child of bone b is joint b + 1.

    Returns
    -------
    dict
        Camera name -> scene.
    """
    j_uv, j_depth = project(joints_mm, cameras, return_depth=True)  # (T, J, C, 2), (T, J, C)
    m_uv, m_depth = project(markers_mm, cameras, return_depth=True)
    j_uv = np.where((j_depth > 0)[..., None], j_uv, np.nan)
    m_uv = np.where((m_depth > 0)[..., None], m_uv, np.nan)
    bones = np.stack([np.asarray(bone_parent_joint), np.arange(1, len(bone_parent_joint) + 1)], axis=1)
    return {cam.name: AnimalScene(cam, j_uv[:, :, c], m_uv[:, :, c], bones)
            for c, cam in enumerate(cameras)}


class BoardScene:
    """A ChArUco board held still for ``hold_frames`` triggers per view, view after view.

    Parameters
    ----------
    images
        The camera's pre-rendered views: a sequence of (height, width) uint8 images.
    hold_frames
        Triggers each view is held for (a person moving a board pauses at each pose).
    """

    def __init__(self, images: Sequence[np.ndarray], hold_frames: int = 1) -> None:
        if not images:
            raise ValueError("a board scene needs at least one view")
        self._images = [np.ascontiguousarray(i, dtype=np.uint8) for i in images]
        self.shape = self._images[0].shape
        self.hold_frames = max(1, int(hold_frames))

    def view_of(self, trigger_index: int) -> int:
        """Index of the board view exposed by ``trigger_index``."""
        return (int(trigger_index) // self.hold_frames) % len(self._images)

    def render(self, trigger_index: int) -> np.ndarray:
        image = self._images[self.view_of(trigger_index)].copy()
        stamp_index(image, trigger_index)
        return image
