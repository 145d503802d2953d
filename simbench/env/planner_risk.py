"""The planner's risks: collision against the forecast mixture and lane departure under
samples of the map distribution (see `simbench.env.planner`)."""

from __future__ import annotations

import numpy as np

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
    # The closest of the 3 × 3 disc pairs, per (candidate, agent mode, time): a running
    # minimum over the nine pairs on coordinate arrays (C, P, T) — no (…, 3, 3, 2) temporaries,
    # whose tiny trailing axes numpy reduces slowly — and the square root after the min.
    ex, ey = (np.ascontiguousarray(np.moveaxis(ego[..., i], -1, 0)) for i in (0, 1))  # (3, C, T)
    ox, oy = (np.ascontiguousarray(np.moveaxis(other[:, 0, ..., i], -1, 0)) for i in (0, 1))
    d2 = None
    for i in range(3):
        for j in range(3):
            dx = ex[i][:, None] - ox[j][None]  # (C, P, T)
            dy = ey[i][:, None] - oy[j][None]
            v = dx * dx + dy * dy
            d2 = v if d2 is None else np.minimum(d2, v, out=d2)
    dist = np.sqrt(d2)[:, :, None]  # (C, A, K, T) with the (agent, mode) pairs on A, K = 1
    gap = dist - _cover_radius(length, width) - radius[None, :, :, None] - margin
    cx = paths[:, None, None, :, 0] - loc[None, ..., 0]  # (C, A, K, T)
    cy = paths[:, None, None, :, 1] - loc[None, ..., 1]
    n = np.maximum(np.sqrt(cx * cx + cy * cy), 1e-6)
    bx, by = cx / n * scale[None, ..., 0], cy / n * scale[None, ..., 1]
    b = np.sqrt(bx * bx + by * by) + 1e-3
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
    rows = np.flatnonzero(mask)[keep]
    mean = points[keep]  # (B, N, 2)
    cov = np.asarray(obs["map_point_cov"])[rows].astype(np.float64)  # (B, N, 2, 2)
    lowrank = np.asarray(obs["map_lowrank"])[rows].astype(np.float64)  # (B, N, 2, R)
    var = np.stack([cov[..., 0, 0], cov[..., 1, 1]], -1)
    diag = np.maximum(var - (lowrank**2).sum(-1), 0.0)  # D per coordinate (B, N, 2)
    std = np.sqrt(np.maximum(var, 0.0))
    # Every other 0.1 s step: the three covering discs span 5.7 m along the path, more than
    # the ego moves in 0.2 s, so no crossing of a boundary falls between two samples.
    sub = paths[:, 1::2]
    steps = sub.shape[1]
    ego = _discs(sub, _directions(sub), np.full(sub.shape[:2], length)).reshape(-1, 2)
    per_cell = len(ego) // (c * steps)  # discs per (candidate, step)
    threshold = float(_cover_radius(length, width)) + margin
    # Prune (ego disc, segment) pairs out of reach even 4 sigma away from the mean map: only
    # the pairs left are measured in every sample (a few per disc instead of every segment).
    a, b = mean[:, :-1].reshape(-1, 2), mean[:, 1:].reshape(-1, 2)  # (G, 2) every segment
    seg_sigma = np.maximum(std[:, :-1].max(-1), std[:, 1:].max(-1)).reshape(-1)  # (G,)
    pi, gi, d_pair = _near_pairs(ego, a, b, threshold + 4.0 * seg_sigma + 0.5)
    if len(pi) == 0:
        return np.zeros(c)
    limit = np.float32(threshold * threshold)
    if not std.any():  # a deterministic map: one "sample", the mean
        near = d_pair[:, None] < limit  # (M, 1)
    else:
        rank = lowrank.shape[-1]
        z1 = rng.standard_normal((samples, *mean.shape))
        z2 = rng.standard_normal((samples, len(mean), rank))
        x = mean + np.sqrt(diag) * z1 + np.einsum("bnkr,sbr->sbnk", lowrank, z2)  # (S, B, N, 2)
        # Each segment's sampled ends [ax, ay, bx, by] × samples, (G, 4, S), gathered per
        # pair in one take; float32 (metres within 100 m of the ego: 1e-5 m resolution).
        ends = np.concatenate([x[:, :, :-1], x[:, :, 1:]], -1).reshape(samples, -1, 4)
        seg = np.ascontiguousarray(ends.transpose(1, 2, 0), dtype=np.float32)[gi]  # (M, 4, S)
        p = ego[pi].astype(np.float32)
        d2 = _segment_distance_sq(p[:, :1], p[:, 1:], seg[:, 0], seg[:, 1], seg[:, 2], seg[:, 3])
        near = d2 < limit  # (M, S)
    # Whether any pair of a (candidate, step) cell touches: the pairs come sorted by disc, so
    # by cell; per cell the count of touching pairs is a difference of running sums.
    cell = pi // per_cell
    last = np.flatnonzero(np.r_[cell[1:] != cell[:-1], True])
    running = np.cumsum(near, axis=0, dtype=np.int32)[last]
    counts = np.diff(running, axis=0, prepend=np.zeros((1, running.shape[1]), np.int32))
    hit = np.zeros((c * steps, near.shape[1]), bool)
    hit[cell[last]] = counts > 0
    hit = hit.reshape(c, steps, -1)  # (C, T', S)
    # Weighted by how early the road is left: 1 at once, → 0 at the horizon, so that where
    # leaving is unavoidable (a dead end ahead) braking still lowers the risk.
    first = hit.argmax(1)
    return np.where(hit.any(1), 1.0 - first / steps, 0.0).mean(1)


def _segment_distance_sq(
    px: np.ndarray, py: np.ndarray, ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray
) -> np.ndarray:
    """Squared distance from points (px, py) to segments [(ax, ay), (bx, by)] (broadcast),
    from coordinate arrays: no (..., 2) temporaries in the planner's hot loop, and no square
    root (the callers compare with squared thresholds)."""
    dx, dy = bx - ax, by - ay
    px, py = px - ax, py - ay
    t = (px * dx + py * dy) / np.maximum(dx * dx + dy * dy, 1e-12)  # a weak scalar: keeps float32
    np.clip(t, 0.0, 1.0, out=t)
    px -= t * dx
    py -= t * dy
    return px * px + py * py


def _near_pairs(
    discs: np.ndarray, a: np.ndarray, b: np.ndarray, reach: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (disc, segment) pairs closer than `reach` (G,) metres: disc indices (ascending),
    segment indices and squared distances (float32), for discs (P, 2) and segments from a to b
    (G, 2). Segments out of reach of the discs' bounding box are dropped before any exact
    distance is taken (at a junction the map holds many boundaries away from the path)."""
    lo, hi = discs.min(0), discs.max(0)
    gap = np.maximum(np.maximum(np.minimum(a, b) - hi, lo - np.maximum(a, b)), 0.0)
    segs = np.flatnonzero((gap * gap).sum(-1) < reach * reach)
    p = discs.astype(np.float32)
    s = np.concatenate([a[segs], b[segs]], 1).astype(np.float32).T  # (4, G')
    d = _segment_distance_sq(p[:, :1], p[:, 1:], s[0], s[1], s[2], s[3])  # (P, G')
    pi, g = np.nonzero(d < (reach[segs] ** 2).astype(np.float32))
    return pi, segs[g], d[pi, g]
