"""HiVT's training objective: winner-take-all Laplace NLL plus soft-target mode classification."""

from __future__ import annotations

import torch
from torch.nn import functional as F

from simbench.models.predictor.model import Forecast


def to_local(future: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Scene-frame futures (B, A, F, 2) in each agent's local frame."""
    c, s = torch.cos(heading), torch.sin(heading)
    rel = future - origin[:, :, None]
    return torch.stack(
        [
            c[..., None] * rel[..., 0] + s[..., None] * rel[..., 1],
            -s[..., None] * rel[..., 0] + c[..., None] * rel[..., 1],
        ],
        -1,
    )


def prediction_loss(
    forecast: Forecast,
    future: torch.Tensor,
    future_valid: torch.Tensor,
    agent_mask: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """Loss over agents with at least one valid future step.

    future: (B, A, F, 2) scene frame, metres; future_valid: (B, A, F) bool;
    agent_mask: (B, A) bool. Returns {"loss", "reg", "cls"} (scalars, nats per agent).
    The winning mode minimises the summed L2 error over valid steps (HiVT); the regression
    loss is the Laplace NLL of that mode; the mode logits are trained towards
    softmax(−ADE_k), a soft target, with cross-entropy.
    """
    target = to_local(future, forecast.origin, forecast.heading)[:, :, None]  # (B, A, 1, F, 2)
    vmask = future_valid[:, :, None, :].to(target.dtype)  # (B, A, 1, F)
    err = (forecast.loc - target).norm(dim=-1) * vmask  # (B, A, K, F)
    steps = vmask.sum(-1).clamp_min(1.0)  # (B, A, 1)
    ade = err.sum(-1) / steps  # (B, A, K)
    best = ade.argmin(-1)  # (B, A)
    take = best[..., None, None, None].expand(-1, -1, 1, *forecast.loc.shape[-2:])
    loc = forecast.loc.gather(2, take)[:, :, 0]
    scale = forecast.scale.gather(2, take)[:, :, 0]
    nll = (torch.log(2 * scale) + (loc - target[:, :, 0]).abs() / scale).sum(-1)  # (B, A, F)
    train = agent_mask & future_valid.any(-1)
    n = train.sum().clamp_min(1)
    reg = (nll * future_valid).sum(-1)[train].sum() / n
    soft = F.softmax(-ade.detach(), dim=-1)
    cls = -(soft * F.log_softmax(forecast.logits, -1)).sum(-1)[train].sum() / n
    return {"loss": reg + cls, "reg": reg, "cls": cls}
