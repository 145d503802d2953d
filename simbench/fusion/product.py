"""The Gaussian update: products of laws, point information, exact point conditioning.

`fuse(a, b, …)` is the posterior of the 2N coordinates given independent Gaussian measurements
y_i ~ N(x, Σ_i) of the same points under a flat prior: Λ = Σ Σ_i⁻¹, μ = Λ⁻¹ Σ Σ_i⁻¹ y_i (a
proper prior is one more input). For `BlockLowRank` inputs Σ_i = B_i + L_i L_iᵀ it never forms a
2N × 2N matrix: with latent z_i ~ N(0, I_{R_i}), y_i = x + L_i z_i + e_i, e_i ~ N(0, B_i), the
joint information of (x, z) has the blocks Q = Σ B_i⁻¹ (2 × 2 per point), G = [B_i⁻¹ L_i]
(2N × R', R' = Σ R_i) and blkdiag(I + L_iᵀ B_i⁻¹ L_i); integrating x out leaves the information
of z, C_z = blkdiag(I + L_iᵀ B_i⁻¹ L_i) − Gᵀ Q⁻¹ G (R' × R', eigenvalues >= 1: the prior I plus
what the data say about z), so

    Σ_post = Q⁻¹ + (Q⁻¹ G) C_z⁻¹ (Q⁻¹ G)ᵀ = B' + L' L'ᵀ,   B' = Q⁻¹,  L' = Q⁻¹ G chol(C_z)⁻ᵀ,
    ẑ = C_z⁻¹ ([L_iᵀ B_i⁻¹ y_i] − Gᵀ Q⁻¹ h),  μ_post = Q⁻¹ (h − G ẑ),  h = Σ B_i⁻¹ y_i,

exactly: a BlockLowRank posterior of rank R' at O(N·R'² + R'³) per element. **The LRPD posterior
is kept as block-diagonal plus low rank, exact, its rank the sum of its inputs' ranks**;
`max_rank` truncates it (`compress_rank`, marginals kept exactly, cross-point terms of the
dropped directions lost: an approximation, off by default), and above 2N columns the dense form
is both exact and cheaper, so `fuse` switches to it. A `Dense` input sends the whole product
down the dense path (covariance-form Kalman updates, one LU solve per input).

`PointInfo` is information about single points (precision blocks and vectors, possibly
singular: a vehicle track's lateral constraint n nᵀ / σ²); it adds to Q and h, so it keeps the
block-low-rank form. `condition_points` conditions on points known exactly (Schur complement in
O(N·R²): Σ_r|k = B_r + L_r C_k⁻¹ L_rᵀ, C_k = I + L_kᵀ B_k⁻¹ L_k) or with isotropic noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from simbench.errors import ConfigError
from simbench.fusion.batched import blr_product
from simbench.fusion.laws import (
    BlockLowRank,
    Dense,
    Gaussian,
    block_apply,
    block_dense,
    det2,
    flat_mean,
    inv2,
    to_dense,
)


@dataclass(frozen=True, eq=False)
class PointInfo:
    """Gaussian information about single points: precision (E, N, 2, 2) 1/m² (symmetric PSD,
    zero where a point is not observed) and vector (E, N, 2) 1/m (precision · observed value)."""

    precision: np.ndarray
    vector: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.precision, np.float64)
        v = np.asarray(self.vector, np.float64)
        if p.ndim != 4 or p.shape[2:] != (2, 2) or v.shape != p.shape[:3]:
            raise ConfigError(
                f"PointInfo: precision must be (E, N, 2, 2) and vector (E, N, 2), got "
                f"{p.shape} and {v.shape}"
            )
        object.__setattr__(self, "precision", p)
        object.__setattr__(self, "vector", v)

    @classmethod
    def zeros(cls, elements: int, points: int) -> PointInfo:
        return cls(np.zeros((elements, points, 2, 2)), np.zeros((elements, points, 2)))

    @classmethod
    def known_points(cls, mask: Any, values: Any, noise_var: float) -> PointInfo:
        """Points `mask` (E, N) observed at `values` (E, N, 2) m with isotropic noise (m²)."""
        if not noise_var > 0:
            raise ConfigError(f"known_points: noise_var must be > 0 m², got {noise_var!r}")
        m = np.asarray(mask, bool)
        vals = np.asarray(values, np.float64).reshape(*m.shape, 2)
        prec = np.where(m[..., None, None], np.eye(2) / noise_var, 0.0)
        return cls(prec, np.where(m[..., None], vals / noise_var, 0.0))


def fuse(*laws: Gaussian, info: PointInfo | None = None, max_rank: int | None = None) -> Gaussian:
    """Posterior of the points given independent measurements `laws` (and point `info`).

    Every law has the same (E, 2N). BlockLowRank inputs give a BlockLowRank posterior (rank
    Σ R_i, or `max_rank` after `compress_rank`; dense once that rank exceeds 2N); a Dense input
    gives a Dense one. Raises ConfigError when a point gets no information at all.
    """
    if not laws:
        raise ConfigError("fuse needs at least one law")
    shape = laws[0].mean.shape
    for law in laws[1:]:
        if law.mean.shape != shape:
            raise ConfigError(f"fuse: laws have mean shapes {shape} and {law.mean.shape}")
    if info is not None and info.vector.shape != (shape[0], shape[1] // 2, 2):
        raise ConfigError(f"fuse: info has shape {info.vector.shape}, the laws {shape}")
    total_rank = sum(law.rank for law in laws)
    if all(isinstance(law, BlockLowRank) for law in laws) and total_rank <= shape[1]:
        out = _fuse_blocks([law for law in laws if isinstance(law, BlockLowRank)], info)
        if max_rank is not None and out.rank > max_rank:
            out = compress_rank(out, max_rank)
        return out
    return _fuse_dense([to_dense(law) for law in laws], info)


def observe_points(law: Gaussian, info: PointInfo) -> Gaussian:
    """`law` updated with point information (tracks, points seen with small noise)."""
    return fuse(law, info=info)


def _fuse_blocks(laws: list[BlockLowRank], info: PointInfo | None) -> BlockLowRank:
    """The block-low-rank product (module docstring), one compiled pass per element."""
    e, d = laws[0].mean.shape
    n = d // 2
    if info is None:
        prec, vec = np.zeros((0, n, 2, 2)), np.zeros((0, d))
    else:
        prec, vec = info.precision, info.vector.reshape(e, d)
    mean, block, factor, ok = blr_product(
        np.stack([law.block for law in laws]),
        np.stack([law.mean for law in laws]),
        _c(np.concatenate([law.factor for law in laws], axis=2)),
        np.concatenate([np.full(law.rank, k, np.int64) for k, law in enumerate(laws)]),
        _c(prec),
        _c(vec),
    )
    if not ok.all():
        for law in laws:
            _check_blocks(law.block)  # names a singular input block
        raise ConfigError("fuse: some point gets no information (its precision is singular)")
    return BlockLowRank(mean, block, factor, validate=False)


def _c(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _fuse_dense(laws: list[Dense], info: PointInfo | None) -> Dense:
    mean, cov = laws[0].mean, laws[0].cov
    d = mean.shape[1]
    for law in laws[1:]:
        s = cov + law.cov
        x = np.linalg.solve(s, np.concatenate([cov, (law.mean - mean)[..., None]], axis=2))
        mean = mean + np.einsum("eij,ej->ei", cov, x[:, :, d])
        cov = _sym(cov - cov @ x[:, :, :d])
    if info is not None:
        q = block_dense(info.precision)
        a = np.eye(d) + cov @ q  # (Σ⁻¹ + Q)⁻¹ = (I + ΣQ)⁻¹ Σ, no inverse of Σ
        target = mean + np.einsum("eij,ej->ei", cov, info.vector.reshape(mean.shape))
        x = np.linalg.solve(a, np.concatenate([cov, target[..., None]], axis=2))
        cov, mean = _sym(x[:, :, :d]), x[:, :, d]
    return Dense(mean, cov, validate=False)


def condition_points(law: Gaussian, mask: Any, values: Any, noise_var: float = 0.0) -> Gaussian:
    """`law` conditioned on the points `mask` (E, N) being `values` (E, N, 2) m.

    noise_var = 0: known exactly (Gaussian conditioning; those points get their values and a
    zero covariance, so the result is for reading, not for further products); > 0: observed
    with isotropic noise of that variance (m², a `PointInfo` product).
    """
    if noise_var > 0:
        return fuse(law, info=PointInfo.known_points(mask, values, noise_var))
    k = np.asarray(mask, bool)
    vals = flat_mean(np.asarray(values, np.float64).reshape(*k.shape, 2))
    coord = np.repeat(k, 2, axis=1)
    if isinstance(law, Dense):
        return _condition_dense(law, coord, vals)
    dev = np.where(coord, vals - law.mean, 0.0)
    known_q = np.where(
        k[..., None, None], inv2(np.where(k[..., None, None], law.block, np.eye(2))), 0.0
    )
    mean = np.where(coord, vals, law.mean)
    factor = law.factor
    if law.rank:
        ql = block_apply(known_q, factor)
        cap = np.eye(law.rank) + np.swapaxes(factor, 1, 2) @ ql
        v = np.einsum("edr,ed->er", ql, dev)
        w = np.linalg.solve(cap, v[..., None])[..., 0]
        mean = np.where(coord, vals, law.mean + np.einsum("edr,er->ed", factor, w))
        chol = np.linalg.cholesky(0.5 * (cap + np.swapaxes(cap, 1, 2)))
        factor = np.swapaxes(np.linalg.solve(chol, np.swapaxes(factor, 1, 2)), 1, 2)
        factor = np.where(coord[..., None], 0.0, factor)
    block = np.where(k[..., None, None], 0.0, law.block)
    return BlockLowRank(mean, block, factor, validate=False)


def _condition_dense(law: Dense, coord: np.ndarray, vals: np.ndarray) -> Dense:
    """Schur complement with per-element masks: the unknown rows of Σ_kk replaced by I."""
    d = law.dim
    both = coord[:, :, None] & coord[:, None, :]
    s_kk = np.where(both, law.cov, 0.0)
    s_kk[:, np.arange(d), np.arange(d)] += ~coord
    cov_k = np.where(coord[:, None, :], law.cov, 0.0)  # Σ M_k
    dev = np.where(coord, vals - law.mean, 0.0)
    x = np.linalg.solve(s_kk, np.concatenate([np.swapaxes(cov_k, 1, 2), dev[..., None]], 2))
    mean = law.mean + np.einsum("eij,ej->ei", cov_k, x[:, :, d])
    cov = law.cov - cov_k @ x[:, :, :d]
    cov = np.where(coord[:, :, None] | coord[:, None, :], 0.0, _sym(cov))
    return Dense(np.where(coord, vals, mean), cov, validate=False)


def compress_rank(law: BlockLowRank, max_rank: int) -> BlockLowRank:
    """Keep the `max_rank` directions of L with the largest signal-to-block ratio (eigenvectors
    of Lᵀ B⁻¹ L) and move the rest into the blocks: per-point marginals stay exact, the dropped
    directions' correlations between points are lost. An approximation (module docstring)."""
    if max_rank < 0:
        raise ConfigError(f"compress_rank: max_rank must be >= 0, got {max_rank}")
    if law.rank <= max_rank:
        return law
    e, d = law.mean.shape
    q = inv2(_check_blocks(law.block))
    gram = np.swapaxes(law.factor, 1, 2) @ block_apply(q, law.factor)
    _, vecs = np.linalg.eigh(0.5 * (gram + np.swapaxes(gram, 1, 2)))
    rotated = law.factor @ vecs[:, :, ::-1]
    keep, drop = rotated[:, :, :max_rank], rotated[:, :, max_rank:]
    rows = drop.reshape(e, d // 2, 2, -1)
    block = law.block + rows @ np.swapaxes(rows, -1, -2)
    return BlockLowRank(law.mean, _sym(block), np.ascontiguousarray(keep), validate=False)


def to_block_low_rank(law: Gaussian, rank: int) -> BlockLowRank:
    """`law` as blocks plus exactly `rank` factor columns, per-point marginals exact: a
    block-low-rank law of lower rank is padded with zero columns (exact), a higher one
    compressed (`compress_rank`), a dense one split into its top-`rank` eigenpairs L and the
    blocks B_i = Σ_ii − L_i L_iᵀ (positive semi-definite, since Σ − L Lᵀ is). The form the env's
    map estimate carries (per-point marginals plus low-rank rows)."""
    if rank < 0:
        raise ConfigError(f"to_block_low_rank: rank must be >= 0, got {rank}")
    if isinstance(law, BlockLowRank):
        out = compress_rank(law, rank)
        pad = np.zeros((*out.factor.shape[:2], rank - out.rank))
        return BlockLowRank(
            out.mean, out.block, np.concatenate([out.factor, pad], 2), validate=False
        )
    e, d = law.mean.shape
    n = d // 2
    vals, vecs = np.linalg.eigh(law.cov)
    top = min(rank, d)
    factor = np.zeros((e, d, rank))
    factor[:, :, :top] = (
        vecs[:, :, ::-1][:, :, :top] * np.sqrt(np.maximum(vals[:, ::-1][:, :top], 0.0))[:, None, :]
    )
    rows = factor.reshape(e, n, 2, rank)
    blocks = law.cov.reshape(e, n, 2, n, 2)[:, np.arange(n), :, np.arange(n), :].transpose(
        1, 0, 2, 3
    )
    return BlockLowRank(
        law.mean, _sym(blocks - rows @ np.swapaxes(rows, -1, -2)), factor, validate=False
    )


def observe_linear(law: Gaussian, h: Any, y: Any, noise: Any) -> Dense:
    """`law` (as the prior of x) updated with y = H x + e, e ~ N(0, noise): the Kalman update.

    h: (E, M, 2N); y: (E, M) m; noise: (E, M, M) m², positive definite. Rows of H that are zero,
    with y = 0 and a unit noise row uncorrelated with the others, add nothing: the padding that
    batches elements with different numbers of rows.
    """
    prior = to_dense(law)
    h = np.asarray(h, np.float64)
    y = np.asarray(y, np.float64)
    noise = np.asarray(noise, np.float64)
    ph = prior.cov @ np.swapaxes(h, 1, 2)  # (E, 2N, M)
    s = h @ ph + noise
    innov = y - np.einsum("emd,ed->em", h, prior.mean)
    x = np.linalg.solve(s, np.concatenate([np.swapaxes(ph, 1, 2), innov[..., None]], axis=2))
    d = prior.dim
    mean = prior.mean + np.einsum("edm,em->ed", ph, x[:, :, d])
    cov = _sym(prior.cov - ph @ x[:, :, :d])
    return Dense(mean, cov, validate=False)


def _check_blocks(block: np.ndarray) -> np.ndarray:
    if (det2(block) <= 0).any() or (block[..., 0, 0] <= 0).any():
        raise ConfigError(
            "fuse: a law has a singular 2 x 2 block (a point known exactly?); condition with "
            "noise_var > 0 to fuse further"
        )
    return block


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))
