"""Fusion over frames and point conditioning under the true laws: the corruptor's own samples."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import shapely
from scipy import stats
from shapely.geometry import LineString, box

from simbench.config import from_dict
from simbench.fusion import (
    ar1_joint_covariance,
    condition_points,
    ess_factor,
    full_law,
    iid_law,
    mahalanobis_sq,
    stacked_posterior,
)
from simbench.fusion.carry import interpolation_rows, rigid_map
from simbench.fusion.temporal import FrameGeometry
from simbench.geometry import ego_to_world
from simbench.perception import Corruptor, NoiseConfig
from simbench.roads import BevRange, MapClass, PatchExtractor, RoadMap
from simbench.roads.types import LaneGraph, MapElement

N = 10  # 4 frames x 2N = 80 rows: below the sizes where a loaded machine's threaded BLAS crawls
BEV = BevRange()
XS = np.linspace(-100.0, 400.0, 400)
LINES = [np.stack([XS, np.full_like(XS, y)], 1) for y in (-3.5, 3.5)]
LINES.append(np.stack([XS, 1.75 + 2e-4 * (XS - 100.0) ** 2], 1))  # a gentle bend
ROAD = RoadMap(
    tuple(MapElement(MapClass.DIVIDER, p) for p in LINES), LaneGraph(), box(-100, -50, 400, 50)
)
POSES = [np.array([6.0 * t, 0.3 * t, 0.015 * t]) for t in range(4)]
PATCHES = [PatchExtractor(ROAD, BEV, N).extract(p) for p in POSES]


def correlated(**changes: dict) -> NoiseConfig:
    base = {
        "white": {"enabled": True, "sigma": 0.03},
        "along_line": {"enabled": True, "length_scale": 10.0, "sigma_normal1": 0.008},
        "rigid": {"enabled": True, "sigma_yaw": 0.003, "sigma_x": 0.05, "sigma_y": 0.05},
        "temporal": {"enabled": True, "rho": 0.8},
        "effects": {"range_limit": 1000.0},
    }
    for key, table in changes.items():
        base[key] = {**base.get(key, {}), **table}
    return from_dict(NoiseConfig, base, "noise")


def run_frames(noise: NoiseConfig, reps: int, seed: int) -> list[list]:
    """`reps` scenes of the four frames: per scene and frame (patch, observation)."""
    rng = np.random.default_rng(seed)
    cor = Corruptor(noise, N, BEV)
    out = []
    for _ in range(reps):
        cor.reset(rng, ROAD)
        out.append([(patch, cor.corrupt(patch, rng)) for patch in PATCHES])
    return out


def element_frames(scene: list, src: int) -> tuple[list[FrameGeometry], list[np.ndarray], list]:
    """Geometry (world arclength from the road), observed points and GT of element `src`."""
    geoms, obs_pts, gts = [], [], []
    for t, (patch, obs) in enumerate(scene):
        k = int(np.flatnonzero(patch.source_index == src)[0])
        row = int(np.flatnonzero(obs.gt_index == k)[0])
        gt = patch.points[k]
        world = ego_to_world(gt, POSES[t])
        s = shapely.line_locate_point(LineString(LINES[src]), shapely.points(world))
        geoms.append(FrameGeometry(t, POSES[t], gt, s, obs.rigid_jacobian[row]))
        obs_pts.append(obs.points[row])
        gts.append(gt)
    return geoms, obs_pts, gts


def test_joint_covariance_whitens_the_corruptors_noise_over_frames() -> None:
    noise = correlated()
    scenes = run_frames(noise, 120, seed=0)
    last = POSES[-1]
    m2, m2_indep = [], []
    for rep, scene in enumerate(scenes):
        for src in range(len(LINES)):
            geoms, pts, gts = element_frames(scene, src)
            vec = np.concatenate(
                [
                    ((p - g) @ rigid_map(POSES[t], last)[0]).ravel()
                    for t, (p, g) in enumerate(zip(pts, gts))
                ]
            )
            joint = ar1_joint_covariance(geoms, noise, last)
            if rep == 0:  # its diagonal blocks are the stored Σ_true (rotated)
                patch, obs = scene[0]
                k = int(np.flatnonzero(patch.source_index == src)[0])
                t0 = np.kron(np.eye(N), rigid_map(POSES[0], last)[0].T)
                stored = t0 @ obs.cov[int(np.flatnonzero(obs.gt_index == k)[0])] @ t0.T
                np.testing.assert_allclose(joint[: 2 * N, : 2 * N], stored, atol=1e-12)
            z = np.linalg.solve(np.linalg.cholesky(joint), vec)
            m2.append(z @ z)
            blocks = np.zeros_like(joint)
            for a in range(4):
                sl = slice(2 * N * a, 2 * N * (a + 1))
                blocks[sl, sl] = joint[sl, sl]
            m2_indep.append(vec @ np.linalg.solve(blocks, vec))
    dof = 4 * 2 * N
    m2 = np.array(m2)
    assert stats.kstest(m2, stats.chi2(dof).cdf).pvalue > 1e-3
    assert abs(m2.mean() / dof - 1.0) < 0.03
    # frames taken as independent: the same mean (the diagonal blocks are right) but the
    # variance of χ² with far fewer degrees of freedom
    assert np.var(m2) == pytest.approx(2 * dof, rel=0.3)
    assert np.var(np.array(m2_indep)) > 1.4 * 2 * dof


def test_exact_temporal_fusion_is_calibrated_and_independent_fusion_overconfident() -> None:
    noise = correlated()
    scenes = run_frames(noise, 80, seed=1)
    last = POSES[-1]
    exact, indep, rmse = [], [], {"exact": [], "indep": [], "one": []}
    for scene in scenes:
        for src in range(len(LINES)):
            geoms, pts, gts = element_frames(scene, src)
            s_t = geoms[-1].s
            rows, ys, sel = [], [], []
            for t, (g, p) in enumerate(zip(geoms, pts)):
                pos = np.interp(g.s, s_t, np.arange(N, dtype=float))
                valid = (g.s >= s_t[0]) & (g.s <= s_t[-1])
                coord = np.repeat(valid, 2)
                m, shift = rigid_map(POSES[t], last)
                rows.append(interpolation_rows(pos[None], valid[None], N)[0][coord])
                ys.append((p @ m + shift).ravel()[coord])
                sel.append(2 * N * t + np.flatnonzero(coord))
            h, y, sel = np.concatenate(rows), np.concatenate(ys), np.concatenate(sel)
            joint = ar1_joint_covariance(geoms, noise, last)[np.ix_(sel, sel)]
            block = np.zeros_like(joint)
            bounds = np.cumsum([0] + [len(r) for r in rows])
            for a, b in itertools.pairwise(bounds):
                block[a:b, a:b] = joint[a:b, a:b]
            gt = gts[-1].ravel()[None]
            for name, cov, out in (("exact", joint, exact), ("indep", block, indep)):
                post = stacked_posterior(h[None], y[None], cov[None])
                out.append(mahalanobis_sq(post, gt)[0])
                rmse[name].append(((post.mean - gt) ** 2).mean())
            rmse["one"].append(((pts[-1].ravel() - gt) ** 2).mean())
    dof = 2 * N
    exact, indep = np.array(exact), np.array(indep)
    assert stats.kstest(exact, stats.chi2(dof).cdf).pvalue > 1e-3
    assert indep.mean() / dof > 1.2  # overconfident
    one, ex, ind = (np.sqrt(np.mean(rmse[k])) for k in ("one", "exact", "indep"))
    assert ex < ind < one  # fusing helps, the exact joint more


def test_ess_inflation_is_exact_for_stationary_ar1_noise() -> None:
    rng = np.random.default_rng(2)
    f, rho, d = 5, 0.8, 6
    a = rng.normal(size=(d, d))
    sigma = a @ a.T + 0.1 * np.eye(d)
    lag = np.abs(np.arange(f)[:, None] - np.arange(f)[None])
    joint = np.kron(rho**lag, sigma)
    x = rng.normal(size=d)
    draws = rng.multivariate_normal(np.tile(x, f), joint, size=2000)
    h = np.tile(np.eye(d), (f, 1))
    gamma = ess_factor(f, rho)
    assert gamma == pytest.approx(1 + 2 * sum((1 - k / f) * rho**k for k in range(1, f)))
    out = {}
    for name, cov in (
        ("indep", np.kron(np.eye(f), sigma)),
        ("ess", np.kron(np.eye(f), gamma * sigma)),
        ("exact", joint),
    ):
        post = stacked_posterior(
            np.broadcast_to(h, (len(draws), *h.shape)),
            draws,
            np.broadcast_to(cov, (len(draws), *cov.shape)),
        )
        out[name] = mahalanobis_sq(post, np.broadcast_to(x, (len(draws), d))) / d
    assert out["indep"].mean() == pytest.approx(gamma, rel=0.05)
    assert out["ess"].mean() == pytest.approx(1.0, rel=0.05)
    assert out["exact"].mean() == pytest.approx(1.0, rel=0.05)


_TURN = np.array([[np.cos(0.4), np.sin(0.4)], [-np.sin(0.4), np.cos(0.4)]])
SHORT = [  # 24 m pieces wholly inside the patch, at an angle: 1.3 m between points
    MapElement(MapClass.DIVIDER, np.stack([np.linspace(-12, 12, 30), np.full(30, y)], 1) @ _TURN)
    for y in (-5.0, 0.0, 5.0)
]


@pytest.mark.parametrize("ell", [0.0, 10.0, 30.0])
def test_conditioning_on_near_points_pays_only_with_correlated_noise(ell: float) -> None:
    """Far points conditioned with Σ_true beat those with diag Σ_true at ℓ >= 10 m and tie at
    ℓ = 0 (white plus along-line noise, the real corruptor, one frame); the Σ_true posterior is
    calibrated."""
    noise = correlated(
        along_line={"length_scale": ell}, rigid={"enabled": False}, temporal={"enabled": False}
    )
    rng = np.random.default_rng(3)
    n = 20
    road = RoadMap(tuple(SHORT), LaneGraph(), box(-50, -50, 50, 50))
    cor = Corruptor(noise, n, BEV)
    patch = PatchExtractor(road, BEV, n).extract(np.array([0.0, 0.0, 0.0]))
    cor.reset(rng, road)
    gt = patch.points
    near = np.argsort(np.linalg.norm(gt, axis=-1), 1)[:, :3]
    gap = np.abs(np.arange(n)[None, None] - near[:, :, None]).min(1)
    known, far = gap == 0, gap >= 8
    err = {"sigma_true": [], "diag": []}
    m2 = []
    for _ in range(300):
        obs = cor.corrupt(patch, rng)
        rows = obs.gt_index
        g = gt[rows]
        laws = {
            "sigma_true": full_law(obs.points, obs.cov),
            "diag": iid_law(obs.points, np.diagonal(obs.cov, axis1=1, axis2=2)),
        }
        for name, law in laws.items():
            post = condition_points(law, known[rows], g)
            e2 = ((post.mean.reshape(-1, n, 2) - g) ** 2).sum(-1)
            err[name].append(e2[far[rows]])
        m2.append(
            mahalanobis_sq(condition_points(laws["sigma_true"], known[rows], g), g, ~known[rows])
        )
    rmse = {k: np.sqrt(np.concatenate(v).mean()) for k, v in err.items()}
    if ell == 0.0:
        assert rmse["sigma_true"] == pytest.approx(rmse["diag"], rel=1e-9)
    else:
        assert rmse["sigma_true"] < 0.9 * rmse["diag"]  # 18 % at ℓ = 10 m, 55 % at 30 m
    dof = 2 * (n - 3)
    assert stats.kstest(np.concatenate(m2), stats.chi2(dof).cdf).pvalue > 1e-3
