"""Joint bundle adjustment of a camera rig and the board poses, with an analytic sparse Jacobian.

Model and frames
----------------
* Board frame: the board's corner coordinates ``B`` (mm, z = 0), fixed; the known square size
  fixes the scale of the whole solution.
* World frame: during the adjustment, the REFERENCE camera's frame (its pose is fixed at the
  identity: the gauge). The arena frame is applied afterwards (:mod:`recon.calibration.extrinsics`).
* View ``v`` (one synchronised instant) has one board pose, board to world:
  ``X = R(w_v) B + t_v``; camera ``c`` sees ``X_c = R(w_c) X + t_c`` and projects it with
  OpenCV's pinhole + ``(k1, k2, p1, p2, k3)`` model (:mod:`recon.camera`), image origin at the
  centre of the top-left pixel.

Unknowns: per camera the free intrinsics (``fx, fy, cx, cy, k1, k2`` and optionally ``p1, p2``
and ``k3``); per non-reference camera its rotation vector ``w_c`` and optical centre ``C_c``
(``X_c = R(w_c) (X - C_c)``, so ``t_c = -R(w_c) C_c``); per view its rotation vector ``w_v`` and
the world position ``m_v`` of the board's centroid ``B0`` (``X = R(w_v) (B - B0) + m_v``).
Rotating cameras about their centres and boards about their centroids decouples rotations
from translations, which makes the linear solves much cheaper. Residuals: projected minus
observed pixel position, two per observed corner. Each residual row depends on at most
9 + 6 + 6 unknowns, so the Jacobian is assembled analytically straight into CSR form and
``scipy.optimize.least_squares(method="trf", x_scale="jac")`` solves with LSMR, in variables
whitened block by block (block-Jacobi preconditioning, :class:`_WhitenedProblem`).

Rotation-vector derivative used: ``d(R(w) p)/dw = -[R(w) p]_x J_l(w)`` with the left Jacobian
``J_l(w) = I + (1 - cos a)/a^2 [w]_x + (a - sin a)/a^3 [w]_x^2``, ``a = |w|``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import scipy.optimize
import scipy.sparse

from lab.errors import InputDataError, NumericalError
from recon.camera import Camera, CameraSet
from recon.rotations import rotation_matrix_from_rvec
from recon.threads import single_threaded

logger = logging.getLogger(__name__)

#: Intrinsic parameters always optimised, in parameter-vector order.
BASE_INTRINSICS: tuple[str, ...] = ("fx", "fy", "cx", "cy", "k1", "k2")
#: Position of each distortion coefficient in ``Camera.distortion``.
_DISTORTION_INDEX = {"k1": 0, "k2": 1, "p1": 2, "p2": 3, "k3": 4}
#: Fewest inlier corners a view needs to keep its board pose (6 unknowns).
MIN_CORNERS_PER_VIEW = 4
#: Below this ``|w|**2`` the left Jacobian uses its Taylor series.
_SMALL_ANGLE_SQUARED = 1e-8


def intrinsic_names(free_tangential: bool = False, free_k3: bool = False) -> tuple[str, ...]:
    """Names of the optimised intrinsics, in parameter order (``fx ... k2 [p1 p2] [k3]``)."""
    return BASE_INTRINSICS + (("p1", "p2") if free_tangential else ()) \
        + (("k3",) if free_k3 else ())


def _skew(vectors: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``[v]_x``, shape ``(..., 3, 3)`` for ``vectors`` ``(..., 3)``."""
    x, y, z = np.moveaxis(vectors, -1, 0)
    zero = np.zeros_like(x)
    return np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                     np.stack([-y, x, zero], -1)], -2)


def left_jacobian(rvecs: np.ndarray) -> np.ndarray:
    """Left Jacobian ``J_l(w)`` of SO(3) for rotation vectors ``(n, 3)`` rad -> ``(n, 3, 3)``.

    It maps a change of the rotation vector to the rotation it applies on the left:
    ``R(w + d) = Exp(J_l(w) d) R(w)`` to first order.
    """
    theta_squared = np.sum(rvecs * rvecs, axis=-1)
    small = theta_squared < _SMALL_ANGLE_SQUARED
    safe = np.where(small, 1.0, theta_squared)
    theta = np.sqrt(safe)
    first = np.where(small, 0.5 - theta_squared / 24.0, (1.0 - np.cos(theta)) / safe)
    second = np.where(small, 1.0 / 6.0 - theta_squared / 120.0,
                      (theta - np.sin(theta)) / (safe * theta))
    skew = _skew(rvecs)
    return np.eye(3) + first[:, None, None] * skew + second[:, None, None] * (skew @ skew)


@dataclass(frozen=True, eq=False)
class BundleOptions:
    """Settings of :func:`bundle_adjust`.

    Attributes
    ----------
    free_tangential, free_k3
        Also optimise ``p1, p2`` / ``k3`` (otherwise they stay at their initial values).
    loss, f_scale_px
        Robust loss of ``scipy.optimize.least_squares`` and its scale, px.
    outlier_rounds
        Re-solves after rejecting outliers (0: no rejection).
    outlier_sigmas
        A corner is an outlier if its reprojection error exceeds this many robust sigmas
        (``1.4826 * median |residual component|`` of the inliers) ...
    min_outlier_px
        ... and at least this many px (so a near-perfect fit does not reject noise).
    max_nfev
        Evaluation cap per solve; hitting it is a failure (NumericalError).
    ftol, xtol, gtol
        ``least_squares`` tolerances.
    lsmr_tol
        ``atol`` and ``btol`` of LSMR, the inner solver of each trust-region step; looser
        gives inexact steps and many more iterations.
    """

    free_tangential: bool = False
    free_k3: bool = False
    loss: str = "soft_l1"
    f_scale_px: float = 1.0
    outlier_rounds: int = 3
    outlier_sigmas: float = 5.0
    min_outlier_px: float = 1.0
    max_nfev: int = 200
    ftol: float = 1e-10
    xtol: float = 1e-10
    gtol: float = 1e-10
    lsmr_tol: float = 1e-10

    def __post_init__(self) -> None:
        if self.loss not in ("linear", "soft_l1", "huber", "cauchy", "arctan"):
            raise InputDataError(f"bundle option 'loss' must be one of linear, soft_l1, huber, "
                                 f"cauchy, arctan; got {self.loss!r}")
        for name in ("f_scale_px", "outlier_sigmas", "min_outlier_px", "ftol", "xtol", "gtol",
                     "lsmr_tol"):
            if not float(getattr(self, name)) > 0:
                raise InputDataError(f"bundle option {name!r} must be positive; "
                                     f"got {getattr(self, name)!r}")
        if int(self.max_nfev) < 1 or int(self.outlier_rounds) < 0:
            raise InputDataError(f"bundle options 'max_nfev' must be >= 1 and 'outlier_rounds' "
                                 f">= 0; got {self.max_nfev!r}, {self.outlier_rounds!r}")


class BundleProblem:
    """Residuals and analytic sparse Jacobian of one bundle-adjustment problem.

    Parameters
    ----------
    cameras
        Initial cameras (intrinsics, distortion, world-to-camera pose in the reference frame).
    reference
        Index of the gauge camera (its pose must be the identity and stays fixed).
    board_points_mm
        Board corners in the board frame, ``(corner, xyz)``, mm.
    view_rvecs, view_tvecs_mm
        Initial board-to-world poses of the views, ``(view, xyz)`` rad / mm; only the views in
        ``observation_view`` get unknowns.
    observation_camera, observation_view, observation_corner
        Per observed corner its camera, view and corner index, ``(observation,)`` int.
    observation_uv_px
        Observed corner positions, ``(observation, xy)``, px.
    free_tangential, free_k3
        Optimise ``p1, p2`` / ``k3`` too.
    """

    def __init__(self, cameras: CameraSet, reference: int, board_points_mm: np.ndarray,
                 view_rvecs: np.ndarray, view_tvecs_mm: np.ndarray,
                 observation_camera: np.ndarray, observation_view: np.ndarray,
                 observation_corner: np.ndarray, observation_uv_px: np.ndarray, *,
                 free_tangential: bool = False, free_k3: bool = False) -> None:
        self.cameras = cameras
        self.reference = int(reference)
        self.names = intrinsic_names(free_tangential, free_k3)
        # Views rotate about the board's centroid: X = R (B - B0) + c, c = t + R B0 (the
        # centroid in the world), which decouples a view's rotation from its translation.
        board = np.asarray(board_points_mm, dtype=np.float64)
        self.board_centroid_mm = board.mean(axis=0)
        self.board_points_mm = board - self.board_centroid_mm
        self.camera = np.asarray(observation_camera, dtype=np.intp)
        self.corner = np.asarray(observation_corner, dtype=np.intp)
        self.uv_px = np.asarray(observation_uv_px, dtype=np.float64)
        view = np.asarray(observation_view, dtype=np.intp)
        self.views, self.view_slot = np.unique(view, return_inverse=True)
        self.camera_count = len(cameras)
        non_reference = [c for c in range(self.camera_count) if c != self.reference]
        self.camera_slot = np.full(self.camera_count, -1, dtype=np.intp)
        self.camera_slot[non_reference] = np.arange(len(non_reference))
        if not np.allclose(cameras.rotation[self.reference], np.eye(3), atol=1e-12) or \
                not np.allclose(cameras.translation_mm[self.reference], 0.0, atol=1e-9):
            raise ValueError("the reference camera's pose must be the identity")
        # Fixed (not optimised) distortion coefficients stay at the cameras' values.
        self.base_distortion = np.array(cameras.distortion)
        ni = len(self.names)
        self.intrinsic_count = ni
        self.extrinsic_offset = self.camera_count * ni
        self.view_offset = self.extrinsic_offset + 6 * len(non_reference)
        self.size = self.view_offset + 6 * len(self.views)
        self.x0 = self._pack(cameras, np.asarray(view_rvecs)[self.views],
                             np.asarray(view_tvecs_mm)[self.views])
        self._build_sparsity()

    # ------------------------------------------------------------------ packing

    def _pack(self, cameras: CameraSet, view_rvecs: np.ndarray,
              view_tvecs: np.ndarray) -> np.ndarray:
        x = np.empty(self.size)
        intrinsics = x[:self.extrinsic_offset].reshape(self.camera_count, -1)
        for column, name in enumerate(self.names):
            if name in _DISTORTION_INDEX:
                intrinsics[:, column] = cameras.distortion[:, _DISTORTION_INDEX[name]]
            else:
                intrinsics[:, column] = [getattr(camera, name) for camera in cameras]
        extrinsics = x[self.extrinsic_offset:self.view_offset].reshape(-1, 6)
        for c, camera in enumerate(cameras):
            if c != self.reference:
                extrinsics[self.camera_slot[c]] = np.concatenate([camera.rvec, camera.centre_mm])
        centres = view_tvecs + np.einsum("vij,j->vi", rotation_matrix_from_rvec(view_rvecs),
                                         self.board_centroid_mm)
        x[self.view_offset:] = np.concatenate([view_rvecs, centres], axis=1).ravel()
        return x

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                             np.ndarray, np.ndarray]:
        """Split a parameter vector.

        Returns
        -------
        intrinsics : (camera, 4) fx, fy, cx, cy px
        distortion : (camera, 5)
        camera_rvecs, camera_tvecs : (camera, 3) rad, mm (the reference camera's zero)
        view_rvecs, view_tvecs : (view, 3) rad, mm, for the problem's views (``self.views``)
        """
        params = x[:self.extrinsic_offset].reshape(self.camera_count, -1)
        focal_centre = params[:, :4]
        distortion = self.base_distortion.copy()
        for column, name in enumerate(self.names[4:], start=4):
            distortion[:, _DISTORTION_INDEX[name]] = params[:, column]
        camera_pose = np.zeros((self.camera_count, 6))
        mask = self.camera_slot >= 0
        camera_pose[mask] = x[self.extrinsic_offset:self.view_offset].reshape(-1, 6)[
            self.camera_slot[mask]]
        camera_tvecs = -np.einsum("cij,cj->ci", rotation_matrix_from_rvec(camera_pose[:, :3]),
                                  camera_pose[:, 3:])
        view_pose = x[self.view_offset:].reshape(-1, 6)
        view_tvecs = view_pose[:, 3:] - np.einsum(
            "vij,j->vi", rotation_matrix_from_rvec(view_pose[:, :3]), self.board_centroid_mm)
        return (focal_centre, distortion, camera_pose[:, :3], camera_tvecs,
                view_pose[:, :3], view_tvecs)

    def cameras_from(self, x: np.ndarray) -> CameraSet:
        """The cameras a parameter vector describes (reference frame)."""
        focal_centre, distortion, rvecs, tvecs, _, _ = self.unpack(x)
        cameras = []
        for c, camera in enumerate(self.cameras):
            fx, fy, cx, cy = focal_centre[c]
            if not (fx > 0 and fy > 0 and np.all(np.isfinite(distortion[c]))):
                raise NumericalError(
                    f"bundle adjustment produced an invalid camera {camera.name!r} (fx={fx:.4g}, "
                    f"fy={fy:.4g} px, distortion {distortion[c].tolist()}); the initial guess was "
                    f"too far off: record more board views close to camera {camera.name!r}")
            cameras.append(Camera.create(camera.name, fx=fx, fy=fy, cx=cx, cy=cy,
                                         image_size=camera.image_size, rvec=rvecs[c],
                                         translation_mm=tvecs[c], distortion=distortion[c]))
        return CameraSet.create(cameras)

    # ------------------------------------------------------------------ sparsity

    def _build_sparsity(self) -> None:
        """Column indices and CSR row pointers; each row holds [intrinsics, view, camera pose]."""
        ni, count = self.intrinsic_count, len(self.camera)
        moving = self.camera_slot[self.camera] >= 0
        width = ni + 6 + 6 * moving  # per observation (both of its rows)
        row_width = np.repeat(width, 2)
        self.indptr = np.concatenate([[0], np.cumsum(row_width)]).astype(np.int64)
        start = self.indptr[:-1].reshape(count, 2)
        self.pos_intrinsics = start[:, :, None] + np.arange(ni)
        self.pos_view = start[:, :, None] + ni + np.arange(6)
        self.moving = moving
        self.pos_camera = start[moving][:, :, None] + ni + 6 + np.arange(6)
        indices = np.empty(self.indptr[-1], dtype=np.int64)
        indices[self.pos_intrinsics] = (self.camera * ni)[:, None, None] + np.arange(ni)
        indices[self.pos_view] = (self.view_offset + 6 * self.view_slot)[:, None, None] \
            + np.arange(6)
        indices[self.pos_camera] = (self.extrinsic_offset
                                    + 6 * self.camera_slot[self.camera[moving]])[:, None, None] \
            + np.arange(6)
        self.indices = indices

    # ------------------------------------------------------------------ model

    def _forward(self, x: np.ndarray, with_jacobian: bool):
        focal_centre, distortion, cam_r, _, view_r, _ = self.unpack(x)
        view_t = x[self.view_offset:].reshape(-1, 6)[:, 3:]  # board centroids, world
        cam_centre = np.zeros((self.camera_count, 3))
        moving_cameras = self.camera_slot >= 0
        cam_centre[moving_cameras] = x[self.extrinsic_offset:self.view_offset].reshape(-1, 6)[
            self.camera_slot[moving_cameras], 3:]
        cam_rotation = rotation_matrix_from_rvec(cam_r)
        view_rotation = rotation_matrix_from_rvec(view_r)
        c, v = self.camera, self.view_slot
        rotated_board = np.einsum("oij,oj->oi", view_rotation[v], self.board_points_mm[self.corner])
        world = rotated_board + view_t[v]
        point = np.einsum("oij,oj->oi", cam_rotation[c], world - cam_centre[c])
        depth = point[:, 2]
        if np.any(depth <= 0):
            depth = np.where(depth > 0, depth, np.nan)  # behind a camera: non-finite residual
        xn, yn = point[:, 0] / depth, point[:, 1] / depth
        k1, k2, p1, p2, k3 = distortion[c].T
        r2 = xn * xn + yn * yn
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        fx, fy, cx, cy = focal_centre[c].T
        uv = np.stack([fx * xd + cx, fy * yd + cy], axis=1)
        if not with_jacobian:
            return uv, ()
        # d(xd, yd)/d(xn, yn): symmetric [[a, b], [b, d]]
        slope = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        a = radial + 2 * xn * xn * slope + 2 * p1 * yn + 6 * p2 * xn
        b = 2 * xn * yn * slope + 2 * p1 * xn + 2 * p2 * yn
        d = radial + 2 * yn * yn * slope + 6 * p1 * yn + 2 * p2 * xn
        inv = 1.0 / depth
        # d uv / d X_c = diag(f) [[a, b], [b, d]] [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]]
        d_point = np.empty((len(c), 2, 3))
        d_point[:, 0, 0] = fx * a * inv
        d_point[:, 0, 1] = fx * b * inv
        d_point[:, 0, 2] = -fx * (a * xn + b * yn) * inv
        d_point[:, 1, 0] = fy * b * inv
        d_point[:, 1, 1] = fy * d * inv
        d_point[:, 1, 2] = -fy * (b * xn + d * yn) * inv
        d_intrinsics = np.zeros((len(c), 2, self.intrinsic_count))
        d_intrinsics[:, 0, 0] = xd
        d_intrinsics[:, 1, 1] = yd
        d_intrinsics[:, 0, 2] = 1.0
        d_intrinsics[:, 1, 3] = 1.0
        radial_terms = {"k1": r2, "k2": r2 * r2, "k3": r2 * r2 * r2}
        for column, name in enumerate(self.names[4:], start=4):
            if name in radial_terms:
                d_intrinsics[:, 0, column] = fx * xn * radial_terms[name]
                d_intrinsics[:, 1, column] = fy * yn * radial_terms[name]
            elif name == "p1":
                d_intrinsics[:, 0, column] = fx * 2 * xn * yn
                d_intrinsics[:, 1, column] = fy * (r2 + 2 * yn * yn)
            else:  # p2
                d_intrinsics[:, 0, column] = fx * (r2 + 2 * xn * xn)
                d_intrinsics[:, 1, column] = fy * 2 * xn * yn
        d_world = d_point @ cam_rotation[c]  # d uv / d X (world), also d uv / d t_v
        d_view_rvec = -d_world @ _skew(rotated_board) @ left_jacobian(view_r)[v]
        d_view = np.concatenate([d_view_rvec, d_world], axis=2)
        m = self.moving
        d_cam_rvec = -d_point[m] @ _skew(point[m]) @ left_jacobian(cam_r)[c[m]]
        d_camera = np.concatenate([d_cam_rvec, -d_world[m]], axis=2)
        return uv, (d_intrinsics, d_view, d_camera)

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """Projected minus observed positions, ``(2 * observation,)`` px (u, v interleaved)."""
        uv, _ = self._forward(x, with_jacobian=False)
        return (uv - self.uv_px).ravel()

    def jacobian(self, x: np.ndarray) -> scipy.sparse.csr_matrix:
        """d residuals / d x, sparse CSR ``(2 * observation, parameter)``."""
        _, blocks = self._forward(x, with_jacobian=True)
        return self._assemble(*blocks)

    def _assemble(self, d_intrinsics: np.ndarray, d_view: np.ndarray,
                  d_camera: np.ndarray) -> scipy.sparse.csr_matrix:
        data = np.empty(self.indptr[-1])
        data[self.pos_intrinsics] = d_intrinsics
        data[self.pos_view] = d_view
        data[self.pos_camera] = d_camera
        return scipy.sparse.csr_matrix((data, self.indices, self.indptr),
                                       shape=(2 * len(self.camera), self.size))


@dataclass(frozen=True, eq=False)
class BundleResult:
    """Outcome of :func:`bundle_adjust`.

    Attributes
    ----------
    cameras
        Refined cameras, world = reference camera frame.
    view_rvecs, view_tvecs_mm
        Board-to-world pose per view, ``(view, xyz)`` rad / mm; NaN for views without a pose.
    residuals_px
        Projected minus observed position of every observation (rejected ones included),
        ``(observation, xy)`` px; NaN where the view has no pose.
    inlier
        ``(observation,)`` bool: used in the final solve.
    status, message
        ``least_squares``' final status (> 0 converged) and message.
    nfev, njev
        Residual / Jacobian evaluations over all rounds.
    rounds
        Solves run (1 + re-solves after outlier rejection).
    wall_s
        Wall time of the adjustment, s.
    """

    cameras: CameraSet
    view_rvecs: np.ndarray
    view_tvecs_mm: np.ndarray
    residuals_px: np.ndarray
    inlier: np.ndarray
    status: int
    message: str
    nfev: int
    njev: int
    rounds: int
    wall_s: float


def _block_whitening(blocks: np.ndarray, group: np.ndarray, groups: int) -> np.ndarray:
    """``L^-T`` per group, with ``L L^T`` the group's block of ``J^T J``: ``(group, k, k)``.

    ``blocks`` are the Jacobian rows of the group's k columns, ``(observation, xy, k)``.
    """
    size = blocks.shape[2]
    normal = np.zeros((groups, size, size))
    np.add.at(normal, group, np.einsum("oki,okj->oij", blocks, blocks))
    trace = np.trace(normal, axis1=1, axis2=2)
    normal += (1e-12 * trace + 1e-300)[:, None, None] * np.eye(size)
    return np.swapaxes(np.linalg.inv(np.linalg.cholesky(normal)), 1, 2)


class _WhitenedProblem:
    """The problem in block-whitened variables ``z``: ``x = x_ref + P z``.

    ``P`` is block diagonal (per camera intrinsics, per camera pose, per view pose) with
    ``P_b = L_b^-T``, ``L_b L_b^T`` the block of ``J^T J`` at ``x_ref``: block-Jacobi
    preconditioning of LSMR, which ``x_scale`` (diagonal only) cannot express. ``J P`` keeps
    the CSR pattern of ``J`` (blocks mix only their own columns).
    """

    def __init__(self, problem: BundleProblem, x_ref: np.ndarray) -> None:
        self.problem, self.x_ref = problem, x_ref
        _, (d_intrinsics, d_view, d_camera) = problem._forward(x_ref, with_jacobian=True)
        self.camera_group = problem.camera_slot[problem.camera[problem.moving]]
        self.intrinsics = _block_whitening(d_intrinsics, problem.camera, problem.camera_count)
        self.camera_pose = _block_whitening(d_camera, self.camera_group,
                                            problem.camera_count - 1)
        self.view_pose = _block_whitening(d_view, problem.view_slot, len(problem.views))

    def to_x(self, z: np.ndarray) -> np.ndarray:
        p = self.problem
        x = self.x_ref.copy()
        for lo, hi, block in ((0, p.extrinsic_offset, self.intrinsics),
                              (p.extrinsic_offset, p.view_offset, self.camera_pose),
                              (p.view_offset, p.size, self.view_pose)):
            if hi > lo:
                x[lo:hi] += np.einsum("gij,gj->gi", block,
                                      z[lo:hi].reshape(len(block), -1)).ravel()
        return x

    def residuals(self, z: np.ndarray) -> np.ndarray:
        return self.problem.residuals(self.to_x(z))

    def jacobian(self, z: np.ndarray) -> scipy.sparse.csr_matrix:
        p = self.problem
        _, (d_intrinsics, d_view, d_camera) = p._forward(self.to_x(z), with_jacobian=True)
        return p._assemble(d_intrinsics @ self.intrinsics[p.camera],
                           d_view @ self.view_pose[p.view_slot],
                           d_camera @ self.camera_pose[self.camera_group])


def _solve(problem: BundleProblem, x0: np.ndarray, options: BundleOptions
           ) -> scipy.optimize.OptimizeResult:
    """One robust TRF solve from ``x0``; NumericalError unless it converged."""
    whitened = _WhitenedProblem(problem, x0)
    result = scipy.optimize.least_squares(
        whitened.residuals, np.zeros(problem.size), jac=whitened.jacobian, method="trf",
        x_scale="jac", loss=options.loss, f_scale=options.f_scale_px,
        max_nfev=options.max_nfev, ftol=options.ftol, xtol=options.xtol, gtol=options.gtol,
        tr_solver="lsmr", tr_options={"atol": options.lsmr_tol, "btol": options.lsmr_tol})
    if result.status <= 0 or not np.all(np.isfinite(result.x)):
        raise NumericalError(
            f"bundle adjustment did not converge: {result.message} (status {result.status}, "
            f"{result.nfev} evaluations, max_nfev={options.max_nfev}). Raise max_nfev, or check "
            f"the initial calibration: more board views seen by several cameras at once help")
    result.x = whitened.to_x(result.x)
    return result


def bundle_adjust(cameras: CameraSet, reference: int, board_points_mm: np.ndarray,
                  view_rvecs: np.ndarray, view_tvecs_mm: np.ndarray,
                  observation_camera: np.ndarray, observation_view: np.ndarray,
                  observation_corner: np.ndarray, observation_uv_px: np.ndarray,
                  options: BundleOptions | None = None) -> BundleResult:
    """Refine all cameras and board poses jointly, rejecting outlier corners iteratively.

    Parameters
    ----------
    cameras, reference, board_points_mm, view_rvecs, view_tvecs_mm
        The initial guess, as :class:`BundleProblem`; views whose pose is NaN are left out.
    observation_camera, observation_view, observation_corner, observation_uv_px
        The observed corners, ``(observation,)`` int and ``(observation, xy)`` px.
    options
        :class:`BundleOptions`; the defaults if None.

    Returns
    -------
    BundleResult

    Raises
    ------
    NumericalError
        If a solve stops without converging (e.g. at ``max_nfev``) or gives invalid cameras.
    InputDataError
        If no view keeps enough inlier corners.

    Notes
    -----
    Round 0 solves with all observations under the robust loss. Then, up to
    ``outlier_rounds`` times, every observation (rejected ones too, so a wrongly rejected corner
    can come back) is an inlier iff its error is at most
    ``max(outlier_sigmas * sigma, min_outlier_px)``, and the problem is re-solved from the
    current estimate; it stops early when the inlier set no longer changes. Views left with
    fewer than :data:`MIN_CORNERS_PER_VIEW` inliers lose their pose.

    Runs with one BLAS and one torch thread (:func:`recon.threads.single_threaded`): LSMR's
    vector operations are small, and OpenBLAS threads spinning on a busy 2-core machine made
    the adjustment three times slower (measured).
    """
    with single_threaded():
        return _bundle_adjust(cameras, reference, board_points_mm, view_rvecs, view_tvecs_mm,
                              observation_camera, observation_view, observation_corner,
                              observation_uv_px, options or BundleOptions())


def _bundle_adjust(cameras: CameraSet, reference: int, board_points_mm: np.ndarray,
                   view_rvecs: np.ndarray, view_tvecs_mm: np.ndarray,
                   observation_camera: np.ndarray, observation_view: np.ndarray,
                   observation_corner: np.ndarray, observation_uv_px: np.ndarray,
                   options: BundleOptions) -> BundleResult:
    start = time.perf_counter()
    view_rvecs = np.array(view_rvecs, dtype=np.float64)
    view_tvecs = np.array(view_tvecs_mm, dtype=np.float64)
    camera_index = np.asarray(observation_camera, dtype=np.intp)
    view_index = np.asarray(observation_view, dtype=np.intp)
    corner_index = np.asarray(observation_corner, dtype=np.intp)
    uv = np.asarray(observation_uv_px, dtype=np.float64)
    posed = np.all(np.isfinite(view_rvecs), axis=1) & np.all(np.isfinite(view_tvecs), axis=1)
    inlier = posed[view_index].copy()
    current = cameras
    nfev = njev = rounds = 0
    result = None
    problem = None
    residuals = np.full_like(uv, np.nan)
    for round_index in range(options.outlier_rounds + 1):
        counts = np.bincount(view_index[inlier], minlength=len(view_rvecs))
        inlier &= counts[view_index] >= MIN_CORNERS_PER_VIEW
        if not inlier.any():
            raise InputDataError("no board view keeps enough corners for the bundle adjustment; "
                                 "record views where the whole board is seen by several cameras")
        problem = BundleProblem(current, reference, board_points_mm, view_rvecs, view_tvecs,
                                camera_index[inlier], view_index[inlier], corner_index[inlier],
                                uv[inlier], free_tangential=options.free_tangential,
                                free_k3=options.free_k3)
        result = _solve(problem, problem.x0, options)
        nfev += result.nfev
        njev += result.njev or 0
        rounds += 1
        current = problem.cameras_from(result.x)
        *_, solved_r, solved_t = problem.unpack(result.x)
        view_rvecs[:] = np.nan
        view_tvecs[:] = np.nan
        view_rvecs[problem.views], view_tvecs[problem.views] = solved_r, solved_t
        residuals = _all_residuals(current, reference, board_points_mm, view_rvecs, view_tvecs,
                                   camera_index, view_index, corner_index, uv, options)
        component = np.abs(residuals[inlier]).ravel()
        sigma = 1.4826 * float(np.median(component))
        threshold = max(options.outlier_sigmas * sigma, options.min_outlier_px)
        error = np.linalg.norm(residuals, axis=1)
        logger.info("bundle round %d: %d inlier corners, %d evaluations, status %d, RMS %.3f px, "
                    "robust sigma %.3f px", round_index, int(inlier.sum()), result.nfev,
                    result.status, float(np.sqrt(np.mean(error[inlier] ** 2))), sigma)
        if round_index == options.outlier_rounds:
            break
        new_inlier = np.isfinite(error) & (error <= threshold)
        if np.array_equal(new_inlier, inlier):
            break
        inlier = new_inlier
    assert result is not None and problem is not None
    return BundleResult(cameras=current, view_rvecs=view_rvecs, view_tvecs_mm=view_tvecs,
                        residuals_px=residuals, inlier=inlier, status=int(result.status),
                        message=str(result.message), nfev=nfev, njev=njev, rounds=rounds,
                        wall_s=time.perf_counter() - start)


def _all_residuals(cameras: CameraSet, reference: int, board_points_mm: np.ndarray,
                   view_rvecs: np.ndarray, view_tvecs: np.ndarray, camera_index: np.ndarray,
                   view_index: np.ndarray, corner_index: np.ndarray, uv: np.ndarray,
                   options: BundleOptions) -> np.ndarray:
    """Residuals ``(observation, xy)`` px of every observation; NaN where the view has no pose."""
    residuals = np.full_like(uv, np.nan)
    posed = np.all(np.isfinite(view_rvecs), axis=1)[view_index]
    if posed.any():
        problem = BundleProblem(cameras, reference, board_points_mm, view_rvecs, view_tvecs,
                                camera_index[posed], view_index[posed], corner_index[posed],
                                uv[posed], free_tangential=options.free_tangential,
                                free_k3=options.free_k3)
        residuals[posed] = problem.residuals(problem.x0).reshape(-1, 2)
    return residuals
