"""Vectorised polyline geometry: arclength resampling, projection on a polyline and rigid frame
transforms."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


def polyline_length(points: np.ndarray) -> float:
    """Total arclength of `points` (P, 2), metres."""
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def dedupe_consecutive(points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Drop points that repeat their predecessor (zero-length segments break resampling)."""
    if len(points) < 2:
        return points
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > tol
    return points[keep]


def resample_polyline(points: np.ndarray, n: int) -> np.ndarray:
    """Resample a polyline to `n` points equally spaced in arclength.

    points: (P, 2) float, P >= 2. Returns (n, 2) float64 whose first and last points are the
    input's first and last points; a closed polyline (first == last) stays closed.
    """
    pts = dedupe_consecutive(np.asarray(points, dtype=np.float64))
    if len(pts) < 2:
        return np.repeat(np.asarray(points, dtype=np.float64)[:1], n, axis=0)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    targets = np.linspace(0.0, s[-1], n)
    x = np.interp(targets, s, pts[:, 0])
    y = np.interp(targets, s, pts[:, 1])
    return np.stack([x, y], axis=1)


class PolylineProjection(NamedTuple):
    """The nearest point of a polyline to each of some query points (...).

    segment: (...) int, index j of the nearest segment (from vertex j to j + 1).
    t: (...) float in [0, 1], position of the nearest point along that segment.
    point: (..., 2) float, the nearest point itself.
    s: (...) float, its arclength from the first vertex (metres, along the vertices).
    distance: (...) float, from the query point to it (metres).
    cross: (...) float, segment vector × (query − segment start): > 0 where the query lies
        left of the polyline's direction, < 0 right, 0 on its line.
    """

    segment: np.ndarray
    t: np.ndarray
    point: np.ndarray
    s: np.ndarray
    distance: np.ndarray
    cross: np.ndarray


def project_on_polyline(
    line: np.ndarray, xy: np.ndarray, knots: np.ndarray | None = None
) -> PolylineProjection:
    """Project points `xy` (..., 2) on the polyline `line` (P >= 2, 2) (same frame, metres):
    each on its nearest segment (the first of equally near ones). knots: (P,) the arclength at
    every vertex, when the caller keeps them (they are the cumulated segment lengths)."""
    line = np.asarray(line, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64)
    a = line[:-1]
    d = np.diff(line, axis=0)
    dd = np.maximum((d * d).sum(-1), 1e-12)
    if knots is None:
        knots = np.concatenate([[0.0], np.cumsum(np.linalg.norm(d, axis=1))])
    rel = xy[..., None, :] - a
    t = np.clip((rel * d).sum(-1) / dd, 0.0, 1.0)
    proj = a + t[..., None] * d
    dist = np.linalg.norm(xy[..., None, :] - proj, axis=-1)
    j = dist.argmin(-1)
    t_j = np.take_along_axis(t, j[..., None], -1)[..., 0]
    d_j = d[j]
    rel_j = np.take_along_axis(rel, j[..., None, None].repeat(2, -1), -2)[..., 0, :]
    return PolylineProjection(
        segment=j,
        t=t_j,
        point=np.take_along_axis(proj, j[..., None, None].repeat(2, -1), -2)[..., 0, :],
        s=knots[j] + t_j * np.sqrt(dd[j]),
        distance=np.take_along_axis(dist, j[..., None], -1)[..., 0],
        cross=d_j[..., 0] * rel_j[..., 1] - d_j[..., 1] * rel_j[..., 0],
    )


def rotation(yaw: float) -> np.ndarray:
    """2 x 2 rotation matrix by `yaw` radians (counter-clockwise)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def world_to_ego(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Express world points (..., 2) in the ego frame of `pose` = (x, y, yaw): x forward, y left."""
    rot = rotation(float(pose[2]))
    return (np.asarray(points) - pose[:2]) @ rot


def ego_to_world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Inverse of `world_to_ego`."""
    rot = rotation(float(pose[2]))
    return np.asarray(points) @ rot.T + pose[:2]


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi
