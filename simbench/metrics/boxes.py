"""Oriented-box geometry for the closed-loop scores: corners, the separating-axis overlap
test, constant-velocity time to collision. Boxes are ``[x, y, yaw, length, width]`` around the
vehicle centre, world frame (metres, radians)."""

from __future__ import annotations

import numpy as np

TTC_HORIZON_S = 3.0


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners (..., 4, 2) of boxes (..., 5) = [x, y, yaw, length, width], counter-clockwise."""
    boxes = np.asarray(boxes, dtype=np.float64)
    c, s = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    hl, hw = 0.5 * boxes[..., 3], 0.5 * boxes[..., 4]
    sx = np.array([1.0, -1.0, -1.0, 1.0])
    sy = np.array([1.0, 1.0, -1.0, -1.0])
    dx = sx * hl[..., None]
    dy = sy * hw[..., None]
    x = boxes[..., 0, None] + c[..., None] * dx - s[..., None] * dy
    y = boxes[..., 1, None] + s[..., None] * dx + c[..., None] * dy
    return np.stack([x, y], -1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether oriented boxes a (..., 5) and b (..., 5) overlap (broadcast), by the separating
    axis theorem on the four edge normals. Touching boxes do not overlap."""
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    d = b[..., :2] - a[..., :2]
    ua = np.stack([np.cos(a[..., 2]), np.sin(a[..., 2])], -1)
    ub = np.stack([np.cos(b[..., 2]), np.sin(b[..., 2])], -1)
    va = np.stack([-ua[..., 1], ua[..., 0]], -1)
    vb = np.stack([-ub[..., 1], ub[..., 0]], -1)
    separated = np.zeros(d.shape[:-1], bool)
    for axis in (ua, va, ub, vb):
        dist = np.abs((d * axis).sum(-1))
        ra = 0.5 * a[..., 3] * np.abs((ua * axis).sum(-1)) + 0.5 * a[..., 4] * np.abs(
            (va * axis).sum(-1)
        )
        rb = 0.5 * b[..., 3] * np.abs((ub * axis).sum(-1)) + 0.5 * b[..., 4] * np.abs(
            (vb * axis).sum(-1)
        )
        separated |= dist >= ra + rb
    return ~separated


def time_to_collision(
    ego_box: np.ndarray,
    ego_velocity: np.ndarray,
    boxes: np.ndarray,
    velocities: np.ndarray,
    horizon: float = TTC_HORIZON_S,
    dt: float = 0.1,
) -> np.ndarray:
    """Constant-velocity time to collision of the ego with each agent: (A,) seconds, `horizon`
    where no overlap is predicted within it. ego_box (5,), ego_velocity (2,) m/s; boxes (A, 5),
    velocities (A, 2). Boxes keep their headings.

    Only agents whose circumscribed circle comes within reach of the ego's over [0, horizon]
    (closest approach of the centres under the relative velocity) are tested box by box:
    the others cannot overlap at any τ, so the result is the same, at a fraction of the cost."""
    ego_box = np.asarray(ego_box, np.float64)
    boxes = np.asarray(boxes, np.float64)
    first = np.full(len(boxes), horizon)
    rel = boxes[:, :2] - ego_box[:2]
    vel = np.asarray(velocities, np.float64) - np.asarray(ego_velocity, np.float64)
    when = np.clip(-(rel * vel).sum(1) / np.maximum((vel * vel).sum(1), 1e-12), 0.0, horizon)
    closest = rel + when[:, None] * vel
    reach = _circumradius(ego_box) + _circumradius(boxes)
    can = np.flatnonzero((closest * closest).sum(1) < reach * reach)
    if len(can) == 0:
        return first
    tau = np.arange(1, round(horizon / dt) + 1) * dt  # (T,)
    ego = np.broadcast_to(ego_box, (len(tau), 5)).copy()
    ego[:, :2] += tau[:, None] * np.asarray(ego_velocity)
    other = np.broadcast_to(boxes[can], (len(tau), len(can), 5)).copy()  # (T, A', 5)
    other[..., :2] += tau[:, None, None] * np.asarray(velocities, np.float64)[can][None]
    hit = boxes_overlap(ego[:, None], other)  # (T, A')
    first[can] = np.where(hit.any(0), tau[hit.argmax(0)], horizon)
    return first


def _circumradius(boxes: np.ndarray) -> np.ndarray:
    """Half the diagonal of boxes (..., 5): no point of the box is farther from its centre."""
    return 0.5 * np.hypot(boxes[..., 3], boxes[..., 4])


def overlapping(ego_box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """`boxes_overlap` of the ego box (5,) with boxes (A, 5), testing by the separating axes
    only the boxes whose circumscribed circles meet the ego's."""
    boxes = np.asarray(boxes, np.float64)
    ego_box = np.asarray(ego_box, np.float64)
    rel = boxes[:, :2] - ego_box[:2]
    reach = _circumradius(ego_box) + _circumradius(boxes)
    hit = np.zeros(len(boxes), bool)
    can = np.flatnonzero((rel * rel).sum(1) < reach * reach)
    if len(can):
        hit[can] = boxes_overlap(ego_box, boxes[can])
    return hit


__all__ = ["TTC_HORIZON_S", "box_corners", "boxes_overlap", "overlapping", "time_to_collision"]
