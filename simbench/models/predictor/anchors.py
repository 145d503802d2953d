"""Lane-following anchors: where an agent would be if it kept its speed along its lane.

The predictor is handed, per agent, one path read off the (estimated) map — the centerline it
drives on, continued through the successor best aligned with it at each end — sampled at the
agent's current speed every 0.1 s. A decoder mode can follow it (a learned gate per mode) or
not; without a centerline near the agent there is no anchor. This gives the map a direct way
into the forecast, which a small model trained for a few epochs on a CPU does not find by
itself from attention over map tokens (the map-shift test shows it: without anchors a shifted
map changes nothing).

Lines are treated as undirected (a mapper's polylines have no reliable direction): each is
followed in the direction closer to the agent's heading.
"""

from __future__ import annotations

import numpy as np

from simbench.roads.types import MapClass

MAX_OFFSET_M = 4.0  # a centerline farther than this from the agent is not its lane
MAX_ANGLE = np.deg2rad(45.0)  # nor one whose direction differs more than this
JOIN_M = 2.5  # a successor starts within this of the end of the current line
ANGLE_COST_M = 3.0  # metres per radian of heading error when choosing lines
DT_S = 0.1  # the anchor's time step
MAX_LINKS = 4  # successors followed at most


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _best_starts(lines: np.ndarray, p: np.ndarray, heading: np.ndarray) -> list:
    """Per agent, (element, segment, fraction, reversed) of the best projection of its
    position `p` (A, 2) with `heading` (A,) on `lines` (L, N, 2), or None when no line is near
    enough and aligned: all agents against all segments at once, (A, L, N-1)."""
    a, b = lines[:, :-1], lines[:, 1:]
    d = b - a
    dd = np.maximum((d * d).sum(-1), 1e-12)  # (L, N-1)
    rel = p[:, None, None] - a[None]  # (A, L, N-1, 2)
    t = np.clip((rel * d).sum(-1) / dd, 0.0, 1.0)
    dist = np.linalg.norm(a + t[..., None] * d - p[:, None, None], axis=-1)
    err = _wrap(np.arctan2(d[..., 1], d[..., 0]) - heading[:, None, None])
    rev = np.abs(err) > np.pi / 2
    err = np.where(rev, _wrap(err + np.pi), err)
    ok = (dist < MAX_OFFSET_M) & (np.abs(err) < MAX_ANGLE) & (dd > 1e-6)
    cost = np.where(ok, dist + ANGLE_COST_M * np.abs(err), np.inf).reshape(len(p), -1)
    best = cost.argmin(1)
    out = []
    for i, k in enumerate(best):
        if not ok[i].any():
            out.append(None)
            continue
        e, j = np.unravel_index(int(k), ok.shape[1:])
        out.append((int(e), int(j), float(t[i, e, j]), bool(rev[i, e, j])))
    return out


class _Ends:
    """Both ends of every line, for finding successors: the first point and the direction of
    the first segment of each line followed forwards (column 0) and backwards (column 1)."""

    def __init__(self, lines: np.ndarray) -> None:
        n = lines.shape[1]
        self.start = np.stack([lines[:, 0], lines[:, -1]], 1)  # (L, 2, 2)
        second = np.stack([lines[:, min(1, n - 1)], lines[:, n - 1 - min(1, n - 1)]], 1)
        step = second - self.start
        self.angle = np.arctan2(step[..., 1], step[..., 0])  # (L, 2)

    def successor(self, end: np.ndarray, direction: float, used: set[int]):
        """(element, reversed) of the line that continues from `end` best aligned with
        `direction`, or None; ties go to the lower element, forwards first."""
        gap = np.linalg.norm(self.start - end, axis=-1)
        err = np.abs(_wrap(self.angle - direction))
        ok = (gap <= JOIN_M) & (err < MAX_ANGLE)
        ok[list(used)] = False
        if not ok.any():
            return None
        cost = np.where(ok, gap + ANGLE_COST_M * err, np.inf)
        e, o = np.unravel_index(int(np.argmin(cost)), ok.shape)
        return int(e), bool(o)


def _centerlines(points: np.ndarray, classes: np.ndarray) -> np.ndarray | None:
    lines = np.asarray(points, np.float64)[np.asarray(classes) == MapClass.CENTERLINE]
    if len(lines) == 0 or lines.shape[1] < 2:
        return None
    return lines


def lane_anchor(
    points: np.ndarray,
    classes: np.ndarray,
    origin: np.ndarray,
    heading: float,
    speed: float,
    steps: int,
    dt: float = DT_S,
    max_links: int = MAX_LINKS,
) -> np.ndarray | None:
    """(steps, 2) positions, scene frame, metres, every `dt` s at constant `speed` (m/s) along
    the agent's lane; None without a centerline near the agent at `origin` (2,) with
    `heading` (rad). points: (E, N, 2) map element means; classes: (E,)."""
    lines = _centerlines(points, classes)
    if lines is None:
        return None
    origin = np.asarray(origin, np.float64)[None]
    start = _best_starts(lines, origin, np.array([float(heading)]))[0]
    return _follow(lines, _Ends(lines), start, speed, steps, dt, max_links)


def _follow(
    lines: np.ndarray,
    ends: _Ends,
    start: tuple | None,
    speed: float,
    steps: int,
    dt: float,
    max_links: int,
) -> np.ndarray | None:
    """The anchor (steps, 2) from `start` (see `_best_starts`) along `lines` and up to
    `max_links` successors."""
    if start is None:
        return None
    e, j, t, rev = start
    line = lines[e][::-1] if rev else lines[e]
    if rev:  # segment j of the reversed line is segment N-2-j of the original, t -> 1 - t
        j, t = len(line) - 2 - j, 1.0 - t
    first = line[j] + t * (line[j + 1] - line[j])
    path = [first[None], line[j + 1 :]]
    used = {e}
    for _ in range(max_links):
        end, prev = path[-1][-1], (path[-1][-2] if len(path[-1]) > 1 else path[-2][-1])
        step = end - prev
        nxt = ends.successor(end, float(np.arctan2(step[1], step[0])), used)
        if nxt is None:
            break
        used.add(nxt[0])
        path.append((lines[nxt[0]][::-1] if nxt[1] else lines[nxt[0]])[1:])
    path = np.concatenate(path)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=-1)
    keep = np.concatenate([[True], seg > 1e-6])
    path = path[keep]
    if len(path) < 2:
        return None
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=-1))])
    want = max(float(speed), 0.0) * dt * np.arange(1, steps + 1)
    # beyond the end of the mapped lane: straight on along its last direction
    tail = path[-1] - path[-2]
    tail = tail / max(float(np.linalg.norm(tail)), 1e-9)
    x = np.interp(want, s, path[:, 0]) + np.maximum(want - s[-1], 0.0) * tail[0]
    y = np.interp(want, s, path[:, 1]) + np.maximum(want - s[-1], 0.0) * tail[1]
    return np.stack([x, y], -1)


def current_speed(history: np.ndarray, valid: np.ndarray, dt: float = 0.1, window: int = 5):
    """m/s from the last `window` valid steps of `history` (H, 2), 0 without two."""
    idx = np.flatnonzero(valid)
    if len(idx) < 2:
        return 0.0
    idx = idx[-(window + 1) :]
    return float(np.linalg.norm(history[idx[-1]] - history[idx[0]]) / ((idx[-1] - idx[0]) * dt))


def batch_anchors(
    history: np.ndarray,
    history_valid: np.ndarray,
    heading: np.ndarray,
    points: np.ndarray,
    classes: np.ndarray,
    steps: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Anchors of the A agents of one keyframe: (A, steps, 2) float32 scene frame and (A,)
    bool; agents without a valid current state or a lane get none."""
    a = len(heading)
    out = np.zeros((a, steps, 2), np.float32)
    ok = np.zeros(a, bool)
    lines = _centerlines(points, classes)
    live = np.flatnonzero(history_valid[:, -1])
    if lines is None or len(live) == 0:
        return out, ok
    ends = _Ends(lines)
    origins = history[live, -1].astype(np.float64)
    starts = _best_starts(lines, origins, heading[live].astype(np.float64))
    for i, start in zip(live, starts, strict=True):
        speed = current_speed(history[i], history_valid[i])
        path = _follow(lines, ends, start, speed, steps, DT_S, MAX_LINKS)
        if path is not None:
            out[i], ok[i] = path, True
    return out, ok
