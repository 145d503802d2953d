"""MapTR AP: hand-computed cases, MapTR's prefilter and resampling, and a per-pair reference."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from scipy.spatial.distance import cdist

from simbench.errors import ConfigError
from simbench.geometry import resample_polyline
from simbench.metrics.map_ap import (
    MapAP,
    average_precision,
    buffer_candidates,
    candidate_chamfer,
    chamfer_matrix,
    resample_many,
)

NAMES = ("divider", "ped_crossing", "boundary", "centerline")


def line(x0: float, y0: float, x1: float, y1: float, n: int = 20) -> np.ndarray:
    return resample_polyline(np.array([[x0, y0], [x1, y1]]), n)


def rectangle(cx: float, cy: float, n: int = 20) -> np.ndarray:
    corners = np.array([[cx - 4, cy - 1.5], [cx + 4, cy - 1.5], [cx + 4, cy + 1.5],
                        [cx - 4, cy + 1.5], [cx - 4, cy - 1.5]])  # fmt: skip
    return resample_polyline(corners, n)


def run_metric(samples: list, **kwargs) -> dict:
    """samples: [(preds [(cls, score, pts)], gts [(cls, pts)])]."""
    m = MapAP(**kwargs)
    for preds, gts in samples:
        m.update(
            np.array([c for c, _, _ in preds], np.int64),
            np.array([s for _, s, _ in preds]),
            [p for _, _, p in preds],
            np.array([c for c, _ in gts], np.int64),
            [p for _, p in gts],
        )
    return m.compute()


# --- an independent per-pair reference of MapTR's protocol, written with shapely ------------
def ref_resample(pts: np.ndarray) -> np.ndarray:
    ls = shapely.LineString(pts)
    return np.array([ls.interpolate(d).coords[0] for d in np.linspace(0, ls.length, 100)])


def ref_pair(p: np.ndarray, g: np.ndarray) -> float:
    """Chamfer distance when the 2 m flat/mitre buffers meet, else inf."""
    a, b = ref_resample(p), ref_resample(g)
    buf = [shapely.LineString(x).buffer(2.0, cap_style="flat", join_style="mitre") for x in (a, b)]
    if not buf[0].intersects(buf[1]):
        return np.inf
    d = cdist(a, b)
    return (d.min(axis=1).mean() + d.min(axis=0).mean()) / 2


def ref_ap(samples: list, cls: int, thr: float) -> float:
    dets, n_gt = [], 0  # dets: (score, is_tp)
    for preds, gts in samples:
        g = [pts for c, pts in gts if c == cls]
        n_gt += len(g)
        p = sorted([(s, pts) for c, s, pts in preds if c == cls and len(pts) >= 2],
                   key=lambda t: -t[0])  # fmt: skip
        covered = [False] * len(g)
        for score, pts in p:
            dists = [ref_pair(pts, gp) for gp in g]
            j = int(np.argmin(dists)) if g else -1
            ok = bool(g) and dists[j] <= thr and not covered[j]
            if ok:
                covered[j] = True
            dets.append((score, ok))
    if n_gt == 0:
        return 0.0
    dets.sort(key=lambda t: -t[0])
    ap, prev_r, tp = 0.0, 0.0, 0
    precisions, recalls = [], []
    for i, (_, ok) in enumerate(dets, start=1):
        tp += ok
        recalls.append(tp / n_gt)
        precisions.append(tp / i)
    for i, r in enumerate(recalls):
        if r > prev_r:
            ap += (r - prev_r) * max(precisions[i:])
            prev_r = r
    return ap


def check_against_reference(samples: list) -> dict:
    result = run_metric(samples)
    for c, name in enumerate(NAMES):
        for thr in (0.5, 1.0, 1.5):
            expected = ref_ap(samples, c, thr)
            assert result["AP"][name][f"{thr:g}"] == pytest.approx(expected, abs=1e-12), (name, thr)
    return result


# --- hand-computed cases -----------------------------------------------------------------------
def test_end_to_end_collinear_segments_are_no_candidates() -> None:
    # GT x in [0, 1.5], prediction x in [1.6, 3.1] on the same line. Every prediction point's
    # nearest GT point is (1.5, 0): mean distance (1.6 + 3.1) / 2 - 1.5 = 0.85, and the same
    # the other way, so CD = 0.85 m. Flat caps stop the 2 m buffers at the end points, and the
    # gap is 0.1 m: MapTR never compares them, so the prediction is an FP at every threshold.
    gt, pred = line(0, 0, 1.5, 0), line(1.6, 0, 3.1, 0)
    a, b = resample_many([pred]), resample_many([gt])
    assert chamfer_matrix(a, b)[0, 0] == pytest.approx(0.85, abs=1e-12)
    assert not buffer_candidates(a, b)[0, 0]
    assert candidate_chamfer(a, b)[0, 0] == np.inf
    samples = [([(0, 0.9, pred)], [(0, gt)])]
    assert all(v == 0.0 for v in run_metric(samples)["AP"]["divider"].values())
    unfiltered = run_metric(samples, buffer_radius=None)["AP"]["divider"]
    assert unfiltered == {"0.5": 0.0, "1": 1.0, "1.5": 1.0}
    # Overlapping by 0.1 m instead, the buffers meet: CD = (1.4^2 / 2) / 1.5 = 0.653 m
    # (continuous; the 100-point samples give slightly less), a TP at 1.0 and 1.5 m.
    over = line(1.4, 0, 2.9, 0)
    assert chamfer_matrix(resample_many([over]), b)[0, 0] == pytest.approx(0.6533, abs=0.01)
    ap = run_metric([([(0, 0.9, over)], [(0, gt)])])["AP"]["divider"]
    assert ap == {"0.5": 0.0, "1": 1.0, "1.5": 1.0}


def test_zero_length_prediction_never_matches() -> None:
    # All points at (5, 0) on the GT x in [0, 10], sampled at x_k = 10 k / 99: the dot's
    # nearest sample is 5/99 m away, and mean_k |x_k - 5| = 250/99 m, so CD = 255/198 = 1.288,
    # within 1.5 m; but its buffer is empty, so MapTR never compares it.
    gt = line(0, 0, 10, 0)
    dot = np.repeat([[5.0, 0.0]], 20, axis=0)
    cd = chamfer_matrix(resample_many([dot]), resample_many([gt]))[0, 0]
    assert cd == pytest.approx(255 / 198, abs=1e-12)
    samples = [([(2, 0.8, dot), (2, 0.7, dot[:2])], [(2, gt)])]
    assert all(v == 0.0 for v in run_metric(samples)["AP"]["boundary"].values())
    assert run_metric(samples, buffer_radius=None)["AP"]["boundary"]["1.5"] == 1.0


def test_predictions_with_fewer_than_two_points_are_dropped() -> None:
    gt = line(-20, 2, 20, 2)
    samples = [([(0, 0.9, gt[:1]), (0, 0.5, gt)], [(0, gt)])]
    result = run_metric(samples)
    # Kept as an FP above the TP it would halve the AP; dropped, AP is 1.
    assert result["AP"]["divider"]["0.5"] == 1.0
    assert result["num_pred"]["divider"] == 1


def test_class_without_gt_counts_as_zero() -> None:
    # GT only for dividers, perfectly predicted; a centerline prediction with no GT at all.
    # MapTR's cls_aps.mean(0).mean(): (1 + 0 + 0 + 0) / 4 = 0.25.
    a = line(-20, 2, 20, 2)
    samples = [([(0, 0.9, a), (3, 0.8, a)], [(0, a)])]
    result = run_metric(samples)
    assert result["mAP"] == pytest.approx(0.25)
    assert result["AP"]["centerline"] == {"0.5": 0.0, "1": 0.0, "1.5": 0.0}
    assert result["class_AP"] == {"divider": 1.0, "ped_crossing": 0.0, "boundary": 0.0,
                                  "centerline": 0.0}  # fmt: skip
    skipped = run_metric(samples, count_empty_classes=False)  # eval_map's own mean
    assert skipped["mAP"] == 1.0 and skipped["AP"]["centerline"]["0.5"] is None


def test_ties_in_score_follow_input_order() -> None:
    # Equal scores: an FP in the first sample and a TP in the second. The stable sort keeps
    # sample order: precision 1/2 at recall 1, AP 0.5; the other order gives AP 1.
    a = line(-20, 2, 20, 2)
    fp_sample = ([(0, 0.7, a)], [])
    tp_sample = ([(0, 0.7, a)], [(0, a)])
    assert run_metric([fp_sample, tp_sample])["AP"]["divider"]["0.5"] == 0.5
    assert run_metric([tp_sample, fp_sample])["AP"]["divider"]["0.5"] == 1.0


def test_perfect_predictions_give_ap_one() -> None:
    gts = [(0, line(-20, 2, 20, 2)), (2, line(-20, -8, 25, -6)), (1, rectangle(10, 0)),
           (3, line(-25, 0, 25, 0))]  # fmt: skip
    preds = [(c, 0.9 - 0.1 * i, p) for i, (c, p) in enumerate(gts)]
    result = check_against_reference([(preds, gts), (preds, gts)])
    assert result["mAP"] == pytest.approx(1.0)


def test_shift_of_0_7_m() -> None:
    gts = [(0, line(-20, 2, 20, 2)), (0, line(-20, -6, 20, -6))]
    preds = [(0, 0.9, p + np.array([0.0, 0.7])) for _, p in gts]
    a, b = resample_many([preds[0][2]]), resample_many([gts[0][1]])
    assert chamfer_matrix(a, b)[0, 0] == pytest.approx(0.7)
    ap = run_metric([(preds, gts)], count_empty_classes=False)["AP"]["divider"]
    assert ap == {"0.5": 0.0, "1": 1.0, "1.5": 1.0}


def test_duplicate_is_a_false_positive() -> None:
    a, b = line(-20, 2, 20, 2), line(-20, -6, 20, -6)
    gts = [(2, a), (2, b)]
    preds = [(2, 0.9, a), (2, 0.8, a + 0.05), (2, 0.7, b)]
    result = check_against_reference([(preds, gts)])
    # TP, FP, TP: recall (.5, .5, 1), precision (1, .5, 2/3) -> AP = .5 * 1 + .5 * 2/3.
    assert result["AP"]["boundary"]["1.5"] == pytest.approx(5 / 6)


def test_misses_cap_recall() -> None:
    gts = [(3, line(-20, y, 20, y)) for y in (-9.0, -3.0, 3.0, 9.0)]
    preds = [(3, 0.9, gts[0][1]), (3, 0.5, gts[2][1])]
    assert check_against_reference([(preds, gts)])["AP"]["centerline"]["0.5"] == 0.5


def test_closed_line_in_another_ordering() -> None:
    gt = rectangle(5, 2)
    ring = gt[:-1]
    other = np.concatenate([ring[7:], ring[:7]])[::-1]
    pred = np.vstack([other, other[:1]])
    assert not np.allclose(pred, gt)
    result = check_against_reference([([(1, 0.8, pred)], [(1, gt)])])
    assert all(v == pytest.approx(1.0) for v in result["AP"]["ped_crossing"].values())


def test_sample_without_gt_makes_false_positives() -> None:
    a = line(-20, 2, 20, 2)
    samples = [([(0, 0.8, a)], [(0, a)]), ([(0, 0.9, a)], [])]
    # FP (0.9) before TP (0.8): precision 1/2 at recall 1.
    assert check_against_reference(samples)["AP"]["divider"]["0.5"] == 0.5


# --- MapTR's resampling, Chamfer distance and prefilter, exactly -----------------------------
def random_lines(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """Wiggles, zigzags, rings, rectangles, hairpins, stubs, zero-length and near-straight."""
    out = []
    for k in range(n):
        kind, p = k % 8, int(rng.integers(2, 9))
        if kind == 0:
            pts = np.cumsum(rng.normal(0, rng.uniform(0.05, 4), (p, 2)), axis=0)
        elif kind == 1:
            pts = np.stack([np.linspace(0, rng.uniform(0.1, 20), p), (np.arange(p) % 2) * 2.0], 1)
        elif kind == 2:
            th = np.linspace(0, 2 * np.pi, p + 1)
            pts = np.stack([rng.uniform(0.5, 6) * np.cos(th), rng.uniform(0.5, 6) * np.sin(th)], 1)
        elif kind == 3:
            pts = np.array([[0.0, 0.0], [rng.uniform(0.05, 3), 0.0]])
        elif kind == 4:
            pts = np.repeat(rng.normal(0, 3, (1, 2)), p, axis=0)
        elif kind == 5:
            x = rng.uniform(1, 8)
            pts = np.array([[0, 0], [x, 0], [x - rng.uniform(0.5, x), rng.normal(0, 0.05)]])
        elif kind == 6:
            w, h = rng.uniform(1, 8), rng.uniform(1, 5)
            pts = np.array([[0, 0], [w, 0], [w, h], [0, h], [0, 0]], dtype=float)
        else:
            x = np.sort(rng.uniform(0, rng.uniform(0.5, 30), 20))
            pts = np.stack([x, rng.normal(0, rng.choice([0.003, 0.05, 0.3]), 20)], 1)
        rot = rng.uniform(0, 2 * np.pi)
        r = np.array([[np.cos(rot), -np.sin(rot)], [np.sin(rot), np.cos(rot)]])
        out.append(pts @ r.T + rng.uniform(-8, 8, 2))
    return out


def test_resampling_equals_shapely_interpolate_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    lines = random_lines(rng, 64)
    lines[5] = np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 1.0], [3.0, 1.0]])  # repeated point
    got = resample_many(lines)
    for k, pts in enumerate(lines):
        assert np.array_equal(got[k], ref_resample(pts)), k
    same_length = np.stack([x for x in lines if len(x) == 2])
    assert np.array_equal(
        resample_many(same_length), np.stack([ref_resample(x) for x in same_length])
    )


def test_chamfer_equals_cdist_bit_for_bit() -> None:
    rng = np.random.default_rng(1)
    a = resample_many(random_lines(rng, 12))
    b = resample_many(random_lines(rng, 9))
    got = chamfer_matrix(a, b)
    for i in range(len(a)):
        for j in range(len(b)):
            d = cdist(a[i], b[j])
            assert got[i, j] == (d.min(axis=-2).mean() + d.min(axis=-1).mean()) / 2


def test_prefilter_equals_shapely_on_hard_lines() -> None:
    rng = np.random.default_rng(2)
    lines = random_lines(rng, 160)
    a, b = resample_many(lines[:80]), resample_many(lines[80:])
    buf = [shapely.buffer(shapely.linestrings(x), 2.0, cap_style="flat", join_style="mitre")
           for x in (a, b)]  # fmt: skip
    meets = shapely.intersects(buf[0][:, None], buf[1][None, :])
    assert 0.05 < meets.mean() < 0.95
    assert np.array_equal(buffer_candidates(a, b), meets)
    full = np.where(meets, chamfer_matrix(a, b), np.inf)
    for limit in (0.5, 1.5, 3.0):
        expected = np.where(full <= limit, full, np.inf)
        assert np.array_equal(candidate_chamfer(a, b, max_distance=limit), expected)
    assert np.array_equal(candidate_chamfer(a, b), full)


def test_random_scenes_match_reference() -> None:
    rng = np.random.default_rng(3)
    samples = []
    for _ in range(4):
        gts = [(int(rng.integers(0, 4)), line(*rng.uniform(-15, 15, 4))) for _ in range(5)]
        gts.append((0, line(0, 0, 1.0, 0)))  # a short stub
        preds = []
        for c, p in gts:
            for _ in range(int(rng.integers(0, 3))):
                cls = c if rng.random() < 0.8 else int(rng.integers(0, 4))
                q = p + rng.normal(0, 0.6, 2)
                if rng.random() < 0.3:  # a piece just past the GT's end
                    u = (p[-1] - p[-2]) / np.linalg.norm(p[-1] - p[-2])
                    q = line(*(p[-1] + 0.1 * u), *(p[-1] + 1.6 * u))
                preds.append((cls, float(rng.random()), q))
        samples.append((preds, gts))
    check_against_reference(samples)


def test_average_precision_envelope() -> None:
    # Precision is interpolated by its running maximum from the right.
    ap = average_precision(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3]))
    assert ap == pytest.approx(5 / 6)


def test_bad_arguments() -> None:
    with pytest.raises(ConfigError, match="thresholds"):
        MapAP(thresholds=(0.0,))
    with pytest.raises(ConfigError, match="buffer_radius"):
        MapAP(buffer_radius=0.0)
    with pytest.raises(ValueError, match="at least 2"):
        MapAP().update(np.zeros(0), np.zeros(0), [], np.array([0]), [np.zeros((1, 2))])
