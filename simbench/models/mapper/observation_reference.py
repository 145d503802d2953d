"""The sensor as a mapper: the reference rows every mapper is read against.

- ``observation`` as a det prediction: every observed element (false positives included, as
  the sensor reports them) with score 1 and its observed class, scored by MapTR's mAP — the
  ceiling of a mapper that reads its sensor.
- Its densities on the eligible elements (not a false positive, every point visible, not a
  ring — those whose residual Σ_true describes exactly): the GT under N(obs, Σ_true), under
  N(obs, diag Σ_true) and under N(obs, rank-R factor-analysis fit of Σ_true) — NLL, coverage,
  KS of the Mahalanobis² against χ²(2N), energy score. These are what a head of each family
  reaches with the observation as its mean and the best covariance it can express; a mapper
  that knows road shapes can beat them (they are references, not floors).
- ``gt_mean_nll``: the GT under N(GT, Σ_true), what a perfect mean with Σ_true would score
  (no realisable mapper: it shows how much the mean's error costs).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from simbench.data.torch_dataset import collate_keyframes
from simbench.metrics.calibration import NLL, Coverage, EnergyScore, MahalanobisKS
from simbench.metrics.family_floors import diagonal_floor, factor_analysis
from simbench.metrics.map_ap import MapAP
from simbench.models.mapper.evaluate import observation_of_gt
from simbench.uncertainty import FullGauss, IIDGauss, LRPDGauss


class _DensityScores:
    def __init__(self) -> None:
        self.nll, self.coverage, self.ks, self.energy = NLL(), Coverage(), MahalanobisKS(), None

    def update(self, dist: Any, target: torch.Tensor, samples: torch.Tensor | None) -> None:
        self.nll.update(dist, target)
        self.coverage.update(dist, target)
        self.ks.update(dist, target)
        if samples is not None:
            self.energy = self.energy or EnergyScore()
            self.energy.update(samples, target)

    def compute(self) -> dict[str, Any]:
        cov = self.coverage.compute()
        return {
            "nll": self.nll.compute()["nll"],
            "coverage": {k.split("@")[1]: v for k, v in cov.items()},
            "ks": self.ks.compute()["ks"],
            "energy_score": None if self.energy is None else self.energy.compute()["energy_score"],
        }


def evaluate_observation(
    dataset: Sequence,
    rank: int = 6,
    batch_size: int = 16,
    samples: int = 16,
    seed: int = 0,
    num_classes: int = 4,
) -> dict[str, Any]:
    """The observation's reference rows over every keyframe of `dataset` (module docstring).

    rank: R of the low-rank-plus-diagonal family fit. NLL in nats per element.
    """
    gen = torch.Generator().manual_seed(seed)
    ap = MapAP(num_classes=num_classes)
    full, diag, lrpd = _DensityScores(), _DensityScores(), _DensityScores()
    gt_mean = NLL()
    elements = 0
    for start in range(0, len(dataset), batch_size):
        stop = min(start + batch_size, len(dataset))
        batch = collate_keyframes([dataset[i] for i in range(start, stop)])
        for b in range(batch["raster"].shape[0]):
            om, gm = batch["obs_mask"][b], batch["gt_mask"][b]
            ap.update(
                batch["obs_classes"][b, om].numpy(),
                np.ones(int(om.sum())),
                batch["obs_points"][b, om].double().numpy(),
                batch["gt_classes"][b, gm].numpy(),
                batch["gt_points"][b, gm].double().numpy(),
            )
        obs_of = observation_of_gt(batch)
        keep = (obs_of >= 0) & batch["gt_mask"] & ~batch["gt_closed"]
        bi, gi = torch.nonzero(keep, as_tuple=True)
        if len(bi) == 0:
            continue
        mi = obs_of[bi, gi]
        target = batch["gt_points"][bi, gi].flatten(-2).double()
        obs = batch["obs_points"][bi, mi].flatten(-2).double()
        cov = batch["obs_cov"][bi, mi].double()
        elements += len(bi)
        truth = FullGauss.from_covariance(obs, cov)
        full.update(truth, target, truth.sample(samples, gen))
        d = IIDGauss(mean=obs, var=diagonal_floor(cov))
        diag.update(d, target, d.sample(samples, gen))
        if rank > 0:
            fd, ff = factor_analysis(cov, rank)
            lr = LRPDGauss(mean=obs, diag=fd, factor=ff)
            lrpd.update(lr, target, lr.sample(samples, gen))
        gt_mean.update(FullGauss.from_covariance(target, cov), target)
    result = ap.compute()
    report: dict[str, Any] = {
        "mAP": result["mAP"],
        "mAP_by_threshold": result["mAP_by_threshold"],
        "AP": result["AP"],
        "num_frames": result["num_samples"],
        "num_elements": elements,
        "densities": None,
        "gt_mean_nll": None,
    }
    if elements:
        report["densities"] = {"true": full.compute(), "diagonal": diag.compute()}
        if rank > 0:
            report["densities"][f"lrpd_rank{rank}"] = lrpd.compute()
        report["gt_mean_nll"] = gt_mean.compute()["nll"]
    return report


__all__ = ["evaluate_observation"]
