"""Stationary unit-variance kernels over arclength for the along-line noise field.

A kernel maps distances d (metres, any shape, d >= 0) and a length scale ℓ > 0 (metres) to
correlations k(d) with k(0) = 1. ℓ = 0 is handled by the caller as the white-noise limit.
Register new kernels in `KERNELS`; the config accepts any registered name.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from simbench.registry import Registry

Kernel = Callable[[np.ndarray, float | np.ndarray], np.ndarray]  # ℓ broadcasts against d

KERNELS: Registry[Kernel] = Registry("noise kernel")


@KERNELS.register("rbf")
def rbf(d: np.ndarray, length_scale: float) -> np.ndarray:
    """Squared exponential exp(−d² / 2ℓ²)."""
    r = d / length_scale
    return np.exp(-0.5 * r * r)


@KERNELS.register("matern32")
def matern32(d: np.ndarray, length_scale: float) -> np.ndarray:
    """Matérn ν = 3/2: (1 + √3 d/ℓ) exp(−√3 d/ℓ)."""
    r = np.sqrt(3.0) * d / length_scale
    return (1.0 + r) * np.exp(-r)


@KERNELS.register("matern52")
def matern52(d: np.ndarray, length_scale: float) -> np.ndarray:
    """Matérn ν = 5/2: (1 + √5 d/ℓ + 5d²/3ℓ²) exp(−√5 d/ℓ)."""
    r = np.sqrt(5.0) * d / length_scale
    return (1.0 + r + r * r / 3.0) * np.exp(-r)


def correlation(
    s_a: np.ndarray,
    s_b: np.ndarray,
    period: np.ndarray,
    kernel: str,
    length_scale: float | np.ndarray,
) -> np.ndarray:
    """Correlation matrices between arclength samples of a batch of lines.

    s_a: (M, P) and s_b: (M, Q) float64, arclength, metres.
    length_scale: ℓ metres, one for all lines or (M,) one per line (varied conditions).
    period: (M,) float64, the ring circumference for closed lines, `inf` for open ones.
        On rings the distance is the chord (P/π)|sin(πΔs/P)| of the circle of circumference
        P, which keeps every kernel positive definite (it is a Euclidean distance in R²) and
        makes s and s + P the same point.
    Returns (M, P, Q) float64. ℓ = 0 gives the white-noise limit: 1 where the points coincide
    (distance < 1e-9 m), else 0.
    """
    ds = np.abs(s_a[:, :, None] - s_b[:, None, :])
    ring = np.isfinite(period)
    if ring.any():
        p = period[ring][:, None, None]
        ds[ring] = (p / np.pi) * np.abs(np.sin(np.pi * ds[ring] / p))
    if np.ndim(length_scale) == 0:
        if length_scale == 0.0:
            return (ds < 1e-9).astype(np.float64)
        return KERNELS.get(kernel)(ds, length_scale)
    ell = np.asarray(length_scale, np.float64)
    out = (ds < 1e-9).astype(np.float64)  # the ℓ = 0 lines keep the white-noise limit
    pos = ell > 0.0
    if pos.any():
        out[pos] = KERNELS.get(kernel)(ds[pos], ell[pos][:, None, None])
    return out
