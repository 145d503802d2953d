"""Table V on keyframes made here by the real corruptor (no SUMO): structure and known answers."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from shapely.geometry import Polygon, box

from simbench.config import from_dict
from simbench.errors import ConfigError
from simbench.fusion.table import TableConfig, fusion_table
from simbench.fusion.table_data import LawSpec, observation_source, split_scenes
from simbench.perception import Corruptor, NoiseConfig
from simbench.roads import BevRange, MapClass, PatchExtractor, RoadMap
from simbench.roads.types import LaneGraph, MapElement

N = 10
BEV = BevRange()
XS = np.linspace(-100.0, 400.0, 300)
ELEMENTS = (
    MapElement(MapClass.DIVIDER, np.stack([XS, np.full_like(XS, 0.0)], 1)),
    MapElement(MapClass.BOUNDARY, np.stack([XS, np.full_like(XS, -3.5)], 1)),
    MapElement(MapClass.CENTERLINE, np.stack([XS, 1.75 + 1e-4 * (XS - 50.0) ** 2], 1)),
    MapElement(
        MapClass.PED_CROSSING,
        np.array(Polygon([(40, -3), (44, -3), (44, 3), (40, 3)]).exterior.coords),
        closed=True,
    ),
)
ROAD = RoadMap(ELEMENTS, LaneGraph(), box(-100, -20, 400, 20))


def noise_config(ell: float) -> NoiseConfig:
    table = {
        "white": {"sigma": 0.03},
        "along_line": {"length_scale": ell, "sigma_normal1": 0.008},
        "rigid": {"enabled": True, "sigma_yaw": 0.003, "sigma_x": 0.05, "sigma_y": 0.05},
        "temporal": {"enabled": True, "rho": 0.8},
        "effects": {"range_limit": 1000.0},
    }
    return from_dict(NoiseConfig, table, "noise")


def keyframes(noise: NoiseConfig, scenes: int, frames: int, seed: int) -> list[SimpleNamespace]:
    """Keyframes of an ego driving along the road at 6 m per keyframe, one vehicle ahead on the
    centerline (its 2 s history in the ego frame), the corruptor's observations."""
    rng = np.random.default_rng(seed)
    ext = PatchExtractor(ROAD, BEV, N)
    cor = Corruptor(noise, N, BEV)
    out = []
    for scene in range(scenes):
        cor.reset(rng, ROAD)
        x0 = 8.0 * scene
        for t in range(frames):
            pose = np.array([x0 + 6.0 * t, 0.2 * np.sin(t), 0.01 * t])
            patch = ext.extract(pose)
            obs = cor.corrupt(patch, rng)
            hx = x0 + 6.0 * t + 10.0 + np.linspace(-24.0, 0.0, 21)  # 12 m/s, 10 Hz
            world = np.stack([hx, 1.75 + 1e-4 * (hx - 50.0) ** 2], 1)
            rot = np.array(
                [[np.cos(pose[2]), -np.sin(pose[2])], [np.sin(pose[2]), np.cos(pose[2])]]
            )
            local = (world - pose[:2]) @ rot
            yaw = np.arctan(2e-4 * (hx - 50.0)) - pose[2]
            hist = np.concatenate([local, yaw[:, None], np.zeros((21, 2))], 1)[None]
            out.append(
                SimpleNamespace(
                    scene_index=scene,
                    step=t * 5,
                    ego_pose=pose,
                    gt_classes=patch.classes,
                    gt_points=patch.points,
                    gt_closed=patch.closed,
                    obs_classes=obs.classes,
                    obs_points=obs.points,
                    obs_visible=obs.visible,
                    obs_gt_index=obs.gt_index,
                    obs_cov=obs.cov,
                    obs_rigid_jacobian=obs.rigid_jacobian,
                    obs_rigid_cov=obs.rigid_cov,
                    agents_history=hist.astype(np.float32),
                    agents_history_valid=np.ones((1, 21), bool),
                )
            )
    return out


def test_pieces_are_linked_across_keyframes_with_their_arclength() -> None:
    kfs = keyframes(noise_config(10.0), 1, 5, seed=0)
    scene = split_scenes(kfs)[0]
    for t in range(1, 5):
        link, kf = scene.prev[t], kfs[t]
        lines = kf.gt_classes != MapClass.PED_CROSSING
        assert (link[lines] >= 0).all()  # the long lines continue from keyframe to keyframe
        assert (kf.gt_classes[link[lines]] == kfs[t - 1].gt_classes[link[lines]]).all()
        for k in np.flatnonzero(lines):  # sliding by the ego's 6 m along the world line
            assert scene.s[t][k][0] - scene.s[t - 1][link[k]][0] == pytest.approx(6.0, abs=0.5)
    # the crossing enters clipped (a line) at keyframe 2, is a whole ring from keyframe 3 on,
    # and then keeps its samples: the same arclengths (the field's "still" case)
    ring = np.flatnonzero(kfs[4].gt_classes == MapClass.PED_CROSSING)
    assert len(ring) == 1 and kfs[4].gt_closed[ring[0]]
    prev = scene.prev[4][ring[0]]
    assert prev >= 0 and np.abs(scene.s[4][ring[0]] - scene.s[3][prev]).max() < 1e-6
    new = np.flatnonzero(kfs[3].gt_classes == MapClass.PED_CROSSING)
    assert scene.prev[3][new[0]] == -1  # a clipped line does not continue as a ring


def test_table_scores_every_law_and_knows_the_answers() -> None:
    noise = noise_config(10.0)
    kfs = keyframes(noise, scenes=3, frames=7, seed=1)
    cfg = TableConfig(frames=(1, 3), bootstrap=50, cluster_keyframes=2, far_gap=4)
    out = fusion_table([(noise, kfs)], np.random.default_rng(0), cfg)
    json.dumps(out)  # plain JSON
    info = out["datasets"][0]
    assert info["length_scale"] == 10.0 and info["keyframes"] == 21
    assert info["rebuilt_sigma_true_max_rel_err"] < 1e-3
    assert info["association_agreement"] > 0.95
    rows = {(r["law"], r["frames"], r["variant"]): r for r in out["rows"]}
    laws = {"sigma_true", "sigma_true_indep", "diag", "diag_indep", "det"}
    assert {k[0] for k in rows} == laws
    for law in laws:
        for f in (1, 3):
            for variant in ("none", "cond", "centerline", "tracks"):
                row = rows[(law, f, variant)]
                assert row["n_elements"] > 0
                lo, hi = row["far_rmse"]["ci95"]
                assert lo <= row["far_rmse"]["value"] <= hi
    assert rows[("sigma_true", 1, "others_scene")]["n_elements"] > 0
    # F = 1: the frame laws are the observation's; fusing three frames helps
    one, three = rows[("sigma_true", 1, "none")], rows[("sigma_true", 3, "none")]
    assert three["far_rmse"]["value"] < one["far_rmse"]["value"]
    # the exact joint is calibrated, the same law taken as independent frames is not
    assert 0.8 < three["maha_per_dim"]["value"] < 1.25
    indep = rows[("sigma_true_indep", 3, "none")]
    assert indep["maha_per_dim"]["value"] > three["maha_per_dim"]["value"] + 0.1
    # conditioning: Σ_true moves the far points, diag Σ_true cannot
    cond = rows[("sigma_true", 1, "cond")]["far_rmse"]["value"]
    assert cond < rows[("diag", 1, "cond")]["far_rmse"]["value"]
    assert rows[("diag", 1, "cond")]["far_rmse"]["value"] == pytest.approx(
        rows[("diag", 1, "none")]["far_rmse"]["value"]
    )
    gains = {(g["frames"], g["variant"]): g for g in out["gains"]}
    assert gains[(1, "none")]["sigma_true_vs_diag"]["value"] == pytest.approx(0.0, abs=1e-9)
    assert gains[(1, "cond")]["sigma_true_vs_diag"]["value"] > 0


def test_a_learned_source_plugs_in_and_bad_configs_fail() -> None:
    noise = noise_config(2.0)
    kfs = keyframes(noise, scenes=1, frames=4, seed=2)
    spec = LawSpec("learned_iid", observation_source("diag"), "ess")
    out = fusion_table(
        [(noise, kfs)],
        np.random.default_rng(1),
        TableConfig(frames=(1, 2), bootstrap=20),
        laws=[spec],
    )
    assert {r["law"] for r in out["rows"]} == {"learned_iid"}
    with pytest.raises(ConfigError, match="temporal"):
        LawSpec("x", observation_source("diag"), "magic")
    with pytest.raises(ConfigError, match="frames"):
        TableConfig(frames=())
