"""The planner's reference path from the estimated map: the centerline to follow, chained
at junctions towards the navigation waypoint, or a shifted divider/boundary, resampled every
`STEP_M` metres, and the ego's Frenet coordinates on it (see `simbench.planning.lane`)."""

from __future__ import annotations

import numpy as np

from simbench.geometry import project_on_polyline
from simbench.planning import kernels
from simbench.planning.config import PlannerConfig
from simbench.roads.types import MapClass

STEP_M = 1.0  # reference path resolution, metres


def _oriented(lines: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """`lines` (L, N, 2) each reversed where it points backwards at the ego's projection (a
    mapper's lines have no reliable direction), with the projection's distance, heading and
    arclength ahead per line (`planner_kernels.oriented_projection`)."""
    oriented, distance, heading, ahead = kernels.oriented_projection(
        np.ascontiguousarray(lines, np.float64)
    )
    return oriented, {"distance": distance, "heading": heading, "ahead": ahead}


def _best_line(lines: np.ndarray, search: float, waypoint: np.ndarray | None) -> np.ndarray | None:
    """The line of `lines` (L, N, 2) to follow, oriented and chained with its continuations:
    the cheapest by distance + 3 m/rad · |heading error| + 0.5 · (distance from the
    navigation waypoint to the chained path). Continuations: a line (either direction) whose
    start lies within 2.5 m of the path's end, turning by less than 45° and reaching on at
    least 2 m; among several the nearest (to the waypoint, when given); at most four links.
    One compiled pass (`planner_kernels.best_centerline`)."""
    if len(lines) == 0 or lines.shape[1] < 2:
        return None
    use = waypoint is not None
    point = np.asarray(waypoint if use else (0.0, 0.0), np.float64)
    path = kernels.best_centerline(np.ascontiguousarray(lines, np.float64), search, point, use)
    return path if len(path) else None


def _offset_line(line: np.ndarray, shift: float) -> np.ndarray:
    """`line` (P, 2) moved by `shift` metres along its left normal (per vertex)."""
    d = np.gradient(line, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return line + shift * np.stack([-d[:, 1], d[:, 0]], 1)


def _resample(line: np.ndarray, length: float) -> np.ndarray:
    """`line` from its first point, every `STEP_M` metres, extended straight to `length`."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    line = line[keep]
    if len(line) < 2:
        return np.stack([np.arange(0.0, length, STEP_M), np.zeros(int(np.ceil(length)))], 1)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    total = max(length, s[-1])
    grid = np.arange(0.0, total + STEP_M, STEP_M)
    inside = grid <= s[-1]
    out = np.empty((len(grid), 2))
    out[inside, 0] = np.interp(grid[inside], s, line[:, 0])
    out[inside, 1] = np.interp(grid[inside], s, line[:, 1])
    tail = line[-1] - line[-2]
    tail /= max(np.linalg.norm(tail), 1e-9)
    out[~inside] = line[-1] + (grid[~inside] - s[-1])[:, None] * tail
    return out


def reference_path(
    points: np.ndarray,
    classes: np.ndarray,
    cfg: PlannerConfig,
    length: float,
    waypoint: np.ndarray | None = None,
) -> tuple[np.ndarray, str]:
    """The reference path (P, 2) every metre in the ego frame, starting behind the ego, and
    what it was made from ("centerline", "divider", "boundary" or "none"). `waypoint` (2,),
    the navigation waypoint, picks the branch at junctions."""
    centerlines = points[classes == MapClass.CENTERLINE]
    line = _best_line(centerlines, cfg.centerline_search_m, waypoint)
    source = "centerline"
    if line is None:
        line, source = _lane_from_lines(points, classes, cfg)
    if line is None:
        xs = np.arange(-5.0, length + STEP_M, STEP_M)
        return np.stack([xs, np.zeros_like(xs)], 1), "none"
    # Start a few metres behind the ego's projection, so the projection is interior.
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    d = np.linalg.norm(line, axis=1)
    s_ego = s[int(np.argmin(d))]
    start = max(0.0, s_ego - 5.0)
    x = np.interp(start, s, line[:, 0]), np.interp(start, s, line[:, 1])
    line = np.concatenate([np.array([x]), line[s > start]])
    return _resample(line, length + 5.0), source


def _lane_from_lines(
    points: np.ndarray, classes: np.ndarray, cfg: PlannerConfig
) -> tuple[np.ndarray | None, str]:
    """A lane centre from the nearest aligned divider or boundary (right-hand traffic)."""
    keep = (classes == MapClass.DIVIDER) | (classes == MapClass.BOUNDARY)
    if not keep.any():
        return None, "none"
    lines, proj = _oriented(points[keep])
    ok = (
        (proj["distance"] <= 3.0 * cfg.lane_half_width)
        & (np.abs(proj["heading"]) <= np.pi / 3)
        & (proj["ahead"] >= 1.0)
    )
    if not ok.any():
        return None, "none"
    k = int(np.argmin(np.where(ok, proj["distance"], np.inf)))
    line = lines[k]
    j = int(np.argmin(np.linalg.norm(line, axis=1)))
    side = 1.0 if line[j, 1] > 0 else -1.0  # which side of the ego the line is on
    name = "divider" if classes[keep][k] == MapClass.DIVIDER else "boundary"
    return _offset_line(line, -side * cfg.lane_half_width), name


def _project(ref: np.ndarray, s_ref: np.ndarray) -> tuple[float, float, float]:
    """Arclength s0, signed lateral offset d0 (left > 0) and heading of the reference at the
    ego's projection (the ego is the origin, heading 0)."""
    proj = project_on_polyline(ref, np.zeros(2), s_ref)
    j = int(proj.segment)
    d = ref[j + 1] - ref[j]
    heading = float(np.arctan2(d[1], d[0]))
    rel = -proj.point  # origin relative to its projection
    normal = np.array([-np.sin(heading), np.cos(heading)])
    # The reference is resampled every STEP_M metres of the line it follows: s counts them,
    # not the chords between the samples.
    return float(s_ref[j] + proj.t * STEP_M), float(rel @ normal), heading


def _curve_speed(
    ref: np.ndarray, s_ref: np.ndarray, s0: float, speed: float, cfg: PlannerConfig
) -> float:
    """√(a_lat,max / κ_max) over the reference from the ego to 3 s (at least 20 m) ahead."""
    heading = np.unwrap(np.arctan2(np.diff(ref[:, 1]), np.diff(ref[:, 0])))
    # Curvature over 5 m baselines (smooths the mapper's point noise).
    kappa = np.abs(heading[5:] - heading[:-5]) / (5.0 * STEP_M)
    s_mid = s_ref[:-1][:-5] + 2.5 * STEP_M
    ahead = (s_mid >= s0) & (s_mid <= s0 + max(20.0, 3.0 * speed))
    if not ahead.any():
        return np.inf
    k = float(kappa[ahead].max())
    return float(np.sqrt(cfg.max_lat_accel / k)) if k > 1e-6 else np.inf
