"""`inspect_dataset`: counts, noise statistics versus range, and the exactness self-check."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from simbench.config import from_dict
from simbench.data.exactness import ExactnessCheck
from simbench.data.keyframe import Keyframe
from simbench.data.reader import Dataset
from simbench.perception.config import NoiseConfig
from simbench.perception.law import LAW_COLUMNS
from simbench.roads.types import CLASS_NAMES

RANGE_BIN_M = 5.0
_HIST_STEP_M = 0.001  # displacement histogram resolution: percentiles exact to 1 mm
_HIST_MAX_M = 20.0


class NoiseStats:
    """Displacement |obs − gt| of visible points of non-FP elements, by range |gt| from the
    ego in `RANGE_BIN_M` bins: count, mean, 95th percentile, and the RMS that Σ_true predicts
    (√(σ²x + σ²y) averaged over the same points). Streams; memory is O(bins)."""

    def __init__(self, max_range: float) -> None:
        self.edges = np.arange(0.0, max_range + RANGE_BIN_M, RANGE_BIN_M)
        nb = len(self.edges) - 1
        self._hist = np.zeros((nb, int(_HIST_MAX_M / _HIST_STEP_M) + 1), np.int64)
        self._sum = np.zeros(nb)
        self._var = np.zeros(nb)

    def add(self, kf: Keyframe) -> None:
        sel = ~kf.obs_false_positive
        if not sel.any():
            return
        obs = kf.obs_points[sel]
        gt = kf.gt_points[kf.obs_gt_index[sel]]
        vis = kf.obs_visible[sel]
        n = kf.num_points
        diag = np.diagonal(kf.obs_cov[sel], axis1=1, axis2=2).reshape(-1, n, 2).sum(-1)
        disp = np.linalg.norm(obs - gt, axis=-1)[vis]
        dist = np.linalg.norm(gt, axis=-1)[vis]
        b = np.clip(np.digitize(dist, self.edges) - 1, 0, len(self._sum) - 1)
        h = np.minimum((disp / _HIST_STEP_M).astype(np.int64), self._hist.shape[1] - 1)
        np.add.at(self._hist, (b, h), 1)
        np.add.at(self._sum, b, disp)
        np.add.at(self._var, b, diag[vis])

    def result(self) -> list[dict[str, Any]]:
        out = []
        for i in range(len(self._sum)):
            count = int(self._hist[i].sum())
            row: dict[str, Any] = {
                "range_m": [float(self.edges[i]), float(self.edges[i + 1])],
                "points": count,
            }
            if count:
                cdf = np.cumsum(self._hist[i])
                p95 = (np.searchsorted(cdf, 0.95 * count) + 1) * _HIST_STEP_M
                row["mean_m"] = float(self._sum[i] / count)
                row["p95_m"] = float(p95)
                row["predicted_rms_m"] = float(np.sqrt(self._var[i] / count))
            out.append(row)
        return out


def _law_summary(laws: list[np.ndarray]) -> dict[str, list[float]] | None:
    """[min, median, max] of each law column over the distinct laws among the given (K, 4)
    rows (one per scene, or one per road element); None without laws."""
    if not laws:
        return None
    rows = np.unique(np.concatenate(laws), axis=0)
    if len(rows) == 0:
        return None
    q = np.quantile(rows, [0.0, 0.5, 1.0], axis=0)
    return {name: [float(v) for v in q[:, i]] for i, name in enumerate(LAW_COLUMNS)}


def _counts() -> dict[str, Any]:
    zeros = dict.fromkeys(CLASS_NAMES, 0)
    return {
        "gt_elements": dict(zeros),
        "observed": dict(zeros),
        "false_positives": 0,
        "misses": 0,
        "partially_visible": 0,
        "agents": 0,
    }


def inspect_dataset(ds: Dataset, progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Read every keyframe of `ds` once and summarise it (a JSON-compatible dict): counts
    (per class; observed counts use the observed, possibly confused, class; misses are GT
    elements that no observation corrupts), noise statistics and the exactness self-check.
    `progress(k)` is called after each keyframe. With varied conditions, ``laws`` gives
    [min, median, max] of each law column over the distinct laws of the GT elements of each
    scene's first keyframe (None otherwise)."""
    noise = from_dict(NoiseConfig, ds.config["noise"], "noise")
    counts = _counts()
    noise_stats = NoiseStats(ds.bev.radius)
    check = ExactnessCheck(ds.num_points, independent_frames=noise.rho == 0.0)
    nc = len(CLASS_NAMES)
    laws: list[np.ndarray] = []
    seen: set[int] = set()
    for kf in ds:
        if kf.gt_law is not None and kf.scene_index not in seen:
            laws.append(kf.gt_law)
        seen.add(kf.scene_index)
        gt = np.bincount(kf.gt_classes, minlength=nc)
        real = ~kf.obs_false_positive
        obs = np.bincount(kf.obs_classes[real], minlength=nc)
        for c, name in enumerate(CLASS_NAMES):
            counts["gt_elements"][name] += int(gt[c])
            counts["observed"][name] += int(obs[c])
        counts["false_positives"] += int((~real).sum())
        counts["misses"] += len(kf.gt_classes) - len(np.unique(kf.obs_gt_index[real]))
        counts["partially_visible"] += int((real & ~kf.obs_visible.all(1)).sum())
        counts["agents"] += len(kf.agents_type)
        noise_stats.add(kf)
        check.add(kf)
        if progress is not None:
            progress(1)
    totals = ds.manifest["totals"]
    return {
        "root": str(ds.root),
        "scenario": ds.config.get("name", ""),
        "root_seed": ds.manifest["root_seed"],
        "scenes": totals["scenes"],
        "keyframes": len(ds),
        "shards": totals["shards"],
        "counts": counts,
        "noise_vs_range": noise_stats.result(),
        "exactness": check.result().to_json(),
        "laws": _law_summary(laws),
    }
