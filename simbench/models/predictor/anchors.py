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

import math

import numpy as np
from numba import njit

from simbench.roads.types import MapClass

MAX_OFFSET_M = 4.0  # a centerline farther than this from the agent is not its lane
MAX_ANGLE = np.deg2rad(45.0)  # nor one whose direction differs more than this
JOIN_M = 2.5  # a successor starts within this of the end of the current line
ANGLE_COST_M = 3.0  # metres per radian of heading error when choosing lines
DT_S = 0.1  # the anchor's time step
MAX_LINKS = 4  # successors followed at most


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
    path, found, _ = _anchor_kernel(
        lines,
        np.asarray(origin, np.float64).reshape(1, 2),
        np.array([float(heading)]),
        np.array([float(speed)]),
        steps,
        dt,
        max_links,
    )
    return path[0] if found[0] else None


@njit(cache=True)
def current_speeds(
    history: np.ndarray, valid: np.ndarray, rows: np.ndarray, dt: float = 0.1, window: int = 5
) -> np.ndarray:
    """m/s of agents `rows` (R,) of `history` (A, H, 2) / `valid` (A, H): the displacement over
    their last `window` valid steps (from the (window + 1)-th last valid one to the last) over
    its duration; 0 for an agent with fewer than two valid steps."""
    out = np.zeros(len(rows))
    for q in range(len(rows)):
        i = rows[q]
        last, first, seen = -1, -1, 0
        for k in range(history.shape[1] - 1, -1, -1):
            if valid[i, k]:
                if last < 0:
                    last = k
                first = k
                seen += 1
                if seen == window + 1:
                    break
        if seen < 2:
            continue
        # In the history's own precision (training data is float32), as np.linalg.norm of
        # the difference was: the anchors of every dataset stay what they were.
        dx = history[i, last, 0] - history[i, first, 0]
        dy = history[i, last, 1] - history[i, first, 1]
        out[q] = math.sqrt(dx * dx + dy * dy) / ((last - first) * dt)
    return out


def batch_anchors(
    history: np.ndarray,
    history_valid: np.ndarray,
    heading: np.ndarray,
    points: np.ndarray,
    classes: np.ndarray,
    steps: int,
    with_elements: bool = False,
) -> tuple[np.ndarray, ...]:
    """Anchors of the A agents of one keyframe: (A, steps, 2) float32 scene frame and (A,)
    bool; agents without a valid current state or a lane get none. The same anchors as
    `lane_anchor` agent by agent, in one compiled pass (`_anchor_kernel`): the closed loop
    asks for them every 0.1 s.

    with_elements: also return (A, MAX_LINKS + 1) int64, the rows of `points` of the lines
    each anchor follows in order, −1 padded (all −1 without an anchor) — what a precision
    gate weights the anchor by (`gate.anchor_weight`)."""
    a = len(heading)
    lines = _centerlines(points, classes)
    live = np.flatnonzero(history_valid[:, -1])
    used = np.full((a, MAX_LINKS + 1), -1, np.int64)
    if lines is None or len(live) == 0:
        empty = np.zeros((a, steps, 2), np.float32), np.zeros(a, bool)
        return (*empty, used) if with_elements else empty
    speeds = current_speeds(
        np.ascontiguousarray(history), np.ascontiguousarray(history_valid), live, DT_S
    )
    path, found, line_rows = _anchor_kernel(
        np.ascontiguousarray(lines),
        np.ascontiguousarray(history[live, -1], np.float64),
        np.ascontiguousarray(heading[live], np.float64),
        speeds,
        steps,
        DT_S,
        MAX_LINKS,
    )
    out = np.zeros((a, steps, 2), np.float32)
    ok = np.zeros(a, bool)
    out[live[found]] = path[found]
    ok[live] = found
    if not with_elements:
        return out, ok
    rows = np.flatnonzero(np.asarray(classes) == MapClass.CENTERLINE)  # line -> element row
    picked = line_rows[found]
    used[live[found]] = np.where(picked >= 0, rows[np.maximum(picked, 0)], -1)
    return out, ok, used


@njit(cache=True)
def _anchor_kernel(
    lines: np.ndarray,
    origins: np.ndarray,
    headings: np.ndarray,
    speeds: np.ndarray,
    steps: int,
    dt: float,
    max_links: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Anchors (A, steps, 2) of agents at `origins` (A, 2) with `headings` and `speeds` (A,)
    on centerlines (L, N, 2), whether each has one (A,), and the lines each follows in order
    (A, max_links + 1) int64, −1 padded.

    Per agent: the best projection on any segment (distance + `ANGLE_COST_M` · heading error,
    within `MAX_OFFSET_M` and `MAX_ANGLE`, each line followed in the direction nearer the
    heading); from there along the line and up to `max_links` successors (a line not yet used
    whose start, either end, lies within `JOIN_M` of the path's end and turns by less than
    `MAX_ANGLE`, the cheapest by gap + `ANGLE_COST_M` · turn; ties to the lower element,
    forwards first); repeated points dropped; sampled every `dt` at the agent's speed and
    continued straight along the last segment beyond the end."""
    n_lines, n = lines.shape[0], lines.shape[1]
    pi = np.pi
    out = np.zeros((len(origins), steps, 2))
    found = np.zeros(len(origins), np.bool_)
    followed = np.full((len(origins), max_links + 1), -1, np.int64)
    # both ends of every line (`_Ends`): start point and first-segment angle per orientation
    second = min(1, n - 1)
    start = np.empty((n_lines, 2, 2))
    angle = np.empty((n_lines, 2))
    for e in range(n_lines):
        for o in range(2):
            i0, i1 = (0, second) if o == 0 else (n - 1, n - 1 - second)
            start[e, o, 0], start[e, o, 1] = lines[e, i0, 0], lines[e, i0, 1]
            angle[e, o] = math.atan2(
                lines[e, i1, 1] - start[e, o, 1], lines[e, i1, 0] - start[e, o, 0]
            )
    path = np.empty((n * (max_links + 1) + 1, 2))
    for q in range(len(origins)):
        px, py, heading = origins[q, 0], origins[q, 1], headings[q]
        best, best_e, best_j, best_t, best_rev = np.inf, -1, 0, 0.0, False
        for e in range(n_lines):
            for j in range(n - 1):
                ax, ay = lines[e, j, 0], lines[e, j, 1]
                dx, dy = lines[e, j + 1, 0] - ax, lines[e, j + 1, 1] - ay
                dd = max(dx * dx + dy * dy, 1e-12)
                t = min(max(((px - ax) * dx + (py - ay) * dy) / dd, 0.0), 1.0)
                qx, qy = ax + t * dx - px, ay + t * dy - py
                dist = math.sqrt(qx * qx + qy * qy)
                err = (math.atan2(dy, dx) - heading + pi) % (2 * pi) - pi
                rev = abs(err) > pi / 2
                if rev:
                    err = (err + pi + pi) % (2 * pi) - pi
                if dist < MAX_OFFSET_M and abs(err) < MAX_ANGLE and dd > 1e-6:
                    cost = dist + ANGLE_COST_M * abs(err)
                    if cost < best:
                        best, best_e, best_j, best_t, best_rev = cost, e, j, t, rev
        if best_e < 0:
            continue
        # `_follow`: the path from the projection along the line and its successors
        e, j, t = best_e, best_j, best_t
        if best_rev:
            j, t = n - 2 - j, 1.0 - t
        count = 0
        for k in range(j, n):
            src = k if not best_rev else n - 1 - k
            if k == j:
                nxt = j + 1 if not best_rev else n - 2 - j
                sx, sy = lines[e, src, 0], lines[e, src, 1]
                path[0, 0] = sx + t * (lines[e, nxt, 0] - sx)
                path[0, 1] = sy + t * (lines[e, nxt, 1] - sy)
            else:
                path[count, 0], path[count, 1] = lines[e, src, 0], lines[e, src, 1]
            count += 1
        used = np.zeros(n_lines, np.bool_)
        used[e] = True
        chain = np.full(max_links + 1, -1, np.int64)
        chain[0] = e
        for link in range(max_links):
            ex, ey = path[count - 1, 0], path[count - 1, 1]
            direction = math.atan2(ey - path[count - 2, 1], ex - path[count - 2, 0])
            cheapest, ce, co = np.inf, -1, 0
            for f in range(n_lines):
                if used[f]:
                    continue
                for o in range(2):
                    gx, gy = start[f, o, 0] - ex, start[f, o, 1] - ey
                    gap = math.sqrt(gx * gx + gy * gy)
                    err = abs((angle[f, o] - direction + pi) % (2 * pi) - pi)
                    if gap <= JOIN_M and err < MAX_ANGLE:
                        cost = gap + ANGLE_COST_M * err
                        if cost < cheapest:
                            cheapest, ce, co = cost, f, o
            if ce < 0:
                break
            used[ce] = True
            chain[link + 1] = ce
            for k in range(1, n):
                src = k if co == 0 else n - 1 - k
                path[count, 0], path[count, 1] = lines[ce, src, 0], lines[ce, src, 1]
                count += 1
        # drop repeated points (a point within 1e-6 m of the one before it)
        kept = np.empty((count, 2))
        kept[0] = path[0]
        m = 1
        for k in range(1, count):
            dx, dy = path[k, 0] - path[k - 1, 0], path[k, 1] - path[k - 1, 1]
            if math.sqrt(dx * dx + dy * dy) > 1e-6:
                kept[m] = path[k]
                m += 1
        if m < 2:
            continue
        s = np.zeros(m)
        for k in range(1, m):
            dx, dy = kept[k, 0] - kept[k - 1, 0], kept[k, 1] - kept[k - 1, 1]
            s[k] = s[k - 1] + math.sqrt(dx * dx + dy * dy)
        tx, ty = kept[m - 1, 0] - kept[m - 2, 0], kept[m - 1, 1] - kept[m - 2, 1]
        norm = max(math.sqrt(tx * tx + ty * ty), 1e-9)
        tx, ty = tx / norm, ty / norm
        want = max(speeds[q], 0.0) * dt * np.arange(1, steps + 1)
        xs = np.interp(want, s, kept[:m, 0])
        ys = np.interp(want, s, kept[:m, 1])
        for k in range(steps):
            beyond = max(want[k] - s[m - 1], 0.0)
            out[q, k, 0] = xs[k] + beyond * tx
            out[q, k, 1] = ys[k] + beyond * ty
        found[q] = True
        followed[q] = chain
    return out, found, followed
