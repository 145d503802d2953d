"""Temporal correlation: successive frames of one sensor are not independent measurements.

The corruptor's correlated noise is AR(1) per frame (coefficient ρ): its along-line latent field
f_t = ρ^g·(T_t f_{t−1} + η_t) + √(1 − ρ^{2g}) ε_t, where T_t = K(s_t, s_{t−1}) (K_{t−1} + τI)⁻¹
carries the field from the previous frame's samples s_{t−1} to the new ones s_t (T_t = I when
the samples did not move), η_t is the conditional's independent remainder and g the frames
since the element was last in the patch; its rigid error r_t = ρ r_{t−1} + √(1 − ρ²) ε_t, with
the white noise fresh every frame. So, exactly, for frames a < b of one element

    Cov(f_a, f_b) = ρ^{g_b} Cov(f_a, f_{b−1}) T_bᵀ,        Cov(r_a, r_b) = ρ^{b−a} S,

and the noise of point i of frame a is A_{a,i} f_{a,i} + J_{a,i} r_a + w (A the along-line
amplitudes, J the rigid Jacobian, both at the ground truth). `ar1_joint_covariance` assembles the
joint covariance of an element's noise over its frames from that recursion, in one ego frame;
with it the stacked frames are one Gaussian measurement of the current points (`stacked_posterior`,
generalised least squares): the exact treatment of Σ_true.

A learned head knows no such decomposition. Its stated assumption is that its whole covariance
is AR(1) with one ρ: the mean of F frames of stationary AR(1) noise with covariance Σ has
covariance γ(F, ρ)·Σ / F with γ = 1 + 2 Σ_{k<F} (1 − k/F) ρ^k, so fusing the F frames as
independent after inflating each by γ (`ess_factor`, F / γ the effective sample size) is
exactly calibrated for that model; where part of the noise is fresh each frame (white) it is
conservative.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from simbench.errors import ConfigError
from simbench.fusion.carry import rigid_map
from simbench.fusion.laws import Dense
from simbench.perception.config import NoiseConfig
from simbench.perception.corruptor import along_line_amplitudes
from simbench.perception.field import NUGGET
from simbench.perception.kernels import correlation

_STILL = 1e-9  # metres: samples that moved less count as not moved (the field's own test)


def ess_factor(frames: int, rho: float) -> float:
    """γ(F, ρ) = 1 + 2 Σ_{k=1}^{F−1} (1 − k/F) ρ^k >= 1: the variance of the mean of F frames
    of stationary AR(1) noise over that of F independent ones."""
    if frames < 1 or not 0.0 <= rho < 1.0:
        raise ConfigError(f"ess_factor: need frames >= 1 and 0 <= rho < 1, got {frames}, {rho}")
    k = np.arange(1, frames)
    return float(1.0 + 2.0 * ((1.0 - k / frames) * rho**k).sum())


def stacked_posterior(h: np.ndarray, y: np.ndarray, cov: np.ndarray) -> Dense:
    """Posterior of x (2N) given y = H x + e, e ~ N(0, cov), flat prior (GLS).

    h: (E, M, 2N); y: (E, M) m; cov: (E, M, M) m², positive definite (padding rows as in
    `simbench.fusion.product.observe_linear`). H must have full column rank (every point seen).
    One solve with cov per element: Λ = Hᵀ cov⁻¹ H, μ = Λ⁻¹ Hᵀ cov⁻¹ y.
    """
    e, _, d = h.shape
    mean = np.empty((e, d))
    post = np.empty((e, d, d))
    for i in range(e):
        x = np.linalg.solve(cov[i], np.concatenate([h[i], y[i][:, None]], 1))
        info = h[i].T @ x[:, :d]
        z = np.linalg.solve(
            0.5 * (info + info.T), np.concatenate([np.eye(d), (h[i].T @ x[:, d])[:, None]], 1)
        )
        post[i], mean[i] = z[:, :d], z[:, d]
    return Dense(mean, 0.5 * (post + np.swapaxes(post, 1, 2)), validate=False)


@dataclass(frozen=True, eq=False)
class FrameGeometry:
    """One frame of one world element, as the corruptor saw it.

    frame: the corruptor's frame counter (consecutive keyframes of a dataset scene differ by 1).
    pose: (3,) ego pose (x, y, yaw) of that frame. gt: (N, 2) ground-truth points, ego frame of
    that frame, m. s: (N,) their arclength along the world element, m (any common origin along
    the element's frames). jacobian: (2N, 3) ∂points/∂(yaw, x, y) at gt (the observation's).
    closed: a ring; period: its circumference in m (inf for open lines).
    """

    frame: int
    pose: np.ndarray
    gt: np.ndarray
    s: np.ndarray
    jacobian: np.ndarray
    closed: bool = False
    period: float = np.inf


def ar1_joint_covariance(
    frames: Sequence[FrameGeometry], noise: NoiseConfig, pose: np.ndarray
) -> np.ndarray:
    """The joint covariance (Σ 2N_a, Σ 2N_a) m² of one element's corruptor noise over `frames`
    (in increasing `frame` order, every frame the element was in the patch), each frame's
    2N coordinates in turn, all expressed in the ego frame of `pose`. Its diagonal blocks are
    the frames' Σ_true (rotated); the off-diagonal ones the AR(1) law of the module docstring.
    """
    if not frames:
        raise ConfigError("ar1_joint_covariance needs at least one frame")
    order = [f.frame for f in frames]
    if order != sorted(order) or len(set(order)) != len(order):
        raise ConfigError("ar1_joint_covariance: frames must be in strictly increasing order")
    rho = noise.rho
    al = noise.along_line
    npts = [len(f.gt) for f in frames]
    total = 2 * sum(npts)
    out = np.zeros((total, total))
    rots = [rigid_map(f.pose, pose)[0] for f in frames]
    if al.enabled:
        # latent correlation of the field over all frames' points, then one product with the
        # amplitudes: Σ_GP[(i, a), (l, b)] = C_il (A_i A_lᵀ)_ab
        amps = np.concatenate(
            [
                np.swapaxes(m, 0, 1)
                @ along_line_amplitudes(al, f.gt[None], np.array([f.closed]))[0]
                for m, f in zip(rots, frames)
            ]
        )
        kern = [_corr(al, f.s, f.s, f.period) + NUGGET * np.eye(len(f.s)) for f in frames]
        steps = [
            rho ** (frames[b].frame - frames[b - 1].frame)
            * _transition(al, frames[b - 1], frames[b], kern[b - 1])
            for b in range(1, len(frames))
        ]
        offs = np.concatenate([[0], np.cumsum(npts)])
        corr = np.zeros((offs[-1], offs[-1]))
        for a in range(len(frames)):
            c = kern[a]  # Cov(f_a, f_b) for b = a, a + 1, …
            for b in range(a, len(frames)):
                if b > a:
                    c = c @ steps[b - 1].T
                corr[offs[a] : offs[a + 1], offs[b] : offs[b + 1]] = c
                corr[offs[b] : offs[b + 1], offs[a] : offs[a + 1]] = c.T
        flat = amps.reshape(total, 2)  # row (i, a) = A_i[a, :]
        out += (flat @ flat.T) * np.repeat(np.repeat(corr, 2, axis=0), 2, axis=1)
    if noise.rigid.enabled:
        jac = np.concatenate([_rotate_rows(f.jacobian, m) for m, f in zip(rots, frames)])
        index = np.concatenate([np.full(2 * k, f.frame) for k, f in zip(npts, frames)])
        lag = np.abs(index[:, None] - index[None, :])
        out += rho**lag * (jac @ noise.rigid_cov() @ jac.T)
    if noise.white.enabled:
        out[np.arange(total), np.arange(total)] += noise.white.sigma**2
    return 0.5 * (out + out.T)


def _corr(al, s_a: np.ndarray, s_b: np.ndarray, period: float) -> np.ndarray:
    return correlation(s_a[None], s_b[None], np.array([period]), al.kernel, al.length_scale)[0]


def _transition(al, old: FrameGeometry, new: FrameGeometry, k_old: np.ndarray) -> np.ndarray:
    """T = K(s_new, s_old)(K_old + τI)⁻¹ (N_new, N_old), or I when the samples did not move."""
    if len(old.s) == len(new.s) and np.abs(old.s - new.s).max() < _STILL:
        return np.eye(len(new.s))
    k_no = _corr(al, new.s, old.s, new.period)
    return np.linalg.solve(k_old, k_no.T).T


def _rotate_rows(jac: np.ndarray, m: np.ndarray) -> np.ndarray:
    """(2N, 3) Jacobian of one frame with each point's rows rotated into another frame (Mᵀ J_i)."""
    n = jac.shape[0] // 2
    return np.einsum("ba,nbk->nak", m, jac.reshape(n, 2, 3)).reshape(2 * n, 3)
