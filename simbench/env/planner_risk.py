"""The planner's risks: collision against the forecast mixture and lane departure under
samples of the map distribution (see `simbench.env.planner`)."""

from __future__ import annotations

import numpy as np

from simbench.env.planner_path import point_segment_distance_sq
from simbench.roads.types import MapClass


def _cover_radius(length: np.ndarray | float, width: np.ndarray | float) -> np.ndarray:
    """Radius of three equal discs at −L/3, 0, +L/3 that cover an L × W box."""
    return np.hypot(np.asarray(length) / 6.0, np.asarray(width) / 2.0)


def _discs(centres: np.ndarray, direction: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Three disc centres (..., 3, 2) at −L/3, 0, +L/3 along unit `direction` (..., 2)."""
    offsets = np.array([-1.0, 0.0, 1.0]) / 3.0
    along = offsets[:, None] * (length[..., None, None] * direction[..., None, :])
    return centres[..., None, :] + along


def _norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis (of size 2), without `np.linalg.norm`'s overhead."""
    return np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])


def _directions(paths: np.ndarray) -> np.ndarray:
    """Unit heading (..., T, 2) along paths (..., T, 2) from the previous point (the first
    from the second step), (1, 0) where the path stands still."""
    d = np.diff(paths, axis=-2)
    d = np.concatenate([d[..., :1, :], d], axis=-2)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    unit = np.where(n > 1e-6, d / np.maximum(n, 1e-12), np.array([1.0, 0.0]))
    return unit


def collision_risk(
    paths: np.ndarray,
    obs: dict[str, np.ndarray],
    length: float,
    width: float,
    margin: float,
    reference: np.ndarray | None = None,
) -> np.ndarray:
    """Risk (C,) of the candidates `paths` (C, T, 2) against the forecast mixture in `obs`:
    the most overlapping (agent, mode) probability mass at one time, which exceeds 1 where
    several agents are close (`simbench.env.planner`).

    An agent that stays put has no direction in its forecast: its heading is taken from
    ``obs["agent_state"]`` when the observation has it, else from the `reference` path (P, 2)
    at its nearest point (vehicles stand along the road), else it is one disc of half its
    diagonal."""
    mask = np.asarray(obs["agent_mask"]) > 0
    # Followers are theirs to avoid (SUMO drives them to keep their gap; nuPlan's at-fault
    # convention): counted, they make braking for the car ahead look dangerous.
    mask &= np.asarray(obs["forecast_loc"])[:, 0, 0, 0] >= -0.5 * length
    c, t = paths.shape[:2]
    if not mask.any():
        return np.zeros(c)
    loc = np.asarray(obs["forecast_loc"], np.float64)[mask][:, :, :t]  # (A, K, T, 2)
    prob = np.asarray(obs["forecast_prob"], np.float64)[mask]  # (A, K)
    scale = np.asarray(obs["forecast_scale"], np.float64)[mask][:, :, :t]
    size = np.asarray(obs["agent_size"], np.float64)[mask]  # (A, 2)
    # Agents that never come near any candidate (at 10 scales) cannot matter.
    reach = _norm(paths[None, None] - loc[:, :, None])  # (A, K, C, T)
    near = (reach - 10.0 * _norm(scale)[:, :, None] - length - size[:, None, None, None, 0]).min(
        axis=(1, 2, 3)
    ) < 0.0
    if not near.any():
        return np.zeros(c)
    loc, prob, scale, size = loc[near], prob[near], scale[near], size[near]
    # Modes of negligible probability (constant velocity pads K with zero-probability
    # copies) are dropped: one flat axis of (agent, mode) pairs.
    a_idx, k_idx = np.nonzero(prob > 1e-3)
    loc, scale = loc[a_idx, k_idx][:, None], scale[a_idx, k_idx][:, None]
    prob, size = prob[a_idx, k_idx][:, None], size[a_idx]
    near = near.nonzero()[0][a_idx]
    ego_dir = _directions(paths)  # (C, T, 2)
    ego = _discs(paths, ego_dir, np.full((c, t), length))  # (C, T, 3, 2)
    moved = np.linalg.norm(loc[:, :, -1] - loc[:, :, 0], axis=-1) > 0.5  # (A, K)
    agent_dir = _directions(loc)  # (A, K, T, 2)
    known = moved.copy()
    still = _still_heading(obs, mask, near, loc, reference)  # (A', 2) or None
    if still is not None:
        agent_dir = np.where(moved[..., None, None], agent_dir, still[:, None, None])
        known[:] = True
    agent_len = np.where(known[..., None], size[:, None, None, 0], 0.0) * np.ones((1, 1, t))
    other = _discs(loc, agent_dir, agent_len)  # (A, K, T, 3, 2)
    radius = np.where(
        known,
        _cover_radius(size[:, None, 0], size[:, None, 1]),
        0.5 * np.hypot(size[:, None, 0], size[:, None, 1]),
    )
    # Gaps between all disc pairs: (C, A, K, T, 3, 3).
    # The square root after the min over the 3 × 3 pairs, per axis: no (…, 2) temporaries.
    dx = ego[:, None, None, :, :, None, 0] - other[None, :, :, :, None, :, 0]
    dy = ego[:, None, None, :, :, None, 1] - other[None, :, :, :, None, :, 1]
    dist = np.sqrt((dx * dx + dy * dy).min(axis=(-1, -2)))  # (C, A, K, T)
    gap = dist - _cover_radius(length, width) - radius[None, :, :, None] - margin
    centre = paths[:, None, None] - loc[None]  # (C, A, K, T, 2)
    u = centre / np.maximum(_norm(centre), 1e-6)[..., None]
    b = np.sqrt(((u * scale[None]) ** 2).sum(-1)) + 1e-3
    # Overlapping discs: 1 plus the depth (m), so that driving deeper into a car that the
    # (conservative) discs already touch still costs more than standing.
    p = np.where(gap <= 0.0, 1.0 - gap, np.exp(-np.maximum(gap, 0.0) / b))
    risk = (p * prob[None, :, :, None]).sum(axis=(1, 2))  # (C, T)
    return risk.max(1)


def _still_heading(
    obs: dict[str, np.ndarray],
    mask: np.ndarray,
    near: np.ndarray,
    loc: np.ndarray,
    reference: np.ndarray | None,
) -> np.ndarray | None:
    """Unit headings (A, 2) for agents whose forecast does not move (see `collision_risk`)."""
    if "agent_state" in obs:
        yaw = np.asarray(obs["agent_state"], np.float64)[mask][near, 2]
        return np.stack([np.cos(yaw), np.sin(yaw)], -1)
    if reference is None or len(reference) < 2:
        return None
    tangent = np.gradient(reference, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    j = np.linalg.norm(loc[:, 0, :1] - reference[None], axis=-1).argmin(1)  # (A,)
    return tangent[j]


def departure_risk(
    paths: np.ndarray,
    points: np.ndarray,
    classes: np.ndarray,
    obs: dict[str, np.ndarray],
    mask: np.ndarray,
    length: float,
    width: float,
    margin: float,
    samples: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Departure risk (C,) in [0, 1]: over map samples, the mean of 1 − t/T for the first time
    t at which a candidate's discs touch a sampled boundary (0 where they never do)."""
    c = len(paths)
    keep = classes == MapClass.BOUNDARY
    if not keep.any():
        return np.zeros(c)
    mean = points[keep]  # (B, N, 2)
    cov = np.asarray(obs["map_point_cov"], np.float64)[mask][keep]  # (B, N, 2, 2)
    lowrank = np.asarray(obs["map_lowrank"], np.float64)[mask][keep]  # (B, N, 2, R)
    var = np.stack([cov[..., 0, 0], cov[..., 1, 1]], -1)
    diag = np.maximum(var - (lowrank**2).sum(-1), 0.0)  # D per coordinate (B, N, 2)
    std = np.sqrt(np.maximum(var, 0.0))
    # Every other 0.1 s step: the three covering discs span 5.7 m along the path, more than
    # the ego moves in 0.2 s, so no crossing of a boundary falls between two samples.
    sub = paths[:, 1::2]
    ego = _discs(sub, _directions(sub), np.full(sub.shape[:2], length)).reshape(-1, 2)
    threshold = float(_cover_radius(length, width)) + margin
    # Prune (ego disc, segment) pairs out of reach even 4 sigma away from the mean map: only
    # the pairs left are measured in every sample (a few per disc instead of every segment).
    a, b = mean[:, :-1].reshape(-1, 2), mean[:, 1:].reshape(-1, 2)  # (G, 2) every segment
    seg_sigma = np.maximum(std[:, :-1].max(-1), std[:, 1:].max(-1)).reshape(-1)  # (G,)
    reach = threshold + 4.0 * seg_sigma + 0.5
    steps = sub.shape[1]
    pi, gi, d_pair = _near_pairs(ego.reshape(c, steps, -1, 2), a, b, reach)
    if len(pi) == 0:
        return np.zeros(c)
    if not std.any():  # a deterministic map: one "sample", the mean
        near = d_pair[None] < threshold * threshold  # (1, M)
    else:
        el, seg = np.divmod(gi, mean.shape[1] - 1)
        rank = lowrank.shape[-1]
        z1 = rng.standard_normal((samples, *mean.shape))
        z2 = rng.standard_normal((samples, len(mean), rank))
        x = mean + np.sqrt(diag) * z1 + np.einsum("bnkr,sbr->sbnk", lowrank, z2)  # (S, B, N, 2)
        sa, sb = x[:, el, seg], x[:, el, seg + 1]  # (S, M, 2)
        near = point_segment_distance_sq(ego[pi][None], sa, sb) < threshold * threshold
    s_idx, m_idx = np.nonzero(near)
    hit_disc = np.zeros((len(near), len(ego)), bool)  # (S, P)
    hit_disc[s_idx, pi[m_idx]] = True
    hit = hit_disc.reshape(len(near), c, steps, -1).any(-1)  # (S, C, T')
    # Weighted by how early the road is left: 1 at once, → 0 at the horizon, so that where
    # leaving is unavoidable (a dead end ahead) braking still lowers the risk.
    first = hit.argmax(-1)
    return np.where(hit.any(-1), 1.0 - first / steps, 0.0).mean(0)


def _near_pairs(
    discs: np.ndarray, a: np.ndarray, b: np.ndarray, reach: np.ndarray, chunk: int = 4
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (disc, segment) pairs closer than `reach` (G,) metres, and their squared distances.

    discs: (C, T, K, 2) disc centres (flattened in this order for the returned disc index);
    a, b: (G, 2) segment ends. Segments whose bounding box is out of reach of the bounding
    box of a chunk of `chunk` time steps are skipped before any exact distance is taken:
    the candidates run along one path, so each chunk sees only the boundary next to it.
    """
    c, t, k, _ = discs.shape
    index = np.arange(c * t * k).reshape(c, t, k)
    seg_lo, seg_hi = np.minimum(a, b), np.maximum(a, b)
    pis, gis, ds = [], [], []
    for t0 in range(0, t, chunk):
        pts = discs[:, t0 : t0 + chunk].reshape(-1, 2)
        lo, hi = pts.min(0), pts.max(0)
        gap = np.maximum(np.maximum(seg_lo - hi, lo - seg_hi), 0.0)
        segs = np.flatnonzero((gap * gap).sum(-1) < reach * reach)
        if len(segs) == 0:
            continue
        d = point_segment_distance_sq(pts[:, None], a[segs][None], b[segs][None])  # (P', G')
        p_local, g_local = np.nonzero(d < reach[segs] ** 2)
        pis.append(index[:, t0 : t0 + chunk].reshape(-1)[p_local])
        gis.append(segs[g_local])
        ds.append(d[p_local, g_local])
    if not pis:
        empty = np.zeros(0, np.int64)
        return empty, empty, np.zeros(0)
    return np.concatenate(pis), np.concatenate(gis), np.concatenate(ds)
