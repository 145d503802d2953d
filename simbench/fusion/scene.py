"""Scene-level coupling: the rigid pose error shared by every element of a frame.

The corruptor moves all elements of a frame by one rigid error r ~ N(0, S) (yaw, x, y) through
their Jacobians J_k, so y_k = x_k + J_k r + u_k with u_k ~ N(0, Σ_k − J_k S J_kᵀ) independent
across elements (white and along-line noise). Information on one element (a vehicle track on a
centerline, points known from a short-range view) then tells something about r, and r about
every other element: a track on one lane corrects the next divider too.

`fuse_scene_rigid` is the exact joint posterior of (x_1, …, x_K, r), elements given side
information (Λ_k, h_k) on x_k (possibly none: Λ_k = 0, flat). Integrating each x_k out gives
r's information from element k, with W_k = (Σ_k − J_k S J_kᵀ)⁻¹ and A_k = Λ_k + W_k,

    Λ_r,k = J_kᵀ W_k J_k − J_kᵀ W_k A_k⁻¹ W_k J_k,
    h_r,k = J_kᵀ W_k y_k − J_kᵀ W_k A_k⁻¹ (h_k + W_k y_k),

(zero for an element without side information: its flat prior absorbs r), so
Σ_r = (S⁻¹ + Σ_k Λ_r,k)⁻¹ = S (I + Σ_k Λ_r,k S)⁻¹ (S may be singular), r̂ = Σ_r Σ_k h_r,k, and
each element's marginal is x_k | r ~ N(A_k⁻¹ (h_k + W_k (y_k − J_k r)), A_k⁻¹) averaged over r:
mean at r̂, covariance A_k⁻¹ + (A_k⁻¹ W_k J_k) Σ_r (A_k⁻¹ W_k J_k)ᵀ. Dense, O(K·N³).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simbench.errors import ConfigError
from simbench.fusion.laws import Dense, Gaussian, block_dense, to_dense
from simbench.fusion.product import PointInfo


@dataclass(frozen=True, eq=False)
class RigidPosterior:
    """The posterior of the shared rigid error (yaw rad, x m, y m): mean (3,), cov (3, 3)."""

    mean: np.ndarray
    cov: np.ndarray


def fuse_scene_rigid(
    observations: Gaussian,
    jacobians: np.ndarray,
    rigid_cov: np.ndarray,
    side: PointInfo | tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[Dense, RigidPosterior]:
    """Per-element posteriors of one frame with the rigid error shared.

    observations: E elements, mean y_k (E, 2N) m and covariance Σ_k (each its Σ_true, the rigid
    part included); jacobians: (E, 2N, 3) J_k; rigid_cov: (3, 3) S; side: information on x_k,
    a `PointInfo` or (precision (E, 2N, 2N), vector (E, 2N)); None: no element has any.
    Returns the E marginal posteriors and r's posterior.
    """
    obs = to_dense(observations)
    e, d = obs.mean.shape
    jac = np.asarray(jacobians, np.float64)
    s = np.asarray(rigid_cov, np.float64)
    if jac.shape != (e, d, 3) or s.shape != (3, 3):
        raise ConfigError(f"fuse_scene_rigid: jacobians must be {(e, d, 3)}, rigid_cov (3, 3)")
    if side is None:
        lam, hvec = np.zeros((e, d, d)), np.zeros((e, d))
    elif isinstance(side, PointInfo):
        lam, hvec = block_dense(side.precision), side.vector.reshape(e, d)
    else:
        lam, hvec = (np.asarray(a, np.float64) for a in side)
    own = obs.cov - jac @ s @ np.swapaxes(jac, 1, 2)
    w = _spd_inverse(own, "the observation covariance minus its rigid part")
    a_inv = _spd_inverse(lam + w, "side information plus the observation")
    wj = w @ jac  # (E, 2N, 3)
    aw = a_inv @ wj  # A⁻¹ W J
    wy = np.einsum("eij,ej->ei", w, obs.mean)
    info_r = (np.swapaxes(jac, 1, 2) @ wj - np.swapaxes(wj, 1, 2) @ aw).sum(0)
    vec_r = (
        np.einsum("eik,ei->k", wj, obs.mean)
        - np.einsum("eik,ei->k", aw, hvec + wy)  # Jᵀ W A⁻¹ (h + W y)
    )
    cov_r = s @ np.linalg.inv(np.eye(3) + info_r @ s)
    cov_r = 0.5 * (cov_r + cov_r.T)
    r_hat = cov_r @ vec_r
    resid = obs.mean - jac @ r_hat
    mean = np.einsum("eij,ej->ei", a_inv, hvec + np.einsum("eij,ej->ei", w, resid))
    cov = a_inv + aw @ cov_r @ np.swapaxes(aw, 1, 2)
    post = Dense(mean, 0.5 * (cov + np.swapaxes(cov, 1, 2)), validate=False)
    return post, RigidPosterior(r_hat, cov_r)


def _spd_inverse(a: np.ndarray, what: str) -> np.ndarray:
    try:
        chol = np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        raise ConfigError(f"fuse_scene_rigid: {what} is not positive definite") from None
    inv_l = np.linalg.solve(chol, np.broadcast_to(np.eye(a.shape[-1]), a.shape))
    return np.swapaxes(inv_l, -1, -2) @ inv_l
