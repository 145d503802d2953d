"""Gauge- and rotation-invariant per-point features of a map element's covariance.

An LRPD covariance Σ = D + κ·L·Lᵀ is the same for L and L·Q (Q orthogonal), so the raw rows
of L are a gauge the predictor cannot read. Everything here is a function of Σ alone, and it
is projected on the element's own tangent t_i and normal n_i at each point, so it is also
invariant to rotating the scene: the features are plain scalars that need no rotation into
an agent's frame.

Per point i (columns of `invariant_features`, `INVARIANT_NAMES`):
- s_t, s_n: standard deviations along the tangent and the normal, metres;
- ρ_tn: the tangent–normal correlation of the point's 2 × 2 marginal;
- ρ_nn(1), ρ_tt(1): correlation of the normal (tangent) displacements of point i and its
  next point (the previous one for the last point) — the cross-covariance of neighbours;
- ρ_nn(5): the same for the normal displacement 5 points along (back for the last points):
  how far the noise stays rigid along the line, which is what an iid head cannot express.

A certain map (zero covariance) has all features zero; so do correlations of a point with
zero variance.
"""

from __future__ import annotations

import numpy as np

INVARIANT_NAMES = ("s_t", "s_n", "rho_tn", "rho_nn1", "rho_tt1", "rho_nn5")
INVARIANT_DIM = len(INVARIANT_NAMES)
_FAR_LAG = 5
_EPS = 1e-9


def tangents(mean: np.ndarray) -> np.ndarray:
    """Unit tangents (E, N, 2) of polylines `mean` (E, N, 2): central differences, one-sided
    at the ends; (1, 0) where a polyline is degenerate."""
    if mean.shape[1] < 2:
        out = np.zeros_like(mean)
        out[..., 0] = 1.0
        return out
    d = np.empty_like(mean)
    d[:, 1:-1] = mean[:, 2:] - mean[:, :-2]
    d[:, 0] = mean[:, 1] - mean[:, 0]
    d[:, -1] = mean[:, -1] - mean[:, -2]
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    flat = norm[..., 0] < 1e-9
    d = d / np.maximum(norm, 1e-9)
    d[flat] = (1.0, 0.0)
    return d


def _partner(n: int, lag: int) -> np.ndarray:
    """For each point the index `lag` ahead, or `lag` behind where that falls off the end."""
    idx = np.arange(n)
    ahead = idx + lag
    behind = np.maximum(idx - lag, 0)
    return np.where(ahead < n, ahead, behind)


def invariant_features(mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(E, N, 6) float32 invariant features (see the module docstring).

    mean: (E, N, 2) metres; cov: (E, 2N, 2N) m², the dense covariance of each element with
    coordinates flattened (x1, y1, …, xN, yN).
    """
    mean = np.asarray(mean, np.float64)
    cov = np.asarray(cov, np.float64)
    e, n = mean.shape[:2]
    if e == 0:
        return np.zeros((0, n, INVARIANT_DIM), np.float32)
    blocks = cov.reshape(e, n, 2, n, 2).transpose(0, 1, 3, 2, 4)  # (E, N, N, 2, 2)
    idx = np.arange(n)

    def form(u: np.ndarray, v: np.ndarray, j: np.ndarray) -> np.ndarray:
        return np.einsum("eni,enij,enj->en", u, blocks[:, idx, j], v[:, j])

    return _features(mean, form)


def invariant_features_lowrank(mean: np.ndarray, rows: np.ndarray, diag: np.ndarray) -> np.ndarray:
    """`invariant_features` of Σ = diag(D) + L·Lᵀ without forming the 2N × 2N matrix: the
    quadratic forms uᵢᵀ Σᵢⱼ vⱼ from the factor rows projected on u and v (equal up to rounding).

    mean: (E, N, 2) metres; rows: (E, N, 2, R) the rows of L per point coordinate, metres;
    diag: (E, N, 2) D per point coordinate, m².
    """
    mean = np.asarray(mean, np.float64)
    rows = np.asarray(rows, np.float64)
    diag = np.asarray(diag, np.float64)
    e, n = mean.shape[:2]
    if e == 0:
        return np.zeros((0, n, INVARIANT_DIM), np.float32)
    idx = np.arange(n)
    projected: dict[int, np.ndarray] = {}  # id(u) -> (E, N, R) uᵢᵀ Lᵢ, u is t or n

    def project(u: np.ndarray) -> np.ndarray:
        if id(u) not in projected:
            projected[id(u)] = np.einsum("eni,enir->enr", u, rows)
        return projected[id(u)]

    def form(u: np.ndarray, v: np.ndarray, j: np.ndarray) -> np.ndarray:
        out = np.einsum("enr,enr->en", project(u), project(v)[:, j])
        same = j == idx  # D only where a point is its own partner
        out[:, same] += (u * diag * v).sum(-1)[:, same]
        return out

    return _features(mean, form)


def _features(mean: np.ndarray, form) -> np.ndarray:
    """The features from `form(u, v, j)`: (E, N) uᵢᵀ Σ(i, j[i]) v_j[i] for directions u, v
    (E, N, 2) and partner indices j (N,)."""
    n = mean.shape[1]
    idx = np.arange(n)
    t = tangents(mean)
    nrm = np.stack([-t[..., 1], t[..., 0]], -1)
    var_t, var_n = form(t, t, idx), form(nrm, nrm, idx)
    c_tn = form(t, nrm, idx)
    s_t, s_n = np.sqrt(np.maximum(var_t, 0.0)), np.sqrt(np.maximum(var_n, 0.0))

    def corr(u: np.ndarray, s: np.ndarray, lag: int) -> np.ndarray:
        j = _partner(n, lag)
        return form(u, u, j) / (s * s[:, j] + _EPS)

    out = np.stack(
        [
            s_t,
            s_n,
            c_tn / (s_t * s_n + _EPS),
            corr(nrm, s_n, 1),
            corr(t, s_t, 1),
            corr(nrm, s_n, _FAR_LAG),
        ],
        -1,
    )
    return np.clip(out, -50.0, 50.0).astype(np.float32)


def diagonal_only(cov: np.ndarray) -> np.ndarray:
    """The diagonal of each covariance (E, 2N, 2N) as a dense diagonal matrix: the iid
    (per-coordinate independent) version of Σ."""
    cov = np.asarray(cov)
    return np.einsum("eij,ij->eij", cov, np.eye(cov.shape[-1]))


def principal_factor(cov: np.ndarray, rank: int) -> np.ndarray:
    """(E, N, 2, R) float32, per point the rows of F = V_R·diag(√λ_R), the R leading
    eigenpairs of each covariance (E, 2N, 2N) m²: Σ − F·Fᵀ is positive semi-definite, so F is
    a low-rank factor (the rows a sample-based encoder draws the structure from) whose
    residual marginals are valid. Each column's largest entry is made positive (the factor is
    then a function of Σ, up to ties of eigenvalues). R larger than 2N is padded with zeros."""
    cov = np.asarray(cov, np.float64)
    e, n2 = cov.shape[0], cov.shape[-1]
    out = np.zeros((e, n2, rank))
    if e and rank:
        lam, vec = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
        r = min(rank, n2)
        lam, vec = lam[:, ::-1][:, :r], vec[:, :, ::-1][:, :, :r]
        big = np.take_along_axis(vec, np.abs(vec).argmax(1)[:, None], 1)
        vec = vec * np.where(big < 0, -1.0, 1.0)
        out[:, :, :r] = vec * np.sqrt(np.maximum(lam, 0.0))[:, None]
    return out.reshape(e, n2 // 2, 2, rank).astype(np.float32)
