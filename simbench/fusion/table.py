"""Table V — what fusion buys: scores of each law before and after fusion, on generated scenes.

For every dataset (one corruptor length scale ℓ each), law (`simbench.fusion.table_data.LawSpec`:
Σ_true with its exact AR(1) joint, Σ_true fused as independent frames, diag Σ_true, det with
a stated σ, or any source of per-element estimates such as a mapper's), number of frames F and
variant, the scores of `simbench.fusion.table_stats` with n and 95 % bootstrap intervals:

- F frames: each element of keyframe t fused with its own estimates of keyframes t − F + 1 … t
  (the same world element, `piece_links`), carried to frame t and entered as linear
  observations of its current points at their ground-truth arclength positions (the table
  measures the laws, not the alignment; `associate`'s agreement with the ground truth is
  reported beside it), all stacked in one generalised least squares: with the exact joint
  covariance of the corruptor for "exact" (`ar1_joint_covariance`), block-diagonal over frames
  for "independent", and that inflated by γ(F, ρ) for "ess". Every F is scored on the same
  keyframes (those with max(F) − 1 predecessors).
- variants: "none"; "cond", the element's `condition_points` points nearest the ego known
  exactly (the issue's stand-in for an accurate short-range view); "centerline" and "tracks",
  centerline elements without and with the vehicle tracks of the keyframe (the 2 s histories,
  the ego's included, each sample moved laterally by N(0, σ_lat²) drawn with the table's
  generator since the simulated vehicles drive exactly on their lane centres);
  "others" and "others_scene" (F = 1, laws with `scene`), the other elements without and with
  the tracks' information passed on through the shared rigid error (`fuse_scene_rigid`).
- far points: those at least `far_gap` indices from every one of the `condition_points` points
  nearest the ego, in every variant, so the far-point RMSE compares like with like.

`fusion_table` returns a plain JSON-able dict; the caller opens the datasets (fusion sits below
`simbench.data`) and passes (noise config, keyframes) pairs.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from simbench.errors import ConfigError
from simbench.fusion.carry import carry, interpolation_rows, sagitta_bound
from simbench.fusion.laws import Dense, covariance, take, to_dense
from simbench.fusion.product import PointInfo, condition_points, fuse
from simbench.fusion.scene import fuse_scene_rigid
from simbench.fusion.table_checks import Checks, smooth_at
from simbench.fusion.table_data import (
    Estimates,
    KeyframeLike,
    LawSpec,
    Scene,
    default_laws,
    estimate_row,
    geometry_of,
    rms_sigma,
    seen_rows,
    split_scenes,
)
from simbench.fusion.table_stats import STATS, element_stats, gain, summarise
from simbench.fusion.temporal import (
    ar1_joint_covariance,
    ess_factor,
    stacked_posterior,
)
from simbench.fusion.tracks import TrackConfig, track_information
from simbench.perception.config import NoiseConfig

CENTERLINE = 3


@dataclass(frozen=True)
class TableConfig:
    """frames: the F values; condition_points, far_gap: see the module docstring; tracks: the
    lateral law and gates; bootstrap: resamples; cluster_keyframes: consecutive keyframes per
    bootstrap cluster; rho: ρ of the "ess" laws (None: the dataset's corruptor ρ); det_sigma:
    the det law's σ in m (None: √ mean diag Σ_true of the dataset); max_keyframes: per dataset;
    interp_tol: earlier frames' points on segments of the current GT whose `sagitta_bound`
    exceeds this (m) are not used (the interpolation model would be off by more)."""

    frames: tuple[int, ...] = (1, 3, 10)
    condition_points: int = 3
    far_gap: int = 8
    tracks: TrackConfig = field(default_factory=TrackConfig)
    bootstrap: int = 1000
    cluster_keyframes: int = 10
    rho: float | None = None
    det_sigma: float | None = None
    max_keyframes: int | None = None
    interp_tol: float = 0.02

    def __post_init__(self) -> None:
        if not self.frames or min(self.frames) < 1:
            raise ConfigError(f"fusion.table.frames must be positive integers, got {self.frames}")
        if self.condition_points < 1 or self.far_gap < 1 or self.bootstrap < 10:
            raise ConfigError("fusion.table: condition_points, far_gap >= 1, bootstrap >= 10")


LawsArg = Sequence[LawSpec] | Callable[[float], Sequence[LawSpec]] | None


def fusion_table(
    datasets: Sequence[tuple[NoiseConfig, Iterable[KeyframeLike]]],
    rng: np.random.Generator,
    config: TableConfig = TableConfig(),
    laws: LawsArg = None,
) -> dict[str, object]:
    """Table V over `datasets`; `laws` the row groups (default `default_laws(det_sigma)`, or a
    callable of det_sigma). Returns {"config", "datasets", "rows", "gains"}."""
    out: dict[str, object] = {"config": _jsonable(asdict(config)), "datasets": [], "rows": []}
    gains: list[dict[str, object]] = []
    for noise, keyframes in datasets:
        kfs = list(keyframes)[: config.max_keyframes]
        det_sigma = config.det_sigma or rms_sigma(kfs)
        specs = list(laws(det_sigma) if callable(laws) else (laws or default_laws(det_sigma)))
        rho = noise.rho if config.rho is None else config.rho
        scenes = split_scenes(kfs)
        cells: dict[tuple[str, int, str], dict[tuple[int, int], np.ndarray]] = {}
        checks = Checks(config.interp_tol)
        for si, scene in enumerate(scenes):
            ev = _SceneEval(scene, noise, specs, config, rho, rng)
            for t in range(max(config.frames) - 1, len(scene.keyframes)):
                ev.keyframe(t, cells, (si, t // config.cluster_keyframes))
            checks.scene(scene, noise)
        clusters = sorted({c for cell in cells.values() for c in cell})
        draws = rng.integers(0, len(clusters), (config.bootstrap, len(clusters)))
        sums = {key: _cluster_sums(cell, clusters) for key, cell in cells.items()}
        ell = noise.along_line.length_scale
        temporal = {s.name: s.temporal for s in specs}
        for (law, f, variant), s in sorted(sums.items()):
            row = {"length_scale": ell, "law": law, "temporal": temporal[law], "frames": f}
            out["rows"].append({**row, "variant": variant, **summarise(s, draws)})  # type: ignore[union-attr]
        gains.extend(_gains(sums, draws, ell, config.frames))
        out["datasets"].append(  # type: ignore[union-attr]
            {
                "length_scale": ell,
                "rho": noise.rho,
                "rho_assumed_by_ess": rho,
                "det_sigma": round(det_sigma, 5),
                "scenes": len(scenes),
                "keyframes": len(kfs),
                "clusters": len(clusters),
                **checks.summary(),
            }
        )
    out["gains"] = gains
    return out


class _SceneEval:
    """The posteriors and scores of one scene's keyframes, estimates cached per keyframe."""

    def __init__(self, scene: Scene, noise, specs, config: TableConfig, rho: float, rng) -> None:
        self.scene, self.noise, self.specs, self.cfg, self.rho = scene, noise, specs, config, rho
        self.rng = rng
        self._est: dict[tuple[str, int], Estimates] = {}

    def est(self, spec: LawSpec, t: int) -> Estimates:
        key = (spec.name, t)
        if key not in self._est:
            self._est[key] = spec.source(self.scene.keyframes[t])
        return self._est[key]

    def keyframe(self, t: int, cells: dict, cluster: tuple[int, int]) -> None:
        kf = self.scene.keyframes[t]
        hist = np.asarray(kf.agents_history, np.float64)
        valid = np.asarray(kf.agents_history_valid, bool)
        psi = hist[..., 2]
        dev = self.rng.normal(0.0, self.cfg.tracks.sigma_lateral, psi.shape)
        pos = hist[..., :2] + dev[..., None] * np.stack([-np.sin(psi), np.cos(psi)], -1)
        for spec in self.specs:
            est = self.est(spec, t)
            if len(est.gt_index) == 0:
                continue
            gt = np.asarray(kf.gt_points, np.float64)[est.gt_index]
            e, n = gt.shape[:2]
            near = np.argsort(np.linalg.norm(gt, axis=-1), axis=1)[:, : self.cfg.condition_points]
            idx = np.arange(n)
            gap = np.abs(idx[None, None, :] - near[:, :, None]).min(1)
            known = gap == 0
            far = gap >= self.cfg.far_gap
            every = np.ones((e, n), bool)
            centre = np.asarray(kf.gt_classes)[est.gt_index] == CENTERLINE
            info = None
            if centre.any():
                lines = est.law.mean[centre].reshape(-1, n, 2)
                info, _ = track_information(lines, pos, psi, valid, self.cfg.tracks)

            def add(f: int, variant: str, stats: np.ndarray, name: str = spec.name) -> None:
                cell = cells.setdefault((name, f, variant), {})
                cell[cluster] = cell.get(cluster, 0.0) + stats.sum(0)

            posts = self.fused(spec, t, est)
            for f in self.cfg.frames:
                post = posts[f]
                add(f, "none", element_stats(post, gt, every, far))
                cond = to_dense(condition_points(post, known, gt))
                add(f, "cond", element_stats(cond, gt, ~known, far))
                if info is not None:
                    sub = to_dense(take(post, centre))
                    add(f, "centerline", element_stats(sub, gt[centre], every[centre], far[centre]))
                    fused = to_dense(fuse(sub, info=info))
                    add(f, "tracks", element_stats(fused, gt[centre], every[centre], far[centre]))
                if f == 1 and spec.scene and info is not None and (~centre).any():
                    self._scene_rows(kf, est, info, centre, gt, far, add)

    def _scene_rows(self, kf, est, info, centre, gt, far, add) -> None:
        rows = seen_rows(kf)
        jac = np.asarray(kf.obs_rigid_jacobian, np.float64)[rows]
        e, n = gt.shape[:2]
        side_p = np.zeros((e, n, 2, 2))
        side_v = np.zeros((e, n, 2))
        side_p[centre], side_v[centre] = info.precision, info.vector
        post, _ = fuse_scene_rigid(
            est.law, jac, np.asarray(kf.obs_rigid_cov), PointInfo(side_p, side_v)
        )
        other = ~centre
        every = np.ones((int(other.sum()), n), bool)
        base = to_dense(take(est.law, other))
        add(1, "others", element_stats(base, gt[other], every, far[other]))
        add(1, "others_scene", element_stats(take(post, other), gt[other], every, far[other]))

    def fused(self, spec: LawSpec, t: int, est: Estimates) -> dict[int, Dense]:
        """Posteriors (E) of keyframe t's estimates fused over each F of the config."""
        out = {f: to_dense(est.law) for f in self.cfg.frames if f == 1}
        many = [f for f in self.cfg.frames if f > 1]
        if not many:
            return out
        elements = [
            self._parts(spec, t, int(k), i, est, max(many)) for i, k in enumerate(est.gt_index)
        ]
        for f in many:
            systems = [self._system(spec, t, parts, f) for parts in elements]
            m = max(len(y) for _, y, _ in systems)
            e, d = len(systems), est.law.dim
            h, y, cov = np.zeros((e, m, d)), np.zeros((e, m)), np.zeros((e, m, m))
            cov[:, np.arange(m), np.arange(m)] = 1.0
            for i, (hi, yi, ci) in enumerate(systems):
                k = len(yi)
                h[i, :k], y[i, :k], cov[i, :k, :k] = hi, yi, ci
            out[f] = stacked_posterior(h, y, cov)
        return out

    def _parts(self, spec, t, piece, row, est, frames):
        """One element's estimates over the last `frames` keyframes, as rows of the stacked
        system: (parts, joint) with parts (keyframe, chain position, coordinates used,
        H rows, y, own covariance) and, for "exact", the joint noise covariance over the chain."""
        sc = self.scene
        chain = [(t, piece)]
        while len(chain) < frames and chain[-1][0] > 0:
            j, k = chain[-1]
            prev = int(sc.prev[j][k])
            if prev < 0:
                break
            chain.append((j - 1, prev))
        chain.reverse()
        pose_t = np.asarray(sc.keyframes[t].ego_pose, np.float64)
        s_t = sc.s[t][piece]
        n = len(s_t)
        parts = []
        for ci, (j, k) in enumerate(chain):
            law = take(est.law, [row]) if j == t else estimate_row(self.est(spec, j), k)
            if law is None:
                continue
            kf = sc.keyframes[j]
            s_j = sc.s[j][k]
            if j == t or np.abs(s_j - s_t).max() < 1e-6:
                pos, valid = np.arange(n, dtype=np.float64), np.ones(n, bool)
            elif bool(kf.gt_closed[k]):
                continue
            else:
                pos = np.interp(s_j, s_t, np.arange(n, dtype=np.float64))
                valid = (s_j >= s_t[0] - 1e-6) & (s_j <= s_t[-1] + 1e-6)
                valid &= smooth_at(pos, self._bound(t, piece), self.cfg.interp_tol)
            if not valid.any():
                continue
            carried = carry(law, np.asarray(kf.ego_pose, np.float64), pose_t)
            coord = np.repeat(valid, 2)
            h = interpolation_rows(pos[None], valid[None], n)[0][coord]
            own = covariance(carried)[0][np.ix_(coord, coord)]
            parts.append((j, ci, coord, h, carried.mean[0][coord], own))
        joint = None
        if spec.temporal == "exact":
            geoms = [geometry_of(sc, j, k) for j, k in chain[parts[0][1] :]]
            joint = (parts[0][1], ar1_joint_covariance(geoms, self.noise, pose_t))
        return parts, joint

    def _system(self, spec, t, element, frames):
        """(H, y, cov) of one element's estimates of the last `frames` keyframes, stacked."""
        parts, joint = element
        use = [p for p in parts if p[0] > t - frames]
        h = np.concatenate([p[3] for p in use])
        y = np.concatenate([p[4] for p in use])
        if joint is not None:
            first, cov = joint
            n2 = len(use[0][2])
            sel = np.concatenate([(ci - first) * n2 + np.flatnonzero(c) for _, ci, c, *_ in use])
            return h, y, cov[np.ix_(sel, sel)]
        gamma = ess_factor(len(use), self.rho) if spec.temporal == "ess" else 1.0
        out = np.zeros((len(y), len(y)))
        lo = 0
        for p in use:
            b = p[5]
            out[lo : lo + len(b), lo : lo + len(b)] = gamma * b
            lo += len(b)
        return h, y, out

    def _bound(self, t: int, piece: int) -> np.ndarray:
        return sagitta_bound(np.asarray(self.scene.keyframes[t].gt_points[piece], np.float64))


def _cluster_sums(cell: dict, clusters: list) -> np.ndarray:
    out = np.zeros((len(clusters), len(STATS)))
    pos = {c: i for i, c in enumerate(clusters)}
    for c, s in cell.items():
        out[pos[c]] = s
    return out


def _gains(sums, draws, ell, frames) -> list[dict[str, object]]:
    out = []
    for f in frames:
        for variant in ("none", "cond", "tracks"):
            a, b = sums.get(("sigma_true", f, variant)), sums.get(("diag", f, variant))
            if a is None or b is None:
                continue
            row = {"length_scale": ell, "frames": f, "variant": variant}
            row["sigma_true_vs_diag"] = gain(a, b, draws)
            base = sums.get(("sigma_true", 1, "none" if variant != "tracks" else "centerline"))
            if base is not None:
                row["sigma_true_vs_observation"] = gain(a, base, draws)
            out.append(row)
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x
