"""MapTR AP against a brute-force reference (explicit loops and PR curve) and known values."""

from __future__ import annotations

import numpy as np
import pytest

from simbench.errors import ConfigError
from simbench.geometry import resample_polyline
from simbench.metrics.map_ap import MapAP, average_precision, chamfer_matrix


def line(x0: float, y0: float, x1: float, y1: float, n: int = 20) -> np.ndarray:
    return resample_polyline(np.array([[x0, y0], [x1, y1]]), n)


def rectangle(cx: float, cy: float, n: int = 20) -> np.ndarray:
    corners = np.array([[cx - 4, cy - 1.5], [cx + 4, cy - 1.5], [cx + 4, cy + 1.5],
                        [cx - 4, cy + 1.5], [cx - 4, cy - 1.5]])  # fmt: skip
    return resample_polyline(corners, n)


# --- the independent reference ---------------------------------------------------------------
def ref_chamfer(a: np.ndarray, b: np.ndarray) -> float:
    a = resample_polyline(a, 100)
    b = resample_polyline(b, 100)
    ab = [float(np.hypot(*(b - p).T).min()) for p in a]
    ba = [float(np.hypot(*(a - q).T).min()) for q in b]
    return (sum(ab) / len(ab) + sum(ba) / len(ba)) / 2


def ref_ap(samples: list, cls: int, thr: float) -> float | None:
    """samples: [(preds [(cls, score, pts)], gts [(cls, pts)])]."""
    dets = []  # (score, is_tp)
    n_gt = 0
    for preds, gts in samples:
        g = [pts for c, pts in gts if c == cls]
        n_gt += len(g)
        p = sorted([(s, pts) for c, s, pts in preds if c == cls], key=lambda t: -t[0])
        covered = [False] * len(g)
        for score, pts in p:
            if not g:
                dets.append((score, False))
                continue
            dists = [ref_chamfer(pts, gp) for gp in g]
            j = int(np.argmin(dists))
            ok = dists[j] <= thr and not covered[j]
            if ok:
                covered[j] = True
            dets.append((score, ok))
    if n_gt == 0:
        return None
    dets.sort(key=lambda t: -t[0])
    recalls, precisions, tp = [], [], 0
    for i, (_, ok) in enumerate(dets, start=1):
        tp += ok
        recalls.append(tp / n_gt)
        precisions.append(tp / i)
    ap, prev_r = 0.0, 0.0
    for i, r in enumerate(recalls):
        if r > prev_r:
            ap += (r - prev_r) * max(precisions[i:])
            prev_r = r
    return ap


def run_metric(samples: list) -> dict:
    m = MapAP()
    for preds, gts in samples:
        m.update(
            np.array([c for c, _, _ in preds], np.int64),
            np.array([s for _, s, _ in preds]),
            [p for _, _, p in preds],
            np.array([c for c, _ in gts], np.int64),
            [p for _, p in gts],
        )
    return m.compute()


def check_against_reference(samples: list) -> dict:
    result = run_metric(samples)
    for c, name in enumerate(("divider", "ped_crossing", "boundary", "centerline")):
        for thr in (0.5, 1.0, 1.5):
            expected = ref_ap(samples, c, thr)
            got = result["AP"][name][f"{thr:g}"]
            if expected is None:
                assert got is None
            else:
                assert got == pytest.approx(expected, abs=1e-9), (name, thr)
    return result


# --- known cases -------------------------------------------------------------------------------
def test_perfect_predictions_give_ap_one() -> None:
    gts = [(0, line(-20, 2, 20, 2)), (2, line(-20, -8, 25, -6)), (1, rectangle(10, 0))]
    preds = [(c, 0.9 - 0.1 * i, p) for i, (c, p) in enumerate(gts)]
    result = check_against_reference([(preds, gts), (preds, gts)])
    assert result["mAP"] == pytest.approx(1.0)
    assert result["AP"]["centerline"]["0.5"] is None  # no GT: excluded from the mean


def test_shift_of_0_7_m() -> None:
    gts = [(0, line(-20, 2, 20, 2)), (0, line(-20, -6, 20, -6))]
    preds = [(0, 0.9, p + np.array([0.0, 0.7])) for _, p in gts]
    assert chamfer_matrix(
        resample_polyline(preds[0][2], 100)[None], resample_polyline(gts[0][1], 100)[None]
    )[0, 0] == pytest.approx(0.7)
    result = check_against_reference([(preds, gts)])
    ap = result["AP"]["divider"]
    assert ap["0.5"] == 0.0 and ap["1"] == pytest.approx(1.0) and ap["1.5"] == pytest.approx(1.0)
    assert result["mAP"] == pytest.approx(2 / 3)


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
    result = check_against_reference([(preds, gts)])
    assert result["AP"]["centerline"]["0.5"] == pytest.approx(0.5)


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
    result = check_against_reference(samples)
    # FP (0.9) before TP (0.8): precision 1/2 at recall 1.
    assert result["AP"]["divider"]["0.5"] == pytest.approx(0.5)


def test_random_scenes_match_reference() -> None:
    rng = np.random.default_rng(3)
    samples = []
    for _ in range(4):
        gts = [(int(rng.integers(0, 3)), line(*rng.uniform(-15, 15, 4))) for _ in range(4)]
        preds = []
        for c, p in gts:
            for _ in range(int(rng.integers(0, 3))):
                cls = c if rng.random() < 0.8 else int(rng.integers(0, 3))
                preds.append((cls, float(rng.random()), p + rng.normal(0, 0.6, 2)))
        samples.append((preds, gts))
    check_against_reference(samples)


def test_average_precision_envelope() -> None:
    # Precision is interpolated by its running maximum from the right.
    ap = average_precision(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3]))
    assert ap == pytest.approx(5 / 6)


def test_bad_thresholds() -> None:
    with pytest.raises(ConfigError, match="thresholds"):
        MapAP(thresholds=(0.0,))
