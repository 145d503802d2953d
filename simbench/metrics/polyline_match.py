"""MapTR's polyline geometry for evaluation, vectorised: resampling, Chamfer distance and the
buffer prefilter (hustvl/MapTR `map_utils/mean_ap.py` and `tpfp_chamfer.py`).

- `resample_many`: shapely's `LineString.interpolate` at `linspace(0, length, n)`, bit for bit.
- `chamfer_pairs` / `chamfer_matrix`: the symmetric mean Chamfer distance with the same
  floating-point operations as MapTR's `cdist` path, bit for bit.
- `buffer_candidates`: MapTR's prefilter, pairs whose 2 m buffers (flat caps, mitre joins,
  mitre limit 5) intersect.
- `candidate_chamfer`: both at once, fast: distances of candidates, inf elsewhere.

Speed, without changing a decision: at thresholds up to t, a pair decides nothing unless it
is a candidate *and* its distance is <= t (otherwise the prediction is an FP either way, or
another candidate GT is nearer). So `candidate_chamfer(..., max_distance=t)` rules pairs out
in numpy first, by the distance between their bounding boxes and then by a lower bound from
the boxes of runs of 10 samples (both bound the Chamfer distance from below); computes the
distances of the rest in cache-sized batches; and for pairs within t settles the buffer
test from those point distances where a sample of one line lies surely inside the other's
buffer (`_inside_buffer`), building exact shapely buffers only for the few pairs left
(ends that touch, stubs, sharp reversals).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely

EVAL_POINTS = 100
BUFFER_RADIUS = 2.0  # MapTR: custom_polyline_score(..., linewidth=2.)
MITRE_LIMIT = 5.0  # shapely's default, which MapTR uses
_CHUNK = 16  # pairs per distance block: 16 x 100 x 100 float64 = 1.3 MB stays in cache
_MARGIN = 0.05  # of the buffer radius, in the sure-intersection test


def _resample_group(pts: np.ndarray, n: int) -> np.ndarray:
    """(K, P, 2) polylines, P >= 2 -> (K, n, 2): shapely's interpolate at linspace(0, L, n).

    GEOS walks the segments with a running length and takes the first segment whose end lies
    beyond the target, p0 + f * (p1 - p0); the targets 0 and L give the end points exactly.
    """
    k, p, _ = pts.shape
    d = np.diff(pts, axis=1)
    seg = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])  # GEOS: sqrt(dx*dx + dy*dy)
    ends = np.cumsum(seg, axis=1)  # (K, P-1) running length at each segment's end
    length = ends[:, -1]
    t = np.zeros((k, n))
    pos = length > 0
    if pos.any():  # linspace changes its arithmetic for all rows if any row has zero length
        t[pos] = np.linspace(0.0, length[pos], n, axis=1)
    # First segment ending past t (P-1: past the end).
    idx = (ends[:, None, :] <= t[:, :, None]).sum(axis=2, dtype=np.intp)
    seg_i = np.minimum(idx, p - 2) + np.arange(k)[:, None] * (p - 1)
    starts = np.concatenate([np.zeros((k, 1)), ends[:, :-1]], axis=1)
    start = starts.ravel()[seg_i]  # running length at the segment's start
    ln = seg.ravel()[seg_i]
    frac = (t - start) / np.where(ln > 0, ln, 1.0)
    p0 = pts[:, :-1].reshape(-1, 2)[seg_i]
    dp = d.reshape(-1, 2)[seg_i]
    out = p0 + frac[..., None] * dp
    out = np.where((idx >= p - 1)[..., None], pts[:, -1:], out)
    return np.where((t <= 0)[..., None], pts[:, :1], out)


def resample_many(polylines: Sequence[np.ndarray] | np.ndarray, n: int = EVAL_POINTS) -> np.ndarray:
    """Resample each polyline (P_i, 2), P_i >= 2, to `n` points: (K, n, 2) float64, metres.

    Equal to shapely's `LineString(p).interpolate(d)` at `d = linspace(0, length, n)` bit for
    bit (MapTR's resampling), vectorised over polylines with the same number of points. A
    zero-length polyline gives `n` copies of its first point.
    """
    out = np.zeros((len(polylines), n, 2))
    if isinstance(polylines, np.ndarray) and polylines.ndim == 3:
        if len(polylines) and polylines.shape[1] < 2:
            raise ValueError(f"polylines have {polylines.shape[1]} point(s); at least 2 are needed")
        if len(polylines):
            out[:] = _resample_group(polylines.astype(np.float64, copy=False), n)
        return out
    arrays = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polylines]
    groups: dict[int, list[int]] = {}
    for k, a in enumerate(arrays):
        if len(a) < 2:
            raise ValueError(f"polyline {k} has {len(a)} point(s); at least 2 are needed")
        groups.setdefault(len(a), []).append(k)
    for idx in groups.values():
        out[np.asarray(idx)] = _resample_group(np.stack([arrays[i] for i in idx]), n)
    return out


def _turn_cosines(lines: np.ndarray) -> np.ndarray:
    """(K, J) cosine of the turning angle at every join of (K, S, 2) lines (1: straight on).

    A closed line (first point == last, as GEOS tests it) is buffered as a ring, so its
    closing vertex is a join too. Zero-length segments count as reversals (-1).
    """
    d = np.diff(lines, axis=1)
    norm = np.sqrt((d * d).sum(axis=2))
    u = d / np.where(norm > 0, norm, 1.0)[..., None]  # zero-length segments: u = 0
    closed = (lines[:, 0] == lines[:, -1]).all(axis=1) & (lines.shape[1] >= 4)
    wrap = np.where(closed, (u[:, -1] * u[:, 0]).sum(axis=1), 1.0)
    cos = np.concatenate([(u[:, :-1] * u[:, 1:]).sum(axis=2), wrap[:, None]], axis=1)
    zero = norm == 0
    cos[:, :-1][zero[:, :-1] | zero[:, 1:]] = -1.0
    cos[:, -1][closed & (zero[:, -1] | zero[:, 0])] = -1.0
    return cos


def buffer_reach(radius: float = BUFFER_RADIUS) -> float:
    """How far from a line its flat/mitre buffer can reach, whatever the line's shape.

    Every buffer point is within `radius` of the (GEOS-simplified) line but for mitre joins:
    a join within the mitre limit ends MITRE_LIMIT * radius from its vertex at most, and a
    sharper one is bevelled MITRE_LIMIT * radius along the bisector, its ends within
    radius * sqrt(MITRE_LIMIT**2 + 1) of the vertex. GEOS's simplification keeps a subset of
    the vertices, so no measure of the input's turns can bound it more tightly; 1 % margin.
    """
    return 1.01 * radius * float(np.hypot(MITRE_LIMIT, 1.0)) + 1e-6


def _box_overlap(ba: np.ndarray, bb: np.ndarray) -> np.ndarray:
    """(P, 4), (G, 4) boxes [xmin, ymin, xmax, ymax] -> (P, G) bool, True where they overlap."""
    return (
        (ba[:, None, 0] <= bb[None, :, 2])
        & (bb[None, :, 0] <= ba[:, None, 2])
        & (ba[:, None, 1] <= bb[None, :, 3])
        & (bb[None, :, 1] <= ba[:, None, 3])
    )


def _reach_boxes(lines: np.ndarray, radius: float) -> np.ndarray:
    """(K, 4) boxes that contain each line's buffer: its bounding box grown by its reach."""
    r = buffer_reach(radius)
    return np.concatenate([lines.min(axis=1) - r, lines.max(axis=1) + r], axis=1)


def _buffers(lines: np.ndarray, radius: float) -> np.ndarray:
    with np.errstate(all="ignore"):  # GEOS warns on zero-length lines (their buffer is empty)
        return shapely.buffer(
            shapely.linestrings(lines),
            radius,
            cap_style="flat",
            join_style="mitre",
            mitre_limit=MITRE_LIMIT,
        )


def _shapely_intersects(
    a: np.ndarray, b: np.ndarray, ii: np.ndarray, jj: np.ndarray, radius: float
) -> np.ndarray:
    """(M,) exact buffer test of pairs (a[ii], b[jj]), building each buffer once."""
    if len(ii) == 0:
        return np.zeros(0, dtype=bool)
    ua, ia = np.unique(ii, return_inverse=True)
    ub, ib = np.unique(jj, return_inverse=True)
    bufs = _buffers(np.concatenate([a[ua], b[ub]]), radius)
    return shapely.intersects(bufs[ia], bufs[len(ua) + ib])


def buffer_candidates(
    a: np.ndarray,
    b: np.ndarray,
    radius: float = BUFFER_RADIUS,
    allowed: np.ndarray | None = None,
) -> np.ndarray:
    """MapTR's prefilter: (P, G) bool, True where the `radius` buffers of a[p] and b[g] meet.

    a: (P, S, 2), b: (G, T, 2) resampled lines, metres; buffers have flat caps and mitre
    joins (`tpfp_chamfer.custom_polyline_score`). `allowed` (P, G) bool restricts the pairs
    tested (e.g. same class); the others are False. Boxes first, shapely for the rest.
    """
    out = np.zeros((len(a), len(b)), dtype=bool)
    if len(a) == 0 or len(b) == 0:
        return out
    box = _box_overlap(_reach_boxes(a, radius), _reach_boxes(b, radius))
    if allowed is not None:
        box &= allowed
    ii, jj = np.nonzero(box)
    out[ii, jj] = _shapely_intersects(a, b, ii, jj, radius)
    return out


def _chunk_boxes(lines: np.ndarray, chunks: int = 10) -> np.ndarray:
    """(K, S, 2) -> (K, c, 4) bounding boxes of `chunks` runs of consecutive samples."""
    k, n, _ = lines.shape
    c = chunks if n % chunks == 0 else 1
    runs = lines.reshape(k, c, n // c, 2)
    return np.concatenate([runs.min(axis=2), runs.max(axis=2)], axis=2)


def _chamfer_lower_bound(ca: np.ndarray, cb: np.ndarray) -> np.ndarray:
    """(M,) lower bounds of Chamfer distances from the chunk boxes (M, c, 4) of the pairs.

    A sample's distance to its nearest sample of the other line is at least the distance
    between its chunk's box and the nearest chunk box of the other line.
    """
    gap = np.maximum(
        ca[:, :, None, :2] - cb[:, None, :, 2:], cb[:, None, :, :2] - ca[:, :, None, 2:]
    )
    gap = np.maximum(gap, 0.0)
    d = np.sqrt((gap * gap).sum(axis=3))  # (M, c, c)
    return 0.5 * (d.min(axis=2).mean(axis=1) + d.min(axis=1).mean(axis=1))


def _inside_buffer(
    d2: np.ndarray, witness_a: np.ndarray, tame_b: np.ndarray, radius: float
) -> np.ndarray:
    """(C,) True where a sample of line a lies surely inside the buffer of line b.

    d2: (C, S, T) squared distances between the samples of a and b; witness_a (C, S) and
    tame_b (C,) from `_line_flags`. A witness sample a_i lies on a, away from its ends, so
    inside a's buffer. It is inside b's flat/mitre buffer when it is within `radius` of b
    and its nearest point of b is not an end point of b: it then lies in a segment's
    rectangle or in a join's mitre, which holds the round join of any turn but an exact
    reversal (GEOS bevels that flat; tame lines have none). The nearest point is not an end
    point when an interior sample b_j is nearer than both end points. Margins of 5 % of the
    radius cover GEOS's simplification of the input (1 %) and rounding; pairs this test
    does not settle go to shapely.
    """
    out = np.zeros(len(tame_b), dtype=bool)
    todo = np.flatnonzero(tame_b)
    for rows in (slice(None, None, 7), slice(None)):  # a few witnesses settle most pairs
        if len(todo) == 0:
            break
        hit = _witness(d2[todo, rows], witness_a[todo, rows], radius)
        out[todo[hit]] = True
        todo = todo[~hit]
    return out


def _witness(d2: np.ndarray, witness_a: np.ndarray, radius: float) -> np.ndarray:
    """(C,) some witness a_i within radius of b, nearest to an interior sample of b."""
    m = _MARGIN * radius
    t = d2.shape[2]
    j = d2.argmin(axis=2)
    near = np.sqrt(np.take_along_axis(d2, j[..., None], axis=2)[..., 0])
    ends = np.sqrt(np.minimum(d2[:, :, 0], d2[:, :, -1]))
    ok = (j > 0) & (j < t - 1) & (near <= radius - m) & (near + m < ends) & witness_a
    return ok.any(axis=1)


def _line_flags(lines: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(K, S) witness samples (farther than 2 margins from both end points) and (K,) tame
    lines (positive length, no join that (nearly) reverses: cosine of the turn > -0.99)."""
    m2 = (2 * _MARGIN * radius) ** 2
    e0, e1 = lines - lines[:, :1], lines - lines[:, -1:]
    r0 = (e0 * e0).sum(axis=2)
    witness = (r0 > m2) & ((e1 * e1).sum(axis=2) > m2)
    positive = r0.max(axis=1) > 0  # some point differs from the first: positive length
    return witness, positive & (_turn_cosines(lines).min(axis=1, initial=1.0) > -0.99)


def _pair_kernel(
    a: np.ndarray,
    b: np.ndarray,
    radius: float | None = None,
    flags_a: tuple[np.ndarray, np.ndarray] | None = None,
    flags_b: tuple[np.ndarray, np.ndarray] | None = None,
    within: float = np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Chamfer distances (M,) of pairs a (M, S, 2), b (M, T, 2) and (M,) bool: buffers surely
    meet (`_inside_buffer` either way), tested for pairs with distance <= `within` only
    (all False when `radius` is None).

    The same operations as MapTR's `cdist` then `min(-1).mean()` / `min(-2).mean()`, so the
    distances are equal to the bit (sqrt is monotone, so it is taken after the minimum).
    """
    cd = np.zeros(len(a))
    sure = np.zeros(len(a), dtype=bool)
    ax, ay = np.ascontiguousarray(a[..., 0]), np.ascontiguousarray(a[..., 1])
    bx, by = np.ascontiguousarray(b[..., 0]), np.ascontiguousarray(b[..., 1])
    for lo in range(0, len(a), _CHUNK):
        sl = slice(lo, lo + _CHUNK)
        d2 = np.subtract(ax[sl, :, None], bx[sl, None, :])
        d2 *= d2
        dy = np.subtract(ay[sl, :, None], by[sl, None, :])
        dy *= dy
        d2 += dy  # dx * dx + dy * dy, as scipy's cdist
        ab = np.sqrt(d2.min(axis=2)).mean(axis=-1)
        ba = np.sqrt(d2.min(axis=1)).mean(axis=-1)
        cd[lo : lo + _CHUNK] = (ba + ab) / 2
        if radius is None or flags_a is None or flags_b is None:
            continue
        sel = lo + np.flatnonzero(cd[lo : lo + _CHUNK] <= within)
        (wa, ta), (wb, tb) = ((f[sel] for f in fl) for fl in (flags_a, flags_b))
        block = d2[sel - lo]
        hit = _inside_buffer(block, wa, tb, radius)
        rest = np.flatnonzero(~hit)
        hit[rest] = _inside_buffer(block[rest].transpose(0, 2, 1), wb[rest], ta[rest], radius)
        sure[sel] = hit
    return cd, sure


def chamfer_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Symmetric mean Chamfer distance of matched pairs: a (M, S, 2), b (M, T, 2) -> (M,), m.

    Equal to the bit to MapTR's `cdist`-based value.
    """
    return _pair_kernel(a, b, None)[0]


def chamfer_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Symmetric mean Chamfer distance between every pair: a (P, S, 2), b (G, T, 2) -> (P, G), m.

    CD(a, b) = (mean_i min_j |a_i - b_j| + mean_j min_i |a_i - b_j|) / 2.
    """
    ii, jj = np.meshgrid(np.arange(len(a)), np.arange(len(b)), indexing="ij")
    return chamfer_pairs(a[ii.ravel()], b[jj.ravel()]).reshape(len(a), len(b))


def _box_distance(ba: np.ndarray, bb: np.ndarray) -> np.ndarray:
    """(P, 4), (G, 4) boxes -> (P, G) distances between them (0 where they overlap)."""
    gap = np.maximum(ba[:, None, :2] - bb[None, :, 2:], bb[None, :, :2] - ba[:, None, 2:])
    gap = np.maximum(gap, 0.0)
    return np.sqrt((gap * gap).sum(axis=2))


def candidate_chamfer(
    a: np.ndarray,
    b: np.ndarray,
    radius: float | None = BUFFER_RADIUS,
    allowed: np.ndarray | None = None,
    max_distance: float | None = None,
) -> np.ndarray:
    """(P, G) Chamfer distances of buffer candidates (`buffer_candidates`), inf elsewhere.

    a: (P, S, 2), b: (G, T, 2) resampled lines, metres. `radius=None` skips the prefilter
    (every allowed pair is a candidate). With `max_distance`, distances above it are inf
    too, and matching at thresholds <= `max_distance` is unchanged by that: pairs whose
    bounding boxes, then whose cheap lower bound, are farther apart are never computed, and
    only pairs within it get the buffer test.
    """
    cd = np.full((len(a), len(b)), np.inf)
    if len(a) == 0 or len(b) == 0:
        return cd
    pairs = np.ones((len(a), len(b)), dtype=bool) if allowed is None else allowed.copy()
    if max_distance is not None:  # Chamfer >= the distance between the bounding boxes
        boxes_a = np.concatenate([a.min(axis=1), a.max(axis=1)], axis=1)
        boxes_b = np.concatenate([b.min(axis=1), b.max(axis=1)], axis=1)
        pairs &= _box_distance(boxes_a, boxes_b) <= max_distance
    elif radius is not None:
        pairs &= _box_overlap(_reach_boxes(a, radius), _reach_boxes(b, radius))
    ii, jj = np.nonzero(pairs)
    if max_distance is not None:
        keep = _chamfer_lower_bound(_chunk_boxes(a)[ii], _chunk_boxes(b)[jj]) <= max_distance
        ii, jj = ii[keep], jj[keep]
    if radius is None:
        dist, sure = _pair_kernel(a[ii], b[jj])
    else:
        ua, ia = np.unique(ii, return_inverse=True)
        ub, ib = np.unique(jj, return_inverse=True)
        fa, fb = _line_flags(a[ua], radius), _line_flags(b[ub], radius)
        within = np.inf if max_distance is None else max_distance
        dist, sure = _pair_kernel(
            a[ii], b[jj], radius, (fa[0][ia], fa[1][ia]), (fb[0][ib], fb[1][ib]), within
        )
    if max_distance is not None:
        keep = dist <= max_distance
        ii, jj, dist, sure = ii[keep], jj[keep], dist[keep], sure[keep]
    if radius is not None:
        todo = np.flatnonzero(~sure)
        sure[todo] = _shapely_intersects(a, b, ii[todo], jj[todo], radius)
        ii, jj, dist = ii[sure], jj[sure], dist[sure]
    cd[ii, jj] = dist
    return cd


__all__ = [
    "BUFFER_RADIUS",
    "EVAL_POINTS",
    "MITRE_LIMIT",
    "buffer_candidates",
    "buffer_reach",
    "candidate_chamfer",
    "chamfer_matrix",
    "chamfer_pairs",
    "resample_many",
]
