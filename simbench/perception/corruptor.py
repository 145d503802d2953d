"""The corruptor: ground-truth `MapPatch` -> noisy `Observation` with the exact covariance.

Gaussian part, per element k with ground-truth points p_i (ego frame), i = 1..N:

    noise_k = σ_w ξ              1. white, ξ ~ N(0, I_2N)
            + [A_i f(s_i)]_i     2. along-line GP, A_i = [t_i n_i]·diag(σ_t(d_i), σ_n(d_i))
            + J_k r              3. rigid, r = (yaw, x, y) ~ N(0, S), shared per frame

with t_i / n_i the unit tangent / left normal of the ground-truth line at p_i, d_i = |p_i| the
range, σ(d) = σ0 + σ1·d, f = (f_t, f_n) two independent unit GPs over the element's arclength
s (see `simbench.perception.field`), and J_k = ∂p/∂(yaw, x, y) the first-order effect of a
rotation about the ego origin plus a translation (first order, so the noise stays exactly
Gaussian). Hence, exactly,

    Σ_true = σ_w² I + [K_ij A_i A_jᵀ]_ij + J_k S J_kᵀ,      Cov(noise_k, noise_l) = J_k S J_lᵀ,

with K_ij = k(s_i, s_j) + τ δ_ij (τ = `field.NUGGET` = 1e-6, included in Σ_true). Each
component is sampled from its own factor (f = chol(K) η, r = √S η, ξ), so the sum is exactly
N(0, Σ_true); no jitter is added to Σ_true itself. Pieces of one world element get
independent fields within a frame, so the along-line part has no cross-element covariance.

4. Temporal: f and r follow AR(1) with coefficient ρ per frame, keeping those marginals exact at
every frame; white noise is fresh every frame (measurement noise). The field of a patch element
is keyed by (`patch.source_index`, its rank among the pieces of that source) and parametrised
over the *world* element's arclength when a `RoadMap` is given to `reset`, so consecutive
frames see the same field where they overlap. Without a road map the arclength is measured
along each clipped piece from its first point, so the field slides with the clip boundary.

5. Varied conditions (``[noise.vary]``, `simbench.perception.law`): the law (amplitude factor
on A_i, ℓ, σ_w, miss probability) is drawn at `reset` per scene, or per world element (from a
per-scene seed and the element's source index, so it does not depend on the order elements
appear in) and stays fixed for the scene; Σ_true above holds per element with its own law, and
`Observation.law` records it. With ``[noise.cue]`` the observation also carries each point's
return strength (`SensorCue`), drawn by the rasteriser as an extra channel.

Non-Gaussian effects, applied afterwards and not described by Σ_true: range limit and occlusion
(per point, on the ground-truth geometry), misses (whole elements), truncation (a contiguous
sub-range stays visible), false positives (smooth random curves of a random class, with the
same Gaussian noise model and covariance), class confusion. Elements with no visible point are
dropped. The exactness contract therefore holds for the Gaussian part only.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString

from simbench.errors import ConfigError, DataError
from simbench.geometry import ego_to_world
from simbench.perception.config import NUM_CLASSES, NoiseConfig
from simbench.perception.field import AlongLineField
from simbench.perception.law import (
    AMPLITUDE,
    LAW_UNIFORMS,
    LENGTH_SCALE,
    MISS_PROB0,
    WHITE_SIGMA,
    draw_laws,
    fixed_law,
)
from simbench.perception.observation import Observation
from simbench.perception.visibility import check_boxes, occluded, occluders
from simbench.roads.patch import BevRange, MapPatch
from simbench.roads.types import RoadMap

FP_LENGTH = (5.0, 25.0)
"""Range of false-positive curve lengths, metres."""
FP_CURVATURE = 0.05
"""False-positive curvature is uniform in ±FP_CURVATURE, 1/m."""


class Corruptor:
    """Simulated perception of a map patch.

    config: the noise profile. num_points: N, points per element. bev: the patch range
    (false positives are drawn inside it, and points outside it are invisible).
    Call `reset` at the start of every scene, then `corrupt` once per frame, in order.
    """

    def __init__(self, config: NoiseConfig, num_points: int, bev: BevRange) -> None:
        if not isinstance(config, NoiseConfig):
            kind = type(config).__name__
            raise ConfigError(f"corruptor config must be a NoiseConfig, got {kind}")
        if isinstance(num_points, bool) or not isinstance(num_points, int) or num_points < 2:
            raise ConfigError(f"num_points must be an integer >= 2, got {num_points!r}")
        self.config = config
        self.num_points = num_points
        self.bev = bev
        al = config.along_line
        self._field = AlongLineField(al.kernel, al.length_scale, config.rho)
        self._rigid_cov = config.rigid_cov()
        self._rigid_std = np.sqrt(np.diag(self._rigid_cov))
        self._rigid_state: np.ndarray | None = None
        self._world: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._world_map: RoadMap | None = None
        self._confusion = config.effects.confusion_matrix()
        self._confuse = not np.array_equal(self._confusion, np.eye(NUM_CLASSES))
        self._vary = config.vary.enabled
        self._scene_law: np.ndarray | None = None  # (4,), per = "scene"
        self._law_seed: int | None = None  # per = "element": laws from (seed, source index)
        self._element_laws: dict[int, np.ndarray] = {}

    # --- scene lifecycle --------------------------------------------------------------------
    def reset(self, rng: np.random.Generator, road_map: RoadMap | None = None) -> None:
        """Start a new scene: forget the temporal state and draw the rigid error's initial
        state from its stationary law. `road_map`, when given, is the world map the patches
        come from; the along-line field is then parametrised by world arclength."""
        self._field.reset()
        self._rigid_state = self._rigid_std * rng.standard_normal(3)
        if self._vary:
            self._draw_scene_law(rng)
        if road_map is None:
            self._world = None
            return
        if self._world is not None and self._world_map is road_map:
            return  # same map as the previous scene: keep its geometry
        self._world_map = road_map
        els = road_map.elements
        geoms = np.empty(len(els), dtype=object)
        geoms[:] = [LineString(e.points) for e in els]
        lengths = np.array([e.length for e in els], np.float64)
        closed = np.array([e.closed for e in els], bool)
        self._world = (geoms, lengths, closed)

    def _draw_scene_law(self, rng: np.random.Generator) -> None:
        """This scene's law (per = "scene") or the seed of its element laws (per = "element")."""
        self._element_laws = {}
        if self.config.vary.per == "scene":
            self._scene_law = draw_laws(self.config, rng.random((1, LAW_UNIFORMS)))[0]
            self._field.length_scale = float(self._scene_law[LENGTH_SCALE])
        else:
            self._law_seed = int(rng.integers(0, 2**63 - 1))

    def _element_law(self, source: int) -> np.ndarray:
        law = self._element_laws.get(source)
        if law is None:
            seq = np.random.SeedSequence(self._law_seed, spawn_key=(source,))
            u = np.random.default_rng(seq).random((1, LAW_UNIFORMS))
            law = self._element_laws[source] = draw_laws(self.config, u)[0]
        return law

    def laws(self, patch: MapPatch) -> np.ndarray:
        """(K, 4) float64, the law (`simbench.perception.law.LAW_COLUMNS`) each element of
        `patch` is perceived under in this scene; without varied conditions the fixed law."""
        k = len(patch)
        if not self._vary:
            return np.tile(fixed_law(self.config), (k, 1))
        if self._scene_law is None and self._law_seed is None:
            raise DataError(
                "Corruptor.reset must start the scene before corrupt when noise.vary is on"
            )
        if self.config.vary.per == "scene":
            return np.tile(self._scene_law, (k, 1))
        return np.array([self._element_law(int(i)) for i in patch.source_index]).reshape(k, -1)

    def corrupt(
        self,
        patch: MapPatch,
        rng: np.random.Generator,
        agents: np.ndarray | None = None,
    ) -> Observation:
        """Perceive `patch` for one frame.

        patch: K ground-truth elements, N points each. rng: the only randomness.
        agents: (A, 5) float64 [x, y, yaw, length, width], ego frame, metres / radians; the
            occluders when `effects.occlusion` is on (ignored otherwise).
        """
        if patch.num_points != self.num_points:
            raise DataError(
                f"patch has {patch.num_points} points per element, the corruptor {self.num_points}"
            )
        boxes = check_boxes(agents)
        eff = self.config.effects
        boxes = occluders(boxes) if eff.occlusion else np.zeros((0, 5))
        n = self.num_points
        self._field.step()
        r = self._rigid_error(rng)

        k = len(patch)
        fp_gt, fp_cls = self._false_positive_curves(rng)
        f = len(fp_gt)
        law = None
        if self._vary:
            law = np.concatenate([self.laws(patch), self._false_positive_laws(f, rng)])
        truth = np.concatenate([patch.points, fp_gt])
        classes = np.concatenate([patch.classes, fp_cls])
        closed = np.concatenate([patch.closed, np.zeros(f, bool)])
        gt_index = np.concatenate([np.arange(k), np.full(f, -1)]).astype(np.int64)
        s, period = self._arclength(patch)
        s = np.concatenate([s, _chord_arclength(fp_gt)])
        period = np.concatenate([period, np.full(f, np.inf)])
        keys = [*_keys(patch), *([None] * f)]  # false positives carry no temporal state
        cov, jac, noise = self._gaussian(truth, closed, s, period, keys, r, rng, law)

        dist = np.linalg.norm(truth, axis=-1)
        visible = (dist <= eff.range_limit) & self._in_bev(truth)
        if len(boxes):
            visible &= ~occluded(truth, boxes)
        keep = np.ones(len(truth), bool)
        varied_miss = law is not None and self.config.vary.miss_prob0 is not None
        if eff.miss_prob0 > 0.0 or eff.miss_prob1 > 0.0 or varied_miss:
            near = np.where(visible[:k], dist[:k], np.inf).min(1, initial=np.inf)
            near = np.where(np.isfinite(near), near, 0.0)
            miss0 = law[:k, MISS_PROB0] if law is not None else eff.miss_prob0
            p_miss = np.clip(miss0 + eff.miss_prob1 * near, 0.0, 1.0)
            keep[:k] = rng.random(k) >= p_miss
        if eff.truncation_prob > 0.0:
            visible[:k] &= self._truncation_window(k, n, rng)
        if self._confuse:
            classes[:k] = self._confused(classes[:k], rng)
        keep &= visible.any(1)
        strength = self._strength(truth, law)[keep] if self.config.cue.enabled else None

        return Observation(
            classes=classes[keep].astype(np.int64),
            points=(truth + noise)[keep],
            visible=visible[keep],
            false_positive=gt_index[keep] < 0,
            gt_index=gt_index[keep],
            closed=closed[keep],
            cov=cov[keep],
            rigid_jacobian=jac[keep],
            rigid_cov=self._rigid_cov.copy(),
            ego_pose=np.asarray(patch.ego_pose, np.float64).copy(),
            range_limit=float(eff.range_limit),
            occluders=boxes,
            law=None if law is None else law[keep],
            strength=strength,
        )

    def _false_positive_laws(self, f: int, rng: np.random.Generator) -> np.ndarray:
        """(F, 4) laws of this frame's false positives: the scene's, or fresh draws per element."""
        if self.config.vary.per == "scene":
            return np.tile(self._scene_law, (f, 1))
        if f == 0:
            return np.zeros((0, len(fixed_law(self.config))))
        return draw_laws(self.config, rng.random((f, LAW_UNIFORMS)))

    def _point_sigma(self, gt: np.ndarray, law: np.ndarray | None) -> np.ndarray:
        """(M, N) RMS per-coordinate spread of white + along-line noise at each point, m."""
        cfg = self.config
        var = np.zeros(gt.shape[:2])
        if cfg.along_line.enabled:
            al = cfg.along_line
            dist = np.sqrt((gt * gt).sum(-1))
            sig_t = al.sigma_tangent0 + al.sigma_tangent1 * dist
            sig_n = al.sigma_normal0 + al.sigma_normal1 * dist
            amp = 1.0 if law is None else law[:, AMPLITUDE, None]
            var += 0.5 * (sig_t * sig_t + sig_n * sig_n) * amp * amp
        if cfg.white.enabled:
            white = cfg.white.sigma if law is None else law[:, WHITE_SIGMA, None]
            var += white * white
        return np.sqrt(var)

    def _strength(self, gt: np.ndarray, law: np.ndarray | None) -> np.ndarray:
        """(M, N) return strength in (0, 1], see `SensorCue`."""
        sigma = self._point_sigma(gt, law)
        ref = self.config.cue.reference_sigma
        return np.where(sigma > 0.0, np.minimum(1.0, ref / np.maximum(sigma, 1e-300)), 1.0)

    # --- Gaussian components ----------------------------------------------------------------
    def _rigid_error(self, rng: np.random.Generator) -> np.ndarray:
        """This frame's (yaw, x, y): AR(1) from the previous frame's, marginally N(0, S)."""
        fresh = self._rigid_std * rng.standard_normal(3)
        rho = self.config.rho
        if self._rigid_state is not None:
            fresh = rho * self._rigid_state + np.sqrt(1.0 - rho * rho) * fresh
        self._rigid_state = fresh
        return fresh

    def _gaussian(
        self,
        gt: np.ndarray,
        closed: np.ndarray,
        s: np.ndarray,
        period: np.ndarray,
        keys: list[tuple[int, int] | None],
        r: np.ndarray,
        rng: np.random.Generator,
        law: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Noise and its exact covariance for ground-truth lines `gt` (M, N, 2); `law` (M, 4)
        the varied law of each line (None: the config's).

        Returns cov (M, 2N, 2N), rigid Jacobian (M, 2N, 3), noise (M, N, 2).
        """
        m, n = gt.shape[:2]
        cfg = self.config
        noise = np.zeros((m, n, 2))
        if cfg.along_line.enabled and m:
            per_element = law is not None and cfg.vary.per == "element"
            ell = law[:, LENGTH_SCALE] if per_element else None
            z, corr = self._field.sample(s, period, rng, keys, ell)
            amp = self._amplitudes(gt, closed)  # (M, N, 2, 2)
            if law is not None:
                amp *= law[:, AMPLITUDE, None, None, None]
            noise += amp[..., 0] * z[..., :1] + amp[..., 1] * z[..., 1:]
            # Σ_GP[(i,a),(j,b)] = K_ij (A_i A_jᵀ)_ab: the Gram matrix of the flattened columns
            # times K expanded to 2 × 2 blocks (a contiguous product, not a 5-D broadcast).
            flat = amp.reshape(m, 2 * n, 2)
            cov = flat @ np.swapaxes(flat, 1, 2)
            expanded = np.empty((m, n, 2, n, 2))
            expanded[...] = corr[:, :, None, :, None]
            cov *= expanded.reshape(m, 2 * n, 2 * n)
        else:
            cov = np.zeros((m, 2 * n, 2 * n))
        if law is not None and cfg.white.enabled and cfg.vary.white_sigma is not None:
            sigma = law[:, WHITE_SIGMA]
            noise += sigma[:, None, None] * rng.standard_normal((m, n, 2))
            diag = np.arange(2 * n)
            cov[:, diag, diag] += (sigma * sigma)[:, None]
        elif cfg.white.enabled and cfg.white.sigma > 0.0:
            noise += cfg.white.sigma * rng.standard_normal((m, n, 2))
            diag = np.arange(2 * n)
            cov[:, diag, diag] += cfg.white.sigma**2
        jac = _rigid_jacobian(gt)
        if cfg.rigid.enabled:
            noise += (jac @ r).reshape(m, n, 2)
            cov += jac @ self._rigid_cov @ np.swapaxes(jac, 1, 2)
        return cov, jac, noise

    def _amplitudes(self, gt: np.ndarray, closed: np.ndarray) -> np.ndarray:
        """A_i = [t_i n_i]·diag(σ_t(d_i), σ_n(d_i)) per point: (M, N, 2, 2), columns
        (tangent, normal)."""
        al = self.config.along_line
        d = np.empty_like(gt)  # central differences, one-sided at the ends
        d[:, 1:-1] = gt[:, 2:] - gt[:, :-2]
        d[:, 0] = gt[:, 1] - gt[:, 0]
        d[:, -1] = gt[:, -1] - gt[:, -2]
        if closed.any():  # on a ring the ends are one point: difference across it
            d[closed, 0] = gt[closed, 1] - gt[closed, -2]
            d[closed, -1] = d[closed, 0]
        norm = np.sqrt((d * d).sum(-1))
        flat = norm < 1e-9  # a degenerate (zero-length) line: any unit frame will do
        tx = np.where(flat, 1.0, d[..., 0] / np.maximum(norm, 1e-12))
        ty = np.where(flat, 0.0, d[..., 1] / np.maximum(norm, 1e-12))
        dist = np.sqrt((gt * gt).sum(-1))
        sig_t = al.sigma_tangent0 + al.sigma_tangent1 * dist
        sig_n = al.sigma_normal0 + al.sigma_normal1 * dist
        amp = np.empty((*gt.shape[:2], 2, 2))
        amp[..., 0, 0] = tx * sig_t
        amp[..., 1, 0] = ty * sig_t
        amp[..., 0, 1] = -ty * sig_n  # the left normal (−t_y, t_x)
        amp[..., 1, 1] = tx * sig_n
        return amp

    def _arclength(self, patch: MapPatch) -> tuple[np.ndarray, np.ndarray]:
        """Arclength of every patch point (K, N) and ring period (K,) (inf for open lines)."""
        gt = patch.points
        closed = patch.closed
        if self._world is None:
            s = _chord_arclength(gt)
            return s, np.where(closed, s[:, -1], np.inf)
        geoms, lengths, world_closed = self._world
        src = patch.source_index
        if len(src) and (src.min() < 0 or src.max() >= len(geoms)):
            raise DataError(
                f"patch.source_index goes up to {src.max()} but the road map given to "
                f"Corruptor.reset has {len(geoms)} elements; reset with the patch's road map"
            )
        world = ego_to_world(gt, patch.ego_pose)
        s = np.empty(gt.shape[:2])
        open_ = ~closed
        if open_.any():
            # Pieces are clipped from the world line and resampled along it, so their
            # samples are equally spaced in world arclength between the two end points.
            ends = world[open_][:, [0, -1]].reshape(-1, 2)
            lines = np.repeat(geoms[src[open_]], 2)
            loc = shapely.line_locate_point(lines, shapely.points(ends)).reshape(-1, 2)
            s[open_] = np.linspace(loc[:, 0], loc[:, 1], gt.shape[1], axis=1)
        if closed.any():
            pts = world[closed].reshape(-1, 2)
            lines = np.repeat(geoms[src[closed]], gt.shape[1])
            loc = shapely.line_locate_point(lines, shapely.points(pts))
            s[closed] = loc.reshape(-1, gt.shape[1])
        period = np.where(closed & world_closed[src], lengths[src], np.inf)
        return s, period

    # --- non-Gaussian effects ---------------------------------------------------------------
    def _false_positive_curves(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Smooth random arcs inside the BEV: points (F, N, 2), classes (F,) int64."""
        rate = self.config.effects.false_positive_rate
        n = self.num_points
        f = int(rng.poisson(rate)) if rate > 0.0 else 0
        if f == 0:
            return np.zeros((0, n, 2)), np.zeros(0, np.int64)
        b = self.bev
        start = rng.uniform([b.x_min, b.y_min], [b.x_max, b.y_max], (f, 2))
        heading = rng.uniform(-np.pi, np.pi, f)
        length = rng.uniform(*FP_LENGTH, f)
        curvature = rng.uniform(-FP_CURVATURE, FP_CURVATURE, f)
        classes = rng.integers(0, NUM_CLASSES, f).astype(np.int64)
        ds = length / (n - 1)
        mid = heading[:, None] + curvature[:, None] * ds[:, None] * (np.arange(n - 1) + 0.5)
        steps = ds[:, None, None] * np.stack([np.cos(mid), np.sin(mid)], -1)
        pts = np.concatenate([start[:, None], start[:, None] + np.cumsum(steps, 1)], 1)
        return pts, classes

    def _in_bev(self, pts: np.ndarray) -> np.ndarray:
        b, tol = self.bev, 1e-6
        x, y = pts[..., 0], pts[..., 1]
        in_x = (x >= b.x_min - tol) & (x <= b.x_max + tol)
        return in_x & (y >= b.y_min - tol) & (y <= b.y_max + tol)

    def _truncation_window(self, k: int, n: int, rng: np.random.Generator) -> np.ndarray:
        """(k, n) bool: all True for untouched elements, a random contiguous run for cut ones."""
        eff = self.config.effects
        cut = rng.random(k) < eff.truncation_prob
        frac = rng.uniform(eff.truncation_min_fraction, 1.0, k)
        n_keep = np.clip(np.ceil(frac * n).astype(np.int64), 1, n)
        start = np.floor(rng.random(k) * (n - n_keep + 1)).astype(np.int64)
        i = np.arange(n)
        window = (i >= start[:, None]) & (i < (start + n_keep)[:, None])
        return ~cut[:, None] | window

    def _confused(self, classes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Observed classes drawn from the rows P[true] of the confusion matrix."""
        cdf = np.cumsum(self._confusion[classes], axis=1)
        u = rng.random(len(classes))
        return np.minimum((u[:, None] >= cdf).sum(1), NUM_CLASSES - 1).astype(np.int64)


def _keys(patch: MapPatch) -> list[tuple[int, int]]:
    """(source_index, rank among the pieces of that source in patch order) per element."""
    src = np.asarray(patch.source_index, np.int64)
    order = np.argsort(src, kind="stable")
    sorted_src = src[order]
    first = np.r_[True, sorted_src[1:] != sorted_src[:-1]] if len(src) else np.zeros(0, bool)
    group_start = np.maximum.accumulate(np.where(first, np.arange(len(src)), 0))
    rank = np.empty(len(src), np.int64)
    rank[order] = np.arange(len(src)) - group_start
    return list(zip(src.tolist(), rank.tolist()))


def _chord_arclength(pts: np.ndarray) -> np.ndarray:
    """Cumulative chord length along each line: (M, N) from (M, N, 2), metres."""
    seg = np.linalg.norm(np.diff(pts, axis=1), axis=-1)
    return np.concatenate([np.zeros((len(pts), 1)), np.cumsum(seg, 1)], 1)


def _rigid_jacobian(pts: np.ndarray) -> np.ndarray:
    """∂(x1, y1, …, xN, yN)/∂(yaw, x, y) of a small rotation about the origin plus a
    translation, at `pts` (M, N, 2): (M, 2N, 3)."""
    m, n = pts.shape[:2]
    jac = np.zeros((m, n, 2, 3))
    jac[..., 0, 0] = -pts[..., 1]
    jac[..., 1, 0] = pts[..., 0]
    jac[..., 0, 1] = 1.0
    jac[..., 1, 2] = 1.0
    return jac.reshape(m, 2 * n, 3)
