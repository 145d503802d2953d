"""A recursive map filter: each frame's estimate fused with the carried posterior of its element.

`MapFusion` keeps one posterior per tracked element, in the ego frame of the last update. Each
`update` (one perception frame):

1. carries every tracked posterior to the new pose (`simbench.fusion.carry.carry`, exact);
2. associates them with the frame's elements (`simbench.fusion.associate.associate`: same class,
   directed mean distance <= `gate`, one-to-one); unmatched tracks are dropped (their element
   left the patch or was missed), unmatched elements start new tracks;
3. fuses: where the carried points project onto the new element within `align_tol` point
   spacings of the same indices (a static ego, an element wholly inside the patch: the same
   samples of the world line, up to the estimates' noise along the line) with the
   block-low-rank product (`fuse`, O(N·R²)); otherwise the carried posterior becomes a linear
   observation of the new points (interpolation onto them, dense,
   `simbench.fusion.carry.as_observation` + `observe_linear`), its points on segments whose
   `sagitta_bound` exceeds `interp_tol` left out;
4. returns the posteriors of the frame's elements, with the temporal assumption applied.

Temporal assumption (`FusionConfig.temporal`): "independent" fuses frames as independent
measurements (right only for noise that is fresh every frame); "ess" (default) assumes the whole
covariance AR(1) with ρ per frame and reports the posterior inflated by γ(F, ρ), F the frames
fused into the track (`simbench.fusion.temporal.ess_factor`); the tracked posterior itself stays
uninflated so that the next frame's product is the plain independent one. The exact Σ_true
treatment needs the corruptor's latent decomposition, which the filter does not see; it is
`simbench.fusion.temporal.ar1_joint_covariance` with `stacked_posterior`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simbench.config import check_choice, check_range
from simbench.fusion.associate import DEFAULT_GATE, align_order, associate
from simbench.fusion.carry import as_observation, carry, project_points, sagitta_bound
from simbench.fusion.laws import BlockLowRank, Dense, Gaussian, pad_rank, scale, take, to_dense
from simbench.fusion.product import PointInfo, fuse, observe_linear
from simbench.fusion.temporal import ess_factor


@dataclass(frozen=True)
class FusionConfig:
    """gate: association gate, m; temporal: "independent" or "ess"; rho: AR(1) coefficient per
    frame assumed by "ess"; max_rank: truncate block-low-rank posteriors above this rank (None:
    exact); align_tol: point spacings within which carried points count as the same samples;
    interp_tol: m, the largest `sagitta_bound` of a segment that old points may be
    interpolated on (measured on the current estimate, so above its noise's bends)."""

    gate: float = DEFAULT_GATE
    temporal: str = "ess"
    rho: float = 0.8
    max_rank: int | None = None
    align_tol: float = 0.05
    interp_tol: float = 0.05

    def __post_init__(self) -> None:
        check_range("fusion.gate", self.gate, 0.0, 100.0, lo_open=True)
        check_choice("fusion.temporal", self.temporal, ("independent", "ess"))
        check_range("fusion.rho", self.rho, 0.0, 1.0, hi_open=True)
        if self.max_rank is not None:
            check_range("fusion.max_rank", self.max_rank, 0, 10_000)
        check_range("fusion.align_tol", self.align_tol, 0.0, 0.5)
        check_range("fusion.interp_tol", self.interp_tol, 0.0, 10.0)


class MapFusion:
    """Per-episode state of the recursive filter; call `reset` at every episode start."""

    def __init__(self, config: FusionConfig = FusionConfig()) -> None:
        self.config = config
        self._law: Gaussian | None = None  # uninflated posteriors of the tracks, ego frame of _pose
        self._classes = np.zeros(0, np.int64)
        self._frames = np.zeros(0, np.int64)
        self._pose = np.zeros(3)

    def reset(self) -> None:
        self._law = None
        self._classes = np.zeros(0, np.int64)
        self._frames = np.zeros(0, np.int64)

    def update(
        self,
        law: Gaussian,
        classes: np.ndarray,
        closed: np.ndarray,
        pose: np.ndarray,
        info: PointInfo | None = None,
    ) -> tuple[Gaussian, np.ndarray]:
        """Fuse this frame's estimate `law` (E elements, ego frame of `pose` = (x, y, yaw)) with
        classes (E,) and closed (E,) flags. Returns the posteriors (E) and frames fused (E,).

        info: this frame's point information (E, N), e.g. `track_information` on the
        centerlines; it enters the returned posteriors only, not the tracked ones, because a
        2 s track history reappears in the next frames and would otherwise count again."""
        pose = np.asarray(pose, np.float64)
        classes = np.asarray(classes, np.int64)
        closed = np.asarray(closed, bool)
        e, d = law.mean.shape
        n = d // 2
        post, frames = law, np.ones(e, np.int64)
        if self._law is not None and len(self._law) and e:
            carried = carry(self._law, self._pose, pose)
            match = associate(
                carried.mean.reshape(-1, n, 2),
                self._classes,
                law.mean.reshape(e, n, 2),
                classes,
                self.config.gate,
            )
            cur = np.flatnonzero(match >= 0)
            if len(cur):
                old = _aligned_order(take(carried, match[cur]), law.mean[cur], closed[cur])
                fused = self._fuse(take(law, cur), old)
                post = _scatter(law, cur, fused)
                frames[cur] = self._frames[match[cur]] + 1
        self._law, self._classes, self._frames, self._pose = post, classes, frames, pose
        if self.config.temporal == "ess" and (frames > 1).any():
            post = scale(post, np.array([ess_factor(int(f), self.config.rho) for f in frames]))
        if info is not None:
            post = fuse(post, info=info)
        return post, frames

    def _fuse(self, new: Gaussian, old: Gaussian) -> Gaussian:
        """Posteriors of matched pairs (M elements each): block-low-rank where aligned."""
        m, d = new.mean.shape
        n = d // 2
        lines = new.mean.reshape(m, n, 2)
        t, _, inside = project_points(old.mean.reshape(m, n, 2), lines)
        aligned = np.abs(t - np.arange(n)).max(1) <= self.config.align_tol
        seg = np.clip(np.floor(t).astype(np.int64), 0, n - 2)
        smooth = np.take_along_axis(sagitta_bound(lines), seg, 1) <= self.config.interp_tol
        inside &= smooth | (np.abs(t - np.rint(t)) < 1e-6)
        out: list[tuple[np.ndarray, Gaussian]] = []
        if aligned.any():
            idx = np.flatnonzero(aligned)
            out.append((idx, fuse(take(new, idx), take(old, idx), max_rank=self.config.max_rank)))
        if (~aligned).any():
            idx = np.flatnonzero(~aligned)
            h, y, noise = as_observation(take(old, idx), t[idx], inside[idx], n)
            out.append((idx, observe_linear(take(new, idx), h, y, noise)))
        if len(out) == 1:
            return out[0][1]
        return _scatter(
            to_dense(new), out[0][0], to_dense(out[0][1]), out[1][0], to_dense(out[1][1])
        )


def _aligned_order(old: Gaussian, target: np.ndarray, closed: np.ndarray) -> Gaussian:
    """Each carried law with its points in the ordering nearest its current element's."""
    m, d = old.mean.shape
    n = d // 2
    orders = np.stack(
        [
            align_order(old.mean[i].reshape(n, 2), target[i].reshape(n, 2), bool(closed[i]))
            for i in range(m)
        ]
    )
    if (orders == np.arange(n)).all():
        return old
    coords = np.stack([2 * orders, 2 * orders + 1], 2).reshape(m, d)
    rows = np.arange(m)[:, None]
    mean = old.mean[rows, coords]
    if isinstance(old, Dense):
        return Dense(
            mean, old.cov[rows[:, :, None], coords[:, :, None], coords[:, None, :]], validate=False
        )
    return BlockLowRank(mean, old.block[rows, orders], old.factor[rows, coords], validate=False)


def _scatter(base: Gaussian, *pairs: object) -> Gaussian:
    """`base` with the elements at each index array replaced by the following law: one batch,
    block-low-rank when all parts are (ranks padded with zero columns), else dense."""
    parts = [(np.asarray(pairs[k]), pairs[k + 1]) for k in range(0, len(pairs), 2)]
    laws = [base] + [law for _, law in parts]
    if all(isinstance(x, BlockLowRank) for x in laws):
        r = max(x.rank for x in laws)
        base = pad_rank(base, r)
        mean, block, factor = base.mean.copy(), base.block.copy(), base.factor.copy()
        for idx, law in parts:
            law = pad_rank(law, r)
            mean[idx], block[idx], factor[idx] = law.mean, law.block, law.factor
        return BlockLowRank(mean, block, factor, validate=False)
    dense = to_dense(base)
    mean, cov = dense.mean.copy(), dense.cov.copy()
    for idx, law in parts:
        law = to_dense(law)
        mean[idx], cov[idx] = law.mean, law.cov
    return Dense(mean, cov, validate=False)
