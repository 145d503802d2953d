"""The BEV raster: shape, orientation, class channels, visible-only drawing, visibility mask."""

from __future__ import annotations

import numpy as np
import pytest

from simbench.errors import ConfigError
from simbench.perception import NUM_CHANNELS, Corruptor, NoiseConfig, Observation, rasterize
from simbench.perception.demo import grid_road_map
from simbench.perception.raster import VISIBILITY_CHANNEL, raster_shape
from simbench.roads import BevRange, MapClass, PatchExtractor

N = 20
BEV = BevRange()
RES = 0.3


def observation(
    lines: list[np.ndarray],
    classes: list[int],
    visible: list[np.ndarray] | None = None,
    range_limit: float = 100.0,
    occluders: np.ndarray | None = None,
) -> Observation:
    """A hand-made observation of noise-free polylines (N, 2), ego frame."""
    m = len(lines)
    pts = np.stack(lines)
    vis = np.ones((m, N), bool) if visible is None else np.stack(visible)
    return Observation(
        classes=np.array(classes, np.int64),
        points=pts,
        visible=vis,
        false_positive=np.zeros(m, bool),
        gt_index=np.arange(m),
        closed=np.zeros(m, bool),
        cov=np.zeros((m, 2 * N, 2 * N)),
        rigid_jacobian=np.zeros((m, 2 * N, 3)),
        rigid_cov=np.zeros((3, 3)),
        ego_pose=np.zeros(3),
        range_limit=range_limit,
        occluders=np.zeros((0, 5)) if occluders is None else occluders,
    )


def segment(a: tuple[float, float], b: tuple[float, float]) -> np.ndarray:
    return np.linspace(a, b, N)


def pixel(x: float, y: float) -> tuple[int, int]:
    """(row, col) of the ego-frame point (x, y)."""
    return int((BEV.x_max - x) // RES), int((BEV.y_max - y) // RES)


def test_shape_dtype_and_values() -> None:
    assert raster_shape(BEV, RES) == (200, 100)
    obs = observation([segment((-20, 0), (20, 0))], [int(MapClass.DIVIDER)])
    img = rasterize(obs, BEV, RES)
    assert img.shape == (NUM_CHANNELS, 200, 100) == (5, 200, 100)
    assert img.dtype == np.uint8
    assert set(np.unique(img).tolist()) <= {0, 255}


def test_orientation_front_is_row_zero_left_is_column_zero() -> None:
    front = segment((25.0, -5.0), (25.0, 5.0))  # across the road, 25 m ahead
    left = segment((-10.0, 12.0), (10.0, 12.0))  # along the road, 12 m to the left
    obs = observation([front, left], [int(MapClass.PED_CROSSING), int(MapClass.BOUNDARY)])
    img = rasterize(obs, BEV, RES)
    rows = np.flatnonzero(img[MapClass.PED_CROSSING].any(1))
    cols = np.flatnonzero(img[MapClass.BOUNDARY].any(0))
    assert abs(rows.mean() - pixel(25.0, 0.0)[0]) <= 1.0  # row 16: near the top
    assert abs(cols.mean() - pixel(0.0, 12.0)[1]) <= 1.0  # column 10: near the left edge
    assert img[MapClass.PED_CROSSING][pixel(25.0, 0.0)] == 255
    assert img[MapClass.BOUNDARY][pixel(0.0, 12.0)] == 255
    # each line only in its own class channel
    assert not img[MapClass.DIVIDER].any() and not img[MapClass.CENTERLINE].any()


def test_only_visible_points_are_drawn() -> None:
    line = segment((-20.0, 3.0), (20.0, 3.0))
    vis = line[:, 0] > 0.0  # only the front half was seen
    img = rasterize(observation([line], [int(MapClass.CENTERLINE)], [vis]), BEV, RES)
    channel = img[MapClass.CENTERLINE]
    assert channel[pixel(10.0, 3.0)] == 255
    assert not channel[pixel(-10.0, 3.0)]
    assert not channel[pixel(-1.5, 3.0)]  # no segment bridges the invisible gap
    lone = np.zeros(N, bool)
    lone[5] = True
    img = rasterize(observation([line], [int(MapClass.CENTERLINE)], [lone]), BEV, RES)
    assert 1 <= img[MapClass.CENTERLINE].sum() // 255 <= 4  # a dot


def test_visibility_channel_range_and_shadow() -> None:
    box = np.array([[10.0, 0.0, 0.0, 2.0, 4.0]])  # x in [9, 11], y in [-2, 2]
    obs = observation([segment((-5, 0), (5, 0))], [0], range_limit=20.0, occluders=box)
    mask = rasterize(obs, BEV, RES)[VISIBILITY_CHANNEL]
    assert mask[pixel(5.0, 0.0)] == 255  # in front of the box
    assert mask[pixel(15.0, 0.0)] == 0  # behind it
    assert mask[pixel(15.0, 6.0)] == 255  # beside the shadow
    assert mask[pixel(-15.0, 0.0)] == 255  # behind the ego, in range
    assert mask[pixel(-25.0, 0.0)] == 0  # out of range
    assert mask[pixel(10.0, 0.0)] == 0  # the box itself
    full = rasterize(observation([segment((-5, 0), (5, 0))], [0]), BEV, RES)
    assert full[VISIBILITY_CHANNEL].all()


def test_corrupted_patch_raster_matches_points() -> None:
    road = grid_road_map(num_junctions=1)
    patch = PatchExtractor(road, BEV, N).extract(np.array([0.0, -1.75, 0.2]))
    corruptor = Corruptor(NoiseConfig(), N, BEV)
    rng = np.random.default_rng(0)
    corruptor.reset(rng, road)
    obs = corruptor.corrupt(patch, rng)
    img = rasterize(obs, BEV, RES)
    hit, near = [], []
    for k in range(len(obs)):
        inside = (np.abs(obs.points[k, :, 0]) < 29.5) & (np.abs(obs.points[k, :, 1]) < 14.5)
        for x, y in obs.points[k][inside]:
            r, c = pixel(x, y)
            hit.append(img[obs.classes[k], r, c] == 255)
            near.append(img[obs.classes[k], r - 1 : r + 2, c - 1 : c + 2].max() == 255)
    # Every point is drawn, in its own pixel or (at a wide line's end cap) a neighbour.
    assert all(near) and np.mean(hit) > 0.98


def test_bad_arguments() -> None:
    obs = observation([segment((-5, 0), (5, 0))], [0])
    with pytest.raises(ConfigError, match="raster resolution"):
        rasterize(obs, BEV, 0.0)
    with pytest.raises(ConfigError, match="line_width"):
        rasterize(obs, BEV, RES, line_width=0)
