"""MapTR's vectorised-map average precision with Chamfer-distance matching.

Protocol (hustvl/MapTR, `map_utils/mean_ap.py`, `tpfp.py`, `tpfp_chamfer.py`):

1. Every predicted and ground-truth polyline is resampled to 100 points equally spaced in
   arclength.
2. Per sample and class, the distance between a prediction and a GT element is the symmetric
   mean Chamfer distance: the mean of the two directed mean nearest-point distances.
3. Per sample and class, each prediction is assigned to its *nearest* GT element. Going through
   the predictions in descending score, a prediction is a true positive when that distance is
   <= the threshold and its nearest GT is not yet covered (it then covers it); otherwise it is a
   false positive. A sample without GT of that class makes all its predictions false positives.
4. Per class and threshold, the TP/FP flags of all samples are sorted by score, accumulated
   into a precision-recall curve, and AP is the VOC all-point area under its interpolated
   (monotone) envelope.
5. mAP at a threshold is the mean AP over classes with at least one GT element; the reported
   mAP is the mean over the thresholds {0.5, 1.0, 1.5} m.

MapTR only computes Chamfer distances where the two lines' 2 m buffers intersect; lines whose
buffers do not intersect are more than 4 m apart, so skipping that prefilter changes no
decision at thresholds <= 1.5 m.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial.distance import cdist

from simbench.errors import ConfigError
from simbench.geometry import resample_polyline
from simbench.roads.types import CLASS_NAMES

THRESHOLDS: tuple[float, ...] = (0.5, 1.0, 1.5)
EVAL_POINTS = 100


def resample_many(polylines: Sequence[np.ndarray] | np.ndarray, n: int = EVAL_POINTS) -> np.ndarray:
    """Resample each polyline (P_i, 2) to `n` points: (K, n, 2) float64, metres."""
    out = np.zeros((len(polylines), n, 2))
    for k, pts in enumerate(polylines):
        out[k] = resample_polyline(np.asarray(pts, dtype=np.float64), n)
    return out


def chamfer_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Symmetric mean Chamfer distance between every pair: a (P, S, 2), b (G, T, 2) -> (P, G), m.

    CD(a, b) = (mean_i min_j |a_i - b_j| + mean_j min_i |a_i - b_j|) / 2.
    """
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    p, s, _ = a.shape
    g, t, _ = b.shape
    d = cdist(a.reshape(-1, 2), b.reshape(-1, 2)).reshape(p, s, g, t)
    return 0.5 * (d.min(axis=3).mean(axis=1) + d.min(axis=1).mean(axis=2))


def tp_fp(scores: np.ndarray, cd: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """MapTR's greedy TP/FP assignment of one sample and class.

    scores: (P,) confidences; cd: (P, G) Chamfer distances, metres. Returns (tp, fp), each (P,)
    float in {0, 1}, in the input order.
    """
    p, g = cd.shape
    tp = np.zeros(p)
    fp = np.zeros(p)
    if g == 0:
        fp[:] = 1.0
        return tp, fp
    nearest = cd.argmin(axis=1)
    nearest_cd = cd[np.arange(p), nearest]
    covered = np.zeros(g, dtype=bool)
    # Sequential by nature: whether a prediction is a TP depends on the better-scored ones.
    for i in np.argsort(-scores, kind="stable"):
        j = nearest[i]
        if nearest_cd[i] <= threshold and not covered[j]:
            covered[j] = True
            tp[i] = 1.0
        else:
            fp[i] = 1.0
    return tp, fp


def average_precision(recall: np.ndarray, precision: np.ndarray) -> float:
    """VOC all-point AP: area under the monotone envelope of the precision-recall curve.

    recall, precision: (D,) along detections sorted by descending score.
    """
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    step = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1]))


class MapAP:
    """Accumulates MapTR AP over samples, torchmetrics-style: `update` per sample, `compute`.

    Example:
        metric = MapAP()
        for frame in frames:
            metric.update(pred_classes, pred_scores, pred_points, gt_classes, gt_points)
        result = metric.compute()  # {"mAP": ..., "AP": {"divider": {"0.5": ...}, ...}, ...}
    """

    def __init__(
        self,
        num_classes: int = len(CLASS_NAMES),
        thresholds: Sequence[float] = THRESHOLDS,
        num_samples: int = EVAL_POINTS,
        class_names: Sequence[str] | None = None,
    ) -> None:
        if num_classes < 1:
            raise ConfigError(f"num_classes must be >= 1, got {num_classes}")
        if not thresholds or any(t <= 0 for t in thresholds):
            raise ConfigError(f"thresholds must be positive metres, got {list(thresholds)}")
        names = class_names or [*CLASS_NAMES, *(f"class{i}" for i in range(4, num_classes))]
        self.class_names = tuple(names[:num_classes])
        self.num_classes = num_classes
        self.thresholds = tuple(float(t) for t in thresholds)
        self.num_samples = num_samples
        self.reset()

    def reset(self) -> None:
        self._scores: list[list[np.ndarray]] = [[] for _ in range(self.num_classes)]
        self._tp: list[list[np.ndarray]] = [[] for _ in range(self.num_classes)]
        self._num_gt = np.zeros(self.num_classes, dtype=np.int64)
        self._num_samples_seen = 0

    def update(
        self,
        pred_classes: np.ndarray,
        pred_scores: np.ndarray,
        pred_points: Sequence[np.ndarray] | np.ndarray,
        gt_classes: np.ndarray,
        gt_points: Sequence[np.ndarray] | np.ndarray,
    ) -> None:
        """Add one sample.

        pred_classes: (P,) int; pred_scores: (P,) float; pred_points: P polylines (P_i, 2),
        metres, ego frame (an array (P, n, 2) works). gt_classes: (G,) int; gt_points: G
        polylines (G_i, 2); closed GT elements repeat their first point at the end.
        """
        pred_classes = np.asarray(pred_classes, dtype=np.int64).reshape(-1)
        pred_scores = np.asarray(pred_scores, dtype=np.float64).reshape(-1)
        gt_classes = np.asarray(gt_classes, dtype=np.int64).reshape(-1)
        if not (len(pred_classes) == len(pred_scores) == len(pred_points)):
            raise ValueError("pred_classes, pred_scores and pred_points must have equal length")
        if len(gt_classes) != len(gt_points):
            raise ValueError("gt_classes and gt_points must have equal length")
        pred = resample_many(pred_points, self.num_samples)
        gt = resample_many(gt_points, self.num_samples)
        self._num_samples_seen += 1
        for c in range(self.num_classes):
            pi = np.flatnonzero(pred_classes == c)
            gi = np.flatnonzero(gt_classes == c)
            self._num_gt[c] += len(gi)
            if len(pi) == 0:
                continue
            cd = chamfer_matrix(pred[pi], gt[gi])
            flags = np.stack([tp_fp(pred_scores[pi], cd, t)[0] for t in self.thresholds])
            self._scores[c].append(pred_scores[pi])
            self._tp[c].append(flags)

    def compute(self) -> dict:
        """{"mAP": float, "mAP_by_threshold": {thr: float}, "AP": {class: {thr: float|None}},
        "num_gt": {class: int}, "num_pred": {class: int}}; thresholds are keyed like "0.5".

        A class without GT has AP None and does not enter the means (as in MapTR).
        """
        keys = [f"{t:g}" for t in self.thresholds]
        ap: dict[str, dict[str, float | None]] = {}
        num_pred: dict[str, int] = {}
        for c, name in enumerate(self.class_names):
            scores = np.concatenate(self._scores[c]) if self._scores[c] else np.zeros(0)
            num_pred[name] = len(scores)
            if self._num_gt[c] == 0:
                ap[name] = dict.fromkeys(keys)
                continue
            tp_all = (
                np.concatenate(self._tp[c], axis=1) if self._tp[c] else np.zeros((len(keys), 0))
            )
            order = np.argsort(-scores, kind="stable")
            ap[name] = {}
            for k, key in enumerate(keys):
                tp = np.cumsum(tp_all[k, order])
                fp = np.cumsum(1.0 - tp_all[k, order])
                eps = np.finfo(np.float32).eps
                recall = tp / max(float(self._num_gt[c]), eps)
                precision = tp / np.maximum(tp + fp, eps)
                ap[name][key] = average_precision(recall, precision)
        by_thr = {}
        for key in keys:
            vals = [v[key] for v in ap.values() if v[key] is not None]
            by_thr[key] = float(np.mean(vals)) if vals else 0.0
        return {
            "mAP": float(np.mean(list(by_thr.values()))),
            "mAP_by_threshold": by_thr,
            "AP": ap,
            "num_gt": {n: int(self._num_gt[c]) for c, n in enumerate(self.class_names)},
            "num_pred": num_pred,
            "num_samples": self._num_samples_seen,
        }


__all__ = [
    "EVAL_POINTS",
    "THRESHOLDS",
    "MapAP",
    "average_precision",
    "chamfer_matrix",
    "resample_many",
    "tp_fp",
]
