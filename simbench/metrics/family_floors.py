"""The best covariance of each head family for a known Gaussian truth (the floors).

A head family can only express some covariances: ``iid-*`` a diagonal, ``lrpd`` D + L·Lᵀ of
rank R. For residuals r ~ N(0, Σ_true) the member that minimises the expected NLL
(equivalently KL(N(0, Σ_true) ‖ N(0, Σ))) is

- diagonal: diag(Σ_true) (the KL-optimal diagonal keeps the marginal variances);
- low rank plus diagonal: the maximum-likelihood factor-analysis fit of Σ_true, found by EM
  (Rubin & Thayer 1982) from the top-R eigenvectors.

Scoring the GT under N(shared mean, family-best Σ) gives the floor a head of that family with
that mean can reach: the reference for the covariance-only comparison of the mapper heads.
"""

from __future__ import annotations

import torch


def diagonal_floor(cov: torch.Tensor) -> torch.Tensor:
    """The KL-best diagonal of cov (..., D, D): its diagonal (..., D)."""
    return cov.diagonal(dim1=-2, dim2=-1).clone()


def factor_analysis(
    cov: torch.Tensor, rank: int, iters: int = 60, min_var: float = 1e-8
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ML factor-analysis fit D + L·Lᵀ of covariances cov (..., D, D), float64 inside.

    Returns (diag (..., D), factor (..., D, R)), maximising the expected Gaussian likelihood
    of data with covariance `cov` (so minimising KL(N(0, cov) ‖ N(0, D + L·Lᵀ))). D stays
    >= min_var. `iters` EM steps from the top-R eigenvectors; each step cannot lower the
    likelihood.
    """
    s = cov.double()
    dim = s.shape[-1]
    rank = max(0, min(int(rank), dim))
    if rank == 0:
        return diagonal_floor(s), s.new_zeros(*s.shape[:-1], 0)
    evals, evecs = torch.linalg.eigh(s)
    top = evals[..., -rank:].clamp_min(0.0)
    lam = evecs[..., -rank:] * top.sqrt()[..., None, :]
    psi = (diagonal_floor(s) - (lam**2).sum(-1)).clamp_min(min_var)
    eye = torch.eye(rank, dtype=s.dtype, device=s.device)
    for _ in range(iters):
        # β = Λᵀ Σ⁻¹ through the Woodbury form: (I + Λᵀ Ψ⁻¹ Λ)⁻¹ Λᵀ Ψ⁻¹.
        lt_pinv = (lam / psi[..., :, None]).mT  # (..., R, D)
        cap = eye + lt_pinv @ lam
        beta = torch.linalg.solve(cap, lt_pinv)  # (..., R, D)
        s_bt = s @ beta.mT  # (..., D, R)
        ezz = eye - beta @ lam + beta @ s_bt
        lam = torch.linalg.solve(ezz, s_bt.mT).mT
        psi = (diagonal_floor(s) - (lam * s_bt).sum(-1)).clamp_min(min_var)
    return psi.to(cov.dtype), lam.to(cov.dtype)


__all__ = ["diagonal_floor", "factor_analysis"]
