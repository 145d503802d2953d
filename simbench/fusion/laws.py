"""Gaussian laws of map elements for fusion: every uncertainty head's law in two representations.

An element is a polyline of N points flattened (x1, y1, …, xN, yN): 2N coordinates, metres, ego
frame. Fusion holds a batch of E elements with one N as

- `BlockLowRank`: Σ = blkdiag(B_1, …, B_N) + L Lᵀ with B_i 2 × 2 (m²) and L 2N × R (m). It holds
  det (σ² I, R = 0), iid (diagonal B), blockdiag (B) and lrpd (B = diag D, L = √κ·L) exactly and
  stays closed under what fusion does to them: the rigid carry rotates each B_i and the rows of L
  (a diagonal D would not stay diagonal, hence 2 × 2 blocks), point selection (a marginal), exact
  point conditioning and the product with another BlockLowRank (`simbench.fusion.product`: the
  ranks add up). Densities use Woodbury and the matrix determinant lemma with the capacitance
  C = I + Lᵀ B⁻¹ L (R × R, eigenvalues >= 1): O(N·R² + R³) per element, no 2N × 2N matrix.
- `Dense`: Σ (2N × 2N): the `full` head, and whatever leaves that family (re-parametrisation onto
  other points, observations that mix points, the stacked frames, the scene coupling).

Both are frozen float64 value types. `mahalanobis_sq` and `log_prob` take an optional per-point
mask (E, N) that selects the marginal of the masked points: excluded points get B_i = I, zero
rows of L and a zero residual, which leaves the determinant and the quadratic form of exactly
that marginal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from simbench.errors import ConfigError
from simbench.fusion.batched import block_apply

LOG_2PI = math.log(2.0 * math.pi)


def _array(name: str, value: Any, ndim: int) -> np.ndarray:
    out = np.asarray(value, dtype=np.float64)
    if out.ndim != ndim:
        raise ConfigError(f"{name} must have {ndim} dims, got shape {out.shape}")
    if not np.isfinite(out).all():
        raise ConfigError(f"{name} has non-finite values")
    return out


def flat_mean(mean: Any) -> np.ndarray:
    """Means (E, N, 2) or (E, 2N) as (E, 2N) float64, metres."""
    m = np.asarray(mean, dtype=np.float64)
    if m.ndim == 3 and m.shape[-1] == 2:
        m = m.reshape(len(m), -1)
    if m.ndim != 2 or m.shape[1] % 2 or m.shape[1] < 4:
        raise ConfigError(f"mean must be (E, N, 2) or (E, 2N) with N >= 2, got {m.shape}")
    return _array("mean", m, 2)


@dataclass(frozen=True, eq=False)
class BlockLowRank:
    """Σ = blkdiag(block) + factor·factorᵀ per element.

    mean: (E, 2N) m; block: (E, N, 2, 2) m², symmetric, positive definite (positive
    semi-definite only where points are known exactly, `condition_points`); factor: (E, 2N, R) m,
    R >= 0, row 2i for x_i and 2i + 1 for y_i.
    """

    mean: np.ndarray
    block: np.ndarray
    factor: np.ndarray
    validate: bool = True

    def __post_init__(self) -> None:
        if not self.validate:
            return
        mean = flat_mean(self.mean)
        e, d = mean.shape
        block = _array("block", self.block, 4)
        factor = _array("factor", self.factor, 3)
        if block.shape != (e, d // 2, 2, 2):
            raise ConfigError(f"block must have shape {(e, d // 2, 2, 2)}, got {block.shape}")
        if factor.shape[:2] != (e, d):
            raise ConfigError(f"factor must have shape ({e}, {d}, R), got {factor.shape}")
        if not np.allclose(block, np.swapaxes(block, -1, -2), rtol=1e-10, atol=1e-14):
            raise ConfigError("block must hold symmetric 2 x 2 matrices")
        if (block[..., 0, 0] < 0).any() or (det2(block) < -1e-18).any():
            raise ConfigError("block must hold positive semi-definite 2 x 2 matrices")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "block", block)
        object.__setattr__(self, "factor", factor)

    @property
    def dim(self) -> int:
        return int(self.mean.shape[1])

    @property
    def rank(self) -> int:
        return int(self.factor.shape[2])

    def __len__(self) -> int:
        return int(self.mean.shape[0])


@dataclass(frozen=True, eq=False)
class Dense:
    """A dense Gaussian per element: mean (E, 2N) m, cov (E, 2N, 2N) m², symmetric PSD."""

    mean: np.ndarray
    cov: np.ndarray
    validate: bool = True

    def __post_init__(self) -> None:
        if not self.validate:
            return
        mean = flat_mean(self.mean)
        e, d = mean.shape
        cov = _array("cov", self.cov, 3)
        if cov.shape != (e, d, d):
            raise ConfigError(f"cov must have shape {(e, d, d)}, got {cov.shape}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", 0.5 * (cov + np.swapaxes(cov, 1, 2)))

    @property
    def dim(self) -> int:
        return int(self.mean.shape[1])

    @property
    def rank(self) -> int:
        return 0

    def __len__(self) -> int:
        return int(self.mean.shape[0])


Gaussian = BlockLowRank | Dense


# --- 2 × 2 blocks --------------------------------------------------------------------------
def det2(b: np.ndarray) -> np.ndarray:
    """Determinants of 2 × 2 matrices (..., 2, 2)."""
    return b[..., 0, 0] * b[..., 1, 1] - b[..., 0, 1] * b[..., 1, 0]


def inv2(b: np.ndarray) -> np.ndarray:
    """Inverses of 2 × 2 matrices (..., 2, 2), closed form (no LAPACK call per block)."""
    out = np.empty_like(b)
    det = det2(b)
    out[..., 0, 0] = b[..., 1, 1] / det
    out[..., 1, 1] = b[..., 0, 0] / det
    out[..., 0, 1] = -b[..., 0, 1] / det
    out[..., 1, 0] = -b[..., 1, 0] / det
    return out


def block_dense(block: np.ndarray) -> np.ndarray:
    """blkdiag(block) as a dense (E, 2N, 2N) matrix."""
    e, n = block.shape[:2]
    out = np.zeros((e, n, 2, n, 2))
    idx = np.arange(n)
    out[:, idx, :, idx, :] = block.transpose(1, 0, 2, 3)
    return out.reshape(e, 2 * n, 2 * n)


# --- constructors, one per head ------------------------------------------------------------
def det_law(mean: Any, sigma: float | np.ndarray) -> BlockLowRank:
    """The det head with a stated isotropic σ (m, a float or (E,)): Σ = σ² I."""
    m = flat_mean(mean)
    s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (len(m),))
    if not (s > 0).all():
        raise ConfigError(f"det_law: sigma must be > 0 m, got {sigma!r}")
    block = (s**2)[:, None, None, None] * np.eye(2)
    return BlockLowRank(
        m, np.broadcast_to(block, (len(m), m.shape[1] // 2, 2, 2)).copy(), _no_factor(m)
    )


def iid_law(mean: Any, var: Any) -> BlockLowRank:
    """iid-gauss: variances var (E, 2N) m² > 0."""
    m = flat_mean(mean)
    v = _array("var", var, 2)
    if v.shape != m.shape or not (v > 0).all():
        raise ConfigError(f"iid_law: var must be positive with shape {m.shape}, got {v.shape}")
    block = np.zeros((*m.shape[:1], m.shape[1] // 2, 2, 2))
    block[..., 0, 0] = v[:, 0::2]
    block[..., 1, 1] = v[:, 1::2]
    return BlockLowRank(m, block, _no_factor(m))


def blockdiag_law(mean: Any, block: Any) -> BlockLowRank:
    """blockdiag: one 2 × 2 covariance per point, block (E, N, 2, 2) m²."""
    m = flat_mean(mean)
    return BlockLowRank(m, block, _no_factor(m))


def lrpd_law(mean: Any, diag: Any, factor: Any, kappa: float = 1.0) -> BlockLowRank:
    """lrpd: Σ = diag(D) + κ·L Lᵀ, diag (E, 2N) m² > 0, factor (E, 2N, R) m, κ >= 0."""
    if not kappa >= 0:
        raise ConfigError(f"lrpd_law: kappa must be >= 0, got {kappa!r}")
    law = iid_law(mean, diag)
    f = _array("factor", factor, 3)
    return BlockLowRank(law.mean, law.block, math.sqrt(kappa) * f)


def full_law(mean: Any, cov: Any) -> Dense:
    """full: a dense covariance cov (E, 2N, 2N) m², positive definite."""
    return Dense(flat_mean(mean), cov)


def law_from_marginals(mean: Any, point_cov: Any, lowrank: Any) -> BlockLowRank:
    """From a map estimate's arrays: means (E, N, 2), per-point marginals (E, N, 2, 2) m² and
    low-rank rows (E, N, 2, R) m (the env's `MapEstimate`): B_i = marginal_i − l_i l_iᵀ."""
    m = flat_mean(mean)
    pc = _array("point_cov", point_cov, 4)
    lr = _array("lowrank", lowrank, 4)
    block = pc - lr @ np.swapaxes(lr, -1, -2)
    return BlockLowRank(
        m, 0.5 * (block + np.swapaxes(block, -1, -2)), lr.reshape(len(m), m.shape[1], -1)
    )


def law_from_distribution(dist: Any, det_sigma: float | None = None) -> Gaussian:
    """Any `simbench.uncertainty` head (torch, any batch shape) as a law over its flattened batch.

    det needs `det_sigma` (m, the stated isotropic σ); iid-laplace becomes the Gaussian of the
    same variance 2b² per coordinate (a moment match: fusion is Gaussian); the others are exact.
    """
    name = getattr(dist, "name", None)
    mean = _numpy(dist.mean)
    dim = mean.shape[-1]
    mean = mean.reshape(-1, dim)
    if name == "det":
        if det_sigma is None:
            raise ConfigError("law_from_distribution: the det head needs det_sigma (m)")
        return det_law(mean, det_sigma)
    if name == "iid-gauss":
        return iid_law(mean, _numpy(dist.var).reshape(-1, dim))
    if name == "iid-laplace":
        return iid_law(mean, 2.0 * _numpy(dist.scale).reshape(-1, dim) ** 2)
    if name == "blockdiag":
        t = _numpy(dist.scale_tril).reshape(-1, dim // 2, 2, 2)
        return blockdiag_law(mean, t @ np.swapaxes(t, -1, -2))
    if name == "lrpd":
        kappa = np.broadcast_to(_numpy(dist.kappa_t), dist.mean.shape[:-1]).reshape(-1)
        factor = _numpy(dist.factor).reshape(len(mean), dim, -1) * np.sqrt(kappa)[:, None, None]
        return lrpd_law(mean, _numpy(dist.diag).reshape(-1, dim), factor)
    if name == "full":
        return full_law(mean, _numpy(dist.covariance()).reshape(-1, dim, dim))
    raise ConfigError(f"law_from_distribution: unknown head {name!r}")


def _numpy(t: Any) -> np.ndarray:
    if hasattr(t, "detach"):
        t = t.detach().cpu().double().numpy()
    return np.asarray(t, dtype=np.float64)


def _no_factor(m: np.ndarray) -> np.ndarray:
    return np.zeros((*m.shape, 0))


# --- conversions and summaries -------------------------------------------------------------
def covariance(law: Gaussian) -> np.ndarray:
    """Dense Σ (E, 2N, 2N) m²; O(N²) memory, for tests, small cases and the dense paths."""
    if isinstance(law, Dense):
        return law.cov
    return block_dense(law.block) + law.factor @ np.swapaxes(law.factor, 1, 2)


def to_dense(law: Gaussian) -> Dense:
    if isinstance(law, Dense):
        return law
    return Dense(law.mean, covariance(law), validate=False)


def marginals(law: Gaussian) -> np.ndarray:
    """Per-point 2 × 2 covariances (E, N, 2, 2) m²."""
    e, d = law.mean.shape
    n = d // 2
    if isinstance(law, Dense):
        blocks = law.cov.reshape(e, n, 2, n, 2)
        return np.diagonal(blocks, axis1=1, axis2=3).transpose(0, 3, 1, 2).copy()
    rows = law.factor.reshape(e, n, 2, -1)
    return law.block + rows @ np.swapaxes(rows, -1, -2)


def take(law: Gaussian, idx: Any) -> Gaussian:
    """The elements `idx` (an index array or a boolean mask over E)."""
    if isinstance(law, Dense):
        return Dense(law.mean[idx], law.cov[idx], validate=False)
    return BlockLowRank(law.mean[idx], law.block[idx], law.factor[idx], validate=False)


def pad_rank(law: BlockLowRank, rank: int) -> BlockLowRank:
    """The same law with zero columns appended to L up to `rank` (to batch laws of mixed R)."""
    if rank < law.rank:
        raise ConfigError(f"pad_rank: rank {rank} < the law's rank {law.rank}")
    pad = np.zeros((*law.factor.shape[:2], rank - law.rank))
    return BlockLowRank(law.mean, law.block, np.concatenate([law.factor, pad], 2), validate=False)


def scale(law: Gaussian, factor: float | np.ndarray) -> Gaussian:
    """The law with its covariance multiplied by `factor` (> 0; a float or (E,))."""
    c = np.broadcast_to(np.asarray(factor, dtype=np.float64), (len(law),))
    if not (c > 0).all():
        raise ConfigError(f"scale: factor must be > 0, got {factor!r}")
    if isinstance(law, Dense):
        return Dense(law.mean, law.cov * c[:, None, None], validate=False)
    return BlockLowRank(
        law.mean,
        law.block * c[:, None, None, None],
        law.factor * np.sqrt(c)[:, None, None],
        validate=False,
    )


# --- densities -----------------------------------------------------------------------------
def log_det_and_quad(
    law: Gaussian, x: np.ndarray, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(log|Σ_m| (E,), r_mᵀ Σ_m⁻¹ r_m (E,), dims (E,)) of the marginal on the `mask`ed points.

    x: (E, 2N) or (E, N, 2) m. mask: (E, N) bool, default all points; dims = 2·(points kept).
    """
    r = flat_mean(x) - law.mean
    e, d = r.shape
    n = d // 2
    keep = np.ones((e, n), bool) if mask is None else np.asarray(mask, bool)
    coord = np.repeat(keep, 2, axis=1)
    r = np.where(coord, r, 0.0)
    dims = coord.sum(1)
    if isinstance(law, Dense):
        cov = np.where(coord[:, :, None] & coord[:, None, :], law.cov, 0.0)
        cov[:, np.arange(d), np.arange(d)] += ~coord
        chol = np.linalg.cholesky(cov)
        z = np.linalg.solve(chol, r[..., None])[..., 0]
        return 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(1), (z * z).sum(1), dims
    block = np.where(keep[..., None, None], law.block, np.eye(2))
    factor = np.where(coord[..., None], law.factor, 0.0)
    q = inv2(block)
    qr = block_apply(q, r)
    log_det = np.log(det2(block)).sum(1)
    if factor.shape[2] == 0:
        return log_det, (r * qr).sum(1), dims
    ql = block_apply(q, factor)
    cap = np.eye(factor.shape[2]) + np.swapaxes(factor, 1, 2) @ ql
    chol = np.linalg.cholesky(cap)
    u = np.einsum("edr,ed->er", factor, qr)
    y = np.linalg.solve(cap, u[..., None])[..., 0]
    res = r - np.einsum("edr,er->ed", factor, y)  # e = r − L y: eᵀB⁻¹e + ‖y‖², both >= 0
    quad = (res * block_apply(q, res)).sum(1) + (y * y).sum(1)
    log_det = log_det + 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(1)
    return log_det, quad, dims


def mahalanobis_sq(law: Gaussian, x: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(x − μ)ᵀ Σ⁻¹ (x − μ) on the masked points, (E,); χ²(dims) when x is drawn from the law."""
    return log_det_and_quad(law, x, mask)[1]


def log_prob(law: Gaussian, x: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Log density (nats) of the marginal on the masked points, (E,)."""
    log_det, quad, dims = log_det_and_quad(law, x, mask)
    return -0.5 * (dims * LOG_2PI + log_det + quad)
