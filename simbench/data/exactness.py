"""The self-check of the corruptor's exactness contract on a generated dataset.

For every keyframe, the residuals r = obs − gt of the eligible elements (not false positives,
every point visible, so neither truncated, occluded nor out of range) are whitened jointly:
their covariance is blockdiag(Σ_k − J_k S J_kᵀ) + J S Jᵀ (per-element Σ_true plus the rigid
error shared across elements), factored as L_B (I + U Uᵀ) L_Bᵀ with L_B the block Cholesky
factor and U = L_B⁻¹ J S^½ of rank 3, so z = (I + U Uᵀ)^−½ L_B⁻¹ r costs O(E·(2N)³) per frame.
If the contract holds, z ~ N(0, I) with independent coordinates within a frame, and each
element's χ² = |z_k|² ~ χ²(2N).

Frames of one scene are dependent when the noise has temporal correlation; then only the first
keyframe of each scene enters the KS test and the sample size behind the tolerances, so the
verdict stays valid. Mean and covariance are estimated from all eligible elements.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import stats

from simbench.data.keyframe import Keyframe

# Tolerances in standard errors of the independent sample. Max over 2N means / (2N)² entries,
# so these rarely fail by chance (P(|N(0,1)| > 5) ≈ 6e-7 per entry).
MEAN_TOL_SE = 5.0
COV_TOL_SE = 5.0
KS_MIN_P = 1e-3


@dataclass(frozen=True)
class ExactnessReport:
    """Verdict of the check.

    elements: eligible elements used for mean and covariance; independent_elements: those in
    the independent sample (KS test, tolerances); noise_free_elements: eligible ones with zero
    covariance and zero residual (left out); invalid_elements: eligible ones whose covariance
    is not positive definite (any makes the check fail). mean_max_abs: max |mean| over the 2N
    whitened coordinates; cov_max_abs_dev: max |Ĉ − I| over entries; ks_pvalue: KS test of
    the χ² values against χ²(2N). status: "pass", "fail" or "skipped" (no eligible element
    with noise).
    """

    status: str
    elements: int
    independent_elements: int
    noise_free_elements: int
    invalid_elements: int
    dof: int
    mean_max_abs: float
    mean_tol: float
    cov_max_abs_dev: float
    cov_tol: float
    chi2_mean: float
    ks_pvalue: float
    ks_min_p: float

    @property
    def passed(self) -> bool:
        return self.status == "pass"

    def to_json(self) -> dict[str, Any]:
        """Plain values; NaN (nothing to measure) becomes None."""
        return {k: None if v != v else v for k, v in asdict(self).items()}


def whiten_frame(kf: Keyframe) -> tuple[np.ndarray, int, int]:
    """Jointly whitened residuals of the eligible elements of `kf`: (E, 2N) float64, plus two
    counts of eligible elements left out: noise-free ones (zero covariance and residual) and
    invalid ones (a local covariance Σ_k − J_k S J_kᵀ that is not positive definite, which
    breaks the contract)."""
    n2 = 2 * kf.num_points
    sel = np.flatnonzero(~kf.obs_false_positive & kf.obs_visible.all(axis=1))
    if len(sel) == 0:
        return np.zeros((0, n2)), 0, 0
    r = (kf.obs_points[sel] - kf.gt_points[kf.obs_gt_index[sel]]).reshape(len(sel), n2)
    S = np.asarray(kf.obs_rigid_cov, np.float64)
    J = kf.obs_rigid_jacobian[sel]
    rigid = J @ S @ np.swapaxes(J, 1, 2)
    cov = kf.obs_cov[sel]
    local = cov - rigid
    local = 0.5 * (local + np.swapaxes(local, 1, 2))
    L, ok = _cholesky(local)
    noise_free = ~ok & ~cov.any(axis=(1, 2)) & ~r.any(axis=1)
    invalid = int((~ok & ~noise_free).sum())
    if not ok.all():
        r, J, L = r[ok], J[ok], L[ok]
        if len(r) == 0:
            return np.zeros((0, n2)), int(noise_free.sum()), invalid
    y = np.linalg.solve(L, r[..., None])[..., 0]  # L_B⁻¹ r, per block
    w, V = np.linalg.eigh(S)
    root = V * np.sqrt(np.clip(w, 0.0, None))  # S^½ (any square root works)
    U = np.linalg.solve(L, J @ root).reshape(-1, 3)  # (E·2N, 3)
    if np.any(U):
        Q, s, _ = np.linalg.svd(U, full_matrices=False)
        c = 1.0 / np.sqrt(1.0 + s * s) - 1.0
        flat = y.reshape(-1)
        y = (flat + Q @ (c * (Q.T @ flat))).reshape(y.shape)
    return y, int(noise_free.sum()), invalid


def _cholesky(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched Cholesky factors of (E, D, D) and which succeeded (singular ones fail)."""
    try:
        return np.linalg.cholesky(a), np.ones(len(a), bool)
    except np.linalg.LinAlgError:
        out = np.zeros_like(a)
        ok = np.zeros(len(a), bool)
        for i, m in enumerate(a):
            try:
                out[i] = np.linalg.cholesky(m)
                ok[i] = True
            except np.linalg.LinAlgError:
                pass
        return out, ok


class ExactnessCheck:
    """Streaming accumulator: `add` keyframes (in dataset order), then `result`.

    independent_frames: True when frames are independent (no temporal correlation); else
        only the first keyframe of each scene counts as independent.
    """

    def __init__(self, num_points: int, independent_frames: bool) -> None:
        self.dof = 2 * num_points
        self.independent_frames = independent_frames
        self._n = 0
        self._sum = np.zeros(self.dof)
        self._outer = np.zeros((self.dof, self.dof))
        self._chi2_ind: list[np.ndarray] = []
        self._chi2_all = 0.0
        self._noise_free = 0
        self._invalid = 0
        self._seen_scenes: set[int] = set()

    def add(self, kf: Keyframe) -> None:
        z, noise_free, invalid = whiten_frame(kf)
        self._noise_free += noise_free
        self._invalid += invalid
        first = kf.scene_index not in self._seen_scenes
        self._seen_scenes.add(kf.scene_index)
        if len(z) == 0:
            return
        self._n += len(z)
        self._sum += z.sum(0)
        self._outer += z.T @ z
        chi2 = (z * z).sum(1)
        self._chi2_all += float(chi2.sum())
        if self.independent_frames or first:
            self._chi2_ind.append(chi2)

    def result(self) -> ExactnessReport:
        n = self._n
        chi2 = np.concatenate(self._chi2_ind) if self._chi2_ind else np.zeros(0)
        n_ind = len(chi2)
        if n == 0 or n_ind == 0:
            nan = float("nan")
            status = "fail" if self._invalid else "skipped"
            counts = (n, n_ind, self._noise_free, self._invalid, self.dof)
            return ExactnessReport(status, *counts, nan, nan, nan, nan, nan, nan, KS_MIN_P)
        mean = self._sum / n
        cov = self._outer / n - np.outer(mean, mean)
        mean_dev = float(np.abs(mean).max())
        cov_dev = float(np.abs(cov - np.eye(self.dof)).max())
        mean_tol = MEAN_TOL_SE / np.sqrt(n_ind)
        cov_tol = COV_TOL_SE * np.sqrt(2.0 / n_ind)  # SE of a sample variance of N(0, 1)
        p = float(stats.kstest(chi2, stats.chi2(self.dof).cdf).pvalue)
        ok = mean_dev <= mean_tol and cov_dev <= cov_tol and p >= KS_MIN_P and not self._invalid
        return ExactnessReport(
            status="pass" if ok else "fail",
            elements=n,
            independent_elements=n_ind,
            noise_free_elements=self._noise_free,
            invalid_elements=self._invalid,
            dof=self.dof,
            mean_max_abs=mean_dev,
            mean_tol=float(mean_tol),
            cov_max_abs_dev=cov_dev,
            cov_tol=float(cov_tol),
            chi2_mean=self._chi2_all / n,
            ks_pvalue=p,
            ks_min_p=KS_MIN_P,
        )
