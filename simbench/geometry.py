"""Vectorised polyline geometry: arclength resampling and rigid frame transforms."""

from __future__ import annotations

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
