"""Mapper training loss: Hungarian matching, then focal classification + the head's NLL.

Per decoder layer (the last one and, as auxiliary losses, the earlier ones):

- **classification**: sigmoid focal loss over all queries and classes, matched queries
  targeting their GT class, the rest "no object" (all classes off), divided by the number
  of GT elements;
- **negative log-likelihood** (probabilistic heads): the head's NLL of the GT polyline in the
  matched ordering (metres), per coordinate. ``loss.nll_gradient`` says where its gradient
  flows: "faithful" (default) trains only the uncertainty head, at a stop-gradient mean and
  trunk — a covariance cannot then explain mean errors away, and the means train exactly as
  det's do —, "detach_mean" also the trunk, "full" everything (the plain NLL);
  ``loss.beta_nll`` > 0 weights each element by its stop-gradient variance^β (β-NLL);
- **points**: MapTR's L1 on normalised point coordinates, weighted by `points_weight`: the
  regression loss of ``det`` and, for the other heads, the anchor of the mean (the NLL's pull
  on the mean fades as the variance grows, and an LRPD factor can explain a mean offset as
  low-rank noise instead of correcting it);
- **direction**: MapTR's direction loss, 1 - cosine between the predicted and GT directions of
  consecutive points (normalised coordinates).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from simbench.errors import DataError
from simbench.models.mapper.config import LossConfig
from simbench.models.mapper.matching import Match, gt_orderings, hungarian_match
from simbench.models.mapper.model import Mapper, MapperOutput


def sigmoid_focal_loss(
    logits: torch.Tensor, targets: torch.Tensor, alpha: float, gamma: float
) -> torch.Tensor:
    """Summed sigmoid focal loss (RetinaNet): logits, targets (..., C) with targets in {0, 1}."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    a_t = alpha * targets + (1 - alpha) * (1 - targets)
    return (a_t * (1 - p_t).pow(gamma) * ce).sum()


@dataclass
class MatchedTargets:
    """Matched pairs of a batch, flattened over frames (M pairs).

    batch / query / gt: (M,) indices; target: (M, N, 2) GT points in the matched ordering,
    metres; ordering: (M,) the index of that ordering; classes: (M,) GT classes.
    """

    batch: torch.Tensor
    query: torch.Tensor
    gt: torch.Tensor
    ordering: torch.Tensor
    target: torch.Tensor
    classes: torch.Tensor


def match_batch(
    model: Mapper, out: MapperOutput, batch: dict, cfg: LossConfig
) -> tuple[MatchedTargets, list[Match]]:
    """Hungarian-match every frame of `batch` against the layer output `out`."""
    gt_points = batch["gt_points"]
    if gt_points.shape[-2] != model.cfg.num_points:
        raise DataError(
            f"dataset has {gt_points.shape[-2]} points per element but the mapper predicts "
            f"{model.cfg.num_points} (model.num_points)"
        )
    gt_mask = batch["gt_mask"]
    matches, parts = [], []
    for b in range(gt_points.shape[0]):
        valid = torch.nonzero(gt_mask[b], as_tuple=True)[0]
        classes = batch["gt_classes"][b, valid]
        if (classes >= model.cfg.num_classes).any():
            raise DataError(
                f"GT class {int(classes.max())} is outside the model's {model.cfg.num_classes}"
            )
        pts = gt_points[b, valid].float()
        closed = batch["gt_closed"][b, valid]
        m = hungarian_match(
            out.logits[b].detach(),
            out.points_norm[b].detach(),
            classes,
            model.to_normalised(pts),
            closed,
            cfg.cost_class,
            cfg.cost_points,
            cfg.focal_alpha,
            cfg.focal_gamma,
        )
        matches.append(m)
        gt_idx = valid[m.gt]
        orders = gt_orderings(pts[m.gt], closed[m.gt])  # (M_b, O, N, 2)
        target = orders[torch.arange(len(m.gt)), m.ordering]
        parts.append(
            (torch.full_like(m.query, b), m.query, gt_idx, m.ordering, target, classes[m.gt])
        )
    cat = [torch.cat(x) for x in zip(*parts)]
    return MatchedTargets(*cat), matches


def direction_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean 1 - cos between consecutive-point directions: pred, target (M, N, 2)."""
    dp = pred[:, 1:] - pred[:, :-1]
    dt = target[:, 1:] - target[:, :-1]
    return (1 - F.cosine_similarity(dp, dt, dim=-1, eps=1e-6)).mean()


def layer_loss(
    model: Mapper, out: MapperOutput, batch: dict, cfg: LossConfig, kappa: float
) -> dict[str, torch.Tensor]:
    """Loss terms of one decoder layer: {"total", "cls", "pts", "nll", "dir"} (scalars)."""
    mt, _ = match_batch(model, out, batch, cfg)
    num_gt = max(len(mt.query), 1)
    targets = torch.zeros_like(out.logits)
    targets[mt.batch, mt.query, mt.classes] = 1.0
    cls = sigmoid_focal_loss(out.logits, targets, cfg.focal_alpha, cfg.focal_gamma) / num_gt
    zero = out.logits.sum() * 0.0
    if len(mt.query) == 0:
        return {"total": cfg.class_weight * cls, "cls": cls, "pts": zero, "nll": zero, "dir": zero}
    pred_norm = out.points_norm[mt.batch, mt.query]
    target_norm = model.to_normalised(mt.target)
    pts = (pred_norm - target_norm).abs().sum(-1).mean()
    dirl = direction_loss(pred_norm, target_norm)
    total = cfg.class_weight * cls + cfg.points_weight * pts + cfg.direction_weight * dirl
    nll = zero
    if model.cfg.head != "det":
        nll = matched_nll(model, out, mt, cfg, kappa)
        total = total + cfg.nll_weight * nll
    return {"total": total, "cls": cls, "pts": pts, "nll": nll, "dir": dirl}


def matched_nll(
    model: Mapper, out: MapperOutput, mt: MatchedTargets, cfg: LossConfig, kappa: float
) -> torch.Tensor:
    """The head's mean NLL per coordinate over the matched pairs, with the gradient routing
    of ``cfg.nll_gradient`` and the β-NLL weighting of ``cfg.beta_nll``."""
    mean = out.mean[mt.batch, mt.query]
    extra = out.extra[mt.batch, mt.query]
    if cfg.nll_gradient != "full":
        mean = mean.detach()
    if cfg.nll_gradient == "faithful":
        if out.features is None:
            raise DataError("the faithful NLL needs the decoder features of the output")
        feats = out.features[mt.batch, mt.query].detach()
        sensor = None if out.sensor is None else out.sensor[mt.batch, mt.query][None]
        points = out.points_norm[mt.batch, mt.query][None]
        extra = model.uncertainty_raw(feats[None], points, sensor)[0]
    dist = model.density(mean, extra, kappa)
    per_element = -dist.log_prob(mt.target.flatten(-2))
    if cfg.beta_nll > 0:
        # Geometric mean of the marginal variances, per element, as a stop-gradient weight.
        var = dist.marginals().diagonal(dim1=-2, dim2=-1).detach()
        per_element = per_element * var.log().mean((-2, -1)).mul(cfg.beta_nll).exp()
    return per_element.mean() / (2 * model.cfg.num_points)


def mapper_loss(
    model: Mapper, outputs: list[MapperOutput], batch: dict, cfg: LossConfig, kappa: float
) -> dict[str, torch.Tensor]:
    """Sum of every layer's loss (earlier layers are MapTR's auxiliary losses).

    Returns {"total", "cls", "pts", "nll", "dir"}; the component terms are the last layer's.
    """
    terms = [layer_loss(model, out, batch, cfg, kappa) for out in outputs]
    result = dict(terms[-1])
    result["total"] = torch.stack([t["total"] for t in terms]).sum()
    return result


__all__ = [
    "MatchedTargets",
    "direction_loss",
    "layer_loss",
    "mapper_loss",
    "match_batch",
    "matched_nll",
    "sigmoid_focal_loss",
]
