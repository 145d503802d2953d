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
    t = tangents(mean)
    nrm = np.stack([-t[..., 1], t[..., 0]], -1)
    idx = np.arange(n)
    own = blocks[:, idx, idx]  # (E, N, 2, 2)
    var_t = np.einsum("eni,enij,enj->en", t, own, t)
    var_n = np.einsum("eni,enij,enj->en", nrm, own, nrm)
    c_tn = np.einsum("eni,enij,enj->en", t, own, nrm)
    s_t, s_n = np.sqrt(np.maximum(var_t, 0.0)), np.sqrt(np.maximum(var_n, 0.0))

    def corr(u: np.ndarray, lag: int) -> np.ndarray:
        j = _partner(n, lag)
        cross = np.einsum("eni,enij,enj->en", u, blocks[:, idx, j], u[:, j])
        s = np.sqrt(np.maximum(np.einsum("eni,enij,enj->en", u, own, u), 0.0))
        return cross / (s * s[:, j] + _EPS)

    out = np.stack(
        [s_t, s_n, c_tn / (s_t * s_n + _EPS), corr(nrm, 1), corr(t, 1), corr(nrm, _FAR_LAG)], -1
    )
    return np.clip(out, -50.0, 50.0).astype(np.float32)


def diagonal_only(cov: np.ndarray) -> np.ndarray:
    """The diagonal of each covariance (E, 2N, 2N) as a dense diagonal matrix: the iid
    (per-coordinate independent) version of Σ."""
    cov = np.asarray(cov)
    return np.einsum("eij,ij->eij", cov, np.eye(cov.shape[-1]))
