"""The along-line noise field: a unit-variance GP over arclength, AR(1) across frames.

Each element carries two independent latent fields (tangent, normal) f(s) ~ GP(0, k + τδ)
over its arclength s, where τ = `NUGGET` keeps the Cholesky factors of long length scales
(K is numerically rank-deficient once ℓ exceeds the point spacing) and of repeated points
stable. The nugget is part of the field, so it is part of the returned covariance.

Across frames the field of an element evolves as f_t = ρ f_{t−1} + √(1 − ρ²) ε_t with ε_t an
independent copy of the field. Only f_{t−1} at the previous frame's sample points s_o is
stored, with the Cholesky factor of K_oo (so no kernel is recomputed); its value at the new
points s_n is drawn from the exact Gaussian conditional given those stored values. Because
the stored values are exactly N(0, K_oo) and the conditional is exact, the new field is
exactly N(0, K_nn) at every frame (marginal exactness), and the lag-1 correlation at a point
seen twice is ρ. An element unseen for k frames uses ρᵏ. When an element's samples did not
move (static ego, pieces wholly inside the patch) the stored values are the previous field
at the new points themselves (g = f_o), and K and its factor are reused.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence

import numpy as np

from simbench.perception.kernels import correlation

NUGGET = 1e-6
"""τ, added to the diagonal of every latent correlation matrix (relative to unit variance)."""

_FORGET = 1e-9  # drop a stored state once its correlation with the present falls below this
_STILL = 1e-9  # metres; samples closer than this to the stored ones count as not moved


class AlongLineField:
    """Latent (tangent, normal) field values per element, with temporal state.

    kernel / length_scale: see `simbench.perception.kernels.correlation`; `sample` may
        override ℓ per element (varied conditions).
    rho: AR(1) coefficient per frame in [0, 1); 0 keeps no state.

    The state is stored per frame as one batch of arrays (s, field, K, chol(K), period, ℓ);
    each element key points at its row in the batch of the frame it was last seen in, and
    a batch is dropped once no key points at it.
    """

    def __init__(self, kernel: str, length_scale: float, rho: float) -> None:
        self.kernel = kernel
        self.length_scale = length_scale
        self.rho = rho
        self._rows: dict[Hashable, tuple[int, int]] = {}  # key -> (frame, row)
        self._batches: dict[int, tuple[np.ndarray, ...]] = {}  # frame -> state arrays
        self._refs: dict[int, int] = {}  # frame -> number of keys pointing at its batch
        self._frame = 0

    def reset(self) -> None:
        """Forget every element (a new scene)."""
        self._rows.clear()
        self._batches.clear()
        self._refs.clear()
        self._frame = 0

    def step(self) -> None:
        """Advance to the next frame; call once per frame before `sample`."""
        self._frame += 1
        if self.rho == 0.0:
            return
        horizon = np.log(_FORGET) / np.log(self.rho)
        for key in [k for k, (f, _) in self._rows.items() if self._frame - f > horizon]:
            self._release(key)

    def _release(self, key: Hashable) -> None:
        frame, _ = self._rows.pop(key)
        self._refs[frame] -= 1
        if self._refs[frame] == 0:
            del self._refs[frame], self._batches[frame]

    def correlation(
        self, s: np.ndarray, period: np.ndarray, length_scale: np.ndarray | None = None
    ) -> np.ndarray:
        """K + τI at the points `s` (M, N) of lines with `period` (M,): (M, N, N); ℓ is
        `length_scale` (M,) where given, else the field's."""
        ell = self.length_scale if length_scale is None else length_scale
        k = correlation(s, s, period, self.kernel, ell)
        k += NUGGET * np.eye(s.shape[1])
        return k

    def _gather(self, keys: Sequence[Hashable | None]) -> tuple[np.ndarray, list[np.ndarray]]:
        """Stored state of `keys`: (positions of the known keys (H,), [s, field, K, chol,
        period, ℓ, frame] stacked over them)."""
        loc = [self._rows.get(k) if k is not None else None for k in keys]
        pos = np.array([i for i, x in enumerate(loc) if x is not None], np.int64)
        if len(pos) == 0:
            return pos, []
        frames = np.array([loc[i][0] for i in pos])
        rows = np.array([loc[i][1] for i in pos])
        first = self._batches[int(frames[0])]
        out = [np.empty((len(pos), *a.shape[1:]), a.dtype) for a in first]
        for f in np.unique(frames):
            sel = frames == f
            for dst, src in zip(out, self._batches[int(f)]):
                dst[sel] = src[rows[sel]]
        return pos, [*out, frames]

    def sample(
        self,
        s: np.ndarray,
        period: np.ndarray,
        rng: np.random.Generator,
        keys: Sequence[Hashable | None] | None = None,
        length_scale: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Draw the latent field at arclengths `s` for one frame.

        s: (M, N) float64, metres. period: (M,) float64, ring circumference or inf.
        keys: one hashable per element identifying it across frames, None for an element
            without temporal state (false positives); None for all: no state at all. A key
            may appear at most once per frame.
        length_scale: (M,) float64, ℓ per element in metres (None: the field's own). An
            element whose ℓ differs from its stored state's restarts (no joint law).
        Returns z: (M, N, 2) float64, (tangent, normal) latent values, and the latent
        correlation K + τI: (M, N, N), so that z[m, :, c] ~ N(0, K[m]) exactly.
        """
        m, n = s.shape
        temporal = keys is not None and self.rho > 0.0
        pos, old = np.zeros(0, np.int64), []
        if temporal:
            named = [k for k in keys if k is not None]
            if len(set(named)) != len(named):
                raise ValueError("AlongLineField.sample: duplicate element keys in one frame")
            pos, old = self._gather(keys)
        s = s.copy()
        k_nn = np.empty((m, n, n))
        chol = np.empty((m, n, n))
        still = np.zeros(m, bool)
        ell = np.full(m, self.length_scale) if length_scale is None else length_scale
        ell = np.asarray(ell, np.float64)
        if len(pos):
            # A ring whose period changed (closed pieces measured without a road map) has no
            # joint law with its past samples: it restarts; so does a changed ℓ.
            usable = np.isclose(old[4], period[pos], rtol=1e-9, atol=0.0)
            usable &= old[5] == ell[pos]
            pos = pos[usable]
            s_o, f_o, k_o, chol_o, _, _, frame_o = (a[usable] for a in old)
        if len(pos):
            # Elements whose samples did not move keep their arclengths, K, factor and field.
            same = np.abs(s_o - s[pos]).max(1) < _STILL
            still[pos[same]] = True
            s[pos[same]] = s_o[same]
            k_nn[pos[same]] = k_o[same]
            chol[pos[same]] = chol_o[same]
        moved = ~still
        if moved.any():
            ell_moved = None if length_scale is None else ell[moved]
            k_nn[moved] = self.correlation(s[moved], period[moved], ell_moved)
            chol[moved] = np.linalg.cholesky(k_nn[moved])
        z = chol @ rng.standard_normal((m, n, 2))
        if not temporal:
            return z, k_nn
        if len(pos):
            g = f_o.copy()
            shift = ~same
            if shift.any():
                p = pos[shift]
                ell_p = self.length_scale if length_scale is None else ell[p]
                g[shift] = self._conditional(
                    s_o[shift], f_o[shift], chol_o[shift], s[p], period[p], k_nn[p], rng, ell_p
                )
            r = (self.rho ** (self._frame - frame_o))[:, None, None]
            z[pos] = r * g + np.sqrt(1.0 - r * r) * z[pos]
        self._store(keys, (s, z.copy(), k_nn, chol, period.astype(np.float64), ell))
        return z, k_nn

    def _store(self, keys: Sequence[Hashable | None], batch: tuple[np.ndarray, ...]) -> None:
        count = 0
        for row, key in enumerate(keys):
            if key is None:
                continue
            if key in self._rows:
                self._release(key)
            self._rows[key] = (self._frame, row)
            count += 1
        if count:
            self._batches[self._frame] = batch
            self._refs[self._frame] = count

    def _conditional(
        self,
        s_o: np.ndarray,
        f_o: np.ndarray,
        chol_o: np.ndarray,
        s_n: np.ndarray,
        period: np.ndarray,
        k_nn: np.ndarray,
        rng: np.random.Generator,
        length_scale: float | np.ndarray,
    ) -> np.ndarray:
        """Previous-frame field at `s_n` given its stored values `f_o` at `s_o`.

        The joint [[K_oo, K_on], [K_no, K_nn]] has the Cholesky factor [[L11, 0], [L21, L22]]
        with L11 the stored factor of K_oo, L21 = K_no L11⁻ᵀ and L22 = chol(K_nn − L21 L21ᵀ);
        the exact conditional draw is g = L21 L11⁻¹ f_o + L22 η. Shapes: s_o, s_n (H, N);
        f_o (H, N, 2); chol_o, k_nn (H, N, N); length_scale: ℓ, one or (H,); returns (H, N, 2).
        """
        n = s_n.shape[1]
        k_on = correlation(s_o, s_n, period, self.kernel, length_scale)
        x = np.linalg.solve(chol_o, np.concatenate([k_on, f_o], axis=2))
        l21 = np.swapaxes(x[:, :, :n], 1, 2)
        l22 = np.linalg.cholesky(k_nn - l21 @ x[:, :, :n])
        return l21 @ x[:, :, n:] + l22 @ rng.standard_normal(f_o.shape)
