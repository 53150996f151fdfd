"""A simulated calibration recording: the rig's ChArUco board rendered through the simulated
cameras, one image folder per camera (what `lab calibrate` reads from a real rig's videos).

Views 0-4 are the board lying flat on the arena floor: view 0 centred on the arena origin with
its x axis along the arena's x, views 1-4 shifted towards the arena's corners (give all five as
floor views, view 0 first: the floor plane is then fitted to five boards); the other views are the
board held at random poses in the arena (:func:`recon.calibration.render.random_board_poses`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from lab.rig import Rig
from lab.workflows.simulation import cameras_from_rig

log = logging.getLogger(__name__)

#: Views of a simulated board recording with the board on the floor (the first at the origin).
FLOOR_VIEWS = (0, 1, 2, 3, 4)
#: The floor view whose board centre is the arena origin.
FLOOR_VIEW = FLOOR_VIEWS[0]
_FLOOR_SHIFTS_MM = ((0.0, 0.0), (300.0, 200.0), (-300.0, -200.0), (300.0, -200.0), (-300.0, 200.0))


def floor_pose(width_mm: float, height_mm: float, shift_mm: tuple[float, float] = (0.0, 0.0)
               ) -> tuple[np.ndarray, np.ndarray]:
    """Board-to-world rotation and translation (mm) of a board lying face up on the floor
    (z = 0), its centre at ``shift_mm`` (x, y) from the origin, board x along world x (board y
    along -world y, board z, into the print, along -world z)."""
    rotation = np.diag([1.0, -1.0, -1.0])
    return rotation, -rotation @ np.array([width_mm / 2, height_mm / 2, 0.0]) + np.array([*shift_mm, 0.0])


def render_board_views(rig: Rig, *, views: int = 40, seed: int = 0, blur_sigma_px: float = 0.8,
                       noise_sd: float = 2.0, supersampling: int = 2,
                       progress: Callable[[int, int], None] | None = None) -> dict[str, list[np.ndarray]]:
    """Render ``views`` synchronised views of the rig's board through every simulated camera.

    Returns
    -------
    dict
        Camera name -> its ``views`` images, each (height, width) uint8.
    """
    from recon.calibration.board import CharucoBoard
    from recon.calibration.render import random_board_poses, render_board_view

    if views <= len(FLOOR_VIEWS):
        raise ValueError(f"a board recording needs more than {len(FLOOR_VIEWS)} views; got {views}")
    cameras = cameras_from_rig(rig)
    board = CharucoBoard.from_definition(rig.calibration_board)
    poses = [floor_pose(*board.size_mm, shift) for shift in _FLOOR_SHIFTS_MM]
    poses += [(p.rotation, p.translation_mm)
              for p in random_board_poses(board, cameras, views - len(poses), seed=seed)]
    rng = np.random.default_rng(seed)
    images: dict[str, list[np.ndarray]] = {camera.name: [] for camera in cameras}
    total = views * len(cameras)
    for v, (rotation, translation) in enumerate(poses):
        for c, camera in enumerate(cameras):
            images[camera.name].append(render_board_view(
                board, camera, rotation, translation, supersampling=supersampling,
                blur_sigma_px=blur_sigma_px, noise_sd=noise_sd, rng=rng))
            if progress is not None:
                progress(v * len(cameras) + c + 1, total)
    log.info("rendered %d views of the board (%s) in %d cameras", views, board.describe(), len(cameras))
    return images


def simulate_board_recording(rig: Rig, out_dir: str | os.PathLike[str], *, views: int = 40, seed: int = 0,
                             blur_sigma_px: float = 0.8, noise_sd: float = 2.0, supersampling: int = 2,
                             progress: Callable[[int, int], None] | None = None) -> dict[str, Path]:
    """Render ``views`` synchronised views of the board into ``out_dir/<camera>/NNNN.png``.

    Returns
    -------
    dict
        Camera name -> its image folder.
    """
    images = render_board_views(rig, views=views, seed=seed, blur_sigma_px=blur_sigma_px,
                                noise_sd=noise_sd, supersampling=supersampling, progress=progress)
    folders = {}
    for name, frames in images.items():
        folder = Path(out_dir) / name
        folder.mkdir(parents=True, exist_ok=True)
        folders[name] = folder
        for v, image in enumerate(frames):
            cv2.imwrite(str(folder / f"{v:04d}.png"), image)
    log.info("wrote the board recording into %s", out_dir)
    return folders
