"""Carrying a posterior to a later frame: the rigid ego-motion transform and the re-parametrisation
onto the new frame's points.

`carry` is exact: the ground truth is fixed in the world and the ego pose known, so a posterior
made in the ego frame of `seen_at` is the same law in the frame of `pose` after the rigid map
p ↦ p·M + t (row vectors, M = R(yaw_seen)ᵀ R(yaw), as `simbench.env.map_estimators.carry_map`):
means move, each 2 × 2 block becomes Mᵀ B M and each point's rows of L become Mᵀ l. The
block-low-rank form is kept.

A clipped element slides through the patch (the ego moves ≈ 6 m per keyframe, the points are
≈ 3 m apart), so the new frame's N points are other samples of the same world line. The carried
posterior then enters the new frame as a *linear observation* of the new points: each old point
at fractional position t (between new points ⌊t⌋ and ⌊t⌋ + 1, `project_points`) is modelled as
the linear interpolation of its two neighbours, μ_old = H x_new + e, e ~ N(0, Σ_old) restricted
to the old points that lie within the new element's extent (dropping the others is an exact
marginal). The model is exact on straight lines; across a bend it is off by the sagitta of
the segment, ≈ h·θ/8 for a segment h long turning by θ at its ends (`sagitta_bound`: 2.5 cm at
h = 3 m, θ = 0.07 rad; tens of cm at a kerb's corner), so old points on segments whose bound
exceeds a tolerance are dropped too (`simbench.fusion.recursive.FusionConfig.interp_tol`). The
update itself (`simbench.fusion.product.observe_linear`) is exact and dense.
"""

from __future__ import annotations

import numpy as np

from simbench.errors import ConfigError
from simbench.fusion.batched import rotate_law
from simbench.fusion.laws import BlockLowRank, Dense, Gaussian, covariance
from simbench.geometry import rotation


def rigid_map(seen_at: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M (2, 2), t (2,)) with p_pose = p_seen @ M + t for row-vector points (metres)."""
    seen_at = np.asarray(seen_at, np.float64)
    pose = np.asarray(pose, np.float64)
    m = rotation(float(seen_at[2])).T @ rotation(float(pose[2]))
    t = (seen_at[:2] - pose[:2]) @ rotation(float(pose[2]))
    return m, t


def carry(law: Gaussian, seen_at: np.ndarray, pose: np.ndarray) -> Gaussian:
    """`law`, made in the ego frame of `seen_at` (x, y, yaw), in the ego frame of `pose`."""
    m, t = rigid_map(seen_at, pose)
    e, d = law.mean.shape
    n = d // 2
    mean = (law.mean.reshape(e, n, 2) @ m + t).reshape(e, d)
    if isinstance(law, Dense):
        big = np.kron(np.eye(n), m)  # p ↦ p·M on every point, as a (2N, 2N) map of row vectors
        return Dense(mean, big.T @ law.cov @ big, validate=False)
    block, factor = rotate_law(
        np.ascontiguousarray(law.block), np.ascontiguousarray(law.factor), np.ascontiguousarray(m)
    )
    return BlockLowRank(mean, block, factor, validate=False)


def project_points(
    points: np.ndarray, line: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest positions on polylines `line` (..., N, 2) of `points` (..., P, 2) (same batch).

    Returns t (..., P): fractional point index in [0, N − 1] (t = i + f is the point
    (1 − f)·line[i] + f·line[i + 1]); dist (..., P): metres to that position; inside (..., P):
    the foot lies on the polyline, not beyond one of its ends (there t is 0 or N − 1 and dist
    the distance to that end).
    """
    a = line[..., None, :-1, :]
    seg = line[..., None, 1:, :] - a
    len2 = np.maximum((seg * seg).sum(-1), 1e-18)
    raw = ((points[..., :, None, :] - a) * seg).sum(-1) / len2  # (..., P, N − 1)
    f = np.clip(raw, 0.0, 1.0)
    dist2 = ((points[..., :, None, :] - a - f[..., None] * seg) ** 2).sum(-1)
    best = dist2.argmin(-1)[..., None]
    fb = np.take_along_axis(f, best, -1)[..., 0]
    rb = np.take_along_axis(raw, best, -1)[..., 0]
    best = best[..., 0]
    last = line.shape[-2] - 2
    inside = ~(((best == 0) & (rb < -1e-9)) | ((best == last) & (rb > 1 + 1e-9)))
    dist = np.sqrt(np.take_along_axis(dist2, best[..., None], -1)[..., 0])
    return best + fb, dist, inside


def sagitta_bound(line: np.ndarray) -> np.ndarray:
    """(..., N − 1) bound h·θ/8 (m) on how far a segment of `line` (..., N, 2) is from the line
    it samples: h the segment's length, θ the larger turning angle at its two ends."""
    d = line[..., 1:, :] - line[..., :-1, :]
    h = np.linalg.norm(d, axis=-1)
    u = d / np.maximum(h, 1e-12)[..., None]
    cos = np.clip((u[..., 1:, :] * u[..., :-1, :]).sum(-1), -1.0, 1.0)
    turn = np.arccos(cos)  # (..., N − 2) at the interior points
    pad = np.zeros((*turn.shape[:-1], 1))
    at = np.concatenate([pad, turn, pad], -1)  # (..., N) per point, 0 at the ends
    return h * np.maximum(at[..., :-1], at[..., 1:]) / 8.0


def interpolation_rows(t: np.ndarray, valid: np.ndarray, num_points: int) -> np.ndarray:
    """H (E, 2M, 2N): row pair m interpolates the N new points at fractional index t[:, m].

    t: (E, M) in [0, N − 1]; valid: (E, M) bool, invalid rows are zero (padding).
    """
    e, m = t.shape
    lo = np.clip(np.floor(t).astype(np.int64), 0, num_points - 2)
    f = t - lo
    w = np.zeros((e, m, num_points))
    ee, mm = np.meshgrid(np.arange(e), np.arange(m), indexing="ij")
    w[ee, mm, lo] = 1.0 - f
    w[ee, mm, lo + 1] += f
    w = np.where(valid[..., None], w, 0.0)
    h = np.zeros((e, m, 2, num_points, 2))
    h[..., 0, :, 0] = w
    h[..., 1, :, 1] = w
    return h.reshape(e, 2 * m, 2 * num_points)


def as_observation(
    carried: Gaussian, t: np.ndarray, valid: np.ndarray, num_points: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The carried posterior as a linear observation (H, y, noise) of the new points.

    carried: E posteriors of M old points each, already in the new frame (`carry`); t (E, M)
    their fractional positions along the new elements, valid (E, M) which lie within them.
    Invalid rows become padding (zero H row, y = 0, unit uncorrelated noise) so the result goes
    straight into `observe_linear`.
    """
    e, d_old = carried.mean.shape
    if t.shape != (e, d_old // 2) or valid.shape != t.shape:
        raise ConfigError(f"as_observation: t and valid must be (E, M) = {(e, d_old // 2)}")
    coord = np.repeat(valid, 2, axis=1)
    h = interpolation_rows(t, valid, num_points)
    y = np.where(coord, carried.mean, 0.0)
    cov = covariance(carried)
    noise = np.where(coord[:, :, None] & coord[:, None, :], cov, 0.0)
    noise[:, np.arange(d_old), np.arange(d_old)] += ~coord
    return h, y, noise
