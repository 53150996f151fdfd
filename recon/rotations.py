"""Rotation vectors (Rodrigues) and rotation matrices, in torch and numpy: the one implementation.

Rotation vectors are axis times angle, shape ``(..., xyz)``, rad; matrices ``(..., 3, 3)``.
The torch map is differentiable everywhere, including at the zero rotation (series there).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import torch

ArrayLike = npt.ArrayLike

#: Below this theta**2 (rad**2) Rodrigues' formula uses its Taylor series (exact in float64).
_SMALL_ANGLE_SQUARED = 1e-8

#: How a rotation vector's components change when mirrored through the y-z plane (x -> -x):
#: rotations are axial vectors, so x stays and y, z change sign.
MIRROR_ROTATION_VECTOR = np.array([1.0, -1.0, -1.0])
MIRROR_ROTATION_VECTOR.setflags(write=False)




def rotation_matrix_along(rvec: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Rodrigues' formula with the vector components on any axis, for batched kinematics.

    Parameters
    ----------
    rvec
        Rotation vectors (axis times angle), rad, with their x, y, z components on axis
        ``dim``, e.g. ``(..., xyz)`` for ``dim=-1`` or ``(bone, xyz, pose)`` for ``dim=1``.
    dim
        The component axis.

    Returns
    -------
    torch.Tensor
        Rotation matrices with their row and column axes in place of ``dim`` (``(..., 3, 3)``
        for ``dim=-1``, ``(bone, 3, 3, pose)`` for ``dim=1``); same dtype and device.

    Notes
    -----
    ``R = cos(t) I + (sin(t)/t) [r]x + ((1 - cos t)/t**2) r r^T`` with ``t = |r|``. When
    autograd records a graph through ``rvec``, the diagonal is ``1 - t**2 (1 - cos t)/t**2``
    and below ``t**2 = 1e-8`` the two ratios use their series ``1 - t**2/6`` and
    ``1/2 - t**2/24`` (the next terms are below half an ulp there), so the map and its
    gradient are finite and exact at ``r = 0``. Without a graph the closed form is used with
    ``t**2`` floored at 1e-300, which is exactly the identity at 0 and elsewhere agrees with
    the series to about 1e-16 (the ratios only multiply terms of size ``t**2``).
    """
    dim = dim % rvec.dim()
    theta_squared = (rvec * rvec).sum(dim)
    if torch.is_grad_enabled() and rvec.requires_grad:
        small = theta_squared < _SMALL_ANGLE_SQUARED
        safe_theta_squared = torch.where(small, 1.0, theta_squared)
        theta = torch.sqrt(safe_theta_squared)
        sin_ratio = torch.where(small, torch.mul(theta_squared, -1.0 / 6.0).add_(1.0),
                                torch.sin(theta) / theta)
        cos_ratio = torch.where(small, torch.mul(theta_squared, -1.0 / 24.0).add_(0.5),
                                (1.0 - torch.cos(theta)) / safe_theta_squared)
        diagonal = torch.mul(cos_ratio, theta_squared).neg_().add_(1.0)
    else:
        safe_theta_squared = theta_squared.clamp_min(1e-300)
        theta = safe_theta_squared.sqrt()
        diagonal = theta.cos()
        sin_ratio = theta.sin().div_(theta)
        cos_ratio = (1.0 - diagonal).div_(safe_theta_squared)
    axis_part = sin_ratio.unsqueeze(dim) * rvec
    ax, ay, az = axis_part.unbind(dim)
    nx, ny, nz = (-axis_part).unbind(dim)
    matrices = torch.stack([diagonal, nz, ay, az, diagonal, nx, ny, ax, diagonal], dim)
    return torch.addcmul(matrices.unflatten(dim, (3, 3)),
                         (cos_ratio.unsqueeze(dim) * rvec).unsqueeze(dim + 1), rvec.unsqueeze(dim))


def rotation_matrix_from_rvec_torch(rvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, differentiable everywhere (Taylor series near the identity).

    Takes rotation vectors (axis times angle) of shape ``(..., xyz)``, rad, and returns
    rotation matrices of shape ``(..., 3, 3)`` with the same dtype and device
    (:func:`rotation_matrix_along` with ``dim=-1``).
    """
    return rotation_matrix_along(rvec, -1)


def rotation_matrix_from_rvec(rvec: ArrayLike) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from rotation vectors ``(..., xyz)`` rad (numpy)."""
    tensor = torch.tensor(np.asarray(rvec, dtype=np.float64))
    return rotation_matrix_from_rvec_torch(tensor).numpy()


def rvec_from_rotation_matrix(rotation: ArrayLike) -> np.ndarray:
    """Rotation vectors from rotation matrices (as ``cv2.Rodrigues``), accurate at every angle.

    The angle is ``atan2(sin, cos)``; the axis comes from the antisymmetric part of R, or,
    beyond 90 degrees, from the largest column of the symmetric part (so angles near pi
    keep full precision, where ``cv2.Rodrigues`` loses about 1e-7 rad). Takes proper
    rotation matrices ``(..., 3, 3)``; returns ``(..., xyz)`` rad with norm in ``[0, pi]``.
    """
    r = np.asarray(rotation, dtype=np.float64)
    twice_sine_axis = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                                r[..., 1, 0] - r[..., 0, 1]], -1)
    sine = np.linalg.norm(twice_sine_axis, axis=-1) / 2
    cosine = (np.trace(r, axis1=-2, axis2=-1) - 1) / 2
    angle = np.arctan2(sine, cosine)
    # Up to 90 degrees: rvec = (2 sin(angle) axis) * angle / (2 sin(angle)); angle/sin -> 1 at 0.
    ratio = np.where(sine > 1e-300, angle / np.where(sine > 1e-300, sine, 1.0), 1.0)
    rvec = twice_sine_axis * (ratio / 2)[..., None]
    # Beyond: (R + R^T) / 2 - cos I = (1 - cos) axis axis^T; its largest column gives the axis.
    obtuse = cosine < 0
    if np.any(obtuse):
        symmetric = (r[obtuse] + np.swapaxes(r[obtuse], -1, -2)) / 2 \
            - cosine[obtuse][:, None, None] * np.eye(3)
        column = np.argmax(np.diagonal(symmetric, axis1=-2, axis2=-1), axis=-1)
        axis = np.take_along_axis(symmetric, column[:, None, None], axis=-1)[..., 0]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        sign = np.where(np.sum(axis * twice_sine_axis[obtuse], axis=-1) < 0, -1.0, 1.0)
        rvec[obtuse] = axis * (sign * angle[obtuse])[:, None]
    return rvec
