"""The planner's risks: collision against the forecast mixture and lane departure under
samples of the map distribution (see `simbench.planning.lane`)."""

from __future__ import annotations

import numpy as np

from simbench.planning import kernels
from simbench.roads.types import MapClass


def _cover_radius(length: np.ndarray | float, width: np.ndarray | float) -> np.ndarray:
    """Radius of three equal discs at −L/3, 0, +L/3 that cover an L × W box."""
    return np.hypot(np.asarray(length) / 6.0, np.asarray(width) / 2.0)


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
    several agents are close (`simbench.planning.lane`).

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
    loc = np.ascontiguousarray(np.asarray(obs["forecast_loc"], np.float64)[mask][:, :, :t])
    prob = np.asarray(obs["forecast_prob"], np.float64)[mask]  # (A, K)
    scale = np.ascontiguousarray(np.asarray(obs["forecast_scale"], np.float64)[mask][:, :, :t])
    size = np.asarray(obs["agent_size"], np.float64)[mask]  # (A, 2)
    # Agents that never come near any candidate (at 10 scales) cannot matter.
    near = kernels.near_agents(paths, loc, scale, size, float(length))
    if not near.any():
        return np.zeros(c)
    # Modes of negligible probability (constant velocity pads K with zero-probability
    # copies) are dropped: one flat axis P of (agent, mode) pairs.
    a_idx, k_idx = np.nonzero((prob > 1e-3) & near[:, None])
    loc, scale = loc[a_idx, k_idx], scale[a_idx, k_idx]  # (P, T, 2)
    prob, size = prob[a_idx, k_idx], size[a_idx]
    ego = kernels.discs(paths, kernels.unit_directions(paths), np.full((c, t), float(length)))
    moved = np.linalg.norm(loc[:, -1] - loc[:, 0], axis=-1) > 0.5  # (P,)
    agent_dir = kernels.unit_directions(loc)  # (P, T, 2)
    known = moved.copy()
    still = _still_heading(obs, mask, a_idx, loc, reference)  # (P, 2) or None
    if still is not None:
        agent_dir = np.where(moved[:, None, None], agent_dir, still[:, None])
        known[:] = True
    agent_len = np.where(known, size[:, 0], 0.0)[:, None] * np.ones((1, t))
    other = kernels.discs(loc, np.ascontiguousarray(agent_dir), agent_len)  # (P, T, 3, 2)
    radius = np.where(
        known,
        _cover_radius(size[:, 0], size[:, 1]),
        0.5 * np.hypot(size[:, 0], size[:, 1]),
    )
    ego_radius = float(_cover_radius(length, width))
    return kernels.overlap_risk(ego, paths, other, loc, scale, prob, radius, ego_radius, margin)


def _still_heading(
    obs: dict[str, np.ndarray],
    mask: np.ndarray,
    agents: np.ndarray,
    loc: np.ndarray,
    reference: np.ndarray | None,
) -> np.ndarray | None:
    """Unit headings (P, 2) of the (agent, mode) pairs, for those whose forecast does not move
    (see `collision_risk`): `agents` (P,) index the masked agents, loc (P, T, 2)."""
    if "agent_state" in obs:
        yaw = np.asarray(obs["agent_state"], np.float64)[mask][agents, 2]
        return np.stack([np.cos(yaw), np.sin(yaw)], -1)
    if reference is None or len(reference) < 2:
        return None
    tangent = kernels.gradient(np.ascontiguousarray(reference, np.float64))
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    j = np.linalg.norm(loc[:, :1] - reference[None], axis=-1).argmin(1)  # (P,)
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
    sub = np.ascontiguousarray(paths[:, 1::2])
    steps = sub.shape[1]
    ego = kernels.discs(sub, kernels.unit_directions(sub), np.full(sub.shape[:2], float(length)))
    ego = ego.reshape(-1, 2)
    threshold = float(_cover_radius(length, width)) + margin
    # Prune (ego disc, segment) pairs out of reach even 4 sigma away from the mean map: only
    # the pairs left are measured in every sample (a few per disc instead of every segment).
    seg_sigma = np.maximum(std[:, :-1].max(-1), std[:, 1:].max(-1))  # (B, N - 1)
    pairs = kernels.near_pairs(ego, mean, threshold + 4.0 * seg_sigma + 0.5)
    if len(pairs[0]) == 0:
        return np.zeros(c)
    if not std.any():  # a deterministic map: one "sample", the mean
        x = mean[None]
    else:
        rank = lowrank.shape[-1]
        z1 = rng.standard_normal((samples, *mean.shape))
        z2 = rng.standard_normal((samples, len(mean), rank))
        x = mean + np.sqrt(diag) * z1 + np.einsum("bnkr,sbr->sbnk", lowrank, z2)  # (S, B, N, 2)
    # Weighted by how early the road is left: 1 at once, → 0 at the horizon, so that where
    # leaving is unavoidable (a dead end ahead) braking still lowers the risk.
    return kernels.first_departure(ego, pairs, np.ascontiguousarray(x), threshold, c, steps).mean(1)
