"""Compiled kernels of the block-low-rank fusion path: small matrices, one element at a time.

The block-low-rank product works on 2 × 2 blocks and R' × R' capacitances (R' <= 2N, typically
6–24) per element; in numpy every step is a call over (E, N, 2, 2) or (E, R', R') arrays whose
per-call overhead and strided temporaries cost more than the arithmetic (a frame of 100
elements took ≈ 1.8 ms in ≈ 50 numpy calls). These loops do the same algebra
(`simbench.fusion.product` has the derivation) element by element in one compiled pass (numba,
compiled once and cached on disk next to this module, as `simbench.env.planner_kernels`), in
float64 without fast-math reassociation.
"""

from __future__ import annotations

import numpy as np
from numba import njit


def block_apply(block: np.ndarray, v: np.ndarray) -> np.ndarray:
    """blkdiag(block) @ v for block (E, N, 2, 2) and v (E, 2N) or (E, 2N, R)."""
    e, n = block.shape[:2]
    if v.ndim == 2:
        return np.einsum("enab,enb->ena", block, v.reshape(e, n, 2)).reshape(e, 2 * n)
    return np.matmul(block, v.reshape(e, n, 2, -1)).reshape(v.shape)


@njit(cache=True, fastmath={"reassoc", "contract"})
def blr_product(
    blocks: np.ndarray,
    means: np.ndarray,
    factor: np.ndarray,
    owner: np.ndarray,
    info_prec: np.ndarray,
    info_vec: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Posterior of K block-low-rank measurements of E elements (flat prior) plus point info.

    blocks: (K, E, N, 2, 2) B_k; means: (K, E, 2N) y_k; factor: (E, 2N, R') the inputs' L_k
    side by side, column c belonging to input owner[c] (R',); info_prec (E, N, 2, 2) and
    info_vec (E, 2N): point information (zero-length arrays: none). Returns mean (E, 2N), block
    (E, N, 2, 2) Q⁻¹, factor (E, 2N, R') Q⁻¹ G chol(C_z)⁻ᵀ and ok (E,) (False: a singular
    precision). One signature whatever K, so one compilation.
    """
    k_num, e_num, n = blocks.shape[0], blocks.shape[1], blocks.shape[2]
    d = 2 * n
    r = factor.shape[2]
    out_mean = np.empty((e_num, d))
    out_block = np.empty((e_num, n, 2, 2))
    out_factor = np.empty((e_num, d, r))
    ok = np.ones(e_num, np.bool_)
    lt = np.empty((r, d))  # this element's L_kᵀ side by side
    ft = np.empty((r, d))  # its posterior factor, transposed
    q = np.empty((k_num, 3, n))  # per input: the precision [[a, b], [b, c]] of each point
    hk = np.empty((k_num, d))
    s = np.empty((3, n))
    g = np.empty((r, d))  # Gᵀ
    p = np.empty((r, d))  # (Q⁻¹ G)ᵀ
    cz = np.empty((r, r))
    w = np.empty((r, r))
    h = np.empty(d)
    bz = np.empty(r)
    wb = np.empty(r)
    has_info = info_prec.shape[0] > 0
    for e in range(e_num):
        for i in range(n):
            qa = qb = qc = hx = hy = 0.0
            if has_info:
                qa = info_prec[e, i, 0, 0]
                qb = 0.5 * (info_prec[e, i, 0, 1] + info_prec[e, i, 1, 0])
                qc = info_prec[e, i, 1, 1]
                hx = info_vec[e, 2 * i]
                hy = info_vec[e, 2 * i + 1]
            for k in range(k_num):
                a = blocks[k, e, i, 0, 0]
                b = 0.5 * (blocks[k, e, i, 0, 1] + blocks[k, e, i, 1, 0])
                c = blocks[k, e, i, 1, 1]
                det = a * c - b * b
                if det <= 0.0 or a <= 0.0:
                    ok[e] = False
                    det = 1.0
                ia, ib, ic = c / det, -b / det, a / det
                q[k, 0, i], q[k, 1, i], q[k, 2, i] = ia, ib, ic
                yx, yy = means[k, e, 2 * i], means[k, e, 2 * i + 1]
                hk[k, 2 * i] = ia * yx + ib * yy
                hk[k, 2 * i + 1] = ib * yx + ic * yy
                qa += ia
                qb += ib
                qc += ic
                hx += hk[k, 2 * i]
                hy += hk[k, 2 * i + 1]
            det = qa * qc - qb * qb
            if det <= 0.0 or qa <= 0.0:
                ok[e] = False
                det = 1.0
            s[0, i], s[1, i], s[2, i] = qc / det, -qb / det, qa / det
            h[2 * i], h[2 * i + 1] = hx, hy
            out_block[e, i, 0, 0], out_block[e, i, 1, 1] = s[0, i], s[2, i]
            out_block[e, i, 0, 1], out_block[e, i, 1, 0] = s[1, i], s[1, i]
            out_mean[e, 2 * i] = s[0, i] * hx + s[1, i] * hy
            out_mean[e, 2 * i + 1] = s[1, i] * hx + s[2, i] * hy
        if r == 0:
            continue
        for j in range(d):
            for c in range(r):
                lt[c, j] = factor[e, j, c]
        # G = B_k⁻¹ L_k column by column, P = Q⁻¹ G, and hz = L_kᵀ B_k⁻¹ y_k
        for col in range(r):
            k = owner[col]
            lrow = lt[col]
            acc = 0.0
            for i in range(n):
                lx, ly = lrow[2 * i], lrow[2 * i + 1]
                gx = q[k, 0, i] * lx + q[k, 1, i] * ly
                gy = q[k, 1, i] * lx + q[k, 2, i] * ly
                g[col, 2 * i], g[col, 2 * i + 1] = gx, gy
                p[col, 2 * i] = s[0, i] * gx + s[1, i] * gy
                p[col, 2 * i + 1] = s[1, i] * gx + s[2, i] * gy
                acc += lx * hk[k, 2 * i] + ly * hk[k, 2 * i + 1]
            bz[col] = acc
        # C_z = blkdiag(I + L_kᵀ G_k) − Gᵀ P, and b = hz − Pᵀ h
        for c1 in range(r):
            for c2 in range(c1 + 1):
                acc = 0.0
                if owner[c1] == owner[c2]:
                    for j in range(d):
                        acc += (lt[c1, j] - p[c1, j]) * g[c2, j]
                else:
                    for j in range(d):
                        acc -= p[c1, j] * g[c2, j]
                cz[c1, c2] = acc
            cz[c1, c1] += 1.0
            acc = 0.0
            for j in range(d):
                acc += p[c1, j] * h[j]
            bz[c1] -= acc
        # Cholesky of C_z (lower, in place; eigenvalues >= 1), then W = chol⁻¹
        for j in range(r):
            acc = cz[j, j]
            for m in range(j):
                acc -= cz[j, m] * cz[j, m]
            if acc <= 0.0:
                ok[e] = False
                acc = 1.0
            cz[j, j] = np.sqrt(acc)
            for i in range(j + 1, r):
                acc = cz[i, j]
                for m in range(j):
                    acc -= cz[i, m] * cz[j, m]
                cz[i, j] = acc / cz[j, j]
        for i in range(r):
            for j in range(r):
                w[i, j] = 0.0
            for j in range(i + 1):
                acc = 1.0 if i == j else 0.0
                for m in range(j, i):
                    acc -= cz[i, m] * w[m, j]
                w[i, j] = acc / cz[i, i]
        # ẑ = Wᵀ W b; mean −= P ẑ; factorᵀ = W Pᵀ (row c = Σ_m W[c, m] P[:, m])
        for i in range(r):
            acc = 0.0
            for m in range(i + 1):
                acc += w[i, m] * bz[m]
            wb[i] = acc
        for i in range(r):
            acc = 0.0
            for m in range(i, r):
                acc += w[m, i] * wb[m]
            bz[i] = acc
        for c in range(r):
            row = ft[c]
            for j in range(d):
                row[j] = 0.0
            for m in range(c + 1):
                wcm = w[c, m]
                for j in range(d):
                    row[j] += wcm * p[m, j]
            zc = bz[c]
            for j in range(d):
                out_mean[e, j] -= p[c, j] * zc
        for j in range(d):
            for c in range(r):
                out_factor[e, j, c] = ft[c, j]
    return out_mean, out_block, out_factor, ok


@njit(cache=True)
def rotate_law(
    block: np.ndarray, factor: np.ndarray, m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Mᵀ B M for every 2 × 2 block (E, N, 2, 2) and Mᵀ l for every point's rows of the factor
    (E, 2N, R): a block-low-rank law under the rigid map p ↦ p·M."""
    e_num, n = block.shape[0], block.shape[1]
    r = factor.shape[2]
    out_b = np.empty_like(block)
    out_f = np.empty_like(factor)
    for e in range(e_num):
        for i in range(n):
            for a in range(2):
                for c in range(2):
                    acc = 0.0
                    for b in range(2):
                        for q in range(2):
                            acc += m[b, a] * block[e, i, b, q] * m[q, c]
                    out_b[e, i, a, c] = acc
            for col in range(r):
                x, y = factor[e, 2 * i, col], factor[e, 2 * i + 1, col]
                out_f[e, 2 * i, col] = m[0, 0] * x + m[1, 0] * y
                out_f[e, 2 * i + 1, col] = m[0, 1] * x + m[1, 1] * y
    return out_b, out_f
