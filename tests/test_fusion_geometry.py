"""Fusion's geometry: the rigid carry, re-parametrisation onto new points, association, tracks,
the rigid scene coupling and the recursive filter."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import box

from simbench.config import from_dict
from simbench.errors import ConfigError
from simbench.fusion import (
    BlockLowRank,
    Dense,
    FusionConfig,
    MapFusion,
    PointInfo,
    TrackConfig,
    associate,
    carry,
    covariance,
    fuse,
    fuse_scene_rigid,
    iid_law,
    lrpd_law,
    mahalanobis_sq,
    observe_linear,
    track_information,
)
from simbench.fusion.associate import align_order
from simbench.fusion.carry import as_observation, project_points, rigid_map, sagitta_bound
from simbench.geometry import ego_to_world, world_to_ego
from simbench.perception import Corruptor, NoiseConfig
from simbench.roads import BevRange, MapClass, PatchExtractor, RoadMap
from simbench.roads.types import LaneGraph, MapElement

N = 8
D = 2 * N


def random_blr(rng: np.random.Generator, e: int = 4, r: int = 2) -> BlockLowRank:
    a = rng.normal(size=(e, N, 2, 2)) * 0.2
    return BlockLowRank(
        rng.normal(size=(e, D)),
        a @ np.swapaxes(a, -1, -2) + 0.02 * np.eye(2),
        rng.normal(size=(e, D, r)) * 0.3,
    )


def test_carry_is_the_law_of_the_moved_points() -> None:
    rng = np.random.default_rng(0)
    law = random_blr(rng)
    seen, pose = np.array([3.0, -2.0, 0.7]), np.array([10.0, 4.0, -0.4])
    moved = carry(law, seen, pose)
    # the mean: points through the world frame
    pts = law.mean.reshape(-1, N, 2)
    ref = world_to_ego(ego_to_world(pts, seen), pose)
    np.testing.assert_allclose(moved.mean.reshape(-1, N, 2), ref, atol=1e-12)
    # the covariance: the linear part of that map on every point
    m, _ = rigid_map(seen, pose)
    t = np.kron(np.eye(N), m.T)
    np.testing.assert_allclose(covariance(moved), t @ covariance(law) @ t.T, atol=1e-12)
    assert isinstance(moved, BlockLowRank)  # the family survives the rotation
    dense = carry(Dense(law.mean, covariance(law)), seen, pose)
    np.testing.assert_allclose(dense.cov, covariance(moved), atol=1e-12)
    back = carry(moved, pose, seen)
    np.testing.assert_allclose(back.mean, law.mean, atol=1e-12)


def test_projection_interpolation_and_bend_bound() -> None:
    line = np.stack([np.arange(N, dtype=float) * 2.0, np.zeros(N)], 1)
    pts = np.array([[3.0, 0.5], [-1.0, 0.0], [20.0, 1.0], [14.0, -0.2]])
    t, dist, inside = project_points(pts, line)
    np.testing.assert_allclose(t, [1.5, 0.0, N - 1, 7.0])
    np.testing.assert_allclose(dist, [0.5, 1.0, np.hypot(6.0, 1.0), 0.2])
    assert inside.tolist() == [True, False, False, True]
    assert np.abs(sagitta_bound(line)).max() == 0.0
    corner = np.concatenate([line[:4], line[3] + np.stack([np.zeros(4), 2.0 * np.arange(1, 5)], 1)])
    bound = sagitta_bound(corner)
    assert bound[2] == pytest.approx(2.0 * (np.pi / 2) / 8) and bound[0] == 0.0


def test_a_carried_posterior_enters_as_an_exact_linear_observation() -> None:
    """Old points at known positions between the new ones: as_observation + observe_linear is
    the posterior of the interpolation model x_old = H x_new, from brute force."""
    rng = np.random.default_rng(1)
    new = iid_law(rng.normal(size=(1, D)), rng.uniform(0.1, 0.3, (1, D)))
    old = random_blr(rng, e=1)
    t = np.array([[0.5, 1.25, 2.0, 3.9, 4.5, 6.99, 7.0, 7.0]])
    valid = np.array([[True, True, True, True, False, True, True, False]])
    h, y, noise = as_observation(old, t, valid, N)
    post = observe_linear(new, h, y, noise)
    k = np.repeat(valid[0], 2)
    hk = h[0][k]
    s_new, s_old = covariance(new)[0], covariance(old)[0][np.ix_(k, k)]
    gain = s_new @ hk.T @ np.linalg.inv(hk @ s_new @ hk.T + s_old)
    mean = new.mean[0] + gain @ (old.mean[0][k] - hk @ new.mean[0])
    np.testing.assert_allclose(post.mean[0], mean, atol=1e-10)
    np.testing.assert_allclose(post.cov[0], s_new - gain @ hk @ s_new, atol=1e-10)
    np.testing.assert_allclose(hk.sum(1), 1.0)  # interpolation weights


def test_association_is_gated_one_to_one_and_ordering_invariant() -> None:
    rng = np.random.default_rng(2)
    xs = np.linspace(0.0, 40.0, N)
    lines = np.stack([np.stack([xs, np.full(N, y)], 1) for y in (-3.5, 0.0, 3.5, 7.0)])
    classes = np.array([0, 0, 2, 3])
    prev = lines + np.array([4.0, 0.0])  # slid along the road, as a clipped piece does
    prev[1] = prev[1][::-1]  # reversed ordering
    prev += rng.normal(0.0, 0.05, prev.shape)
    order = np.array([2, 0, 3, 1])
    found = associate(prev[order], classes[order], lines, classes)
    np.testing.assert_array_equal(order[found], [0, 1, 2, 3])
    wrong_class = associate(prev, np.array([1, 1, 1, 1]), lines, classes)
    assert (wrong_class == -1).all()
    far = associate(prev + np.array([0.0, 1.6]), classes, lines, classes, gate=1.0)
    assert (far == -1).all()  # 1.6 m sideways is another line, not this one
    assert (align_order(prev[1], lines[1], False) == np.arange(N)[::-1]).all()
    ring = np.concatenate(
        [np.stack([np.cos(a), np.sin(a)], 1) for a in [np.linspace(0, 2 * np.pi, N)]]
    )
    shifted = np.concatenate([ring[3:-1], ring[:4]])  # the same ring from another start
    assert np.allclose(shifted[align_order(shifted, ring, True)], ring)


def test_tracks_fix_the_lateral_coordinate_and_are_gated() -> None:
    rng = np.random.default_rng(3)
    xs = np.linspace(0.0, 35.0, N)
    centre = np.stack([np.stack([xs, np.full(N, y)], 1) for y in (0.0, 3.5)])
    cfg = TrackConfig(sigma_lateral=0.2, gate_lateral=1.0, gate_heading=0.5)
    tx = np.linspace(1.0, 34.0, 40)
    tracks = np.stack(
        [
            np.stack([tx, 0.1 + np.zeros(40)], 1),  # on lane 0
            np.stack([tx, np.where(tx < 17, 0.0, 3.5)], 1),  # a lane change halfway
            np.stack([np.full(40, 10.0), np.linspace(-10, 10, 40)], 1),  # crossing
        ]
    )
    heading = np.array([np.zeros(40), np.zeros(40), np.full(40, np.pi / 2)])
    valid = np.ones((3, 40), bool)
    info, use = track_information(centre, tracks, heading, valid, cfg)
    assert use.offered == 120 and use.ambiguous == 0
    prec = info.precision
    assert np.allclose(prec[..., 0, 0], 0.0) and np.allclose(prec[..., 0, 1], 0.0)  # lateral only
    assert (prec[0, :, 1, 1] > 0).sum() >= N - 2 and (prec[1, :, 1, 1] > 0).sum() >= N // 2 - 1
    # one sample per (track, point): at most two tracks per point of lane 0
    assert prec[0, :, 1, 1].max() <= 2 / 0.2**2 + 1e-9
    # lateral estimate: posterior of a broad prior moves to the tracks' offset
    prior = iid_law(centre.reshape(2, D) + np.array([0.0, 0.5] * N), np.full((2, D), 1.0))
    post = fuse(prior, info=info)
    y0 = post.mean[0].reshape(N, 2)[1:-1, 1]
    assert np.abs(y0 - 0.05).max() < 0.3  # between the two tracks, far from the prior's 0.5
    # overlapping centerlines: a sample that fits both is ambiguous and dropped
    twin = np.stack([centre[0], centre[0] + np.array([0.0, 0.3])])
    _, use2 = track_information(twin, tracks[:1], heading[:1], valid[:1], cfg)
    assert use2.ambiguous == 40 and use2.used == 0
    with pytest.raises(ConfigError, match="sigma_lateral"):
        TrackConfig(sigma_lateral=0.0)
    del rng


def test_scene_coupling_equals_the_joint_posterior_and_flat_elements_add_nothing() -> None:
    rng = np.random.default_rng(4)
    e = 3
    a = rng.normal(size=(e, D, D)) * 0.2
    own = a @ np.swapaxes(a, 1, 2) + 0.05 * np.eye(D)
    jac = rng.normal(size=(e, D, 3))
    s = np.diag([0.01, 0.2, 0.3])
    y = rng.normal(size=(e, D))
    b = rng.normal(size=(e, D, D)) * 0.3
    p0 = b @ np.swapaxes(b, 1, 2) + 0.1 * np.eye(D)
    m0 = rng.normal(size=(e, D))
    lam = np.linalg.inv(p0)
    hv = np.einsum("eij,ej->ei", lam, m0)
    obs = Dense(y, own + jac @ s @ np.swapaxes(jac, 1, 2))
    post, rig = fuse_scene_rigid(obs, jac, s, (lam, hv))
    # brute force over z = [x_1, x_2, x_3, r]
    dz = e * D + 3
    pz, mz = np.zeros((dz, dz)), np.zeros(dz)
    hm, rn = np.zeros((e * D, dz)), np.zeros((e * D, e * D))
    for k in range(e):
        sl = slice(k * D, (k + 1) * D)
        pz[sl, sl], mz[sl] = p0[k], m0[k]
        hm[sl, sl], hm[sl, -3:], rn[sl, sl] = np.eye(D), jac[k], own[k]
    pz[-3:, -3:] = s
    gain = pz @ hm.T @ np.linalg.inv(hm @ pz @ hm.T + rn)
    mean = mz + gain @ (y.ravel() - hm @ mz)
    cov = pz - gain @ hm @ pz
    for k in range(e):
        sl = slice(k * D, (k + 1) * D)
        np.testing.assert_allclose(post.mean[k], mean[sl], atol=1e-8)
        np.testing.assert_allclose(post.cov[k], cov[sl, sl], atol=1e-8)
    np.testing.assert_allclose(rig.mean, mean[-3:], atol=1e-8)
    np.testing.assert_allclose(rig.cov, cov[-3:, -3:], atol=1e-8)
    # an element without side information tells nothing about r
    lam2, hv2 = lam.copy(), hv.copy()
    lam2[2], hv2[2] = 0.0, 0.0
    _, with_flat = fuse_scene_rigid(obs, jac, s, (lam2, hv2))
    _, without = fuse_scene_rigid(Dense(y[:2], obs.cov[:2]), jac[:2], s, (lam[:2], hv[:2]))
    np.testing.assert_allclose(with_flat.cov, without.cov, atol=1e-10)
    np.testing.assert_allclose(with_flat.mean, without.mean, atol=1e-10)
    # and the rigid posterior is the prior when nobody has any
    _, none = fuse_scene_rigid(obs, jac, s, PointInfo.zeros(e, N))
    np.testing.assert_allclose(none.cov, s, atol=1e-10)


def test_recursive_filter_static_ego_averages_and_moving_ego_gains() -> None:
    rng = np.random.default_rng(5)
    lines = np.stack([np.stack([np.linspace(0, 30, N), np.full(N, y)], 1) for y in (-3, 0, 3)])
    law = lrpd_law(lines, np.full((3, D), 0.04), rng.normal(size=(3, D, 2)) * 0.2)
    classes, closed, pose = np.array([0, 0, 2]), np.zeros(3, bool), np.array([1.0, 2.0, 0.3])
    f = MapFusion(FusionConfig(temporal="independent"))
    f.update(law, classes, closed, pose)
    again = BlockLowRank(law.mean + np.array([0.0, 0.01] * N), law.block, law.factor)
    post, frames = f.update(again, classes, closed, pose)
    assert isinstance(post, BlockLowRank) and (frames == 2).all()  # aligned: no dense step
    np.testing.assert_allclose(post.mean, law.mean + np.array([0.0, 0.005] * N), atol=1e-10)
    np.testing.assert_allclose(covariance(post), 0.5 * covariance(law), atol=1e-10)
    ess = MapFusion(FusionConfig(temporal="ess", rho=0.5))
    ess.update(law, classes, closed, pose)
    post2, _ = ess.update(again, classes, closed, pose)
    np.testing.assert_allclose(covariance(post2), 0.75 * covariance(law), atol=1e-10)  # γ = 1.5
    # point information (tracks) enters what is reported, not what is tracked
    info = PointInfo.known_points(np.eye(3, N, dtype=bool), law.mean.reshape(3, N, 2), 0.01)
    plain = MapFusion(FusionConfig(temporal="ess", rho=0.5))
    plain.update(law, classes, closed, pose)
    plain.update(again, classes, closed, pose)
    with_info, _ = ess.update(again, classes, closed, pose, info=info)  # third frame each
    without, _ = plain.update(again, classes, closed, pose)
    assert covariance(with_info)[0, 0, 0] < 0.5 * covariance(without)[0, 0, 0]
    after, _ = ess.update(again, classes, closed, pose)  # fourth frame each, no info
    np.testing.assert_allclose(
        covariance(after), covariance(plain.update(again, classes, closed, pose)[0]), atol=1e-12
    )

    # a moving ego on a straight road with the real corruptor: the fused map is better
    xs = np.linspace(-100.0, 300.0, 200)
    road = RoadMap(
        tuple(
            MapElement(MapClass.DIVIDER, np.stack([xs, np.full_like(xs, y)], 1))
            for y in (-3.5, 3.5)
        ),
        LaneGraph(),
        box(-100, -10, 300, 10),
    )
    bev = BevRange()
    noise = from_dict(
        NoiseConfig,
        {
            "white": {"sigma": 0.03},
            "temporal": {"enabled": True, "rho": 0.5},
            "effects": {"range_limit": 1000.0},
        },
        "noise",
    )
    ext = PatchExtractor(road, bev, 20)
    cor = Corruptor(noise, 20, bev)
    err = {"obs": 0.0, "fused": 0.0}
    m2 = []
    for _ in range(8):
        cor.reset(rng, road)
        filt = MapFusion(FusionConfig(temporal="ess", rho=0.5))
        for t in range(6):
            pose = np.array([6.0 * t, 0.1 * t, 0.01 * t])
            patch = ext.extract(pose)
            obs = cor.corrupt(patch, rng)
            post, frames = filt.update(Dense(obs.points, obs.cov), obs.classes, obs.closed, pose)
        gt = patch.points[obs.gt_index]
        assert (frames == 6).all()
        err["obs"] += ((obs.points - gt) ** 2).sum()
        err["fused"] += ((post.mean.reshape(gt.shape) - gt) ** 2).sum()
        m2.append(mahalanobis_sq(post, gt) / (2 * 20))
    assert err["fused"] < 0.8 * err["obs"]
    assert 0.3 < np.mean(m2) < 1.3  # ESS: conservative where the white part is fresh
