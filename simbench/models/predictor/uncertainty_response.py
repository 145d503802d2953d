"""Does a predictor read the map's uncertainty? Its forecasts as Σ is scaled, against known answers.

The same observation means are fed with their covariance multiplied by s ∈ `SCALES`. A
predictor that reads the uncertainty must move toward the **no-map** forecasts as s grows (an
infinitely uncertain map is no map) and toward the **GT-map** forecasts as s shrinks (a
certain map of these means; the closer the means are to the ground truth, the closer). The
references are, by default, the same network fed no map and the GT map (for a precision gate,
`gate`, the first is its exact limit); separately trained no-map and GT-map predictors can be
given instead.

Distances (metres), per agent with a valid current state, between two K-mode forecasts P and
Q in the scene frame: the **mode-matched ADE** — min over one-to-one assignments π of the
modes of mean_k ADE(P_k, Q_π(k)), ADE the mean over the F future steps of the point distance
(all K! assignments are tried: K = 6 gives 720). `uncertainty_response` reports per scale
its mean over agents to each reference, and minADE_K against the true futures (agents with a
fully observed future, `metrics.forecast`).

Scaling Σ by s is exact on every input the predictor reads: the marginals × s, the low-rank
rows × √s, and of the invariant features (`map_features`) the standard deviations s_t, s_n × √s
while the correlations stay (they do not depend on the scale).
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from simbench.errors import DataError
from simbench.metrics.forecast import ForecastMetrics
from simbench.models.predictor.config import PredictorConfig
from simbench.models.predictor.data import AgentSample, MapEstimate, collate_predictor
from simbench.models.predictor.model import HiVTPredictor

SCALES = (0.01, 0.1, 1.0, 10.0, 100.0)
Item = tuple[AgentSample, MapEstimate]
_STD_COLUMNS = (0, 1)  # s_t, s_n among `map_features.INVARIANT_NAMES`


def scale_uncertainty(
    est: MapEstimate, factor: float, elements: Sequence[int] | np.ndarray | None = None
) -> MapEstimate:
    """`est` with the covariance of `elements` (rows; None: all) multiplied by `factor` ≥ 0."""
    rows = np.arange(len(est.classes)) if elements is None else np.asarray(elements, np.int64)
    root = np.float32(np.sqrt(factor))
    cov, low = est.point_cov.copy(), est.lowrank.copy()
    cov[rows] *= np.float32(factor)
    low[rows] *= root
    inv = None
    if est.invariant is not None:
        inv = est.invariant.copy()
        for col in _STD_COLUMNS:
            inv[rows, :, col] *= root
    return dataclasses.replace(est, point_cov=cov, lowrank=low, invariant=inv)


def drop_elements(est: MapEstimate, elements: Sequence[int] | np.ndarray) -> MapEstimate:
    """`est` without the elements at rows `elements`."""
    keep = np.ones(len(est.classes), bool)
    keep[np.asarray(elements, np.int64)] = False
    return MapEstimate(
        classes=est.classes[keep],
        scores=est.scores[keep],
        mean=est.mean[keep],
        point_cov=est.point_cov[keep],
        lowrank=est.lowrank[keep],
        invariant=None if est.invariant is None else est.invariant[keep],
    )


@dataclasses.dataclass(frozen=True)
class AgentForecasts:
    """K-mode forecasts of the agents with a valid current state of a list of keyframes.

    modes: (M, K, F, 2) metres, scene frame; future: (M, F, 2); future_valid: (M, F) bool;
    keyframe: (M,) int64, the item each agent is from; agent: (M,) int64, its row there.
    """

    modes: np.ndarray
    future: np.ndarray
    future_valid: np.ndarray
    keyframe: np.ndarray
    agent: np.ndarray

    def min_ade(self) -> np.ndarray:
        """(M,) minADE_K per agent (the mode of smallest FDE), NaN without a fully observed
        future."""
        metrics = ForecastMetrics()
        metrics.update(self.modes, self.future, self.future_valid)
        out = np.full(len(self.modes), np.nan)
        out[self.future_valid.all(-1)] = metrics.values()[0]
        return out


def forecast_agents(
    model: HiVTPredictor, cfg: PredictorConfig, items: Sequence[Item], batch_size: int = 16
) -> AgentForecasts:
    """`model`'s forecasts (eval mode, no gradients) of every agent of `items`."""
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("m", "f", "v", "k", "a")}
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            for start in range(0, len(items), batch_size):
                chunk = items[start : start + batch_size]
                batch = collate_predictor(chunk, cfg.map_rank, cfg.lane_anchor)
                out = model(batch.inputs)
                mask = batch.inputs.agent_mask.numpy()
                rows, agents = np.nonzero(mask)
                parts["m"].append(out.loc_scene().numpy()[rows, agents])
                parts["f"].append(batch.future.numpy()[rows, agents])
                parts["v"].append(batch.future_valid.numpy()[rows, agents])
                parts["k"].append(rows + start)
                parts["a"].append(agents)
    finally:
        model.train(was_training)
    if not parts["m"]:
        raise DataError("no keyframes to forecast")
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return AgentForecasts(cat["m"], cat["f"], cat["v"], cat["k"], cat["a"])


def mode_matched_distance(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(M,) metres: min over one-to-one mode assignments of the mean ADE between the K-mode
    forecasts p and q, both (M, K, F, 2) in one frame (see the module docstring)."""
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    if p.shape != q.shape:
        raise DataError(f"forecasts of shapes {p.shape} and {q.shape} cannot be matched")
    k = p.shape[1]
    cost = np.linalg.norm(p[:, :, None] - q[:, None], axis=-1).mean(-1)  # (M, K, K)
    perms = np.array(list(itertools.permutations(range(k))))  # (K!, K)
    totals = cost[:, np.arange(k)[None], perms].sum(-1)  # (M, K!)
    return totals.min(-1) / k


def _same_agents(a: Sequence[Item], b: Sequence[Item], what: str) -> None:
    if len(a) != len(b) or any(x.frame_id != y.frame_id for (x, _), (y, _) in zip(a, b)):
        raise DataError(f"the {what} items are not the same keyframes as the observed ones")


def uncertainty_response(
    model: HiVTPredictor,
    cfg: PredictorConfig,
    observed: Sequence[Item],
    ground_truth: Sequence[Item],
    scales: Sequence[float] = SCALES,
    no_map: tuple[HiVTPredictor, PredictorConfig] | None = None,
    gt_map: tuple[HiVTPredictor, PredictorConfig] | None = None,
    batch_size: int = 16,
) -> dict[str, Any]:
    """The forecasts' response to Σ × s, as a JSON-able dict.

    observed: keyframes with observation maps and their Σ (e.g. Σ_true); ground_truth: the
    same keyframes (same order) with GT maps. no_map / gt_map: separately trained reference
    predictors (fed no map / the GT map); None: `model` itself. Returns

    - ``per_scale[str(s)]``: ``to_no_map`` and ``to_gt_map`` (mean mode-matched ADE to each
      reference's modes, metres) and ``minADE{K}`` (against the true futures);
    - ``references``: ``no_map`` / ``gt_map`` — "self" or "separate" — with their own
      ``minADE{K}``; ``agents`` (scored in the distances) and ``agents_with_future``
      (in minADE); ``scales``; ``monotone``: whether ``to_no_map`` falls and ``to_gt_map``
      rises along the increasing scales.
    """
    _same_agents(observed, ground_truth, "ground-truth")
    k = cfg.num_modes
    empty = [(s, MapEstimate.empty(m.mean.shape[1])) for s, m in observed]
    ref_none = forecast_agents(*(no_map or (model, cfg)), empty, batch_size)
    ref_gt = forecast_agents(*(gt_map or (model, cfg)), list(ground_truth), batch_size)
    per_scale: dict[str, dict[str, float]] = {}
    for s in sorted(scales):
        items = [(a, scale_uncertainty(m, s)) for a, m in observed]
        fc = forecast_agents(model, cfg, items, batch_size)
        per_scale[f"{s:g}"] = {
            "to_no_map": float(mode_matched_distance(fc.modes, ref_none.modes).mean()),
            "to_gt_map": float(mode_matched_distance(fc.modes, ref_gt.modes).mean()),
            f"minADE{k}": float(np.nanmean(fc.min_ade())),
        }
    rows = list(per_scale.values())
    to_none = [r["to_no_map"] for r in rows]
    to_gt = [r["to_gt_map"] for r in rows]
    return {
        "scales": [float(s) for s in sorted(scales)],
        "per_scale": per_scale,
        "references": {
            "no_map": "separate" if no_map else "self",
            "gt_map": "separate" if gt_map else "self",
            f"no_map_minADE{k}": float(np.nanmean(ref_none.min_ade())),
            f"gt_map_minADE{k}": float(np.nanmean(ref_gt.min_ade())),
        },
        "agents": len(ref_none.modes),
        "agents_with_future": int(ref_none.future_valid.all(-1).sum()),
        "monotone": {
            "to_no_map_falls": bool(np.all(np.diff(to_none) < 0)),
            "to_gt_map_rises": bool(np.all(np.diff(to_gt) > 0)),
        },
        "distance": "mean over agents of the mode-matched ADE (min over one-to-one mode "
        "assignments of the mean ADE), metres, scene frame",
    }


def agent_map_noise(items: Sequence[Item], fc: AgentForecasts, radius: float = 30.0) -> np.ndarray:
    """(M,) metres: how noisy each forecast agent's map is — the RMS standard deviation
    √(mean tr C_i) of the per-point marginals C_i of the map points within `radius` metres of
    the agent's current position (all of its keyframe's points when none is that close; 0 for
    a keyframe without map points). `fc` says which agents (`forecast_agents` of `items`)."""
    out = np.zeros(len(fc.keyframe))
    for j, (kf, row) in enumerate(zip(fc.keyframe, fc.agent)):
        sample, est = items[kf]
        if not len(est.classes):
            continue
        pts = est.mean.reshape(-1, 2)
        var = np.trace(est.point_cov, axis1=-2, axis2=-1).reshape(-1)
        near = np.linalg.norm(pts - sample.history[row, -1], axis=-1) < radius
        out[j] = float(np.sqrt(var[near].mean() if near.any() else var.mean()))
    return out
