"""Bounded Levenberg-Marquardt for "many frames + one skeleton" reprojection problems.

The variables are a few global ones (skeleton: lengths and marker offsets) and one block per
frame (root and free rotations); each frame's residuals depend only on its own block and
the globals. The normal equations therefore have the bundle-adjustment arrow structure and
are solved through the Schur complement: F small (P x P) frame solves plus one global solve.
The Jacobian is analytic (:mod:`recon.jacobians`, :func:`recon.projection.project_with_jacobian_torch`).

Bounds are handled by projection: a variable on a bound whose gradient pushes outward is held
fixed for the step, and every trial point is clipped into the box.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from recon.camera import CameraSet
from recon.jacobians import MarkerJacobian
from recon.projection import project_torch, project_with_jacobian_torch
from recon.skeleton import Skeleton

log = logging.getLogger(__name__)
F64 = torch.float64


@dataclass(frozen=True)
class Scales:
    """How normalised variables map to physical ones (mm, rad)."""

    length_mm: float
    root_mm: float
    rotation_rad: float


@dataclass
class LMResult:
    """Where Levenberg-Marquardt stopped."""

    x: np.ndarray
    cost: float  # sum of squared residuals, px^2
    iterations: int
    converged: bool
    message: str


class ReprojectionProblem:
    """Residuals and Jacobian blocks of labels/detections against projected skeleton markers.

    Parameters
    ----------
    skeleton, cameras
        The model.
    observed
        (F, C, M, 2) px, NaN where missing.
    weights
        (F, C, M) >= 0 per observation (0 drops it); None for all 1.
    offset_basis
        (M * 3, K) offsets = basis @ v + offset_constant, mm per normalised unit.
    offset_constant
        (M * 3,) mm.
    free_rotation
        (R,) indices of the free components in the flattened (B * 3) rotations.
    scales
        Normalisation of the variables.
    """

    def __init__(self, skeleton: Skeleton, cameras: CameraSet, observed: np.ndarray, weights: np.ndarray | None,
                 offset_basis: np.ndarray, offset_constant: np.ndarray, free_rotation: np.ndarray,
                 scales: Scales) -> None:
        self.skeleton = skeleton
        self.jac = MarkerJacobian(skeleton)
        self.cameras = cameras.to_torch(F64)
        obs = torch.tensor(np.swapaxes(observed, 1, 2), dtype=F64)  # (F, M, C, 2)
        w = np.ones(observed.shape[:-1]) if weights is None else np.asarray(weights, dtype=float)
        self.sqrt_w = torch.tensor(np.sqrt(np.swapaxes(w, 1, 2)), dtype=F64) * torch.isfinite(obs[..., 0])
        self.observed = torch.nan_to_num(obs)
        self.basis = torch.tensor(offset_basis, dtype=F64)
        self.constant = torch.tensor(offset_constant, dtype=F64)
        self.free = torch.as_tensor(free_rotation)
        self.scales = scales
        self.G = skeleton.n_length_groups
        self.K = offset_basis.shape[1]
        self.P = 3 + len(free_rotation)
        self.F = observed.shape[0]

    def select_frames(self, index: slice | np.ndarray) -> ReprojectionProblem:
        """The same problem restricted to some frames (shares the model, slices the observations)."""
        view = object.__new__(ReprojectionProblem)
        view.__dict__.update(self.__dict__)
        view.observed = self.observed[index]
        view.sqrt_w = self.sqrt_w[index]
        view.F = int(view.observed.shape[0])
        return view

    # -- decoding -----------------------------------------------------------------------
    def decode(self, glob: torch.Tensor, poses: torch.Tensor):
        """(lengths mm (G,), offsets mm (M, 3), root mm (F, 3), rotations rad (F, B, 3))."""
        s = self.scales
        lengths = glob[:self.G] * s.length_mm
        offsets = (self.basis @ glob[self.G:] + self.constant).reshape(-1, 3)
        root = poses[:, :3] * s.root_mm
        flat = torch.zeros(poses.shape[0], self.skeleton.n_bones * 3, dtype=F64)
        flat = flat.index_copy(1, self.free, poses[:, 3:] * s.rotation_rad)
        return lengths, offsets, root, flat.reshape(poses.shape[0], -1, 3)

    def markers(self, glob: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        """(F, M, 3) mm: every frame's markers (differentiable)."""
        lengths, offsets, root, rotations = self.decode(glob, poses)
        tree = self.jac.tree
        return tree.markers(tree.forward(root, rotations, tree.bone_lengths(lengths)), offsets)

    def residuals(self, glob: torch.Tensor, poses: torch.Tensor, markers: torch.Tensor | None = None
                  ) -> torch.Tensor:
        """(F, M, C, 2) weighted residuals, 0 where unobserved or behind a camera (``markers``:
        :meth:`markers` of the same arguments, when the caller has them already).

        Differentiable (autograd): the masked entries get zero gradient, not NaN.
        """
        if markers is None:
            markers = self.markers(glob, poses)
        uv = project_torch(markers, self.cameras).uv_px
        keep = (self.sqrt_w[..., None] > 0) & torch.isfinite(uv)
        return torch.where(keep, (uv - self.observed) * self.sqrt_w[..., None], torch.zeros((), dtype=F64))

    def cost(self, glob: torch.Tensor, poses: torch.Tensor) -> float:
        return float(self.residuals(glob, poses).square().sum())

    def linearise(self, glob: torch.Tensor, poses: torch.Tensor, with_global: bool):
        """Residuals (F, n) and Jacobian blocks: pose (F, n, P) and global (F, n, G + K) or None."""
        s = self.scales
        lengths, offsets, root, rotations = self.decode(glob, poses)
        j = self.jac.evaluate(root, rotations, lengths, offsets)
        uv, dproj, _ = project_with_jacobian_torch(j.markers, self.cameras)  # (F,M,C,2), (F,M,C,2,3)
        w = self.sqrt_w[..., None]
        r = torch.nan_to_num((uv - self.observed) * w, nan=0.0)
        dproj = dproj * w[..., None]
        F = poses.shape[0]
        d_root = dproj * s.root_mm  # (F, M, C, 2, 3)
        d_rot = torch.einsum("fmcxk,frmk->fmcxr", dproj, j.d_rotation) * s.rotation_rad
        J_pose = torch.cat([d_root, d_rot], dim=-1).reshape(F, -1, self.P)
        J_glob = None
        if with_global:
            d_len = torch.einsum("fmcxk,fgmk->fmcxg", dproj, j.d_length) * s.length_mm
            basis = self.basis.reshape(-1, 3, self.K)  # (M, 3, K)
            d_off_world = torch.einsum("fmij,mjk->fmik", j.d_offset, basis)  # (F, M, 3, K)
            d_off = torch.einsum("fmcxi,fmik->fmcxk", dproj, d_off_world)
            J_glob = torch.cat([d_len, d_off], dim=-1).reshape(F, -1, self.G + self.K)
        return r.reshape(F, -1), J_pose, J_glob


    def column_norms(self, glob: torch.Tensor, poses: torch.Tensor) -> np.ndarray:
        """Norms of the Jacobian's columns, [global (G + K), poses (F * P)] (for preconditioning)."""
        _, Jp, Jg = self.linearise(glob, poses, True)
        glob_norms = Jg.square().sum(dim=(0, 1)).sqrt()
        pose_norms = Jp.square().sum(dim=1).sqrt()
        return np.concatenate([glob_norms.numpy(), pose_norms.numpy().reshape(-1)])


def _active(x: torch.Tensor, grad: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Variables on a bound whose descent direction (-grad) points out of the box."""
    tol = 1e-12
    return ((x <= lo + tol) & (grad > 0)) | ((x >= hi - tol) & (grad < 0))


def levenberg_marquardt(problem: ReprojectionProblem, glob: np.ndarray, poses: np.ndarray,
                        glob_bounds: np.ndarray, pose_bounds: np.ndarray, *, optimise_global: bool,
                        max_iterations: int = 100, tolerance: float = 1e-10, stall_window: int = 5,
                        stall_fraction: float = 2e-3,
                        progress: Callable[[int, float], None] | None = None) -> LMResult:
    """Minimise the sum of squared residuals over (global, per-frame) variables inside boxes.

    Parameters
    ----------
    glob
        (G + K,) normalised global variables (held fixed unless ``optimise_global``).
    poses
        (F, P) normalised per-frame variables.
    glob_bounds, pose_bounds
        (G + K, 2) and (P, 2) normalised boxes (+-inf where unbounded).
    tolerance
        Stop when an accepted step lowers the cost by less than this fraction.
    stall_window, stall_fraction
        Stop when the last ``stall_window`` iterations together lowered the cost by less than
        ``stall_fraction`` (projected steps crawl along active bounds; a first-order method
        finishes that part better).
    progress
        Called with (iteration, cost) after each accepted step.

    Returns
    -------
    LMResult
        ``x`` is the concatenation [glob, poses.ravel()].
    """
    g = torch.tensor(glob, dtype=F64)
    p = torch.tensor(poses, dtype=F64)
    g_lo, g_hi = (torch.tensor(glob_bounds[:, i], dtype=F64) for i in (0, 1))
    p_lo, p_hi = (torch.tensor(pose_bounds[:, i], dtype=F64) for i in (0, 1))
    g = torch.clamp(g, g_lo, g_hi)
    p = torch.clamp(p, p_lo, p_hi)
    lam = 1e-3
    cost = problem.cost(g, p)
    costs = [cost]
    converged, message, it = False, "iteration limit reached", 0
    P = problem.P
    eye_p = torch.eye(P, dtype=F64)
    for it in range(1, max_iterations + 1):
        r, Jp, Jg = problem.linearise(g, p, optimise_global)
        grad_p = torch.einsum("fnp,fn->fp", Jp, r)
        act_p = _active(p, grad_p, p_lo, p_hi)
        Jp = Jp * (~act_p)[:, None, :]
        grad_p = grad_p * (~act_p)
        V = Jp.transpose(1, 2) @ Jp  # (F, P, P)
        if optimise_global:
            grad_g = torch.einsum("fnk,fn->k", Jg, r)
            act_g = _active(g, grad_g, g_lo, g_hi)
            Jg = Jg * (~act_g)[None, None, :]
            grad_g = grad_g * (~act_g)
            U = torch.einsum("fnk,fnl->kl", Jg, Jg)
            W = Jg.transpose(1, 2) @ Jp  # (F, K, P)
        accepted = False
        for _attempt in range(12):
            Vd = V + lam * torch.diag_embed(torch.diagonal(V, dim1=1, dim2=2)) + (lam * 1e-6 + 1e-12) * eye_p
            Vd = Vd + torch.diag_embed(act_p.to(F64))
            chol, info = torch.linalg.cholesky_ex(Vd)
            if bool((info != 0).any()) or not bool(torch.isfinite(Vd).all()):
                lam *= 10.0
                continue
            if optimise_global:
                Vinv_Wt = torch.cholesky_solve(W.transpose(1, 2), chol)  # (F, P, K)
                Vinv_b = torch.cholesky_solve(grad_p[..., None], chol)[..., 0]  # (F, P)
                Ud = U + lam * torch.diag(torch.diagonal(U)) + (lam * 1e-6 + 1e-12) * torch.eye(len(g), dtype=F64)
                Ud = Ud + torch.diag(act_g.to(F64))
                S = Ud - torch.einsum("fkp,fpl->kl", W, Vinv_Wt)
                rhs = grad_g - torch.einsum("fkp,fp->k", W, Vinv_b)
                S = 0.5 * (S + S.T)
                try:
                    dg = -torch.linalg.solve(S, rhs)
                except RuntimeError:
                    lam *= 10.0
                    continue
                dp = -(Vinv_b + torch.einsum("fpk,k->fp", Vinv_Wt, dg))
                g_new = torch.clamp(g + dg * (~act_g), g_lo, g_hi)
            else:
                dp = -torch.cholesky_solve(grad_p[..., None], chol)[..., 0]
                g_new = g
            p_new = torch.clamp(p + dp * (~act_p), p_lo, p_hi)
            new_cost = problem.cost(g_new, p_new)
            if math.isfinite(new_cost) and new_cost < cost:
                improvement = (cost - new_cost) / max(cost, 1e-300)
                g, p, cost = g_new, p_new, new_cost
                lam = max(lam / 3.0, 1e-12)
                log.debug("LM %d: cost %.6g, lambda %.2e", it, cost, lam)
                accepted = True
                break
            lam *= 4.0
        if progress is not None:
            progress(it, cost)
        if not accepted:
            converged, message = True, "no further decrease (damping exhausted)"
            break
        costs.append(cost)
        if improvement < tolerance:
            converged, message = True, f"relative decrease {improvement:.2e} < {tolerance:g}"
            break
        if len(costs) > stall_window and costs[-1 - stall_window] - cost < stall_fraction * cost:
            converged, message = True, f"stalled: {stall_window} iterations gained < {stall_fraction:g}"
            break
    log.debug("Levenberg-Marquardt: %d iterations, cost %.6g (%s)", it, cost, message)
    return LMResult(x=np.concatenate([g.numpy(), p.numpy().reshape(-1)]), cost=cost, iterations=it,
                    converged=converged, message=message)
