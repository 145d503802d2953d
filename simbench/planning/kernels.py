"""Compiled inner loops of the planner: its risks (`simbench.planning.risk`) and the
choice of the centerline to follow (`simbench.planning.path`).

The risks are small arrays — 25 candidates × 30 steps × a few dozen (agent, mode) pairs or
(disc, segment) pairs — so numpy spends its time on per-call overhead and (…, 3, 3, 2)
temporaries, not on arithmetic: 2.7 of the planner's 3.2 ms per decision went to the two
risks. These loops do the same arithmetic, in the same order and precision, in one pass
(numba, compiled once and cached on disk next to this module).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

DISC_OFFSETS = (-1.0 / 3.0, 0.0, 1.0 / 3.0)  # the covering discs along the axis, × length


@njit(cache=True)
def unit_directions(paths: np.ndarray) -> np.ndarray:
    """Unit heading (N, T, 2) along paths (N, T, 2) from the previous point (the first from
    the second step), (1, 0) where the path stands still (`planner_risk._directions`)."""
    n, t = paths.shape[0], paths.shape[1]
    out = np.empty((n, t, 2))
    for i in range(n):
        for j in range(t):
            k = j if j > 0 else 1
            if t < 2:
                out[i, j, 0], out[i, j, 1] = 1.0, 0.0
                continue
            dx = paths[i, k, 0] - paths[i, k - 1, 0]
            dy = paths[i, k, 1] - paths[i, k - 1, 1]
            norm = math.sqrt(dx * dx + dy * dy)
            if norm > 1e-6:
                scale = max(norm, 1e-12)
                out[i, j, 0], out[i, j, 1] = dx / scale, dy / scale
            else:
                out[i, j, 0], out[i, j, 1] = 1.0, 0.0
    return out


@njit(cache=True)
def discs(paths: np.ndarray, directions: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Three disc centres (N, T, 3, 2) at −L/3, 0, +L/3 along `directions` (N, T, 2), L
    (N, T) (`planner_risk._discs`)."""
    n, t = paths.shape[0], paths.shape[1]
    out = np.empty((n, t, 3, 2))
    for i in range(n):
        for j in range(t):
            for m in range(3):
                off = DISC_OFFSETS[m]
                for q in range(2):
                    out[i, j, m, q] = paths[i, j, q] + off * (length[i, j] * directions[i, j, q])
    return out


@njit(cache=True)
def near_agents(
    paths: np.ndarray, loc: np.ndarray, scale: np.ndarray, size: np.ndarray, length: float
) -> np.ndarray:
    """Whether each agent (A,) comes within 10 Laplace scales plus both lengths of any
    candidate at the same time: paths (C, T, 2), loc / scale (A, K, T, 2), size (A, 2)."""
    agents, modes, t = loc.shape[0], loc.shape[1], paths.shape[1]
    out = np.zeros(agents, np.bool_)
    for a in range(agents):
        for k in range(modes):
            for j in range(t):
                sx, sy = scale[a, k, j, 0], scale[a, k, j, 1]
                slack = 10.0 * math.sqrt(sx * sx + sy * sy)
                for i in range(paths.shape[0]):
                    dx = paths[i, j, 0] - loc[a, k, j, 0]
                    dy = paths[i, j, 1] - loc[a, k, j, 1]
                    if math.sqrt(dx * dx + dy * dy) - slack - length - size[a, 0] < 0.0:
                        out[a] = True
                        break
                if out[a]:
                    break
            if out[a]:
                break
    return out


@njit(cache=True)
def overlap_risk(
    ego: np.ndarray,
    paths: np.ndarray,
    other: np.ndarray,
    loc: np.ndarray,
    scale: np.ndarray,
    prob: np.ndarray,
    radius: np.ndarray,
    ego_radius: float,
    margin: float,
) -> np.ndarray:
    """Collision risk (C,) = max over t of Σ_pairs prob · p(overlap) for ego discs (C, T, 3, 2)
    at `paths` (C, T, 2) against the (agent, mode) pairs' discs (P, T, 3, 2) at `loc` (P, T, 2)
    with Laplace `scale` (P, T, 2), probability `prob` (P,) and disc radius `radius` (P,)."""
    c, t = paths.shape[0], paths.shape[1]
    pairs = loc.shape[0]
    risk = np.zeros((c, t))
    for i in range(c):
        for p in range(pairs):
            for j in range(t):
                d2 = np.inf
                for m in range(3):
                    ex, ey = ego[i, j, m, 0], ego[i, j, m, 1]
                    for q in range(3):
                        dx = ex - other[p, j, q, 0]
                        dy = ey - other[p, j, q, 1]
                        v = dx * dx + dy * dy
                        if v < d2:
                            d2 = v
                gap = math.sqrt(d2) - ego_radius - radius[p] - margin
                # Overlapping discs: 1 plus the depth (m), so that driving deeper into a car
                # that the (conservative) discs already touch still costs more than standing;
                # apart: the Laplace tail beyond the gap along the ego–agent direction.
                if gap <= 0.0:
                    value = 1.0 - gap
                else:
                    cx = paths[i, j, 0] - loc[p, j, 0]
                    cy = paths[i, j, 1] - loc[p, j, 1]
                    norm = max(math.sqrt(cx * cx + cy * cy), 1e-6)
                    bx = cx / norm * scale[p, j, 0]
                    by = cy / norm * scale[p, j, 1]
                    b = math.sqrt(bx * bx + by * by) + 1e-3
                    value = math.exp(-gap / b)
                risk[i, j] += value * prob[p]
    out = np.empty(c)
    for i in range(c):
        out[i] = risk[i].max() if t else 0.0
    return out


@njit(cache=True)
def _segment_distance_sq32(
    px: np.float32,
    py: np.float32,
    ax: np.float32,
    ay: np.float32,
    bx: np.float32,
    by: np.float32,
) -> np.float32:
    """Squared distance from a point to a segment in float32 (`planner_risk.
    _segment_distance_sq`, the same operations)."""
    dx, dy = bx - ax, by - ay
    px, py = px - ax, py - ay
    t = (px * dx + py * dy) / max(dx * dx + dy * dy, np.float32(1e-12))
    t = min(max(t, np.float32(0.0)), np.float32(1.0))
    px = px - t * dx
    py = py - t * dy
    return px * px + py * py


@njit(cache=True)
def near_pairs(
    discs: np.ndarray, mean: np.ndarray, seg_reach: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (disc, segment) pairs closer than the segment's reach: disc indices (ascending),
    boundary and point indices of the segment, for discs (P, 2), boundaries' mean (B, N, 2)
    and reach (B, N−1). Segments out of reach of the discs' bounding box are dropped before
    any exact distance is taken (a junction's map holds many boundaries away from the path);
    the exact distance is float32, as the sampled ones are."""
    lo_x, lo_y = discs[:, 0].min(), discs[:, 1].min()
    hi_x, hi_y = discs[:, 0].max(), discs[:, 1].max()
    boundaries, points = mean.shape[0], mean.shape[1]
    near_b = np.empty(boundaries * max(points - 1, 0), np.int64)
    near_n = np.empty_like(near_b)
    count = 0
    for b in range(boundaries):
        for n in range(points - 1):
            ax, ay, bx, by = mean[b, n, 0], mean[b, n, 1], mean[b, n + 1, 0], mean[b, n + 1, 1]
            gx = max(max(min(ax, bx) - hi_x, lo_x - max(ax, bx)), 0.0)
            gy = max(max(min(ay, by) - hi_y, lo_y - max(ay, by)), 0.0)
            reach = seg_reach[b, n]
            if gx * gx + gy * gy < reach * reach:
                near_b[count], near_n[count] = b, n
                count += 1
    out_p, out_b, out_n = [], [], []
    for i in range(len(discs)):
        px, py = np.float32(discs[i, 0]), np.float32(discs[i, 1])
        for g in range(count):
            b, n = near_b[g], near_n[g]
            d = _segment_distance_sq32(
                px,
                py,
                np.float32(mean[b, n, 0]),
                np.float32(mean[b, n, 1]),
                np.float32(mean[b, n + 1, 0]),
                np.float32(mean[b, n + 1, 1]),
            )
            if d < np.float32(seg_reach[b, n] ** 2):
                out_p.append(i)
                out_b.append(b)
                out_n.append(n)
    return np.array(out_p, np.int64), np.array(out_b, np.int64), np.array(out_n, np.int64)


@njit(cache=True)
def first_departure(
    discs: np.ndarray,
    pairs: tuple[np.ndarray, np.ndarray, np.ndarray],
    samples: np.ndarray,
    threshold: float,
    candidates: int,
    steps: int,
) -> np.ndarray:
    """Per candidate and map sample (C, S), 1 − t/T for the first step t at which one of the
    candidate's discs (C·T'·3, 2) touches its sampled boundary segment of `pairs` (from
    `near_pairs`), 0 where none does; samples (S, B, N, 2). Distances in float32: metres
    within 100 m of the ego, 1e-5 m resolution."""
    per_cell = len(discs) // (candidates * steps)
    n_samples = samples.shape[0]
    hit = np.zeros((candidates * steps, n_samples), np.bool_)
    limit = np.float32(threshold * threshold)
    disc_idx, seg_b, seg_n = pairs
    for m in range(len(disc_idx)):
        i, b, n = disc_idx[m], seg_b[m], seg_n[m]
        cell = i // per_cell
        px, py = np.float32(discs[i, 0]), np.float32(discs[i, 1])
        for s in range(n_samples):
            if hit[cell, s]:
                continue
            d2 = _segment_distance_sq32(
                px,
                py,
                np.float32(samples[s, b, n, 0]),
                np.float32(samples[s, b, n, 1]),
                np.float32(samples[s, b, n + 1, 0]),
                np.float32(samples[s, b, n + 1, 1]),
            )
            if d2 < limit:
                hit[cell, s] = True
    out = np.zeros((candidates, n_samples))
    for c in range(candidates):
        for s in range(n_samples):
            for k in range(steps):
                if hit[c * steps + k, s]:
                    out[c, s] = 1.0 - k / steps
                    break
    return out


@njit(cache=True)
def _point_segment_distance(px: float, py: float, line: np.ndarray) -> float:
    """Distance from (px, py) to the polyline `line` (P, 2): the nearest of its segments."""
    best = np.inf
    for i in range(len(line) - 1):
        ax, ay = line[i, 0], line[i, 1]
        dx, dy = line[i + 1, 0] - ax, line[i + 1, 1] - ay
        dd = max(dx * dx + dy * dy, 1e-12)
        t = min(max(((px - ax) * dx + (py - ay) * dy) / dd, 0.0), 1.0)
        qx, qy = px - ax - t * dx, py - ay - t * dy
        best = min(best, math.sqrt(qx * qx + qy * qy))
    return best


@njit(cache=True)
def oriented_projection(
    lines: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The ego's (origin's) projection on every line (L, N, 2), each line reversed where it
    points backwards there (a mapper's lines have no reliable direction): the oriented lines
    (L, N, 2), and per line the distance to its nearest segment, that segment's heading
    (oriented, |heading| ≤ π/2) and the arclength ahead of the projection (L,)."""
    n_lines, n = lines.shape[0], lines.shape[1]
    oriented = np.empty_like(lines)
    distance = np.empty(n_lines)
    headings = np.empty(n_lines)
    ahead = np.empty(n_lines)
    for e in range(n_lines):
        best, bj = np.inf, 0
        total = 0.0
        behind_at = 0.0
        for j in range(n - 1):
            ax, ay = lines[e, j, 0], lines[e, j, 1]
            dx, dy = lines[e, j + 1, 0] - ax, lines[e, j + 1, 1] - ay
            seg = math.sqrt(dx * dx + dy * dy)
            t = min(max(-(ax * dx + ay * dy) / max(seg**2, 1e-12), 0.0), 1.0)
            qx, qy = ax + t * dx, ay + t * dy
            dist = math.sqrt(qx * qx + qy * qy)
            if dist < best:
                best, bj, behind_at = dist, j, total + t * seg
            total += seg
        dx, dy = lines[e, bj + 1, 0] - lines[e, bj, 0], lines[e, bj + 1, 1] - lines[e, bj, 1]
        heading = math.atan2(dy, dx)
        in_front = total - behind_at
        if abs(heading) > np.pi / 2:
            heading = (heading + 2 * np.pi) % (2 * np.pi) - np.pi
            in_front = behind_at
            for j in range(n):
                oriented[e, j] = lines[e, n - 1 - j]
        else:
            oriented[e] = lines[e]
        distance[e], headings[e], ahead[e] = best, heading, in_front
    return oriented, distance, headings, ahead


@njit(cache=True)
def best_centerline(
    lines: np.ndarray, search: float, waypoint: np.ndarray, use_waypoint: bool
) -> np.ndarray:
    """The centerline path (P, 2) to follow, oriented along the ego's heading and chained
    with up to four continuations (`planner_path._best_line`), or an empty (0, 2) array.
    lines (L, N, 2) ego frame; `waypoint` (2,) is read only when `use_waypoint`."""
    n_lines, n = lines.shape[0], lines.shape[1]
    oriented, distance, headings, ahead = oriented_projection(lines)
    err = np.abs(headings)
    # both orientations of every line, for the continuations: `_line_ends`
    both = np.empty((2 * n_lines, n, 2))
    both[:n_lines] = oriented
    for e in range(n_lines):
        for j in range(n):
            both[n_lines + e, j] = oriented[e, n - 1 - j]
    start_heading = np.empty(2 * n_lines)
    for e in range(2 * n_lines):
        start_heading[e] = math.atan2(both[e, 1, 1] - both[e, 0, 1], both[e, 1, 0] - both[e, 0, 0])
    line_cost = np.empty(2 * n_lines)
    if use_waypoint:
        for e in range(2 * n_lines):
            line_cost[e] = _point_segment_distance(waypoint[0], waypoint[1], both[e])
    chosen = np.empty((0, 2))
    chosen_cost = np.inf
    buffer = np.empty((5 * n, 2))
    for k in range(n_lines):
        if not (distance[k] <= search and err[k] <= np.pi / 3 and ahead[k] >= 1.0):
            continue
        count = n
        buffer[:n] = oriented[k]
        for _ in range(4):  # `_chain`
            ex, ey = buffer[count - 1, 0], buffer[count - 1, 1]
            end_heading = math.atan2(ey - buffer[count - 2, 1], ex - buffer[count - 2, 0])
            pick, pick_cost = -1, np.inf
            for f in range(2 * n_lines):
                gx, gy = both[f, 0, 0] - ex, both[f, 0, 1] - ey
                gap = math.sqrt(gx * gx + gy * gy)
                turn = abs((start_heading[f] - end_heading + np.pi) % (2 * np.pi) - np.pi)
                hx, hy = both[f, n - 1, 0] - ex, both[f, n - 1, 1] - ey
                if gap <= 2.5 and turn <= np.pi / 4 and math.sqrt(hx * hx + hy * hy) >= 2.0:
                    c = line_cost[f] if use_waypoint else gap
                    if c < pick_cost:
                        pick, pick_cost = f, c
            if pick < 0:
                break
            buffer[count : count + n - 1] = both[pick, 1:]
            count += n - 1
        cost = distance[k] + 3.0 * err[k]
        if use_waypoint:
            cost += 0.5 * _point_segment_distance(waypoint[0], waypoint[1], buffer[:count])
        if cost < chosen_cost:
            chosen, chosen_cost = buffer[:count].copy(), cost
    return chosen


@njit(cache=True)
def gradient(ref: np.ndarray) -> np.ndarray:
    """`np.gradient(ref, axis=0)` of a path (P, 2), P ≥ 2, sampled at unit spacing: central
    differences inside, one-sided at the ends (the same operations)."""
    p = len(ref)
    out = np.empty((p, 2))
    for q in range(2):
        out[0, q] = (ref[1, q] - ref[0, q]) / 1.0
        out[p - 1, q] = (ref[p - 1, q] - ref[p - 2, q]) / 1.0
        for i in range(1, p - 1):
            out[i, q] = (ref[i + 1, q] - ref[i - 1, q]) / 2.0
    return out


@njit(cache=True)
def candidate_paths(
    ref: np.ndarray,
    s_ref: np.ndarray,
    unit_tangent: np.ndarray,
    s0: float,
    d0: float,
    heading0: float,
    speed: float,
    offsets: np.ndarray,
    targets: np.ndarray,
    hard: np.ndarray,
    horizon: int,
    dt: float,
    accel_time: float,
    max_decel: float,
    max_accel: float,
    lateral_time: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Paths (C, T, 2) and speeds (C, T) of the candidates (`planner_candidates.candidates`):
    per candidate a constant speed change to its target (a hard stop at `max_decel`) and a
    quintic lateral move from (d0, ḋ0) to its offset over `lateral_time`, along the reference
    `ref` (P, 2) at arclengths `s_ref` (P,) with unit tangents `unit_tangent` (P, 2)."""
    c = len(offsets)
    paths = np.empty((c, horizon, 2))
    speeds = np.empty((c, horizon))
    t = np.arange(1, horizon + 1) * dt
    tau = np.minimum(t / lateral_time, 1.0)
    h = lateral_time * (speed * math.sin(-heading0))
    blend = np.empty(horizon)
    b1 = np.empty(horizon)
    for k in range(horizon):
        t3, t4, t5 = math.pow(tau[k], 3.0), math.pow(tau[k], 4.0), math.pow(tau[k], 5.0)
        blend[k] = 10 * t3 - 15 * t4 + 6 * t5
        b1[k] = tau[k] - 6 * t3 + 8 * t4 - 3 * t5
    s = np.empty(horizon)
    for i in range(c):
        rate = min(max((targets[i] - speed) / accel_time, -max_decel), max_accel)
        if hard[i]:
            rate = -max_decel
        travelled = 0.0
        previous = speed
        for k in range(horizon):
            v = speed + rate * t[k]
            v = min(v, targets[i]) if rate >= 0 else max(v, targets[i])
            v = max(v, 0.0)
            speeds[i, k] = v
            travelled += 0.5 * (previous + v) * dt
            s[k] = s0 + travelled
            previous = v
        xs = np.interp(s, s_ref, ref[:, 0])
        ys = np.interp(s, s_ref, ref[:, 1])
        tx = np.interp(s, s_ref, unit_tangent[:, 0])
        ty = np.interp(s, s_ref, unit_tangent[:, 1])
        for k in range(horizon):
            d = d0 * (1.0 - blend[k]) + h * b1[k] + offsets[i] * blend[k]
            norm = max(math.hypot(tx[k], ty[k]), 1e-9)
            paths[i, k, 0] = xs[k] - d * ty[k] / norm
            paths[i, k, 1] = ys[k] + d * tx[k] / norm
    return paths, speeds
