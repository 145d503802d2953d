"""The planner's compiled loops against the formulas they implement, written out with numpy
broadcasting (every disc pair, every segment, every sample: no pruning)."""

from __future__ import annotations

import numpy as np

from simbench.planning import kernels


def _paths(rng: np.random.Generator, n: int, t: int) -> np.ndarray:
    return np.cumsum(rng.normal(0.0, 1.0, (n, t, 2)), 1) + rng.uniform(-5.0, 5.0, (n, 1, 2))


def _discs_numpy(paths: np.ndarray, length: np.ndarray) -> np.ndarray:
    d = np.diff(paths, axis=-2)
    d = np.concatenate([d[..., :1, :], d], axis=-2)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    unit = np.where(n > 1e-6, d / np.maximum(n, 1e-12), np.array([1.0, 0.0]))
    along = (
        np.array([-1.0, 0.0, 1.0])[:, None] / 3.0 * (length[..., None, None] * unit[..., None, :])
    )
    return paths[..., None, :] + along


def test_discs_are_the_covering_discs_along_the_heading():
    rng = np.random.default_rng(0)
    paths = _paths(rng, 4, 7)
    paths[0, 3] = paths[0, 2]  # standing still: heading (1, 0)
    length = rng.uniform(1.0, 5.0, (4, 7))
    got = kernels.discs(paths, kernels.unit_directions(paths), length)
    np.testing.assert_allclose(got, _discs_numpy(paths, length), atol=1e-12)
    np.testing.assert_allclose(got[0, 3, 2] - got[0, 3, 1], [length[0, 3] / 3.0, 0.0])


def test_overlap_risk_is_the_summed_overlap_probability_at_the_worst_time():
    rng = np.random.default_rng(1)
    c, p, t = 6, 5, 9
    paths, loc = _paths(rng, c, t), _paths(rng, p, t)
    scale = rng.uniform(0.1, 2.0, (p, t, 2))
    prob = rng.uniform(0.0, 1.0, p)
    radius = rng.uniform(0.5, 1.5, p)
    ego = _discs_numpy(paths, np.full((c, t), 4.5))
    other = _discs_numpy(loc, rng.uniform(0.0, 5.0, (p, t)))
    got = kernels.overlap_risk(ego, paths, other, loc, scale, prob, radius, 1.2, 0.1)
    # every disc pair (C, P, T, 3, 3), the nearest, its gap and the Laplace tail beyond it
    diff = ego[:, None, :, :, None] - other[None, :, :, None]
    gap = np.sqrt((diff**2).sum(-1)).min((-1, -2)) - 1.2 - radius[None, :, None] - 0.1
    centre = paths[:, None] - loc[None]
    unit = centre / np.maximum(np.linalg.norm(centre, axis=-1, keepdims=True), 1e-6)
    b = np.linalg.norm(unit * scale[None], axis=-1) + 1e-3
    value = np.where(gap <= 0.0, 1.0 - gap, np.exp(-np.maximum(gap, 0.0) / b))
    want = (value * prob[None, :, None]).sum(1).max(1)
    assert (gap <= 0.0).any() and (gap > 0.0).any()  # both branches are exercised
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_near_agents_keeps_exactly_those_within_reach():
    rng = np.random.default_rng(2)
    paths = _paths(rng, 5, 8)
    loc = (_paths(rng, 7, 8) + rng.uniform(-25.0, 25.0, (7, 1, 2)))[:, None].repeat(2, 1)
    loc[:, 1] += 4.0  # a second mode beside the first
    scale = rng.uniform(0.0, 0.3, (7, 2, 8, 2))
    size = rng.uniform(3.0, 6.0, (7, 2))
    got = kernels.near_agents(paths, loc, scale, size, 4.5)
    reach = np.linalg.norm(paths[None, None] - loc[:, :, None], axis=-1)
    slack = 10.0 * np.linalg.norm(scale, axis=-1)[:, :, None]
    want = (reach - slack - 4.5 - size[:, None, None, None, 0]).min((1, 2, 3)) < 0.0
    assert want.any() and not want.all()
    np.testing.assert_array_equal(got, want)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    t = np.clip(((p - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - a - t[..., None] * d, axis=-1)


def test_first_departure_is_the_earliest_touch_in_every_sample():
    rng = np.random.default_rng(3)
    candidates, steps, samples = 4, 6, 5
    paths = _paths(rng, candidates, steps)
    discs = _discs_numpy(paths, np.full((candidates, steps), 4.5)).reshape(-1, 2)
    mean = _paths(rng, 3, 10)
    sigma = 0.3
    # samples within 3 sigma of the mean, inside the pruning reach of 4 sigma
    x = mean + sigma * np.clip(rng.standard_normal((samples, *mean.shape)), -2.0, 2.0)
    threshold = 1.2
    reach = np.full((3, 9), threshold + 4.0 * sigma + 0.5)
    pairs = kernels.near_pairs(discs, mean, reach)
    got = kernels.first_departure(discs, pairs, x, threshold, candidates, steps)
    dist = _segment_distance(
        discs[None, :, None], x[:, None, :, :-1].reshape(samples, 1, -1, 2),
        x[:, None, :, 1:].reshape(samples, 1, -1, 2),
    )  # (S, discs, segments)  # fmt: skip
    touch = (dist < threshold).any(-1).reshape(samples, candidates, steps, 3).any(-1)
    first = touch.argmax(-1)
    want = np.where(touch.any(-1), 1.0 - first / steps, 0.0).T  # (C, S)
    assert 0.0 < (want > 0).mean() < 1.0
    np.testing.assert_allclose(got, want)
    # pairs are listed by disc, and every pair is within its reach of the mean
    assert (np.diff(pairs[0]) >= 0).all()
    d_mean = _segment_distance(
        discs[pairs[0]], mean[pairs[1], pairs[2]], mean[pairs[1], pairs[2] + 1]
    )
    assert (d_mean < reach[pairs[1], pairs[2]] + 1e-5).all()


def test_centerline_chain_follows_the_waypoint_at_a_fork():
    from simbench.planning.config import PlannerConfig
    from simbench.planning.path import reference_path
    from simbench.roads.types import MapClass

    x = np.linspace(-10.0, 10.0, 20)
    u = np.linspace(0.0, 19.0, 20)
    lines = np.stack(
        [
            np.stack([x, np.zeros(20)], -1)[::-1],  # the ego's lane, stored backwards
            np.stack([10.3 + u, np.zeros(20)], -1),  # straight on, 0.3 m gap
            np.stack([10.0 + u * np.cos(0.6), 1.0 + u * np.sin(0.6)], -1),  # left, 1 m gap
            np.stack([10.0 + u * np.cos(1.2), u * np.sin(1.2)], -1),  # turns 69°: never
            np.stack([x, np.full(20, 7.0)], -1),  # too far from the ego to follow
        ]
    )
    classes = np.full(5, MapClass.CENTERLINE)
    cfg = PlannerConfig()
    ref, source = reference_path(lines, classes, cfg, 40.0)
    assert source == "centerline" and ref[0, 0] < 0.0  # oriented along the ego's heading
    assert abs(np.interp(25.0, ref[:, 0], ref[:, 1])) < 1e-6  # the nearer start: straight on
    left, _ = reference_path(lines, classes, cfg, 40.0, waypoint=np.array([20.0, 12.0]))
    assert left[-1, 1] > 10.0  # towards the waypoint: the left branch
    assert np.all(np.abs(np.diff(left, axis=0)).sum(1) > 0.5)  # resampled every metre


def test_gradient_is_numpys():
    ref = _paths(np.random.default_rng(4), 1, 30)[0]
    np.testing.assert_array_equal(kernels.gradient(ref), np.gradient(ref, axis=0))


def test_candidate_paths_reach_their_targets_along_the_reference():
    x = np.arange(-5.0, 80.0)
    ref = np.stack([x, np.zeros_like(x)], 1)  # straight along x, every metre
    s_ref = np.arange(len(ref)) * 1.0
    tangent = np.tile([1.0, 0.0], (len(ref), 1))
    offsets = np.array([0.0, 1.0, 0.0])
    targets = np.array([12.0, 8.0, 0.0])
    hard = np.array([False, False, True])
    paths, speeds = kernels.candidate_paths(
        ref, s_ref, tangent, 5.0, 0.0, 0.0, 10.0, offsets, targets, hard, 30, 0.1,
        2.0, 6.0, 2.0, 3.0,
    )  # fmt: skip
    # speed changes at (target − v)/accel_time within the limits, then holds; the hard stop
    # brakes at max_decel to 0 and stays
    np.testing.assert_allclose(speeds[0, :10], 10.0 + 1.0 * np.arange(1, 11) * 0.1)
    np.testing.assert_allclose(speeds[1, -1], 8.0)
    np.testing.assert_allclose(speeds[2, :16], np.maximum(10.0 - 6.0 * np.arange(1, 17) * 0.1, 0))
    assert (speeds[2, 17:] == 0.0).all()
    # positions: the trapezoidal integral of the speed, shifted left by the offset once the
    # quintic has reached it (3 s), and never ahead of where they started at a standstill
    travelled = np.cumsum(0.5 * (np.r_[10.0, speeds[0, :-1]] + speeds[0]) * 0.1)
    np.testing.assert_allclose(paths[0, :, 0], travelled, atol=1e-12)  # s0 = 5 m: x = 0
    np.testing.assert_allclose(paths[1, -1, 1], 1.0, atol=1e-12)
    assert np.all(np.diff(paths[1, :, 1]) >= -1e-12) and paths[1, 0, 1] < 0.01
    assert np.all(np.diff(paths[2, :, 0]) >= 0.0)
