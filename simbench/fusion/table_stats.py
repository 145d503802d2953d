"""Scores of fused elements for the fusion table, summed per cluster, with bootstrap intervals.

Per element (its posterior, the ground truth, which points are free and which are far):

- far / all RMSE: √(mean ‖μ_i − g_i‖²) over the far / all free points, m (Euclidean per point);
- NLL: −log N(g; μ, Σ) of the marginal on the free points, nats per coordinate;
- Mahalanobis²: (g − μ)ᵀ Σ⁻¹ (g − μ) on the free points per coordinate (1 when calibrated);
- coverage: the fraction of free points inside their 95 % marginal ellipse (χ²₂ = 5.991).

Free points are those not conditioned on. Elements are grouped in clusters of consecutive
keyframes (the noise is correlated in time, so keyframes are not independent samples); every
score is a ratio of cluster sums, and its 95 % interval the percentile interval of that ratio
over clusters resampled with replacement (explicit generator). Cells of one dataset share the
resampled clusters, so differences between cells (the gains) get paired intervals.
"""

from __future__ import annotations

import numpy as np

from simbench.fusion.laws import Dense, inv2, log_det_and_quad, marginals

CHI2_2_95 = 5.991464547107979  # 95 % quantile of χ² with 2 degrees of freedom
STATS = ("far_sq", "far_n", "all_sq", "all_n", "nll", "dims", "maha", "cover", "cover_n", "n")


def element_stats(post: Dense, gt: np.ndarray, free: np.ndarray, far: np.ndarray) -> np.ndarray:
    """(E, len(STATS)) per-element sums; post E elements, gt (E, N, 2), free/far (E, N) bool."""
    e, n = free.shape
    mean = post.mean.reshape(e, n, 2)
    err2 = ((mean - gt) ** 2).sum(-1)
    far = far & free
    log_det, quad, dims = log_det_and_quad(post, gt, free)
    nll = 0.5 * (dims * np.log(2 * np.pi) + log_det + quad)
    marg = marginals(post)
    marg = np.where(free[..., None, None], marg, np.eye(2))
    r = np.where(free[..., None], gt - mean, 0.0)
    m2 = np.einsum("ena,enab,enb->en", r, inv2(marg), r)
    out = np.stack(
        [
            (err2 * far).sum(1),
            far.sum(1),
            (err2 * free).sum(1),
            free.sum(1),
            nll,
            dims,
            quad,
            ((m2 <= CHI2_2_95) & free).sum(1),
            free.sum(1),
            np.ones(e),
        ],
        1,
    )
    return out.astype(np.float64)


def summarise(sums: np.ndarray, draws: np.ndarray) -> dict[str, object]:
    """Scores with 95 % intervals from cluster sums (C, len(STATS)) and bootstrap draws (B, C)
    of cluster indices."""
    boot = sums[draws].sum(1)  # (B, len(STATS))
    total = sums.sum(0)
    out: dict[str, object] = {"n_elements": int(total[9]), "n_far_points": int(total[1])}
    for name, value in _scores(total[None]).items():
        ci = np.percentile(_scores(boot)[name], [2.5, 97.5])
        out[name] = {"value": _round(value[0]), "ci95": [_round(ci[0]), _round(ci[1])]}
    return out


def gain(a: np.ndarray, b: np.ndarray, draws: np.ndarray) -> dict[str, object]:
    """1 − far_rmse(a) / far_rmse(b) with a paired 95 % interval (a, b: cluster sums)."""

    def ratio(sa: np.ndarray, sb: np.ndarray) -> np.ndarray:
        return 1.0 - _scores(sa)["far_rmse"] / _scores(sb)["far_rmse"]

    value = ratio(a.sum(0)[None], b.sum(0)[None])[0]
    ci = np.percentile(ratio(a[draws].sum(1), b[draws].sum(1)), [2.5, 97.5])
    return {"value": _round(value), "ci95": [_round(ci[0]), _round(ci[1])]}


def _scores(t: np.ndarray) -> dict[str, np.ndarray]:
    with np.errstate(invalid="ignore", divide="ignore"):
        return {
            "far_rmse": np.sqrt(t[:, 0] / t[:, 1]),
            "all_rmse": np.sqrt(t[:, 2] / t[:, 3]),
            "nll_per_dim": t[:, 4] / t[:, 5],
            "maha_per_dim": t[:, 6] / t[:, 5],
            "coverage95": t[:, 7] / t[:, 8],
        }


def _round(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 5)
