"""Resampling, orderings, patch cropping and rotation."""

import numpy as np
import pytest
from shapely.geometry import box

from simbench.errors import ConfigError
from simbench.geometry import ego_to_world, project_on_polyline, resample_polyline, world_to_ego
from simbench.roads import (
    BevRange,
    Lane,
    LaneGraph,
    MapClass,
    MapElement,
    PatchExtractor,
    RoadMap,
    equivalent_orderings,
)


def test_resample_equal_arclength_spacing():
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])  # an L of length 20
    out = resample_polyline(pts, 21)
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    np.testing.assert_allclose(steps[steps > 0.99], 1.0, atol=1e-12)
    np.testing.assert_allclose(out[0], pts[0])
    np.testing.assert_allclose(out[-1], pts[-1])
    np.testing.assert_allclose(out[10], [10.0, 0.0])


def test_resample_ignores_duplicate_points_and_keeps_rings_closed():
    ring = np.array([[0, 0], [0, 0], [4, 0], [4, 4], [0, 4], [0, 0]], float)
    out = resample_polyline(ring, 17)
    np.testing.assert_allclose(out[0], out[-1])
    np.testing.assert_allclose(out[4], [4, 0])  # perimeter 16 -> a corner every 4 samples
    assert np.isfinite(out).all()


def test_orderings_open_and_closed():
    line = resample_polyline(np.array([[0.0, 0.0], [5.0, 0.0]]), 5)
    o = equivalent_orderings(line, closed=False)
    assert o.shape == (2, 5, 2)
    np.testing.assert_allclose(o[1], line[::-1])
    ring = resample_polyline(np.array([[0, 0], [4, 0], [4, 4], [0, 4], [0, 0]], float), 9)
    o = equivalent_orderings(ring, closed=True)
    assert o.shape == (2 * 8, 9, 2)
    # every ordering is closed and traces the same point set
    np.testing.assert_allclose(o[:, 0], o[:, -1])
    for k in range(len(o)):
        assert {tuple(p) for p in np.round(o[k], 9)} == {tuple(p) for p in np.round(ring, 9)}
    # distinct orderings
    assert len({o[k].tobytes() for k in range(len(o))}) == len(o)


def _straight_map() -> RoadMap:
    els = (
        MapElement(MapClass.DIVIDER, [[-100.0, 0.0], [100.0, 0.0]], id="div"),
        MapElement(MapClass.BOUNDARY, [[-100.0, 7.0], [100.0, 7.0]], id="left"),
        MapElement(
            MapClass.PED_CROSSING,
            [[10.0, -7.0], [14.0, -7.0], [14.0, 7.0], [10.0, 7.0]],
            closed=True,
            id="xing",
        ),
        MapElement(MapClass.CENTERLINE, [[-100.0, 3.5], [100.0, 3.5]], id="c"),
        MapElement(MapClass.DIVIDER, [[500.0, 0.0], [600.0, 0.0]], id="far"),
    )
    lane = Lane("c", [[-100.0, 3.5], [100.0, 3.5]], 3.5)
    return RoadMap(els, LaneGraph((lane,)), box(-100, -7, 100, 7), "test")


def test_patch_crops_to_bev_range():
    patch = PatchExtractor(_straight_map(), BevRange(), num_points=20).extract(
        np.array([0.0, 0.0, 0.0])
    )
    assert patch.points.shape == (4, 20, 2)  # the far divider is outside
    div = patch.points[patch.classes == MapClass.DIVIDER][0]
    np.testing.assert_allclose(sorted([div[0, 0], div[-1, 0]]), [-30.0, 30.0])
    np.testing.assert_allclose(div[:, 1], 0.0, atol=1e-12)
    xing = patch.points[patch.classes == MapClass.PED_CROSSING][0]
    assert patch.closed[patch.classes == MapClass.PED_CROSSING].all()
    np.testing.assert_allclose(xing[0], xing[-1])
    assert xing[:, 0].min() == pytest.approx(10.0) and xing[:, 0].max() == pytest.approx(14.0)
    assert (np.abs(patch.points[..., 0]) <= 30 + 1e-9).all()
    assert (np.abs(patch.points[..., 1]) <= 15 + 1e-9).all()


def test_patch_rotation_puts_heading_on_x():
    # Ego at (0, 3.5) heading +90 deg: the road (along world x) runs along ego y.
    patch = PatchExtractor(_straight_map()).extract(np.array([0.0, 3.5, np.pi / 2]))
    c = patch.points[patch.classes == MapClass.CENTERLINE][0]
    np.testing.assert_allclose(c[:, 0], 0.0, atol=1e-9)  # centerline passes through the ego
    assert np.ptp(c[:, 1]) == pytest.approx(30.0)  # clipped to y in [-15, 15]
    # world <-> ego round trip
    pose = np.array([3.0, -2.0, 0.7])
    pts = np.random.default_rng(0).normal(size=(5, 2))
    np.testing.assert_allclose(ego_to_world(world_to_ego(pts, pose), pose), pts, atol=1e-12)


def test_patch_splits_lines_that_leave_and_reenter():
    # A U-shaped line that exits the patch through the right side and comes back.
    u = MapElement(MapClass.BOUNDARY, [[-20.0, -10.0], [-20.0, 40.0], [20.0, 40.0], [20.0, -10.0]])
    road = RoadMap((u,), LaneGraph(()), box(-30, -15, 30, 15), "test")
    patch = PatchExtractor(road).extract(np.zeros(3))
    assert len(patch) == 2
    np.testing.assert_array_equal(patch.source_index, [0, 0])


def test_lane_coordinates_round_trip():
    lane = Lane("l", [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]], 3.5)
    s = np.array([2.0, 12.0])
    r = np.array([1.0, -0.5])
    xy = lane.position(s, r)
    s2, r2 = lane.local_coordinates(xy)
    np.testing.assert_allclose(s2, s, atol=1e-9)
    np.testing.assert_allclose(r2, r, atol=1e-9)


def test_projection_on_a_polyline():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    xy = np.array([[4.0, 2.0], [13.0, 7.0], [-3.0, 4.0], [10.0, 0.0]])
    p = project_on_polyline(line, xy)
    np.testing.assert_array_equal(p.segment, [0, 1, 0, 0])  # a tie goes to the first
    np.testing.assert_allclose(p.t, [0.4, 0.7, 0.0, 1.0])
    np.testing.assert_allclose(p.point, [[4.0, 0.0], [10.0, 7.0], [0.0, 0.0], [10.0, 0.0]])
    np.testing.assert_allclose(p.s, [4.0, 17.0, 0.0, 10.0])
    np.testing.assert_allclose(p.distance, [2.0, 3.0, 5.0, 0.0])
    # left of the direction > 0, right < 0; beyond the start on the line's extension: 0
    assert p.cross[0] > 0 and p.cross[1] < 0 and p.cross[3] == 0
    one = project_on_polyline(line, xy[1], knots=np.array([5.0, 15.0, 25.0]))
    assert one.segment.shape == () and float(one.s) == 22.0


def test_bad_elements_and_ranges():
    with pytest.raises(ConfigError, match="points must be"):
        MapElement(MapClass.DIVIDER, [[0.0, 0.0]])
    with pytest.raises(ConfigError, match="finite"):
        MapElement(MapClass.DIVIDER, [[0.0, 0.0], [np.nan, 1.0]])
    with pytest.raises(ConfigError, match="x_max > x_min"):
        BevRange(x_min=10, x_max=-10)
    with pytest.raises(ConfigError, match="unknown"):
        LaneGraph((Lane("a", [[0, 0], [1, 0]], 3.5, successors=("b",)),))
