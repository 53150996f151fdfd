"""Projection through the camera model, its Jacobian, and undistortion.

Model (exactly OpenCV's ``k1, k2, p1, p2, k3``), on normalised coordinates::

    x = X_c / Z_c,  y = Y_c / Z_c,  r2 = x**2 + y**2
    radial = 1 + k1 r2 + k2 r2**2 + k3 r2**3
    x_d = x radial + 2 p1 x y + p2 (r2 + 2 x**2)
    y_d = y radial + p1 (r2 + 2 y**2) + 2 p2 x y
    u = fx x_d + cx,  v = fy y_d + cy

with ``X_c = R X + t`` (mm) the point in the camera frame and ``u, v`` in px, origin at the
centre of the top-left pixel (the frames of :mod:`recon.camera`). The distortion polynomial
and the projection are written once, in torch (:func:`distort_normalised_torch`,
:func:`project_torch`); the numpy functions wrap them. Array shapes in docstrings use the
axis names of :mod:`lab.axes`; ``...`` stands for any leading (batch) axes.
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import numpy as np
import torch

from lab.errors import InputDataError
from recon.camera import ArrayLike, Camera, CameraLike, CameraSet, CameraTensors
from recon.tensor_layout import transpose_into

logger = logging.getLogger(__name__)

#: Default Newton stopping threshold of :func:`undistort_points` (normalised units; about
#: 1e-9 px at a focal length of 1000 px). Newton converges quadratically, so the remaining
#: error after the last step is far below this.
UNDISTORT_TOLERANCE = 1e-12
#: Default iteration cap of :func:`undistort_points`; realistic lenses need fewer than 10.
UNDISTORT_MAX_ITERATIONS = 50


# --------------------------------------------------------------------------- projection


class TorchProjection(NamedTuple):
    """Result of :func:`project_torch`."""

    uv_px: torch.Tensor  #: image points, (..., camera, xy) px; NaN where depth <= 0
    depth_mm: torch.Tensor  #: camera-frame Z_c, (..., camera) mm; <= 0 means behind the camera


def distort_normalised_torch(xy: torch.Tensor, distortion: torch.Tensor) -> torch.Tensor:
    """Apply OpenCV's five-coefficient distortion to normalised image coordinates.

    Parameters
    ----------
    xy
        Ideal normalised coordinates ``(X_c/Z_c, Y_c/Z_c)``, shape ``(..., xy)``.
    distortion
        ``(k1, k2, p1, p2, k3)``, shape ``(..., coefficient)`` broadcastable against ``xy``'s
        leading axes (e.g. ``(camera, 5)`` for ``xy`` of shape ``(..., camera, 2)``).

    Returns
    -------
    torch.Tensor
        Distorted normalised coordinates, shape ``(..., xy)``.
    """
    return _distort(xy, _distortion_terms(distortion, -1), -1)


def _distortion_terms(distortion: torch.Tensor, dim: int) -> tuple[torch.Tensor, ...]:
    """``k1, k2, k3, (2 p1, 2 p2), (p2, p1)`` of ``(k1, k2, p1, p2, k3)`` on (kept) axis ``dim``."""
    return (distortion.narrow(dim, 0, 1), distortion.narrow(dim, 1, 1), distortion.narrow(dim, 4, 1),
            2 * distortion.narrow(dim, 2, 2), distortion.narrow(dim, 2, 2).flip(dim))


def _distort(xy: torch.Tensor, terms: tuple[torch.Tensor, ...], dim: int,
             radius_mask: torch.Tensor | None = None) -> torch.Tensor:
    """The distortion polynomial on ``xy`` with x, y on axis ``dim`` (a new array); ``terms``
    from :func:`_distortion_terms`; ``radius_mask`` (0 or NaN, shaped like ``r2``) adds NaNs."""
    k1, k2, k3, tangential_doubled, tangential_swapped = terms
    squares = xy * xy
    r2 = squares.narrow(dim, 0, 1) + squares.narrow(dim, 1, 1)
    if radius_mask is not None:
        r2 = r2.add_(radius_mask)
    radial = torch.addcmul(k1, r2, torch.addcmul(k2, r2, k3))
    radial = torch.addcmul(r2.new_ones(()), r2, radial)  # 1 + r2 (k1 + r2 (k2 + r2 k3))
    # x_d = x radial + 2 p1 x y + p2 (r2 + 2 x^2),  y_d = y radial + 2 p2 x y + p1 (r2 + 2 y^2)
    distorted = torch.add(r2, squares, alpha=2.0).mul_(tangential_swapped)
    distorted = distorted.addcmul_(xy.narrow(dim, 0, 1) * xy.narrow(dim, 1, 1), tangential_doubled)
    return distorted.addcmul_(xy, radial)


def _distortion_jacobian(xy: torch.Tensor, distortion: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Entries of d(x_d, y_d)/d(x, y), which is symmetric: (dxd/dx, dxd/dy = dyd/dx, dyd/dy)."""
    x, y = xy[..., 0], xy[..., 1]
    k1, k2, p1, p2, k3 = distortion.unbind(-1)
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    radial_slope = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
    dxd_dx = radial + 2 * x * x * radial_slope + 2 * p1 * y + 6 * p2 * x
    mixed = 2 * x * y * radial_slope + 2 * p1 * x + 2 * p2 * y
    dyd_dy = radial + 2 * y * y * radial_slope + 6 * p1 * y + 2 * p2 * x
    return dxd_dx, mixed, dyd_dy


def _tensors_for(cameras: CameraLike | CameraTensors, like: torch.Tensor) -> CameraTensors:
    if isinstance(cameras, Camera):
        cameras = CameraSet.create([cameras])
    if isinstance(cameras, CameraSet):
        return cameras.to_torch(like.dtype, like.device)
    if isinstance(cameras, CameraTensors):
        return cameras.to(like.dtype, like.device)
    raise TypeError(f"expected Camera, CameraSet or CameraTensors; got {type(cameras)}")


#: Points per chunk of :func:`project_torch`: the work arrays of one chunk stay in the CPU cache.
_PROJECTION_CHUNK = 16384


def _point_last(parameters: CameraTensors) -> tuple[torch.Tensor, ...]:
    """Camera parameters for :func:`_pinhole_last`: rotation rows ``(C * 3, 3)``, translation
    ``(C * 3, 1)``, focal length and principal point ``(C, 2, 1)``, distortion terms."""
    return (parameters.rotation.reshape(-1, 3), parameters.translation_mm.reshape(-1, 1),
            parameters.focal_px.unsqueeze(-1), parameters.principal_point_px.unsqueeze(-1),
            *_distortion_terms(parameters.distortion.unsqueeze(-1), -2))


def _pinhole_last(points_mm: torch.Tensor, constants: tuple[torch.Tensor, ...], exact: bool
                  ) -> tuple[torch.Tensor, ...]:
    """Project (S, 3) points with the point axis last: uv ``(C, 2, S)`` px (NaN behind a camera)
    and depth ``(C, S)`` mm; with ``exact`` also ``in_front``, the depth made safe to divide by
    and the normalised ``(C, 2, S)``, via ``torch.where`` (zero gradients behind a camera).
    Without (no autograd graph), the same uv come from dividing by the raw depth and, unless
    all depths are positive, adding ``0 * log(sign(depth))`` (0 in front, else NaN) to ``r2``:
    no slow boolean kernels."""
    rotation, translation, focal, principal = constants[:4]
    camera_frame = torch.addmm(translation, rotation, points_mm.t())
    camera_frame = camera_frame.view(len(rotation) // 3, 3, points_mm.shape[0])
    depth = camera_frame[:, 2:]
    if not exact:
        all_in_front = depth.numel() == 0 or bool(depth.min() > 0)
        behind = None if all_in_front else depth.sign().log_().mul_(0.0)
        distorted = _distort(camera_frame[:, :2] / depth, constants[4:], -2, behind)
        return distorted.mul_(focal).add_(principal), depth[:, 0]
    in_front = depth > 0
    safe_depth = torch.where(in_front, depth, 1.0)
    normalised = camera_frame[:, :2] / safe_depth
    uv = _distort(normalised, constants[4:], -2).mul_(focal).add_(principal)
    return (torch.where(in_front, uv, float("nan")), depth[:, 0], in_front[:, 0],
            safe_depth[:, 0], normalised)


def _pinhole(points_mm: torch.Tensor, parameters: CameraTensors
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(uv px NaN behind, depth mm, in front, depth made safe to divide by, normalised xy),
    shaped ``(..., camera, xy)`` and ``(..., camera)``, differentiable (one chunk)."""
    outputs = _pinhole_last(points_mm.reshape(-1, 3), _point_last(parameters), exact=True)
    return tuple(transpose_into(x, x.new_empty(points_mm.shape[:-1] + x.shape[:-1]))
                 for x in outputs)


def project_torch(points_mm: torch.Tensor,
                  cameras: CameraLike | CameraTensors) -> TorchProjection:
    """Project world points into all cameras at once; differentiable, batched.

    Parameters
    ----------
    points_mm
        World points, shape ``(..., xyz)``, mm, floating point (float64 recommended).
    cameras
        A :class:`CameraSet`, a :class:`CameraTensors` (whose tensors may require grad), or a
        single :class:`Camera` (then the camera axis is dropped from the outputs).

    Returns
    -------
    TorchProjection
        ``uv_px`` of shape ``(..., camera, xy)`` px and ``depth_mm`` (camera-frame Z) of shape
        ``(..., camera)`` mm. Points with depth <= 0 (behind a camera) project to NaN; their
        gradients are zero (not NaN) if the NaNs are masked out with ``torch.where`` or
        boolean indexing before reducing.

    Notes
    -----
    Points go in chunks of ``_PROJECTION_CHUNK`` with the point axis last (one matrix product
    to the camera frames, elementwise work on contiguous arrays), transposed into the outputs.
    """
    if not points_mm.is_floating_point():
        raise TypeError(f"points_mm must be a floating-point tensor; got {points_mm.dtype}")
    parameters = _tensors_for(cameras, points_mm)
    constants = _point_last(parameters)
    exact = torch.is_grad_enabled() and (points_mm.requires_grad or parameters.requires_grad)
    flat, count = points_mm.reshape(-1, 3), parameters.rotation.shape[0]
    uv = depth = None
    for start in range(0, max(flat.shape[0], 1), _PROJECTION_CHUNK):
        stop = start + _PROJECTION_CHUNK
        chunk_uv, chunk_depth = _pinhole_last(flat[start:stop], constants, exact)[:2]
        if uv is None:
            uv = chunk_uv.new_empty(points_mm.shape[:-1] + (count, 2))
            depth = chunk_depth.new_empty(points_mm.shape[:-1] + (count,))
        transpose_into(chunk_uv, uv.view(-1, count, 2)[start:stop])
        transpose_into(chunk_depth, depth.view(-1, count)[start:stop])
    if isinstance(cameras, Camera):
        return TorchProjection(uv[..., 0, :], depth[..., 0])
    return TorchProjection(uv, depth)


def project_with_jacobian_torch(points_mm: torch.Tensor, cameras: CameraSet | CameraTensors
                                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project world points into all cameras, with the analytic Jacobian d uv / d X.

    Parameters
    ----------
    points_mm
        World points, shape ``(..., xyz)``, mm.
    cameras
        The cameras (fixed: no derivatives with respect to them).

    Returns
    -------
    uv_px : torch.Tensor
        ``(..., camera, xy)`` px, NaN behind a camera (as :func:`project_torch`).
    jacobian : torch.Tensor
        ``(..., camera, xy, xyz)`` px per mm, 0 behind a camera.
    depth_mm : torch.Tensor
        ``(..., camera)`` camera-frame Z, mm.
    """
    parameters = _tensors_for(cameras, points_mm)
    uv, depth, in_front, safe_depth, normalised = _pinhole(points_mm, parameters)
    # d x_n / d X_c = [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]]
    inv = 1.0 / safe_depth
    zero = torch.zeros_like(inv)
    dn_dc = torch.stack([torch.stack([inv, zero, -normalised[..., 0] * inv], -1),
                         torch.stack([zero, inv, -normalised[..., 1] * inv], -1)], -2)
    a, b, d = _distortion_jacobian(normalised, parameters.distortion)
    dd_dn = torch.stack([torch.stack([a, b], -1), torch.stack([b, d], -1)], -2)
    jac = parameters.focal_px[..., :, None] * (dd_dn @ dn_dc) @ parameters.rotation
    jac = torch.where(in_front[..., None, None], jac, torch.zeros_like(jac))
    return uv, jac, depth


def _float_array(values: ArrayLike, field_name: str, trailing_axes: dict[str, int]) -> np.ndarray:
    """``values`` as float64 whose last axes have the given lengths, else InputDataError."""
    shape = tuple(trailing_axes.values())
    axes_doc = f"(..., {', '.join(trailing_axes)}) = (..., {', '.join(map(str, shape))})"
    try:
        array = np.array(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InputDataError(f"{field_name} must be a numeric array of shape {axes_doc}") from error
    if array.ndim < len(shape) or array.shape[array.ndim - len(shape):] != shape:
        raise InputDataError(f"{field_name} must have shape {axes_doc}; got {array.shape}")
    return array


def _image_axes(cameras: CameraLike) -> dict[str, int]:
    return {"xy": 2} if isinstance(cameras, Camera) else {"camera": len(cameras), "xy": 2}


def project(points_mm: ArrayLike, cameras: CameraLike, *,
            return_depth: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Project world points into cameras (numpy wrapper of :func:`project_torch`).

    Parameters
    ----------
    points_mm
        Shape ``(..., xyz)``, mm; NaN points project to NaN.
    cameras
        A :class:`CameraSet`, or one :class:`Camera` (no camera axis in the outputs).
    return_depth
        Also return the camera-frame depth.

    Returns
    -------
    uv_px : numpy.ndarray
        Shape ``(..., camera, xy)``, px; NaN for points behind a camera (depth <= 0).
    depth_mm : numpy.ndarray
        Only with ``return_depth``: camera-frame Z_c, shape ``(..., camera)``, mm.

    Raises
    ------
    InputDataError
        If ``points_mm`` is not numeric with a last axis of length 3.
    """
    points = _float_array(points_mm, "points_mm", {"xyz": 3})
    with torch.no_grad():
        result = project_torch(torch.from_numpy(points), cameras)
    uv = result.uv_px.numpy()
    return (uv, result.depth_mm.numpy()) if return_depth else uv


# --------------------------------------------------------------------------- undistortion


def radial_fold_radius_squared(distortion: ArrayLike) -> float:
    """Squared normalised radius where the radial distortion first folds back.

    Beyond it, ``r_d = r (1 + k1 r2 + k2 r2**2 + k3 r2**3)`` decreases with ``r``: points
    there are outside the lens model's valid field of view, yet can project back into the
    image (as in OpenCV). It is the smallest positive root ``r2`` of
    ``1 + 3 k1 r2 + 5 k2 r2**2 + 7 k3 r2**3``.

    Returns ``r2`` (dimensionless) for ``distortion`` = ``(k1, k2, p1, p2, k3)``, or ``inf``
    if the radial distortion never folds.
    """
    k1, k2, _, _, k3 = np.asarray(distortion, dtype=np.float64)
    roots = np.roots([7 * k3, 5 * k2, 3 * k1, 1.0])  # np.roots drops leading zeros
    positive = [root.real for root in roots if abs(root.imag) < 1e-12 * max(1.0, abs(root))
                and root.real > 0]
    return min(positive, default=float("inf"))


def _undistort_normalised_torch(distorted: torch.Tensor, distortion: torch.Tensor,
                                fold_radius_squared: torch.Tensor, max_iterations: int,
                                tolerance: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Invert the distortion by Newton's method with the analytic 2x2 Jacobian.

    Returns the ideal normalised coordinates (NaN where not solved) and a bool mask of
    finite inputs that failed: no convergence within ``max_iterations``, or a solution
    outside the invertible region (Jacobian not positive definite, or radius beyond
    ``fold_radius_squared``), where the pixel has no physical preimage.
    """
    finite = torch.isfinite(distorted).all(-1)
    target = torch.where(finite[..., None], distorted, torch.zeros_like(distorted))
    solution = target.clone()
    converged = ~finite
    for _ in range(max_iterations):
        if bool(converged.all()):
            break
        residual = distort_normalised_torch(solution, distortion) - target
        dxd_dx, mixed, dyd_dy = _distortion_jacobian(solution, distortion)
        determinant = dxd_dx * dyd_dy - mixed * mixed
        step = torch.stack([dyd_dy * residual[..., 0] - mixed * residual[..., 1],
                            dxd_dx * residual[..., 1] - mixed * residual[..., 0]], -1) \
            / determinant[..., None]
        solution = torch.where(converged[..., None], solution, solution - step)
        converged = converged | (step.abs().amax(-1) <= tolerance)
    dxd_dx, mixed, dyd_dy = _distortion_jacobian(solution, distortion)
    jacobian_positive_definite = (dxd_dx > 0) & (dxd_dx * dyd_dy - mixed * mixed > 0)
    inside_fold = (solution * solution).sum(-1) < fold_radius_squared
    solved = finite & converged & jacobian_positive_definite & inside_fold \
        & torch.isfinite(solution).all(-1)
    solution = torch.where(solved[..., None], solution, torch.full_like(solution, float("nan")))
    return solution, finite & ~solved


def undistort_points(uv_px: ArrayLike, cameras: CameraLike, *,
                     max_iterations: int = UNDISTORT_MAX_ITERATIONS,
                     tolerance: float = UNDISTORT_TOLERANCE) -> np.ndarray:
    """Exact inverse of the distortion: observed pixels to ideal normalised coordinates.

    Solves ``distort(x, y) = ((u - cx)/fx, (v - cy)/fy)`` per point by Newton's method with
    the analytic Jacobian, starting from the distorted point, until the Newton step is below
    ``tolerance``. Points that do not converge, or converge where the distortion folds back
    (no physical preimage), come out NaN and are reported in one logged warning per camera.

    Parameters
    ----------
    uv_px
        Observed (distorted) image points, px: shape ``(..., camera, xy)`` for a
        :class:`CameraSet`, ``(..., xy)`` for one :class:`Camera`. NaN means missing and
        gives NaN without a warning.
    cameras
        The camera set or single camera the points were observed in.
    max_iterations
        Newton iteration cap.
    tolerance
        Stop once a point's Newton step is at most this (normalised units).

    Returns
    -------
    numpy.ndarray
        Ideal normalised coordinates ``(X_c/Z_c, Y_c/Z_c)``, same shape as ``uv_px``.

    Raises
    ------
    InputDataError
        If ``uv_px`` has the wrong trailing shape.
    """
    uv = _float_array(uv_px, "uv_px", _image_axes(cameras))
    single = isinstance(cameras, Camera)
    camera_set = CameraSet.create([cameras]) if isinstance(cameras, Camera) else cameras
    uv_tensor = torch.from_numpy(uv[..., None, :] if single else uv)
    parameters = camera_set.to_torch()
    with torch.no_grad():
        distorted = (uv_tensor - parameters.principal_point_px) / parameters.focal_px
        fold = torch.tensor([radial_fold_radius_squared(camera.distortion)
                             for camera in camera_set], dtype=torch.float64)
        solution, failed = _undistort_normalised_torch(distorted, parameters.distortion, fold,
                                                       max_iterations, tolerance)
    failures = failed.reshape(-1, len(camera_set)).sum(0)
    for camera, count in zip(camera_set, failures.tolist(), strict=True):
        if count:
            logger.warning(
                "undistortion failed for %d of %d points of camera %r (no convergence within "
                "%d Newton iterations to %.1e, or outside the region where the distortion is "
                "invertible); they are NaN", count, failed.numel() // len(camera_set),
                camera.name, max_iterations, tolerance)
    result = solution.numpy()
    return result[..., 0, :] if single else result


def undistort_points_px(uv_px: ArrayLike, cameras: CameraLike, *,
                        max_iterations: int = UNDISTORT_MAX_ITERATIONS,
                        tolerance: float = UNDISTORT_TOLERANCE) -> np.ndarray:
    """Observed pixels to pixels of the ideal (distortion-free) pinhole with the same K.

    :func:`undistort_points` followed by ``u = fx x + cx, v = fy y + cy`` (as
    ``cv2.undistortPoints`` with ``P = K``); same shape as ``uv_px``, px, NaN where that is.
    """
    normalised = undistort_points(uv_px, cameras, max_iterations=max_iterations,
                                  tolerance=tolerance)
    return normalised * cameras.focal_px + cameras.principal_point_px
