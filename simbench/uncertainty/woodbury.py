"""log|Σ| and rᵀΣ⁻¹r for Σ = D + κ·L·Lᵀ without forming the 2N × 2N matrix.

With the capacitance C = I_R + κ·Lᵀ D⁻¹ L (R × R, eigenvalues >= 1) and y = C⁻¹ Lᵀ D⁻¹ r:

- matrix determinant lemma: log|Σ| = Σ log D + log|C| = Σ log D + 2 Σ log diag chol(C);
- Woodbury: Σ⁻¹ = D⁻¹ − κ D⁻¹ L C⁻¹ Lᵀ D⁻¹, so with the residual e = r − κ L y,
  rᵀΣ⁻¹r = eᵀ D⁻¹ e + κ ‖y‖², a sum of two non-negative terms. This form equals the textbook
  rᵀD⁻¹r − κ ‖chol(C)⁻¹ Lᵀ D⁻¹ r‖² but has no cancellation between two large terms, so it
  stays >= 0 for tiny D and huge L.

Cost per element: O(2N·R² + R³) time and O(2N·R) memory. The forward runs the whole batch as
a few batched matmuls, one batched Cholesky and one batched Cholesky solve (backward stable,
so y stays accurate even when C is ill-conditioned). The gradient is written out analytically
from C⁻¹ (one batched Cholesky inverse, no Cholesky backward, no triangular solves):
with α = Σ⁻¹ r = D⁻¹ e and S = g_logdet·Σ⁻¹ − g_quad·ααᵀ,

    ∂/∂r = 2 g_quad α,                  ∂/∂D = g_logdet·diag(Σ⁻¹) − g_quad·α²,
    ∂/∂L = 2κ S L = 2κ (g_logdet·D⁻¹ L C⁻¹ − g_quad·α yᵀ),
    ∂/∂κ = tr(S L Lᵀ) = g_logdet·tr(Lᵀ D⁻¹ L C⁻¹) − g_quad·‖y‖²,

using Σ⁻¹L = D⁻¹ L C⁻¹ and Lᵀα = y. The backward is first-order only (double backward raises).

κ = 0 gives C = I exactly, so both terms reduce exactly to the diagonal Gaussian's. If the
Cholesky of C fails in float32 (D at its floor and a huge, rank-deficient L), those elements
are recomputed entirely in float64 (with a diagonal jitter as a last resort, also used directly
in float64), so the outputs and gradients stay finite.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch.autograd.function import once_differentiable

_MAX_JITTER_TRIES = 12


def _jittered_cholesky(cap: torch.Tensor) -> torch.Tensor:
    """Cholesky of SPD matrices (B, R, R), adding growing diagonal jitter until it succeeds."""
    chol, info = torch.linalg.cholesky_ex(cap)
    if not bool((info != 0).any()):
        return chol
    eps = torch.finfo(cap.dtype).eps
    scale = cap.diagonal(dim1=-2, dim2=-1).abs().amax(-1).clamp_min(1.0)
    eye = torch.eye(cap.shape[-1], dtype=cap.dtype, device=cap.device)
    for k in range(_MAX_JITTER_TRIES):
        jitter = (eps * 10.0**k) * scale
        chol, info = torch.linalg.cholesky_ex(cap + jitter[:, None, None] * eye)
        if not bool((info != 0).any()):
            return chol
    raise RuntimeError("capacitance Cholesky failed even with jitter; inputs are not finite")


def _terms(
    r: torch.Tensor,
    diag: torch.Tensor,
    factor: torch.Tensor,
    kappa: torch.Tensor,
    *,
    robust: bool,
) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor], torch.Tensor]:
    """Forward pass in the inputs' dtype.

    Returns log|Σ| (B,), rᵀΣ⁻¹r (S, B), the tensors the backward needs
    [D⁻¹ (B, 2N), D⁻¹L (B, 2N, R), LᵀD⁻¹L (B, R, R), chol(C) (B, R, R), e (B, S, 2N),
    y (B, R, S)] and a (B,) mask of the elements whose Cholesky succeeded (all true when
    `robust`, which adds jitter where needed).
    """
    dinv = diag.reciprocal()
    scaled = factor * dinv.unsqueeze(-1)  # D⁻¹ L, (B, 2N, R)
    gram = scaled.mT @ factor  # Lᵀ D⁻¹ L, (B, R, R)
    cap = gram * kappa[:, None, None]
    cap.diagonal(dim1=-2, dim2=-1).add_(1.0)
    if robust:
        chol = _jittered_cholesky(cap)
        ok = torch.ones(cap.shape[0], dtype=torch.bool, device=cap.device)
    else:
        chol, info = torch.linalg.cholesky_ex(cap)
        ok = info == 0
    # residuals as rows (B, S, 2N): the row-vector-times-matrix products are the fast bmm form
    rows = r.transpose(0, 1)
    y = torch.cholesky_solve((rows @ scaled).mT, chol)  # C⁻¹ Lᵀ D⁻¹ r, (B, R, S)
    res = rows - kappa[:, None, None] * (y.mT @ factor.mT)  # e = D α, (B, S, 2N)
    quad = ((res.square() * dinv.unsqueeze(1)).sum(-1) + kappa[:, None] * y.square().sum(1)).mT
    log_det = diag.log().sum(-1) + 2.0 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return log_det, quad, [dinv, scaled, gram, chol, res, y], ok


class _LRPDTerms(torch.autograd.Function):
    """(log|Σ| (B,), rᵀΣ⁻¹r (S, B)) for r (S, B, 2N), D (B, 2N), L (B, 2N, R), κ (B,)."""

    @staticmethod
    def forward(
        ctx: Any,
        r: torch.Tensor,
        diag: torch.Tensor,
        factor: torch.Tensor,
        kappa: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        robust = diag.dtype == torch.float64
        log_det, quad, saved, ok = _terms(r, diag, factor, kappa, robust=robust)
        idx = (~ok).nonzero().squeeze(-1)
        chol_hi = saved[3][:0]
        if idx.numel():  # float32 Cholesky failed: redo those elements in float64
            hi = torch.float64
            ld_hi, q_hi, saved_hi, _ = _terms(
                r[:, idx].to(hi),
                diag[idx].to(hi),
                factor[idx].to(hi),
                kappa[idx].to(hi),
                robust=True,
            )
            dtype = log_det.dtype
            log_det = log_det.index_copy(0, idx, ld_hi.to(dtype))
            quad = quad.index_copy(1, idx, q_hi.to(dtype))
            saved = [
                t.index_copy(0, idx, t_hi.to(dtype))
                for t, t_hi in zip(saved, saved_hi, strict=True)
            ]
            chol_hi = saved_hi[3]
        ctx.save_for_backward(factor, kappa, idx, chol_hi, *saved)
        return log_det, quad

    @staticmethod
    @once_differentiable
    def backward(
        ctx: Any, g_log_det: torch.Tensor, g_quad: torch.Tensor
    ) -> tuple[torch.Tensor | None, ...]:
        factor, kappa, idx, chol_hi, dinv, scaled, gram, chol, res, y = ctx.saved_tensors
        need_r, need_d, need_l, need_k = ctx.needs_input_grad
        alpha = res * dinv.unsqueeze(1)  # Σ⁻¹ r, (B, S, 2N)
        g_alpha = alpha * g_quad.mT.unsqueeze(-1)  # g_quad·α, (B, S, 2N)
        grad_r = grad_d = grad_l = grad_k = None
        if need_r:
            grad_r = 2.0 * g_alpha.transpose(0, 1)
        if not (need_d or need_l or need_k):
            return grad_r, grad_d, grad_l, grad_k
        cinv = torch.cholesky_inverse(chol)  # C⁻¹, (B, R, R)
        if idx.numel():
            cinv.index_copy_(0, idx, torch.cholesky_inverse(chol_hi).to(cinv.dtype))
        if need_k:  # g_logdet·tr(LᵀD⁻¹L C⁻¹) − g_quad·‖y‖²
            trace = (gram * cinv).sum((-2, -1))
            grad_k = g_log_det * trace - (g_quad.mT * y.square().sum(1)).sum(-1)
        if need_d or need_l:
            two_k = 2.0 * kappa
            # p = 2κ·g_logdet·D⁻¹ L C⁻¹, the log-det part of ∂/∂L (the scale is folded into C⁻¹)
            p = scaled @ (cinv * (two_k * g_log_det)[:, None, None])  # (B, 2N, R)
            if need_d:  # g_logdet·diag(Σ⁻¹) = g_logdet·D⁻¹ − ½ D⁻¹ ⊙ rowsum(p ∘ L)
                quad_part = (g_alpha * alpha).sum(1)
                logdet_part = g_log_det.unsqueeze(-1) * dinv - 0.5 * dinv * (p * factor).sum(-1)
                grad_d = logdet_part - quad_part
            if need_l:
                g_outer = (g_alpha * (-two_k)[:, None, None]).mT  # (B, 2N, S)
                if g_outer.shape[-1] == 1:  # one residual per element: a rank-1 update
                    grad_l = p.addcmul_(g_outer, y.mT)
                else:
                    grad_l = p.baddbmm_(g_outer, y.mT)
        return grad_r, grad_d, grad_l, grad_k


def lrpd_log_det_and_inv_quad(
    r: torch.Tensor, diag: torch.Tensor, factor: torch.Tensor, kappa: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """log|Σ| and rᵀΣ⁻¹r for Σ = diag(D) + κ·L·Lᵀ, never forming Σ.

    Args:
        r: residuals (..., 2N) m, broadcast against the batch (extra leading dims allowed).
        diag: D, (*batch, 2N) m², > 0.
        factor: L, (*batch, 2N, R) m.
        kappa: κ >= 0, a tensor broadcastable to `batch`.

    Returns:
        log_det (*batch,) of Σ in m², and quad (broadcast(r.shape[:-1], batch)) unitless.
    """
    batch = tuple(diag.shape[:-1])
    dim, rank = diag.shape[-1], factor.shape[-1]
    out = tuple(torch.broadcast_shapes(tuple(r.shape[:-1]), batch))
    lead = out[: len(out) - len(batch)]
    tail = out[len(out) - len(batch) :]
    if tail != batch:  # r broadcasts a size-1 batch dim: repeat the parameters
        diag = diag.expand(*tail, dim)
        factor = factor.expand(*tail, dim, rank)
        batch = tail
    n_batch, n_lead = math.prod(batch), math.prod(lead)
    r_flat = r.expand(*out, dim).reshape(n_lead, n_batch, dim)
    k_flat = kappa.expand(batch).reshape(n_batch)
    log_det, quad = _LRPDTerms.apply(
        r_flat, diag.reshape(n_batch, dim), factor.reshape(n_batch, dim, rank), k_flat
    )
    return log_det.reshape(batch), quad.reshape(out)
