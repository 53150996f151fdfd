"""Write cameras as the reference ACM's calibration files (calibcam's multicalibration.npy).

The inverse of :func:`recon.formats.acm.read_acm_calibration`: what it reads back (through
the restricted unpickler) are the same cameras, to rounding (about 1e-12 relative).

``multicalibration.npy`` (``np.save`` of a dict, so a pickle) holds
    ``nCameras`` (int); ``A_fit`` (C, 4) ``[fx, cx, fy, cy]`` px; ``k_fit`` (C, 5)
    ``[k1, k2, p1, p2, k3]``; ``RX1_fit`` (C, 3, 3) and ``rX1_fit`` (C, 3) (the same rotations,
    both of which the reference ACM reads); ``tX1_fit`` (C, 3) board squares;
    ``headers`` (per camera ``{"w": width, "h": height}`` px); ``recFileNames`` (C,)
    and, with a reference camera, ``indexRefCam``. ``X_c = R X + t`` maps the calibration
    frame to each camera.
``origin_coord.npy`` holds
    ``origin`` (3,) board squares and ``coord`` (3, 3), the arena axes as columns in
    calibration coordinates: ``x_calib = coord @ x_arena + origin``.

The arena frame is the cameras' world frame. The importer folds ``R' = R coord`` and
``t' = (t + R origin) * square_mm``; this module picks ``coord`` and ``origin`` and stores
``R = R' coord^T`` and ``t = t' / square_mm - R origin``:

* ``reference_camera=None`` (default): ``coord = I``, ``origin = 0``, so the stored
  extrinsics already are in the arena frame (also right for tools that ignore
  origin_coord.npy);
* ``reference_camera=k``: calibcam's own layout, the calibration frame is camera k's
  (``R_k = I``, ``t_k = 0`` exactly), ``coord = R'_k`` and ``origin = t'_k / square_mm``.

The files hold no square size: readers need it (kinelab's ``square_mm``; the reference
ACM's configuration ``scale_factor`` = ``square_mm / 10`` cm). ``recFileNames`` carry the
camera names as ``<name>.ccv`` placeholders unless real names are given; the importer names
cameras ``camN`` from basenames starting ``camN``, so other names need its
``camera_names=`` on reading.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence

import numpy as np

from lab.errors import InputDataError
from recon.camera import CameraSet
from recon.rotations import rvec_from_rotation_matrix

__all__ = ["acm_calibration_dicts", "write_acm_calibration"]

log = logging.getLogger(__name__)


def _reference_index(cameras: CameraSet, reference_camera: int | str | None) -> int | None:
    if reference_camera is None:
        return None
    if isinstance(reference_camera, str):
        return cameras.index(reference_camera)
    index = int(reference_camera)
    if not 0 <= index < len(cameras):
        raise InputDataError(f"reference_camera: expected a camera name or a position in "
                             f"0..{len(cameras) - 1}, got {reference_camera!r}")
    return index


def acm_calibration_dicts(cameras: CameraSet, *, square_mm: float,
                          reference_camera: int | str | None = None,
                          rec_file_names: Sequence[str] | None = None
                          ) -> tuple[dict[str, object], dict[str, np.ndarray]]:
    """The contents of ``multicalibration.npy`` and ``origin_coord.npy`` for these cameras.

    Parameters
    ----------
    cameras
        C cameras in the arena frame, translations mm.
    square_mm
        Side of one calibration-board square, mm: the unit of ``tX1_fit`` and ``origin``
        (65 for the ACM paper's board; 1 stores mm).
    reference_camera
        None for an identity arena fold, else the name or position of the camera whose frame
        becomes the calibration frame (see the module docstring).
    rec_file_names
        (C,) the calibration recordings' file names for ``recFileNames``; by default
        ``<camera name>.ccv``.

    Returns
    -------
    multicalibration : dict
        Keys as in the module docstring; arrays float64.
    origin_coord : dict
        ``origin`` (3,) board squares and ``coord`` (3, 3).

    Raises
    ------
    InputDataError
        If ``square_mm`` is not a positive number, ``reference_camera`` is not a camera, or
        ``rec_file_names`` does not hold one string per camera.
    """
    if not isinstance(cameras, CameraSet):
        raise TypeError(f"cameras: expected a CameraSet, got {type(cameras).__name__}")
    if not isinstance(square_mm, (int, float)) or not math.isfinite(square_mm) \
            or square_mm <= 0:
        raise InputDataError(f"square_mm: expected a positive board square size in mm, got "
                             f"{square_mm!r}")
    files = [f"{name}.ccv" for name in cameras.names] if rec_file_names is None \
        else list(rec_file_names)
    if len(files) != len(cameras) or not all(isinstance(f, str) for f in files):
        raise InputDataError(f"rec_file_names: expected {len(cameras)} file names (one per "
                             f"camera), got {rec_file_names!r}")
    reference = _reference_index(cameras, reference_camera)
    arena_rotations = np.array(cameras.rotation)
    arena_translations = np.array(cameras.translation_mm) / square_mm  # squares
    if reference is None:
        coord, origin = np.eye(3), np.zeros(3)
    else:
        coord, origin = arena_rotations[reference].copy(), arena_translations[reference].copy()
    rotations = arena_rotations @ coord.T
    translations = arena_translations - rotations @ origin
    if reference is not None:  # exactly calibcam's reference camera
        rotations[reference], translations[reference] = np.eye(3), np.zeros(3)
    multicalibration: dict[str, object] = {
        "nCameras": len(cameras),
        "recFileNames": files,
        "headers": [{"w": int(c.image_size[0]), "h": int(c.image_size[1])} for c in cameras],
        "A_fit": np.stack([cameras.focal_px[:, 0], cameras.principal_point_px[:, 0],
                           cameras.focal_px[:, 1], cameras.principal_point_px[:, 1]], axis=1),
        "k_fit": np.array(cameras.distortion),
        "rX1_fit": np.stack([rvec_from_rotation_matrix(r) for r in rotations]),
        "RX1_fit": rotations,
        "tX1_fit": translations,
    }
    if reference is not None:
        multicalibration["indexRefCam"] = reference
    return multicalibration, {"origin": origin, "coord": coord}


def _save(path: str | os.PathLike[str], content: dict[str, object]) -> None:
    with open(path, "wb") as fh:  # a file object: np.save would append .npy to a bare name
        np.save(fh, np.array(content, dtype=object), allow_pickle=True)


def write_acm_calibration(multicalibration_path: str | os.PathLike[str],
                          origin_coord_path: str | os.PathLike[str], cameras: CameraSet, *,
                          square_mm: float, reference_camera: int | str | None = None,
                          rec_file_names: Sequence[str] | None = None) -> None:
    """Write cameras as ``multicalibration.npy`` and ``origin_coord.npy`` (overwriting them).

    Parameters
    ----------
    multicalibration_path, origin_coord_path
        The two files, written under exactly these names.
    cameras, square_mm, reference_camera, rec_file_names
        As :func:`acm_calibration_dicts`.

    Raises
    ------
    InputDataError
        As :func:`acm_calibration_dicts`.
    OSError
        If a file cannot be written.
    """
    multicalibration, origin_coord = acm_calibration_dicts(
        cameras, square_mm=square_mm, reference_camera=reference_camera,
        rec_file_names=rec_file_names)
    _save(multicalibration_path, multicalibration)
    _save(origin_coord_path, origin_coord)
    log.debug("wrote %d cameras to %s and %s (ACM, %g mm per board square)", len(cameras),
              multicalibration_path, origin_coord_path, square_mm)
