"""Map estimators of the closed-loop env: what the ego believes the map is, with uncertainty.

Each turns one frame's ground-truth patch and corrupted observation into a `MapEstimate`
(`simbench.data.map_estimate`): per element a class, a confidence score, the N point means
(ego frame, metres), the per-point 2 × 2 marginal covariances and the rows of a low-rank
factor (the covariance is D + L·Lᵀ with D diagonal, so D = diag(marginal) − rowsum(L²)).

- ``oracle``: the ground-truth patch, scores 1, zero uncertainty.
- ``observation``: the corruptor's observation itself with its exact Σ_true, a stand-in for a
  perfectly calibrated mapper (no training needed). Σ_true is passed as low-rank plus
  diagonal: L = the top-R eigenvectors of Σ − σ_w²·I (σ_w² the white-noise variance)
  scaled by the square roots of their eigenvalues, D = diag(Σ) − rowsum(L²), so the
  per-coordinate variances stay exact and the decomposition is exact whenever the correlated
  part has rank ≤ R (always at R = 2N; on the correlated preset the largest entry of the
  residual is 3 % of the largest of Σ at R = 8 and 0.05 % at R = 16, the default). Only each
  element's own covariance is kept (the rigid error's cross-element part is dropped).
  Elements seen partly (range limit, occlusion, truncation) keep their longest visible run,
  resampled to N points by linear interpolation W, with covariance W Σ Wᵀ (exact); elements
  with fewer than two visible points are dropped. Scores are 1 (false positives included).
- ``mapper``: a trained mapper run: the observation is rasterised (the sensor), the mapper
  predicts, queries whose best class score is below `min_score` are dropped, and the head's
  distribution gives the marginals and, for LRPD, √κ·L.

The env then applies `map_uncertainty` ("full", "diag" keeps only the diagonal of the
marginals, "none" zeroes all) and keeps the `max_map_elements` nearest elements; between
perception frames it carries the last estimate by the ego's motion (`carry_map`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar, Protocol

import numpy as np

from simbench.data.map_estimate import MapEstimate
from simbench.errors import ConfigError
from simbench.geometry import rotation
from simbench.perception.config import NoiseConfig
from simbench.perception.observation import Observation
from simbench.registry import Registry
from simbench.roads.patch import BevRange, MapPatch

if TYPE_CHECKING:  # torch is imported only by the mapper estimator, when it is built
    from simbench.models.mapper.model import Proposals


DEFAULT_MIN_SCORE = 0.3  # the mapper estimator's score threshold when min_score is not set


class EstimatorSettings(Protocol):
    """What `MapEstimator.create` is given of the env's config (a `ClosedLoopConfig`, which
    validates the names against `MAP_ESTIMATORS` and so sits above this module)."""

    @property
    def mapper_run(self) -> str | None: ...
    @property
    def min_score(self) -> float | None: ...
    @property
    def trust_unverified(self) -> bool: ...


class MapEstimator(ABC):
    """Patch + observation -> `MapEstimate` with `rank` low-rank columns (0: none needed)."""

    name: ClassVar[str]
    needs_observation: ClassVar[bool] = True
    # A batched estimator answers many frames in one call and keeps no per-episode state, so
    # the envs of a vector env share one instance (`simbench.env.vector`).
    batched: ClassVar[bool] = False

    @classmethod
    def create(
        cls, config: EstimatorSettings, noise: NoiseConfig, bev: BevRange, num_points: int
    ) -> MapEstimator:
        """Build from the env's config and scenario (what `ClosedLoopEnv` calls)."""
        return cls()

    @abstractmethod
    def estimate(self, patch: MapPatch, obs: Observation | None, rank: int) -> MapEstimate:
        """The map estimate of one frame, ego frame; lowrank (E, N, 2, rank)."""

    def estimate_batch(
        self, items: Sequence[tuple[MapPatch, Observation | None, int]]
    ) -> list[MapEstimate]:
        """`estimate` of each (patch, obs, rank) in `items` (a learned estimator batches)."""
        return [self.estimate(*item) for item in items]


MAP_ESTIMATORS: Registry[type[MapEstimator]] = Registry("map estimator")


def point_marginals(cov: np.ndarray) -> np.ndarray:
    """Per-point 2 × 2 blocks (M, N, 2, 2) of flattened covariances cov (M, 2N, 2N)."""
    m, d = cov.shape[:2]
    n = d // 2
    blocks = cov.reshape(m, n, 2, n, 2)
    return np.diagonal(blocks, axis1=1, axis2=3).transpose(0, 3, 1, 2).copy()


_OVERSAMPLE = 6  # extra sketch columns of the randomized eigensolver
_POWER_ITERATIONS = 1


def lowrank_plus_diagonal(
    cov: np.ndarray, rank: int, floor: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Σ (M, 2N, 2N) ≈ diag(D) + L·Lᵀ with exact diagonal: (D (M, 2N), L (M, 2N, rank)).

    L holds the top-`rank` eigenpairs of Σ − floor·I (`floor`: a known isotropic part, e.g.
    the white-noise variance, m²), columns in descending eigenvalue; D = diag(Σ) − rowsum(L²).
    Exact when Σ − floor·I is positive semi-definite of rank ≤ `rank`. The eigenpairs come
    from a batched randomized range finder (Halko et al. 2011: a fixed Gaussian sketch of
    rank + 6 columns, one power iteration, QR, then the small projected eigenproblem), several
    times faster than a full batched `eigh` at 2N = 40; on the correlated preset at R = 16 its
    L·Lᵀ differs from the exact top-16 one by 4e-7 of the largest entry of Σ.
    """
    m, d = cov.shape[:2]
    r = min(rank, d)
    if m == 0 or r == 0:
        return np.diagonal(cov, axis1=1, axis2=2).copy(), np.zeros((m, d, rank))
    sym = 0.5 * (cov + np.swapaxes(cov, 1, 2)) - floor * np.eye(d)
    k = min(d, r + _OVERSAMPLE)
    # A fixed sketch: deterministic, and independent of the episode's random streams.
    sketch = np.random.default_rng(0).standard_normal((d, k))
    q = np.linalg.qr(sym @ sketch)[0]
    for _ in range(_POWER_ITERATIONS):
        q = np.linalg.qr(sym @ q)[0]
    small = np.swapaxes(q, 1, 2) @ sym @ q  # (M, k, k)
    evals, evecs = np.linalg.eigh(0.5 * (small + np.swapaxes(small, 1, 2)))
    top = np.maximum(evals[:, ::-1][:, :r], 0.0)
    vecs = q @ evecs[:, :, ::-1][:, :, :r]
    factor = np.zeros((m, d, rank))
    factor[:, :, :r] = vecs * np.sqrt(top)[:, None, :]
    diag = np.diagonal(cov, axis1=1, axis2=2) - (factor**2).sum(-1)
    return np.maximum(diag, floor), factor


def _visible_parts(obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point means (M', N, 2), covariances (M', 2N, 2N) and kept rows (M',) of `obs`, each
    element reduced to its longest visible run and resampled to N points (module doc)."""
    vis = obs.visible
    n = obs.num_points
    full = vis.all(1)
    points = obs.points.copy()
    cov = obs.cov.copy()
    keep = full.copy()
    for k in np.flatnonzero(~full):
        start, stop = _longest_run(vis[k])
        if stop - start < 2:
            continue
        t = np.linspace(start, stop - 1, n)
        lo = np.minimum(np.floor(t).astype(np.int64), stop - 2)
        frac = t - lo
        w = np.zeros((n, n))
        w[np.arange(n), lo] = 1.0 - frac
        w[np.arange(n), lo + 1] += frac
        w2 = np.kron(w, np.eye(2))
        points[k] = w @ obs.points[k]
        cov[k] = w2 @ obs.cov[k] @ w2.T
        keep[k] = True
    rows = np.flatnonzero(keep)
    return points[rows], cov[rows], rows


def _longest_run(mask: np.ndarray) -> tuple[int, int]:
    """[start, stop) of the longest run of True in `mask` (first one on ties)."""
    padded = np.concatenate([[0], mask.astype(np.int8), [0]])
    flips = np.diff(padded)
    starts, stops = np.flatnonzero(flips == 1), np.flatnonzero(flips == -1)
    if len(starts) == 0:
        return 0, 0
    i = int(np.argmax(stops - starts))
    return int(starts[i]), int(stops[i])


@MAP_ESTIMATORS.register("oracle")
class OracleMap(MapEstimator):
    name = "oracle"
    needs_observation = False

    def estimate(self, patch: MapPatch, obs: Observation | None, rank: int) -> MapEstimate:
        e, n = len(patch), patch.num_points
        return MapEstimate(
            classes=patch.classes.astype(np.int64),
            scores=np.ones(e, np.float32),
            mean=patch.points.astype(np.float32),
            point_cov=np.zeros((e, n, 2, 2), np.float32),
            lowrank=np.zeros((e, n, 2, rank), np.float32),
        )


@MAP_ESTIMATORS.register("observation")
class ObservationMap(MapEstimator):
    """white_variance: the isotropic white-noise part of Σ_true (m²), kept in D."""

    name = "observation"

    def __init__(self, white_variance: float = 0.0) -> None:
        self.white_variance = white_variance

    @classmethod
    def create(
        cls, config: EstimatorSettings, noise: NoiseConfig, bev: BevRange, num_points: int
    ) -> MapEstimator:
        white = noise.white.sigma**2 if noise.white.enabled else 0.0
        return cls(white)

    def estimate(self, patch: MapPatch, obs: Observation | None, rank: int) -> MapEstimate:
        if obs is None:
            raise ConfigError("the observation map estimator needs the corrupted observation")
        points, cov, rows = _visible_parts(obs)
        e, n = points.shape[:2]
        lowrank = np.zeros((e, n, 2, rank), np.float32)
        if rank > 0 and e:
            _, factor = lowrank_plus_diagonal(cov, rank, self.white_variance)
            lowrank = factor.reshape(e, n, 2, rank).astype(np.float32)
        return MapEstimate(
            classes=obs.classes[rows].astype(np.int64),
            scores=np.ones(e, np.float32),
            mean=points.astype(np.float32),
            point_cov=point_marginals(cov).astype(np.float32),
            lowrank=lowrank,
        )


@MAP_ESTIMATORS.register("mapper")
class MapperMap(MapEstimator):
    """A trained mapper run (see the module docstring); raster at the mapper's resolution."""

    name = "mapper"
    batched = True

    def __init__(
        self,
        run: str | Path,
        bev: BevRange,
        num_points: int,
        min_score: float,
        trust_unverified: bool = False,
    ) -> None:
        import torch

        from simbench.models.mapper.run import load_mapper_run

        self._torch = torch
        self.model, config, meta = load_mapper_run(run, trust_unverified=trust_unverified)
        mc = config.model
        if mc.bev != bev or mc.num_points != num_points:
            raise ConfigError(
                f"mapper run {run} was trained on bev {mc.bev} with N = {mc.num_points}, the "
                f"env's scenario has bev {bev} with N = {num_points}"
            )
        self.resolution = bev.size[0] / mc.raster_height
        if abs(bev.size[1] / mc.raster_width - self.resolution) > 1e-6:
            raise ConfigError(f"mapper run {run} has a non-square raster pixel")
        self.bev = bev
        self.kappa = float(meta.get("kappa", 1.0))
        self.min_score = min_score

    @classmethod
    def create(
        cls, config: EstimatorSettings, noise: NoiseConfig, bev: BevRange, num_points: int
    ) -> MapEstimator:
        if not config.mapper_run:
            raise ConfigError("map_estimator = 'mapper' needs mapper_run")
        min_score = DEFAULT_MIN_SCORE if config.min_score is None else config.min_score
        return cls(config.mapper_run, bev, num_points, min_score, config.trust_unverified)

    def estimate(self, patch: MapPatch, obs: Observation | None, rank: int) -> MapEstimate:
        return self.estimate_batch([(patch, obs, rank)])[0]

    def estimate_batch(
        self, items: Sequence[tuple[MapPatch, Observation | None, int]]
    ) -> list[MapEstimate]:
        """One forward for all `items`: rasters stacked, proposals padded (masked)."""
        from simbench.perception.raster import rasterize

        torch = self._torch
        for _, obs, _ in items:
            if obs is None:
                raise ConfigError("the mapper map estimator needs the corrupted observation")
        rasters = [
            rasterize(obs, self.bev, self.resolution).astype(np.float32) / np.float32(255.0)
            for _, obs, _ in items
        ]
        proposals = self._proposals([obs for _, obs, _ in items])
        with torch.inference_mode():
            out = self.model(torch.from_numpy(np.stack(rasters)), proposals, every_layer=False)[-1]
            dist = self.model.distribution(out, self.kappa)
            best, cls = out.logits.sigmoid().max(-1)
            marginals = dist.marginals().numpy()
            factor = getattr(dist, "factor", None)
            if factor is not None:
                factor = (factor * self.kappa**0.5).numpy()
            points, best, cls = out.points.numpy(), best.numpy(), cls.numpy()
        return [
            self._element_estimate(
                points[b],
                best[b],
                cls[b],
                marginals[b],
                None if factor is None else factor[b],
                rank,
            )
            for b, (_, _, rank) in enumerate(items)
        ]

    def _proposals(self, observations: list[Observation]) -> Proposals | None:
        """The observations as the mapper's query proposals, padded to the longest (None for a
        mapper without proposals)."""
        if not self.model.uses_proposals:
            return None
        torch = self._torch
        from simbench.models.mapper.model import Proposals

        width = max(len(o.classes) for o in observations)
        b, n = len(observations), self.model.cfg.num_points
        classes = np.full((b, width), -1, np.int64)  # -1: padding
        points = np.zeros((b, width, n, 2), np.float32)
        visible = np.zeros((b, width, n), bool)
        mask = np.zeros((b, width), bool)
        for i, o in enumerate(observations):
            e = len(o.classes)
            classes[i, :e] = o.classes
            points[i, :e] = o.points
            visible[i, :e] = o.visible
            mask[i, :e] = True
        return Proposals(
            classes=torch.from_numpy(classes),
            points=torch.from_numpy(points),
            visible=torch.from_numpy(visible),
            mask=torch.from_numpy(mask),
        )

    def _element_estimate(
        self,
        points: np.ndarray,
        best: np.ndarray,
        cls: np.ndarray,
        marginals: np.ndarray,
        factor: np.ndarray | None,
        rank: int,
    ) -> MapEstimate:
        """One frame's estimate from its queries: those scoring below `min_score` dropped."""
        keep = best >= self.min_score
        n = self.model.cfg.num_points
        e = int(keep.sum())
        lowrank = np.zeros((e, n, 2, rank), np.float32)
        if factor is not None and rank > 0:
            f = factor[keep]
            r = min(rank, f.shape[-1])
            lowrank[..., :r] = f.reshape(e, n, 2, -1)[..., :r]
        return MapEstimate(
            classes=cls[keep].astype(np.int64),
            scores=best[keep].astype(np.float32),
            mean=points[keep].astype(np.float32),
            point_cov=marginals[keep].astype(np.float32),
            lowrank=lowrank,
        )


def carry_map(est: MapEstimate, seen_at: np.ndarray, pose: np.ndarray) -> MapEstimate:
    """`est`, made in the ego frame of pose `seen_at` (x, y, yaw), in the frame of `pose`:
    means moved rigidly, covariances and low-rank rows rotated (the same law, new axes)."""
    if np.array_equal(seen_at, pose):
        return est
    # row vectors: p_world = p @ R(seen)ᵀ + t_seen and p_ego = (p_world − t) @ R(pose)
    m = rotation(float(seen_at[2])).T @ rotation(float(pose[2]))
    shift = (seen_at[:2] - pose[:2]) @ rotation(float(pose[2]))
    m32 = m.astype(np.float32)
    return MapEstimate(
        classes=est.classes,
        scores=est.scores,
        mean=(est.mean @ m32 + shift.astype(np.float32)).astype(np.float32),
        point_cov=(m32.T @ est.point_cov @ m32).astype(np.float32),
        lowrank=np.einsum("ji,enjr->enir", m32, est.lowrank).astype(np.float32),
    )


__all__ = [
    "DEFAULT_MIN_SCORE",
    "MAP_ESTIMATORS",
    "EstimatorSettings",
    "MapEstimator",
    "MapperMap",
    "ObservationMap",
    "OracleMap",
    "carry_map",
    "lowrank_plus_diagonal",
    "point_marginals",
]
