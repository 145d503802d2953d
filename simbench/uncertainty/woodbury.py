"""log|Σ| and rᵀΣ⁻¹r for Σ = D + κ·L·Lᵀ without forming the 2N × 2N matrix.

With the capacitance C = I_R + κ·Lᵀ D⁻¹ L (R × R, eigenvalues >= 1) and y = C⁻¹ Lᵀ D⁻¹ r:

- matrix determinant lemma: log|Σ| = Σ log D + log|C| = Σ log D + 2 Σ log diag chol(C);
- Woodbury: Σ⁻¹ = D⁻¹ − κ D⁻¹ L C⁻¹ Lᵀ D⁻¹, so with the residual e = r − κ L y,
  rᵀΣ⁻¹r = eᵀ D⁻¹ e + κ ‖y‖², a sum of two non-negative terms. This form equals the textbook
  rᵀD⁻¹r − κ ‖chol(C)⁻¹ Lᵀ D⁻¹ r‖² but has no cancellation between two large terms, so it
  stays >= 0 for tiny D and huge L.

Cost per element: O(2N·R² + R³) time and O(2N·R) memory. The gradient is written out
analytically from C⁻¹ (one batched Cholesky inverse, no Cholesky backward, no triangular
solves): with α = Σ⁻¹ r = D⁻¹ e, q = diag(L C⁻¹ Lᵀ) and S = g_logdet·Σ⁻¹ − g_quad·ααᵀ,

    ∂/∂r = 2 g_quad α,                  ∂/∂D = g_logdet·(D⁻¹ − κ D⁻² q) − g_quad·α²,
    ∂/∂L = 2κ S L = 2κ (g_logdet·D⁻¹ L C⁻¹ − g_quad·α yᵀ),
    ∂/∂κ = tr(S L Lᵀ) = g_logdet·Σ D⁻¹ q − g_quad·‖y‖²,

using Σ⁻¹L = D⁻¹ L C⁻¹ and Lᵀα = y. The backward is first-order only (double backward raises).

Speed: the work is a few tiny matrix products per element, so on a CPU it is bound by memory
traffic and by the page faults of fresh (B, 2N, R) temporaries, not by arithmetic. Forward and
backward therefore run over chunks of elements whose (b, 2N, R) blocks stay in cache: the
forward reads L once per chunk (one product gives Lᵀ D⁻¹ L and Lᵀ D⁻¹ r together, then one
Cholesky, one Cholesky solve and L y) and saves only (B, R, R) and smaller tensors; the
backward reads L once more and writes ∂/∂L in place into its output (L C⁻¹, then two in-place
updates). The results do not depend on the chunk size beyond float rounding in the products.

κ = 0 gives C = I exactly, so both terms reduce exactly to the diagonal Gaussian's. If the
Cholesky of C fails in float32 (D at its floor and a huge, rank-deficient L), those elements
are recomputed entirely in float64 (with a diagonal jitter as a last resort, also used directly
in float64), so the outputs and gradients stay finite.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch
from torch.autograd.function import once_differentiable

from simbench.uncertainty.validation import broadcast_shape

_MAX_JITTER_TRIES = 12
#: Floats per (b, 2N, R) block of one chunk (1 MiB in float32): small enough to stay in cache
#: and to be recycled by the allocator instead of page-faulted afresh.
_CHUNK_FLOATS = 1 << 18
#: Below this rank the (b, 2N, R) temporaries are handled transposed, as (b, R, 2N): with rows
#: of only R floats, broadcasts along R are slow on a CPU while products of (R, R) by (R, 2N)
#: are fast; from it on the direct layout and one Cholesky inverse are faster (measured).
_TRANSPOSED_BELOW_RANK = 16


def _chunks(n_batch: int, dim: int, width: int) -> list[slice]:
    """Slices of the batch such that one (b, dim, width) block has about _CHUNK_FLOATS floats."""
    size = max(1, _CHUNK_FLOATS // max(1, dim * width))
    return [slice(s, min(s + size, n_batch)) for s in range(0, n_batch, size)]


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


class _Forward(NamedTuple):
    """Forward results of b elements: outputs, what the backward needs, and Cholesky success."""

    log_det: torch.Tensor  # (b,)
    quad: torch.Tensor  # (b, S)
    chol: torch.Tensor  # chol(C), (b, R, R)
    res: torch.Tensor  # e = D α, (b, S, 2N)
    y: torch.Tensor  # C⁻¹ Lᵀ D⁻¹ r, (b, R, S)
    ok: torch.Tensor  # (b,) bool; all true when robust


def _transposed(rank: int) -> bool:
    """Whether the big temporaries use the (b, R, 2N) layout (short rows R) or (b, 2N, R)."""
    return rank < _TRANSPOSED_BELOW_RANK


def _products(rows: torch.Tensor, dinv: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """[Lᵀ D⁻¹ L ; rᵀ D⁻¹ L], (b, R + S, R), for rows r (b, S, 2N) and D⁻¹ (b, 1, 2N).

    One product per chunk with ext = D⁻¹ [L | rᵀ] (a chunk-sized temporary).
    """
    n_batch, dim, rank = factor.shape
    n_res = rows.shape[1]
    prod = factor.new_empty(n_batch, rank + n_res, rank)
    for c in _chunks(n_batch, dim, rank + n_res):
        if _transposed(rank):  # ext as (b, R + S, 2N)
            ext = factor.new_empty(c.stop - c.start, rank + n_res, dim)
            torch.mul(factor[c].mT, dinv[c], out=ext[:, :rank])
            torch.mul(rows[c], dinv[c], out=ext[:, rank:])
            torch.bmm(ext, factor[c], out=prod[c])
        else:  # ext as (b, 2N, R + S)
            ext = factor.new_empty(c.stop - c.start, dim, rank + n_res)
            torch.mul(factor[c], dinv[c].mT, out=ext[..., :rank])
            torch.mul(rows[c].mT, dinv[c].mT, out=ext[..., rank:])
            torch.bmm(ext.mT, factor[c], out=prod[c])
    return prod


def _forward(
    rows: torch.Tensor,
    diag: torch.Tensor,
    factor: torch.Tensor,
    kappa: torch.Tensor,
    *,
    robust: bool,
) -> _Forward:
    """Forward pass of b elements in the inputs' dtype, rows = residuals (b, S, 2N).

    `robust` adds jitter where the Cholesky fails (float64); otherwise failures are flagged.
    """
    rank = factor.shape[-1]
    dinv = diag.reciprocal().unsqueeze(1)  # (b, 1, 2N)
    prod = _products(rows, dinv, factor)
    cap = prod[:, :rank] * kappa[:, None, None]
    cap.diagonal(dim1=-2, dim2=-1).add_(1.0)
    if robust:
        chol = _jittered_cholesky(cap)
        ok = torch.ones(cap.shape[0], dtype=torch.bool, device=cap.device)
    else:
        chol, info = torch.linalg.cholesky_ex(cap)
        ok = info == 0
    y = torch.cholesky_solve(prod[:, rank:].mT, chol)  # (b, R, S)
    ky = y * kappa[:, None, None]
    res = torch.baddbmm(rows, ky.mT, factor.mT, alpha=-1.0)  # e = r − κ L y, (b, S, 2N)
    quad = (res.square() * dinv).sum(-1) + (ky * y).sum(1)
    log_det = diag.log().sum(-1) + 2.0 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return _Forward(log_det, quad, chol, res, y, ok)


def _forward_all(
    rows: torch.Tensor, diag: torch.Tensor, factor: torch.Tensor, kappa: torch.Tensor
) -> tuple[_Forward, torch.Tensor, _Forward]:
    """Forward of all B elements; those whose float32 Cholesky failed are redone in float64.

    Returns the forward results (in the inputs' dtype), the indices of the redone elements and
    their float64 results (empty when none), which the backward reuses.
    """
    out = _forward(rows, diag, factor, kappa, robust=diag.dtype == torch.float64)
    idx = (~out.ok).nonzero().squeeze(-1)
    hi = torch.float64
    sub = (rows[idx].to(hi), diag[idx].to(hi), factor[idx].to(hi), kappa[idx].to(hi))
    if not idx.numel():
        return out, idx, _Forward(*(t[:0].to(hi) if t.is_floating_point() else t[:0] for t in out))
    f_hi = _forward(*sub, robust=True)
    out = _Forward(
        *(t.index_copy(0, idx, t_hi.to(t.dtype)) for t, t_hi in zip(out, f_hi, strict=True))
    )
    return out, idx, f_hi


def _grad_factors(
    diag: torch.Tensor,
    kappa: torch.Tensor,
    res: torch.Tensor,
    g_log_det: torch.Tensor,
    g_quad: torch.Tensor,
) -> tuple[torch.Tensor, ...]:
    """D⁻¹ (b, 2N), α = D⁻¹ e (b, S, 2N), g_quad·α, 2κ·g_logdet·D⁻¹ (b, 1, 2N), −2κ·g_quad·α."""
    dinv = diag.reciprocal()
    alpha = res * dinv.unsqueeze(1)
    g_alpha = alpha * g_quad.unsqueeze(-1)
    two_k = 2.0 * kappa
    scale_ld = (two_k * g_log_det)[:, None, None] * dinv.unsqueeze(1)
    return dinv, alpha, g_alpha, scale_ld, g_alpha * (-two_k)[:, None, None]


def _backward_l(
    factor: torch.Tensor,
    chol: torch.Tensor,
    y: torch.Tensor,
    scale_ld: torch.Tensor,
    outer: torch.Tensor,
    *,
    need_l: bool,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """q = diag(L C⁻¹ Lᵀ) (b, 2N) and, when `need_l`, ∂/∂L (b, 2N, R).

    factor L (b, 2N, R), chol(C) (b, R, R), y (b, R, S), scale_ld = 2κ·g_logdet·D⁻¹ (b, 1, 2N),
    outer = −2κ·g_quad·α (b, S, 2N); ∂/∂L = 2κ g_logdet D⁻¹ L C⁻¹ − 2κ g_quad α yᵀ.
    """
    n_batch, dim, rank = factor.shape
    q = factor.new_empty(n_batch, dim)
    grad_l = torch.empty_like(factor, memory_format=torch.contiguous_format) if need_l else None
    if _transposed(rank):  # via W = chol(C)⁻¹, C⁻¹ = Wᵀ W, temporaries (b, R, 2N)
        eye = torch.eye(rank, dtype=chol.dtype, device=chol.device)
        w = torch.linalg.solve_triangular(chol, eye.expand_as(chol), upper=False)
        for c in _chunks(n_batch, dim, rank):
            u = w[c] @ factor[c].mT  # W Lᵀ
            torch.sum(u.square(), -2, out=q[c])
            if grad_l is None:
                continue
            t = torch.bmm(w[c].mT, u).mul_(scale_ld[c])  # 2κ g_logdet C⁻¹ Lᵀ D⁻¹
            if outer.shape[1] == 1:  # one residual per element: a rank-1 update
                torch.addcmul(t, y[c], outer[c], out=grad_l[c].mT)  # written transposed
            else:
                grad_l[c].copy_(t.baddbmm_(y[c], outer[c]).mT)
        return q, grad_l
    cinv = torch.cholesky_inverse(chol)  # C⁻¹, temporaries (b, 2N, R)
    for c in _chunks(n_batch, dim, rank):
        t = factor[c] @ cinv[c] if grad_l is None else torch.bmm(factor[c], cinv[c], out=grad_l[c])
        torch.sum(t * factor[c], -1, out=q[c])
        if grad_l is None:
            continue
        t.mul_(scale_ld[c].mT)  # 2κ g_logdet D⁻¹ L C⁻¹, in place in grad_l
        if outer.shape[1] == 1:
            t.addcmul_(outer[c].mT, y[c].mT)
        else:
            t.baddbmm_(outer[c].mT, y[c].mT)
    return q, grad_l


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
        out, idx, f_hi = _forward_all(r.transpose(0, 1), diag, factor, kappa)
        saved = (out.chol, out.res, out.y, f_hi.chol, f_hi.res, f_hi.y)
        ctx.save_for_backward(diag, factor, kappa, idx, *saved)
        return out.log_det, out.quad.mT

    @staticmethod
    @once_differentiable
    def backward(
        ctx: Any, g_log_det: torch.Tensor, g_quad: torch.Tensor
    ) -> tuple[torch.Tensor | None, ...]:
        diag, factor, kappa, idx, chol, res, y, chol_hi, res_hi, y_hi = ctx.saved_tensors
        need_r, need_d, need_l, need_k = ctx.needs_input_grad
        g_quad = g_quad.mT  # (B, S)
        dinv, alpha, g_alpha, scale_ld, outer = _grad_factors(diag, kappa, res, g_log_det, g_quad)
        grad_r = 2.0 * g_alpha.transpose(0, 1) if need_r else None  # 2 g_quad·α
        if not (need_d or need_l or need_k):
            return grad_r, None, None, None
        q, grad_l = _backward_l(factor, chol, y, scale_ld, outer, need_l=need_l)
        if idx.numel():  # the elements whose float32 Cholesky failed: again in float64, from
            # the float64 forward (∂/∂L is a difference of large terms there)
            hi = torch.float64
            sub = (diag[idx].to(hi), kappa[idx].to(hi), res_hi)
            _, _, _, scale_hi, outer_hi = _grad_factors(
                *sub, g_log_det[idx].to(hi), g_quad[idx].to(hi)
            )
            q_hi, gl_hi = _backward_l(
                factor[idx].to(hi), chol_hi, y_hi, scale_hi, outer_hi, need_l=need_l
            )
            q.index_copy_(0, idx, q_hi.to(q.dtype))
            if grad_l is not None and gl_hi is not None:
                grad_l.index_copy_(0, idx, gl_hi.to(grad_l.dtype))
        grad_d = grad_k = None
        if need_d:  # g_logdet·diag(Σ⁻¹) − g_quad·α², diag(Σ⁻¹) = D⁻¹ − κ D⁻² q
            sigma_inv_diag = dinv - kappa.unsqueeze(-1) * dinv.square() * q
            grad_d = g_log_det.unsqueeze(-1) * sigma_inv_diag - (g_alpha * alpha).sum(1)
        if need_k:  # g_logdet·Σ D⁻¹ q − g_quad·‖y‖²
            grad_k = g_log_det * (dinv * q).sum(-1) - (g_quad * y.square().sum(1)).sum(-1)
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
    out = broadcast_shape(tuple(r.shape[:-1]), batch)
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
