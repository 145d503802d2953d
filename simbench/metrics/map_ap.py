"""MapTR's vectorised-map average precision with Chamfer-distance matching.

Protocol (hustvl/MapTR, `map_utils/mean_ap.py`, `tpfp.py`, `tpfp_chamfer.py`, and the
dataset's `_evaluate_single`), reproduced decision for decision:

1. Predictions with fewer than 2 points are dropped (neither TP nor FP). Every remaining
   prediction and every GT polyline is resampled to 100 points at `linspace(0, length, 100)`
   in arclength, exactly as shapely's `LineString.interpolate` does it (bit for bit).
2. Per sample and class, a (prediction, GT) pair is a *candidate* only when the two lines'
   2 m buffers (flat caps, mitre joins, shapely's default mitre limit 5) intersect. Flat caps
   stop at a line's end points, so two short collinear segments end to end 0.1 m apart are
   no candidate although their Chamfer distance is small, and a zero-length line (empty
   buffer) is never one. For candidates the distance is the symmetric mean Chamfer distance
   (the mean of the two directed mean nearest-point distances); other pairs count as
   infinitely far (MapTR: a score of -100).
3. Each prediction is assigned to its nearest candidate GT. Going through the predictions in
   descending score, a prediction is a true positive when that distance is <= the threshold
   and its GT is not yet covered (it then covers it); otherwise it is a false positive.
   A sample without GT of that class makes all its predictions false positives.
4. Per class and threshold, the TP/FP flags of all samples are sorted by score, accumulated
   into a precision-recall curve, and AP is the VOC all-point area under its monotone
   envelope. A class without GT has AP 0.
5. The reported mAP is MapTR's `cls_aps.mean(0).mean()`: the mean over classes *and*
   thresholds {0.5, 1.0, 1.5} m, a class without GT counting as 0. (MapTR's `eval_map`
   prints a per-threshold mean that skips such classes; `count_empty_classes=False` gives it.)

One deliberate difference: ties in score are broken by input order (a stable sort, in each
sample and in the global ranking). MapTR's `np.argsort` is not stable, so its result under
ties depends on the numpy build and the CPU.

The geometry (resampling, Chamfer distances, the prefilter, and how it is made fast without
changing a decision) is in `simbench.metrics.polyline_match`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from simbench.errors import ConfigError
from simbench.metrics.polyline_match import (
    BUFFER_RADIUS,
    EVAL_POINTS,
    MITRE_LIMIT,
    buffer_candidates,
    buffer_reach,
    candidate_chamfer,
    chamfer_matrix,
    chamfer_pairs,
    resample_many,
)
from simbench.roads.types import CLASS_NAMES

THRESHOLDS: tuple[float, ...] = (0.5, 1.0, 1.5)


def tp_fp(scores: np.ndarray, cd: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """MapTR's greedy TP/FP assignment of one sample and class.

    scores: (P,) confidences; cd: (P, G) Chamfer distances, metres (inf: no candidate).
    Returns (tp, fp), each (P,) float in {0, 1}, in the input order. Ties in score go in
    input order (stable sort).
    """
    p, g = cd.shape
    tp = np.zeros(p)
    fp = np.zeros(p)
    if g == 0:
        fp[:] = 1.0
        return tp, fp
    nearest = cd.argmin(axis=1).tolist()
    ok = (cd.min(axis=1) <= threshold).tolist()
    covered = [False] * g
    # Sequential by nature: whether a prediction is a TP depends on the better-scored ones.
    for i in np.argsort(-scores, kind="stable").tolist():
        j = nearest[i]
        if ok[i] and not covered[j]:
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

    `buffer_radius`: MapTR's candidate prefilter (metres; None: every pair is a candidate).
    `count_empty_classes`: a class without GT has AP 0 and counts in the means (MapTR's
    reported mAP); False gives it AP None and leaves it out (MapTR's `eval_map` printout).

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
        *,
        buffer_radius: float | None = BUFFER_RADIUS,
        count_empty_classes: bool = True,
    ) -> None:
        if num_classes < 1:
            raise ConfigError(f"num_classes must be >= 1, got {num_classes}")
        if not thresholds or any(t <= 0 for t in thresholds):
            raise ConfigError(f"thresholds must be positive metres, got {list(thresholds)}")
        if num_samples < 2:
            raise ConfigError(f"num_samples must be >= 2, got {num_samples}")
        if buffer_radius is not None and not buffer_radius > 0:
            raise ConfigError(f"buffer_radius must be positive metres or None, got {buffer_radius}")
        names = class_names or [*CLASS_NAMES, *(f"class{i}" for i in range(4, num_classes))]
        self.class_names = tuple(names[:num_classes])
        self.num_classes = num_classes
        self.thresholds = tuple(float(t) for t in thresholds)
        self.num_samples = num_samples
        self.buffer_radius = None if buffer_radius is None else float(buffer_radius)
        self.count_empty_classes = count_empty_classes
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
        metres, ego frame (an array (P, n, 2) works); those with fewer than 2 points are
        dropped. gt_classes: (G,) int; gt_points: G polylines (G_i, 2), G_i >= 2; closed GT
        elements repeat their first point at the end.
        """
        pred_classes = np.asarray(pred_classes, dtype=np.int64).reshape(-1)
        pred_scores = np.asarray(pred_scores, dtype=np.float64).reshape(-1)
        gt_classes = np.asarray(gt_classes, dtype=np.int64).reshape(-1)
        if not (len(pred_classes) == len(pred_scores) == len(pred_points)):
            raise ValueError("pred_classes, pred_scores and pred_points must have equal length")
        if len(gt_classes) != len(gt_points):
            raise ValueError("gt_classes and gt_points must have equal length")
        if isinstance(pred_points, np.ndarray) and pred_points.ndim == 3:
            keep = np.full(len(pred_points), pred_points.shape[1] >= 2)
        else:
            keep = np.array([np.asarray(p).reshape(-1, 2).shape[0] >= 2 for p in pred_points])
        if not keep.all():  # MapTR drops predictions with fewer than 2 points
            kept = np.flatnonzero(keep)
            pred_classes, pred_scores = pred_classes[kept], pred_scores[kept]
            pred_points = [pred_points[i] for i in kept]
        pred = resample_many(pred_points, self.num_samples)
        gt = resample_many(gt_points, self.num_samples)
        self._num_samples_seen += 1
        same = pred_classes[:, None] == gt_classes[None, :]
        # Distances beyond the largest threshold change no decision; they are never computed.
        cd = candidate_chamfer(pred, gt, self.buffer_radius, same, max(self.thresholds))
        for c in range(self.num_classes):
            pi = np.flatnonzero(pred_classes == c)
            gi = np.flatnonzero(gt_classes == c)
            self._num_gt[c] += len(gi)
            if len(pi) == 0:
                continue
            sub = cd[np.ix_(pi, gi)]
            flags = np.stack([tp_fp(pred_scores[pi], sub, t)[0] for t in self.thresholds])
            self._scores[c].append(pred_scores[pi])
            self._tp[c].append(flags)

    def compute(self) -> dict:
        """{"mAP": float, "mAP_by_threshold": {thr: float}, "AP": {class: {thr: float|None}},
        "class_AP": {class: float|None}, "num_gt": {class: int}, "num_pred": {class: int},
        "num_samples": int}; thresholds are keyed like "0.5".

        "class_AP" is a class's AP averaged over thresholds (MapTR's `cls_aps.mean(0)`);
        "mAP" the mean over classes and thresholds (`cls_aps.mean(0).mean()`).
        """
        keys = [f"{t:g}" for t in self.thresholds]
        ap: dict[str, dict[str, float | None]] = {}
        num_pred: dict[str, int] = {}
        for c, name in enumerate(self.class_names):
            scores = np.concatenate(self._scores[c]) if self._scores[c] else np.zeros(0)
            num_pred[name] = len(scores)
            if self._num_gt[c] == 0:  # MapTR: recall 0 everywhere, so AP 0
                ap[name] = dict.fromkeys(keys, 0.0 if self.count_empty_classes else None)
                continue
            tp_all = (
                np.concatenate(self._tp[c], axis=1) if self._tp[c] else np.zeros((len(keys), 0))
            )
            # Stable: tied scores keep sample order (MapTR's default argsort does not promise it).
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
        class_ap = {
            n: None if v[keys[0]] is None else float(np.mean([v[k] for k in keys]))
            for n, v in ap.items()
        }
        return {
            "mAP": float(np.mean(list(by_thr.values()))),
            "mAP_by_threshold": by_thr,
            "AP": ap,
            "class_AP": class_ap,
            "num_gt": {n: int(self._num_gt[c]) for c, n in enumerate(self.class_names)},
            "num_pred": num_pred,
            "num_samples": self._num_samples_seen,
        }


__all__ = [
    "BUFFER_RADIUS",
    "EVAL_POINTS",
    "MITRE_LIMIT",
    "THRESHOLDS",
    "MapAP",
    "average_precision",
    "buffer_candidates",
    "buffer_reach",
    "candidate_chamfer",
    "chamfer_matrix",
    "chamfer_pairs",
    "resample_many",
    "tp_fp",
]
