"""What the ego can see: occlusion by agent boxes, seen from the ego origin.

Boxes are (A, 5) float64 [x, y, yaw, length, width] in the ego frame (metres, radians).
A box that contains the ego origin is ignored (it is the ego itself, or overlaps it).
"""

from __future__ import annotations

import numpy as np

from simbench.errors import ConfigError


def check_boxes(boxes: np.ndarray | None) -> np.ndarray:
    """Validate agent boxes; None gives an empty (0, 5) array."""
    if boxes is None:
        return np.zeros((0, 5))
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 5:
        raise ConfigError(f"agents must be (A, 5) [x, y, yaw, length, width], got {b.shape}")
    if not np.isfinite(b).all() or (b[:, 3:] < 0).any():
        raise ConfigError("agents must be finite with non-negative length and width")
    return b


def _box_frame(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per box: rotation (A, 2, 2), centre (A, 2), half extents (A, 2), ego origin in the box
    frame (A, 2)."""
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    centre = boxes[:, :2]
    half = 0.5 * boxes[:, 3:5]
    origin = np.einsum("aji,aj->ai", rot, -centre)
    return rot, centre, half, origin


def occluders(boxes: np.ndarray) -> np.ndarray:
    """The boxes that can occlude anything: (A', 5), those not containing the ego origin."""
    if len(boxes) == 0:
        return boxes
    _, _, half, origin = _box_frame(boxes)
    return boxes[~(np.abs(origin) <= half).all(-1)]


def occluded(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Whether the segment from the ego origin to each point crosses a box.

    points: (..., 2) float64, ego frame. boxes: (A, 5), as returned by `occluders`.
    Returns (...) bool. Points inside a box are occluded. Slab test, vectorised over
    points × boxes.
    """
    shape = points.shape[:-1]
    if len(boxes) == 0:
        return np.zeros(shape, bool)
    rot, centre, half, origin = _box_frame(boxes)
    p = points.reshape(-1, 1, 2) - centre  # (P, A, 2)
    p_box = np.einsum("aji,paj->pai", rot, p)
    d = p_box - origin
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - origin) / d
        t2 = (half - origin) / d
    lo = np.fmin(t1, t2)
    hi = np.fmax(t1, t2)
    # A zero direction component: the slab is all of t when the origin lies inside it.
    flat = d == 0.0
    inside = np.abs(origin) <= half
    lo = np.where(flat, np.where(inside, -np.inf, np.inf), lo)
    hi = np.where(flat, np.where(inside, np.inf, -np.inf), hi)
    t_in = np.maximum(lo.max(-1), 0.0)
    t_out = np.minimum(hi.min(-1), 1.0)
    return (t_in <= t_out).any(-1).reshape(shape)


def shadow_polygons(boxes: np.ndarray, far: float) -> list[np.ndarray]:
    """Polygons covering the region each box hides, out to distance `far` (metres).

    boxes: (A, 5), as returned by `occluders`. Returns 2A polygons (ego frame, metres): per
    box its outline (4, 2) and the quadrilateral (4, 2) between its two silhouette corners
    and their radial projections at distance `far`. Their union is exactly the set of
    points whose sight line from the origin crosses the box.
    """
    if len(boxes) == 0:
        return []
    rot, centre, half, _ = _box_frame(boxes)
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64)
    corners = centre[:, None, :] + np.einsum("aij,akj->aki", rot, signs[None] * half[:, None])
    u = centre / np.maximum(np.linalg.norm(centre, axis=-1, keepdims=True), 1e-12)
    cross = u[:, None, 0] * corners[..., 1] - u[:, None, 1] * corners[..., 0]
    dot = (u[:, None, :] * corners).sum(-1)
    ang = np.arctan2(cross, dot)
    rows = np.arange(len(boxes))
    c_min = corners[rows, ang.argmin(1)]
    c_max = corners[rows, ang.argmax(1)]
    reach = max(far, 2.0 * float(np.linalg.norm(corners, axis=-1).max()))

    def project(c: np.ndarray) -> np.ndarray:
        return c * (reach / np.maximum(np.linalg.norm(c, axis=-1, keepdims=True), 1e-12))

    quads = np.stack([c_min, c_max, project(c_max), project(c_min)], 1)
    return [*corners, *quads]
