"""`evaluate_mapper`: MapTR mAP, proper scores of the GT, and covariance-only scores.

- **mAP / AP**: `simbench.metrics.map_ap.MapAP` on MapTR's top-k post-processed detections.
- **Proper scores** on the Hungarian-matched predictions (the training matcher), each against
  its GT polyline in the matched ordering: the GT's NLL (the headline calibration), coverage
  of the 50 / 90 / 99 % Mahalanobis regions, the KS statistic of the GT's Mahalanobis²
  against χ²(2N) and the energy score (from samples).
- **On the eligible observed elements** (matched predictions whose GT the sensor saw whole:
  not a false positive, every point visible, not a ring — the elements the corruptor's Σ_true
  describes): the GT's NLL again (``nll_observed``); the **covariance-only** NLL
  ``cov_only_nll``: the GT under N(observation, Σ_pred), the head's covariance at one mean
  shared by every head, so a covariance that absorbs its own mean's errors cannot win; and
  ``floors``, the same score for the best covariance of each family at that mean
  (`simbench.metrics.family_floors`: Σ_true itself, its diagonal, its rank-R factor-analysis
  fit). ``mean_error_rms`` / ``noise_rms`` / ``mean_error_to_noise`` compare the mean's error
  with the sensor noise (√ of the mean diagonal of Σ_true) on those elements.
- **The low-rank loophole** (lrpd): ``lowrank`` holds the medians over matched elements of
  the share of the mean's error μ − GT that lies in span(L) (1 = the factor explains the
  whole error away as correlated noise), of tr(κ·L·Lᵀ) and of tr(D) (m² per element).
- ``kl_to_observation_law`` = KL(N(obs, Σ_true) ‖ N(μ_pred, Σ_pred)): how far the prediction
  is from the law of the observation given the GT. It is *not* a score — a perfect N(GT,
  Σ_true) is 2·(its NLL gap) away from it, copying the observation scores 0 and inflating Σ
  lowers it — and is kept only under this name, for comparison with older reports.

Calibration runs in float64. The ``det`` head has no density: its NLL, coverage and the
covariance-only scores are None (its energy score is the point error).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import torch

from simbench.metrics.calibration import NLL, Coverage, EnergyScore, GaussianKL, MahalanobisKS
from simbench.metrics.family_floors import diagonal_floor, factor_analysis
from simbench.metrics.map_ap import MapAP
from simbench.models.mapper.config import MapperConfig
from simbench.models.mapper.losses import match_batch
from simbench.models.mapper.matching import ordering_index
from simbench.models.mapper.model import Mapper
from simbench.models.mapper.predict import detections, iterate_outputs
from simbench.uncertainty import FullGauss, IIDGauss, LRPDGauss


def coordinate_permutation(closed: torch.Tensor, ordering: torch.Tensor, n: int) -> torch.Tensor:
    """Flattened-coordinate index (M, 2N) of each element's matched ordering."""
    idx = ordering_index(closed, n)  # (M, O, N)
    perm = idx[torch.arange(len(ordering)), ordering]  # (M, N)
    return torch.stack([2 * perm, 2 * perm + 1], dim=-1).flatten(-2)


def observation_of_gt(batch: dict) -> torch.Tensor:
    """(B, K) index of the eligible observation of each GT element, −1 when there is none.

    Eligible: not a false positive and every point visible (not truncated, occluded or out of
    range), so that Σ_true describes the residual obs − GT exactly.
    """
    b, k = batch["gt_classes"].shape
    out = torch.full((b, k), -1, dtype=torch.int64)
    valid = (
        batch["obs_mask"]
        & (batch["obs_gt_index"] >= 0)
        & ~batch["obs_false_positive"]
        & batch["obs_visible"].all(-1)
    )
    bi, mi = torch.nonzero(valid, as_tuple=True)
    out[bi, batch["obs_gt_index"][bi, mi]] = mi
    return out


class FamilyFloors:
    """NLL of targets under N(shared mean, best Σ of each family) for a known Σ_true."""

    def __init__(self, rank: int) -> None:
        self.rank = rank
        self.full, self.diagonal, self.lrpd = NLL(), NLL(), NLL()

    def update(self, target: torch.Tensor, mean: torch.Tensor, true_cov: torch.Tensor) -> None:
        """target, mean (k, 2N) m; true_cov (k, 2N, 2N) m²."""
        self.full.update(FullGauss.from_covariance(mean, true_cov), target)
        self.diagonal.update(IIDGauss(mean=mean, var=diagonal_floor(true_cov)), target)
        if self.rank > 0:
            diag, factor = factor_analysis(true_cov, self.rank)
            self.lrpd.update(LRPDGauss(mean=mean, diag=diag, factor=factor), target)

    def compute(self) -> dict[str, float]:
        out = {"full": self.full.compute()["nll"], "diagonal": self.diagonal.compute()["nll"]}
        if self.rank > 0:
            out[f"lrpd_rank{self.rank}"] = self.lrpd.compute()["nll"]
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
        self.nll, self.nll_obs, self.cov_only = NLL(), NLL(), NLL()
        self.kl, self.coverage, self.energy = GaussianKL(), Coverage(), EnergyScore()
        self.ks = MahalanobisKS()
        self.floors = FamilyFloors(model.cfg.rank if model.cfg.head == "lrpd" else 6)
        self.matched = 0
        self.observed = 0
        self.span_share: list[torch.Tensor] = []
        self.lowrank_trace: list[torch.Tensor] = []
        self.diag_trace: list[torch.Tensor] = []
        self.sq_err = 0.0
        self.sq_noise = 0.0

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
        dist = self.model.density(mean, extra)
        target = mt.target.flatten(-2).double()
        self.matched += len(mt.query)
        self.energy.update(dist.sample(self.samples, self.generator), target)
        if self.probabilistic:
            self.nll.update(dist, target)
            self.coverage.update(dist, target)
            self.ks.update(dist, target)
        if getattr(dist, "factor", None) is not None:
            self._lowrank(dist, mean - target)
        obs_idx = observation_of_gt(batch)[mt.batch, mt.gt]
        closed = batch["gt_closed"][mt.batch, mt.gt]
        # In a re-ordered ring the closing point repeats the first one, so the permuted
        # Σ_true would be singular: rings are left out of the comparison with the truth.
        has = (obs_idx >= 0) & ~closed
        if not has.any():
            return
        sel = torch.nonzero(has, as_tuple=True)[0]
        self.observed += len(sel)
        m = obs_idx[sel]
        perm = coordinate_permutation(closed[sel], mt.ordering[sel], n)
        bi = mt.batch[sel]
        obs = torch.gather(batch["obs_points"][bi, m].flatten(-2).double(), -1, perm)
        cov = batch["obs_cov"][bi, m].double()
        cov = cov[torch.arange(len(perm))[:, None, None], perm[:, :, None], perm[:, None, :]]
        tgt = target[sel]
        self.sq_err += float(((mean[sel] - tgt) ** 2).sum())
        self.sq_noise += float(cov.diagonal(dim1=-2, dim2=-1).sum())
        self.floors.update(tgt, obs, cov)
        if not self.probabilistic:
            return
        sub = _select_elements(dist, sel)
        self.nll_obs.update(sub, tgt)
        self.cov_only.update(dataclasses.replace(sub, mean=obs), tgt)
        self.kl.update(sub, obs, true_cov=cov)

    def _lowrank(self, dist: Any, err: torch.Tensor) -> None:
        factor = dist.factor * dist.kappa_t.reshape(-1, 1, 1).sqrt()
        q, _ = torch.linalg.qr(factor)  # orthonormal basis of span(L), (M, 2N, R)
        inside = (q.mT @ err[..., None]).squeeze(-1).pow(2).sum(-1)
        self.span_share.append(inside / err.pow(2).sum(-1).clamp_min(1e-12))
        self.lowrank_trace.append(factor.pow(2).sum((-2, -1)))
        self.diag_trace.append(dist.diag.sum(-1))

    def compute(self) -> dict[str, Any]:
        ap = self.ap.compute()
        coords = max(self.observed * 2 * self.model.cfg.num_points, 1)
        err = (self.sq_err / coords) ** 0.5 if self.observed else None
        noise = (self.sq_noise / coords) ** 0.5 if self.observed else None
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
            "coverage": None,
            "ks": None,
            "energy_score": self.energy.compute()["energy_score"] if self.matched else None,
            "nll_observed": None,
            "cov_only_nll": None,
            "floors": self.floors.compute() if self.observed else None,
            "mean_error_rms": err,
            "noise_rms": noise,
            "mean_error_to_noise": err / noise if err is not None and noise else None,
            "kl_to_observation_law": None,
            "lowrank": None,
        }
        if self.span_share:
            med = {
                "error_share_in_span": self.span_share,
                "trace_lowrank": self.lowrank_trace,
                "trace_diag": self.diag_trace,
            }
            report["lowrank"] = {k: float(torch.cat(v).median()) for k, v in med.items()}
        if self.probabilistic and self.matched:
            nll = self.nll.compute()
            report["nll"] = nll["nll"]
            report["nll_per_coord"] = nll["nll_per_coord"]
            cov = self.coverage.compute()
            report["coverage"] = {k.split("@")[1]: v for k, v in cov.items()}
            report["ks"] = self.ks.compute()["ks"]
        if self.probabilistic and self.observed:
            report["nll_observed"] = self.nll_obs.compute()["nll"]
            report["cov_only_nll"] = self.cov_only.compute()["nll"]
            report["kl_to_observation_law"] = self.kl.compute()["kl"]
        return report


def _select_elements(dist: Any, index: torch.Tensor) -> Any:
    """The distribution of the elements `index` of a 1-batch-dim distribution."""
    changes = {}
    for f in dataclasses.fields(dist):
        value = getattr(dist, f.name)
        if isinstance(value, torch.Tensor) and value.ndim >= 1 and f.name != "kappa":
            changes[f.name] = value[index]
    return dataclasses.replace(dist, **changes)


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

    NLL in nats per element (2N coordinates), the energy score and RMS errors in metres,
    coverage as fractions keyed "50", "90", "99".
    """
    ev = MapperEvaluator(model, config, samples=samples, seed=seed)
    for batch, out in iterate_outputs(model, dataset, batch_size, device):
        ev.update(batch, out)
    return ev.compute()


__all__ = [
    "FamilyFloors",
    "MapperEvaluator",
    "coordinate_permutation",
    "evaluate_mapper",
    "observation_of_gt",
]
