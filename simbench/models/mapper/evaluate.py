"""`evaluate_mapper`: MapTR mAP plus calibration against the target and against the truth.

- **mAP / AP**: `simbench.metrics.map_ap.MapAP` on MapTR's top-k post-processed detections.
- **Calibration** on the Hungarian-matched predictions (the training matcher), each against its
  GT polyline in the matched ordering: NLL, Mahalanobis coverage (50/90/99 %) and the energy
  score (from samples).
- **Against the truth**: for a matched prediction whose GT element was observed
  (``obs_gt_index``), the truth is N(obs_points, Σ_true), the posterior of the GT given the
  observation under a flat prior. ``oracle_nll`` is the GT's NLL under it (the floor no
  mapper can beat on average) and ``kl_to_truth`` is KL(N(obs, Σ_true) ‖ N(μ_pred, Σ_pred));
  ``nll_observed`` is the mapper's NLL on the same elements, comparable with ``oracle_nll``.
  Closed elements (rings) are left out of these three: matched in a cyclically shifted
  ordering, their closing point repeats the first, and the permuted Σ_true is singular.

Calibration runs in float64. The ``det`` head has no density: its NLL, coverage and KL are
reported as None (its energy score is the point error).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from simbench.metrics.calibration import NLL, Coverage, EnergyScore, GaussianKL, OracleNLL
from simbench.metrics.map_ap import MapAP
from simbench.models.mapper.config import MapperConfig
from simbench.models.mapper.heads import distribution
from simbench.models.mapper.losses import match_batch
from simbench.models.mapper.matching import ordering_index
from simbench.models.mapper.model import Mapper
from simbench.models.mapper.predict import detections, iterate_outputs


def coordinate_permutation(closed: torch.Tensor, ordering: torch.Tensor, n: int) -> torch.Tensor:
    """Flattened-coordinate index (M, 2N) of each element's matched ordering."""
    idx = ordering_index(closed, n)  # (M, O, N)
    perm = idx[torch.arange(len(ordering)), ordering]  # (M, N)
    return torch.stack([2 * perm, 2 * perm + 1], dim=-1).flatten(-2)


def observation_of_gt(batch: dict) -> torch.Tensor:
    """(B, K) index of the observation of each GT element, −1 when it was not observed."""
    b, k = batch["gt_classes"].shape
    out = torch.full((b, k), -1, dtype=torch.int64)
    valid = batch["obs_mask"] & (batch["obs_gt_index"] >= 0) & ~batch["obs_false_positive"]
    bi, mi = torch.nonzero(valid, as_tuple=True)
    out[bi, batch["obs_gt_index"][bi, mi]] = mi
    return out


class MapperEvaluator:
    """Accumulates every mapper metric over batches; `compute()` gives the report dict."""

    def __init__(self, model: Mapper, config: MapperConfig, samples: int = 32, seed: int = 0):
        self.model = model
        self.config = config
        self.samples = samples
        self.generator = torch.Generator().manual_seed(seed)
        self.ap = MapAP(num_classes=model.cfg.num_classes)
        self.probabilistic = model.cfg.head != "det"
        self.nll, self.nll_obs, self.oracle = NLL(), NLL(), OracleNLL()
        self.kl, self.coverage, self.energy = GaussianKL(), Coverage(), EnergyScore()
        self.matched = 0
        self.observed = 0

    @torch.no_grad()
    def update(self, batch: dict, out) -> None:
        gt_mask = batch["gt_mask"]
        for b in range(out.logits.shape[0]):
            det = detections(out, b)
            valid = gt_mask[b]
            self.ap.update(
                det.classes.numpy(),
                det.scores.numpy(),
                det.points.double().numpy(),
                batch["gt_classes"][b, valid].numpy(),
                batch["gt_points"][b, valid].double().numpy(),
            )
        mt, _ = match_batch(self.model, out, batch, self.config.loss)
        if len(mt.query) == 0:
            return
        n = self.model.cfg.num_points
        mean = out.mean[mt.batch, mt.query].double()
        extra = out.extra[mt.batch, mt.query].double()
        dist = distribution(self.model.cfg.head, mean, extra, self.model.cfg.rank, 1.0)
        target = mt.target.flatten(-2).double()
        self.matched += len(mt.query)
        self.energy.update(dist.sample(self.samples, self.generator), target)
        if not self.probabilistic:
            return
        self.nll.update(dist, target)
        self.coverage.update(dist, target)
        obs_idx = observation_of_gt(batch)[mt.batch, mt.gt]
        closed = batch["gt_closed"][mt.batch, mt.gt]
        # In a re-ordered ring the closing point repeats the first one, so the permuted
        # Σ_true would be singular: rings are left out of the comparison with the truth.
        has = (obs_idx >= 0) & ~closed
        if not has.any():
            return
        self.observed += int(has.sum())
        m = obs_idx.clamp_min(0)
        perm = coordinate_permutation(closed, mt.ordering, n)
        obs = batch["obs_points"][mt.batch, m].flatten(-2).double()
        cov = batch["obs_cov"][mt.batch, m].double()
        obs = torch.gather(obs, -1, perm)
        cov = cov[torch.arange(len(perm))[:, None, None], perm[:, :, None], perm[:, None, :]]
        # Unobserved elements get a harmless stand-in truth; the mask drops them.
        eye = torch.eye(2 * n, dtype=cov.dtype)
        cov = torch.where(has[:, None, None], cov, eye)
        obs = torch.where(has[:, None], obs, target)
        self.oracle.update(target, obs, true_cov=cov, mask=has)
        self.kl.update(dist, obs, true_cov=cov, mask=has)
        self.nll_obs.update(dist, target, mask=has)

    def compute(self) -> dict[str, Any]:
        ap = self.ap.compute()
        report: dict[str, Any] = {
            "head": self.model.cfg.head,
            "mAP": ap["mAP"],
            "mAP_by_threshold": ap["mAP_by_threshold"],
            "AP": ap["AP"],
            "num_frames": ap["num_samples"],
            "num_matched": self.matched,
            "num_observed": self.observed,
            "nll": None,
            "nll_per_coord": None,
            "nll_observed": None,
            "oracle_nll": None,
            "kl_to_truth": None,
            "coverage": None,
            "energy_score": self.energy.compute()["energy_score"] if self.matched else None,
        }
        if self.probabilistic and self.matched:
            nll = self.nll.compute()
            report["nll"] = nll["nll"]
            report["nll_per_coord"] = nll["nll_per_coord"]
            cov = self.coverage.compute()
            report["coverage"] = {k.split("@")[1]: v for k, v in cov.items()}
        if self.probabilistic and self.observed:
            report["nll_observed"] = self.nll_obs.compute()["nll"]
            report["oracle_nll"] = self.oracle.compute()["oracle_nll"]
            report["kl_to_truth"] = self.kl.compute()["kl"]
        return report


def evaluate_mapper(
    model: Mapper,
    config: MapperConfig,
    dataset: Sequence,
    batch_size: int = 8,
    samples: int = 32,
    seed: int = 0,
    device: str = "cpu",
) -> dict[str, Any]:
    """Evaluate `model` on every keyframe of `dataset`; see the module docstring for keys.

    NLL and KL are in nats per element (2N coordinates), the energy score in metres, coverage
    as fractions keyed "50", "90", "99".
    """
    ev = MapperEvaluator(model, config, samples=samples, seed=seed)
    for batch, out in iterate_outputs(model, dataset, batch_size, device):
        ev.update(batch, out)
    return ev.compute()


__all__ = ["MapperEvaluator", "coordinate_permutation", "evaluate_mapper", "observation_of_gt"]
