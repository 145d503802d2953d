"""Road maps of real-city style networks (issue 15), on the self-built nets of
tests/sumo_nets.py: lanes with gaps between them, caching of file networks, crops."""

import pytest
import shapely

from simbench.roads import MapClass
from simbench.roads.sumo import read_net
from tests.sumo_nets import LANE_WIDTH_M, build_plain, cached_net, narrow_lanes


def _counts(road_map) -> dict[str, int]:
    return {name: s["count"] for name, s in road_map.stats().items()}


def _assert_dividers_on_the_road(road_map) -> None:
    """Dividers lie in the gaps between lanes: a gap left open shows as a divider off the
    drivable area (up to the 0.01 m rounding of the lane ends)."""
    area = road_map.drivable_area.buffer(0.01)
    for el in road_map.by_class(MapClass.DIVIDER):
        assert area.contains(shapely.LineString(el.points)), el.id


def test_lane_gaps_leave_no_boundary_inside_a_carriageway(tmp_path_factory):
    plain = read_net(cached_net("plain", tmp_path_factory))
    gaps = read_net(cached_net("lane_gaps", tmp_path_factory))
    assert _counts(gaps) == _counts(plain)
    # One ring around the whole junction, no holes: no sliver between lanes.
    assert len(gaps.by_class(MapClass.BOUNDARY)) == 1
    assert shapely.get_num_interior_rings(gaps.drivable_area) == 0
    # The area is the gapless one less the 0.05 m that each outer lane border moved in.
    outer = plain.drivable_area.difference(gaps.drivable_area)
    assert gaps.drivable_area.difference(plain.drivable_area).area < 0.5
    assert outer.area == pytest.approx(0.05 * plain.drivable_area.exterior.length, rel=0.15)
    _assert_dividers_on_the_road(gaps)


@pytest.mark.parametrize("width", [3.25, 3.1, 3.05])
def test_gaps_up_to_the_divider_tolerance_are_closed(width, tmp_path):
    plain = build_plain(tmp_path)
    road_map = read_net(narrow_lanes(plain, tmp_path / "narrow.net.xml", width))
    assert _counts(road_map) == _counts(read_net(plain))
    assert len(shapely.get_parts(road_map.drivable_area)) == 1
    assert road_map.drivable_area.contains(shapely.Point(-40.0, 0.0))
    _assert_dividers_on_the_road(road_map)
    assert shapely.get_num_interior_rings(road_map.drivable_area) == 0


def test_a_median_wider_than_the_tolerance_stays_outlined(tmp_path):
    # 0.6 m between the two directions' 2.7 m lanes is a median strip: the boundary outlines
    # it and no direction divider is drawn (the lane dividers of each edge stay).
    plain = build_plain(tmp_path)
    wide = read_net(narrow_lanes(plain, tmp_path / "median.net.xml", LANE_WIDTH_M - 0.6))
    ids = {el.id for el in wide.by_class(MapClass.DIVIDER)}
    assert ids == {el.id for el in read_net(plain).by_class(MapClass.DIVIDER) if "_" in el.id}
    # The west arm runs along y = 0, between its two directions.
    assert not wide.drivable_area.contains(shapely.Point(-40.0, 0.0))
    assert read_net(plain).drivable_area.contains(shapely.Point(-40.0, 0.0))
