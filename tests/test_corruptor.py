"""The corruptor: exactness of the Gaussian part, its structure, temporal AR(1), effects, errors."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import stats

from simbench.config import from_dict
from simbench.errors import ConfigError, DataError
from simbench.io import atomic_savez, load_npz
from simbench.perception import Corruptor, NoiseConfig, Observation
from simbench.perception.demo import grid_road_map
from simbench.roads import BevRange, MapClass, MapPatch, PatchExtractor, RoadMap
from simbench.scenario import load_scenario

N = 20
BEV = BevRange()
ROAD = grid_road_map(num_junctions=2)
EXTRACTOR = PatchExtractor(ROAD, BEV, N)
POSES = [
    (0.0, -1.75, 0.0),
    (8.0, 3.0, 0.4),
    (30.0, 1.75, np.pi),
    (50.0, -1.75, 0.05),
    (97.0, 5.0, -0.8),
    (100.0, -20.0, 0.5 * np.pi),
    (-40.0, 1.75, 2.5),
    (140.0, -1.75, 0.0),
]
PATCHES = [EXTRACTOR.extract(np.array(p)) for p in POSES]

QUIET = {"effects": {"range_limit": 1000.0}}  # Gaussian components only


def config(**tables: dict) -> NoiseConfig:
    """A NoiseConfig from TOML-like tables; components not named are disabled."""
    base = {
        "white": {"enabled": False},
        "along_line": {"enabled": False},
        "rigid": {"enabled": False},
        "temporal": {"enabled": False},
        **QUIET,
    }
    for name, table in tables.items():
        base[name] = {"enabled": True, **table} if name != "effects" else table
    return from_dict(NoiseConfig, base, "noise")


def merged_patch(patches: list[MapPatch]) -> MapPatch:
    """All elements of several patches in one (without a road map, frames do not matter)."""
    return MapPatch(
        classes=np.concatenate([p.classes for p in patches]),
        points=np.concatenate([p.points for p in patches]),
        closed=np.concatenate([p.closed for p in patches]),
        source_index=np.arange(sum(len(p) for p in patches)),
        ego_pose=np.zeros(3),
        bev=BEV,
    )


def residuals(obs: Observation, patch: MapPatch) -> np.ndarray:
    """(M, 2N) obs − gt, flattened (x1, y1, …)."""
    return (obs.points - patch.points[obs.gt_index]).reshape(len(obs), -1)


def whiten(obs: Observation, patch: MapPatch) -> np.ndarray:
    """Per element L_true⁻¹ (obs − gt): (M, 2N)."""
    chol = np.linalg.cholesky(obs.cov)
    return np.linalg.solve(chol, residuals(obs, patch)[..., None])[..., 0]


def whiten_jointly(obs: Observation, patch: MapPatch) -> np.ndarray:
    """Whitened residuals of all elements of a frame under the full joint covariance
    Σ = B + J S Jᵀ (B: per-element blocks without the rigid part; J: all Jacobians stacked):
    z = (I + U Uᵀ)^(-1/2) L_B⁻¹ r with U = L_B⁻¹ J √S, so z ~ N(0, I_(M·2N)) exactly.
    Only per-element (2N × 2N) factorisations are needed."""
    jac = obs.rigid_jacobian
    root = np.sqrt(obs.rigid_cov)  # S is diagonal
    blocks = obs.cov - jac @ obs.rigid_cov @ np.swapaxes(jac, 1, 2)
    chol = np.linalg.cholesky(blocks)
    y = np.linalg.solve(chol, residuals(obs, patch)[..., None])[..., 0].ravel()
    u = np.linalg.solve(chol, jac @ root).reshape(-1, 3)
    lam, q = np.linalg.eigh(u.T @ u)
    shrink = ((1.0 + lam) ** -0.5 - 1.0) / lam
    return y + u @ (q @ (shrink * (q.T @ (u.T @ y))))


def assert_standard_normal(w: np.ndarray, mean_tol: float, cov_tol: float) -> None:
    """Rows of `w` (n, D) ~ N(0, I): mean, covariance and the χ²(D) law of squared norms."""
    dim = w.shape[1]
    assert np.abs(w.mean(0)).max() < mean_tol
    cov = np.cov(w, rowvar=False)
    assert np.abs(cov - np.eye(dim)).max() < cov_tol
    assert stats.kstest((w * w).sum(1), stats.chi2(dim).cdf).pvalue > 0.01


@pytest.mark.parametrize(
    ("tables", "count"),
    [
        (
            {
                "white": {"sigma": 0.03},
                "along_line": {"kernel": "rbf", "length_scale": 5.0, "sigma_normal1": 0.01},
            },
            40_000,
        ),
        (  # near-rigid limit: K is numerically rank deficient without the nugget
            {
                "white": {"sigma": 0.02},
                "along_line": {"kernel": "matern52", "length_scale": 40.0, "sigma_tangent1": 0.01},
            },
            12_000,
        ),
        ({"white": {"sigma": 0.02}, "along_line": {"length_scale": 0.0}}, 12_000),
    ],
    ids=["rbf", "matern52-long", "iid"],
)
def test_whitened_residuals_are_standard_normal(tables: dict, count: int) -> None:
    """≥ 10⁴ independent elements: mean within 4 standard errors (0.02 at 4·10⁴), covariance
    within 0.05 of I, squared norms χ²(2N)."""
    patch = merged_patch(PATCHES)  # ~350 independent elements per frame
    corruptor = Corruptor(config(**tables), N, BEV)
    rng = np.random.default_rng(1)
    corruptor.reset(rng)
    w = []
    while sum(len(x) for x in w) < count:
        obs = corruptor.corrupt(patch, rng)
        assert len(obs) == len(patch) and not obs.false_positive.any()
        w.append(whiten(obs, patch))
    w = np.concatenate(w)
    assert_standard_normal(w, mean_tol=max(0.02, 4 / np.sqrt(len(w))), cov_tol=0.05)


def test_rigid_cross_element_covariance_is_exact() -> None:
    """With a shared pose error, the whole frame is jointly N(0, blocks + J S Jᵀ)."""
    cfg = config(
        white={"sigma": 0.03},
        along_line={"length_scale": 8.0},
        rigid={"sigma_yaw": 0.01, "sigma_x": 0.3, "sigma_y": 0.2},
    )
    corruptor = Corruptor(cfg, N, BEV)
    rng = np.random.default_rng(2)
    corruptor.reset(rng, ROAD)
    pooled, pit = [], []
    for t in range(160):
        patch = PATCHES[t % len(PATCHES)]
        obs = corruptor.corrupt(patch, rng)
        z = whiten_jointly(obs, patch)
        pooled.append(z)
        pit.append(stats.chi2(len(z)).cdf(z @ z))
    z = np.concatenate(pooled)
    assert abs(z.mean()) < 4 / np.sqrt(len(z))
    assert abs(z.var() - 1.0) < 4 * np.sqrt(2 / len(z))
    assert stats.kstest(pit, "uniform").pvalue > 0.01
    k, l = 0, len(obs) - 1
    jk, jl = obs.rigid_jacobian[k], obs.rigid_jacobian[l]
    np.testing.assert_allclose(obs.cross_cov(k, l), jk @ obs.rigid_cov @ jl.T)
    np.testing.assert_allclose(obs.cross_cov(k, k), obs.cov[k])


def test_iid_limit_has_no_cross_point_covariance() -> None:
    patch = PATCHES[0]
    rng = np.random.default_rng(3)

    def blocks(length_scale: float) -> tuple[np.ndarray, np.ndarray]:
        cfg = config(white={"sigma": 0.02}, along_line={"length_scale": length_scale})
        obs = Corruptor(cfg, N, BEV).corrupt(patch, rng)
        b = obs.cov.reshape(len(obs), N, 2, N, 2)
        return np.abs(b).max(axis=(2, 4)), obs.closed  # (M, N, N) block magnitudes

    mag, closed = blocks(0.0)
    off = ~np.eye(N, dtype=bool)
    assert np.all(mag[~closed][:, off] == 0.0)
    # On rings the closing point is point 0 itself, so only that pair stays correlated.
    ring_off = off.copy()
    ring_off[0, -1] = ring_off[-1, 0] = False
    assert closed.any() and np.all(mag[closed][:, ring_off] == 0.0)
    assert np.all(mag[closed][:, 0, -1] > 0.0)
    mag, _ = blocks(5.0)
    neighbours = mag[:, np.arange(N - 1), np.arange(1, N)]
    assert np.all(neighbours > 0.5 * mag[:, np.arange(N - 1), np.arange(N - 1)])


def test_rigid_only_is_rank_three_and_shared() -> None:
    cfg = config(rigid={"sigma_yaw": 0.01, "sigma_x": 0.2, "sigma_y": 0.1})
    obs = Corruptor(cfg, N, BEV).corrupt(PATCHES[1], np.random.default_rng(4))
    assert max(np.linalg.matrix_rank(c, tol=1e-12) for c in obs.cov) <= 3
    jac = obs.rigid_jacobian
    np.testing.assert_allclose(obs.cov, jac @ obs.rigid_cov @ np.swapaxes(jac, 1, 2))
    # One (yaw, x, y) explains the noise of every element of the frame at once.
    noise = residuals(obs, PATCHES[1]).ravel()
    r, *_ = np.linalg.lstsq(jac.reshape(-1, 3), noise, rcond=None)
    np.testing.assert_allclose(jac.reshape(-1, 3) @ r, noise, atol=1e-12)
    root = np.sqrt(obs.rigid_cov)  # S is diagonal: J S Jᵀ = (J √S)(J √S)ᵀ has rank 3
    assert np.linalg.matrix_rank(jac.reshape(-1, 3) @ root) == 3


def test_closed_elements_stay_closed_without_white_noise() -> None:
    cfg = config(along_line={"length_scale": 4.0}, rigid={})
    rng = np.random.default_rng(5)
    corruptor = Corruptor(cfg, N, BEV)
    corruptor.reset(rng, ROAD)
    obs = corruptor.corrupt(PATCHES[0], rng)
    rings = obs.points[obs.closed]
    assert len(rings) >= 4
    gap = np.linalg.norm(rings[:, 0] - rings[:, -1], axis=-1)
    spread = np.linalg.norm(residuals(obs, PATCHES[0]), axis=-1)[obs.closed] / np.sqrt(N)
    assert np.all(gap < 0.02 * spread)  # only the nugget separates them


def _run_scene(
    corruptor: Corruptor,
    patches: list[MapPatch],
    rng: np.random.Generator,
    road: RoadMap | None = ROAD,
) -> list:
    """Reset (with the road map by default), then corrupt `patches` as consecutive frames."""
    corruptor.reset(rng, road)
    return [(patch, corruptor.corrupt(patch, rng)) for patch in patches]


def _piece_keys(patch: MapPatch) -> list[tuple[int, int]]:
    """(source index, rank among the pieces of that source) per patch element."""
    count: dict[int, int] = {}
    keys = []
    for s in patch.source_index.tolist():
        keys.append((s, count.get(s, 0)))
        count[s] = count.get(s, 0) + 1
    return keys


def _lag1_pairs(frames: list) -> tuple[np.ndarray, np.ndarray]:
    """Standardised noise of the same element (same source piece) in consecutive frames."""
    prev, cur = [], []
    for (p0, o0), (p1, o1) in itertools.pairwise(frames):
        keys0, keys1 = _piece_keys(p0), _piece_keys(p1)
        index0 = {keys0[g]: k for k, g in enumerate(o0.gt_index)}
        r0, r1 = residuals(o0, p0), residuals(o1, p1)
        for k, g in enumerate(o1.gt_index):
            k0 = index0.get(keys1[g])
            if k0 is not None:
                prev.append(r0[k0] / np.sqrt(np.diag(o0.cov[k0])))
                cur.append(r1[k] / np.sqrt(np.diag(o1.cov[k])))
    return np.concatenate(prev), np.concatenate(cur)


def _patches_along(x0: float, speed: float, frames: int, yaw_rate: float = 0.0) -> list:
    return [
        EXTRACTOR.extract(np.array([x0 + speed * t, -1.75, yaw_rate * t])) for t in range(frames)
    ]


@pytest.mark.parametrize("speed", [0.0, 0.5], ids=["static", "moving"])
def test_temporal_lag1_correlation_is_rho(speed: float) -> None:
    rho = 0.8
    cfg = config(
        along_line={"length_scale": 10.0},
        rigid={"sigma_yaw": 0.003},
        temporal={"rho": rho},
    )
    corruptor = Corruptor(cfg, N, BEV)
    rng = np.random.default_rng(6)
    patches = _patches_along(-10.0, speed, 8)
    pairs = [_lag1_pairs(_run_scene(corruptor, patches, rng)) for _ in range(12)]
    prev = np.concatenate([a for a, _ in pairs])
    cur = np.concatenate([b for _, b in pairs])
    assert abs(np.corrcoef(prev, cur)[0, 1] - rho) < 0.05
    # Temporal off: consecutive frames are independent.
    off = Corruptor(config(along_line={"length_scale": 10.0}), N, BEV)
    a, b = _lag1_pairs(_run_scene(off, patches, rng))
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.1


@pytest.mark.parametrize("motion", ["moving", "static"])
def test_temporal_marginals_stay_exact(motion: str) -> None:
    """After several AR(1) steps Σ_true is still exact: a moving, turning ego (conditional
    draws over world arclength) and a static one (stored field reused)."""
    cfg = config(
        white={"sigma": 0.03},
        along_line={"kernel": "matern32", "length_scale": 6.0, "sigma_normal1": 0.01},
        temporal={"rho": 0.7},
    )
    corruptor = Corruptor(cfg, N, BEV)
    rng = np.random.default_rng(7)
    if motion == "moving":
        patches, road = _patches_along(20.0, 1.5, 4, yaw_rate=0.02), ROAD
    else:
        patches, road = [merged_patch(PATCHES)] * 4, None
    w = []
    while sum(len(x) for x in w) < 6_000:
        patch, obs = _run_scene(corruptor, patches, rng, road)[-1]
        w.append(whiten(obs, patch))
    w = np.concatenate(w)
    assert_standard_normal(w, mean_tol=4 / np.sqrt(len(w)), cov_tol=8 / np.sqrt(len(w)))


def test_temporal_without_road_map_runs_on_sliding_pieces() -> None:
    """Without a road map arclength is per piece and clipped rings change period; the field
    slides with the pieces and rings restart, but every frame stays a valid Gaussian."""
    cfg = config(along_line={"length_scale": 5.0}, temporal={"rho": 0.9}, white={"sigma": 0.01})
    corruptor = Corruptor(cfg, N, BEV)
    rng = np.random.default_rng(17)
    frames = _run_scene(corruptor, _patches_along(-12.0, 2.0, 12, yaw_rate=0.03), rng, None)
    for patch, obs in frames:
        assert np.linalg.eigvalsh(obs.cov).min() > 0.0
        assert np.isfinite(whiten(obs, patch)).all()
    a, b = _lag1_pairs(frames)
    assert np.corrcoef(a, b)[0, 1] > 0.5


def test_same_seed_same_observation() -> None:
    cfg = from_dict(NoiseConfig, load_scenario("harsh").noise, "noise")
    agents = np.array([[10.0, 3.0, 0.2, 4.5, 1.9]])

    def run() -> list[Observation]:
        c = Corruptor(cfg, N, BEV)
        rng = np.random.default_rng(8)
        c.reset(rng, ROAD)
        return [c.corrupt(p, rng, agents) for p in PATCHES[:3]]

    for a, b in zip(run(), run()):
        for key, value in a.to_arrays().items():
            np.testing.assert_array_equal(value, b.to_arrays()[key])


def test_observation_round_trips_through_npz(tmp_path) -> None:
    cfg = from_dict(NoiseConfig, load_scenario("harsh").noise, "noise")
    c = Corruptor(cfg, N, BEV)
    rng = np.random.default_rng(9)
    obs = c.corrupt(PATCHES[0], rng, np.array([[10.0, 3.0, 0.2, 4.5, 1.9]]))
    atomic_savez(tmp_path / "obs.npz", obs.to_arrays())
    back = Observation.from_arrays(load_npz(tmp_path / "obs.npz"))
    for key, value in obs.to_arrays().items():
        np.testing.assert_array_equal(value, back.to_arrays()[key])
        assert value.dtype == back.to_arrays()[key].dtype
    with pytest.raises(DataError, match="obs/cov"):
        Observation.from_arrays({k: v for k, v in obs.to_arrays().items() if k != "obs/cov"})


# --- non-Gaussian effects -------------------------------------------------------------------
def test_range_limit_hides_far_points_and_drops_empty_elements() -> None:
    cfg = config(white={"sigma": 0.05}, effects={"range_limit": 12.0})
    patch = PATCHES[0]
    obs = Corruptor(cfg, N, BEV).corrupt(patch, np.random.default_rng(10))
    gt = patch.points[obs.gt_index]
    dist = np.linalg.norm(gt, axis=-1)
    np.testing.assert_array_equal(obs.visible, dist <= 12.0)
    reachable = (np.linalg.norm(patch.points, axis=-1) <= 12.0).any(1)
    assert sorted(obs.gt_index.tolist()) == np.flatnonzero(reachable).tolist()
    assert len(obs) < len(patch)


def _single_line_patch() -> MapPatch:
    y = np.linspace(-10.0, 10.0, N)
    pts = np.stack([np.full(N, 20.0), y], -1)[None]
    return MapPatch(
        np.array([int(MapClass.DIVIDER)]), pts, np.zeros(1, bool), np.zeros(1, np.int64),
        np.zeros(3), BEV,
    )  # fmt: skip


def test_occlusion_hides_points_behind_agents() -> None:
    patch = _single_line_patch()
    box = np.array([[10.0, 0.0, 0.0, 2.0, 4.0]])  # x in [9, 11], y in [-2, 2]
    ego_box = np.array([[0.5, 0.0, 0.0, 4.5, 2.0]])  # contains the origin: ignored
    cfg = config(white={"sigma": 0.01}, effects={"occlusion": True})
    obs = Corruptor(cfg, N, BEV).corrupt(patch, np.random.default_rng(11), np.r_[box, ego_box])
    y = patch.points[0, :, 1]
    # The sight line to (20, y) crosses the box iff |y| * 9 / 20 <= 2.
    np.testing.assert_array_equal(obs.visible[0], np.abs(y) * 9.0 / 20.0 > 2.0)
    np.testing.assert_array_equal(obs.occluders, box)
    off = config(white={"sigma": 0.01})
    assert Corruptor(off, N, BEV).corrupt(patch, np.random.default_rng(0), box).visible.all()


def test_miss_probability_grows_with_range() -> None:
    cfg = config(white={"sigma": 0.02}, effects={"miss_prob0": 0.05, "miss_prob1": 0.02})
    corruptor = Corruptor(cfg, N, BEV)
    rng = np.random.default_rng(12)
    patch = merged_patch(PATCHES)
    seen = np.zeros(len(patch))
    frames = 100
    for _ in range(frames):
        seen[corruptor.corrupt(patch, rng).gt_index] += 1
    p_miss = np.clip(0.05 + 0.02 * np.linalg.norm(patch.points, axis=-1).min(1), 0, 1)
    inner = (p_miss > 0.0) & (p_miss < 1.0)
    p = p_miss[inner]
    z = (frames - seen[inner] - frames * p) / np.sqrt(frames * p * (1 - p))
    assert abs(np.mean(z * z) - 1.0) < 0.3 and np.abs(z).max() < 5.0
    all_missed = config(white={"sigma": 0.02}, effects={"miss_prob0": 1.0})
    assert len(Corruptor(all_missed, N, BEV).corrupt(patch, rng)) == 0


def test_truncation_keeps_one_contiguous_run() -> None:
    cfg = config(
        white={"sigma": 0.02}, effects={"truncation_prob": 1.0, "truncation_min_fraction": 0.5}
    )
    obs = Corruptor(cfg, N, BEV).corrupt(PATCHES[0], np.random.default_rng(13))
    assert len(obs) == len(PATCHES[0])
    for vis in obs.visible:
        idx = np.flatnonzero(vis)
        assert len(idx) >= N // 2 and np.all(np.diff(idx) == 1)
    assert (~obs.visible).any(1).mean() > 0.8


def test_false_positives_are_smooth_curves_with_covariance() -> None:
    cfg = config(
        white={"sigma": 0.02},
        along_line={"length_scale": 5.0},
        effects={"false_positive_rate": 3.0},
    )
    corruptor = Corruptor(cfg, N, BEV)
    rng = np.random.default_rng(14)
    counts = []
    for _ in range(300):
        obs = corruptor.corrupt(PATCHES[0], rng)
        fp = obs.false_positive
        assert np.all(obs.gt_index[fp] == -1) and not fp[: len(PATCHES[0])].any()
        counts.append(fp.sum())
    assert abs(np.mean(counts) - 3.0) < 0.3
    pts = obs.points[obs.false_positive]
    steps = np.linalg.norm(np.diff(pts, axis=1), axis=-1)
    assert np.all(steps < 25.0 / (N - 1) + 0.5)  # no jumps: a curve, not scattered points
    np.linalg.cholesky(obs.cov[obs.false_positive])  # a valid covariance
    assert set(obs.classes[obs.false_positive].tolist()) <= set(range(4))


def test_class_confusion_follows_the_matrix() -> None:
    matrix = [
        [0.7, 0.1, 0.1, 0.1],
        [0.0, 1.0, 0.0, 0.0],
        [0.2, 0.0, 0.8, 0.0],
        [0.0, 0.0, 0.5, 0.5],
    ]
    cfg = config(white={"sigma": 0.02}, effects={"class_confusion": matrix})
    corruptor = Corruptor(cfg, N, BEV)
    rng = np.random.default_rng(15)
    patch = merged_patch(PATCHES)
    counts = np.zeros((4, 4))
    for _ in range(20):
        obs = corruptor.corrupt(patch, rng)
        np.add.at(counts, (patch.classes[obs.gt_index], obs.classes), 1)
    freq = counts / counts.sum(1, keepdims=True)
    assert np.abs(freq - np.array(matrix)).max() < 0.05
    scalar = Corruptor(config(white={"sigma": 0.02}, effects={"class_confusion": 0.3}), N, BEV)
    changed = [
        (o.classes != patch.classes[o.gt_index]).mean()
        for o in (scalar.corrupt(patch, rng) for _ in range(5))
    ]
    assert abs(np.mean(changed) - 0.3) < 0.03


# --- presets and errors ---------------------------------------------------------------------
@pytest.mark.parametrize("name", ["iid", "correlated", "calibration", "harsh"])
def test_presets_load_and_run(name: str) -> None:
    scenario = load_scenario(name)
    cfg = from_dict(NoiseConfig, scenario.noise, "noise")
    c = Corruptor(cfg, scenario.patch.num_points, scenario.patch.bev)
    rng = np.random.default_rng(16)
    c.reset(rng, ROAD)
    obs = c.corrupt(PATCHES[0], rng, np.array([[10.0, 3.0, 0.2, 4.5, 1.9]]))
    assert len(obs) > 0 and np.isfinite(obs.cov).all()
    assert (name == "iid") == (cfg.along_line.length_scale == 0.0)
    assert (name == "harsh") == cfg.effects.occlusion


@pytest.mark.parametrize(
    ("tables", "message"),
    [
        ({"white": {"sigma": -0.1}}, r"noise\.white\.sigma = -0\.1 is out of range"),
        ({"along_line": {"length_scale": -1.0}}, r"noise\.along_line\.length_scale"),
        ({"along_line": {"sigma_normal1": -0.01}}, r"noise\.along_line\.sigma_normal1"),
        ({"along_line": {"kernel": "cubic"}}, r"noise\.along_line\.kernel = 'cubic' is not one"),
        ({"rigid": {"sigma_yaw": -0.01}}, r"noise\.rigid\.sigma_yaw"),
        ({"temporal": {"rho": 1.0}}, r"noise\.temporal\.rho = 1\.0 is out of range; allowed \[0"),
        ({"effects": {"miss_prob0": 1.5}}, r"noise\.effects\.miss_prob0"),
        ({"effects": {"truncation_prob": -0.1}}, r"noise\.effects\.truncation_prob"),
        ({"effects": {"range_limit": 0.0}}, r"noise\.effects\.range_limit"),
        ({"effects": {"false_positive_rate": -1.0}}, r"noise\.effects\.false_positive_rate"),
        ({"effects": {"class_confusion": 1.2}}, r"noise\.effects\.class_confusion = 1\.2"),
        ({"effects": {"class_confusion": [[1.0, 0, 0, 0]]}}, r"4 x 4 matrix"),
        ({"effects": {"class_confusion": [[0.5, 0, 0, 0]] * 4}}, r"class_confusion\[0\] must sum"),
        ({"white": {"sigmaa": 0.1}}, r"unknown key 'sigmaa' in \[noise\.white\]"),
        ({"white": {"sigma": "big"}}, r"noise\.white\.sigma must be a number"),
    ],
)
def test_bad_config_names_the_key(tables: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        from_dict(NoiseConfig, tables, "noise")


def test_bad_inputs_raise_clear_errors() -> None:
    cfg = NoiseConfig()
    with pytest.raises(ConfigError, match="num_points must be an integer >= 2"):
        Corruptor(cfg, 1, BEV)
    with pytest.raises(ConfigError, match="must be a NoiseConfig"):
        Corruptor({"white": {}}, N, BEV)  # type: ignore[arg-type]
    c = Corruptor(cfg, N, BEV)
    rng = np.random.default_rng(0)
    with pytest.raises(ConfigError, match=r"agents must be \(A, 5\)"):
        c.corrupt(PATCHES[0], rng, np.zeros((2, 4)))
    with pytest.raises(DataError, match="10 points per element, the corruptor 20"):
        c.corrupt(PatchExtractor(ROAD, BEV, 10).extract(np.zeros(3)), rng)
    c.reset(rng, grid_road_map(num_junctions=1))
    with pytest.raises(DataError, match="reset with the patch's road map"):
        c.corrupt(PATCHES[7], rng)
