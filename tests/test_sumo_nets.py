"""The self-built test networks of tests/sumo_nets.py have the features they are named after,
and the road reader turns each into a map."""

import gzip
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from simbench.roads.sumo import read_net
from tests.sumo_nets import BUILDERS, LANE_WIDTH_M, OLD_LANE_WIDTH_M, cached_net


def _root(path: Path) -> ET.Element:
    data = path.read_bytes()
    return ET.fromstring(gzip.decompress(data) if path.suffix == ".gz" else data)


@pytest.mark.parametrize("name", sorted(BUILDERS))
def test_every_builder_makes_a_readable_net(name, tmp_path_factory):
    path = cached_net(name, tmp_path_factory)
    assert path.is_file() and cached_net(name, tmp_path_factory) == path
    stats = read_net(path).stats()
    assert stats["centerline"]["count"] > 0 and stats["boundary"]["count"] > 0


def test_the_nets_have_their_features(tmp_path_factory):
    def net(name: str) -> ET.Element:
        return _root(cached_net(name, tmp_path_factory))

    widths = {float(ln.get("width")) for ln in net("lane_gaps").iter("lane")}
    assert widths == {OLD_LANE_WIDTH_M}
    plain_lanes = {ln.get("id"): ln.get("shape") for ln in net("plain").iter("lane")}
    gap_lanes = {ln.get("id"): ln.get("shape") for ln in net("lane_gaps").iter("lane")}
    assert gap_lanes == plain_lanes
    assert {float(ln.get("width")) for ln in net("plain").iter("lane")} == {LANE_WIDTH_M}
    uturns = [
        c
        for c in net("uturn_dead_end").iter("connection")
        if c.get("dir") == "t" and not c.get("from").startswith(":")
    ]
    assert {(c.get("from"), c.get("to")) for c in uturns} == {
        ("ce", "ec"),
        ("cn", "nc"),
        ("cw", "wc"),
        ("cs", "sc"),
    }
    assert not [c for c in net("plain").iter("connection") if c.get("dir") == "t"]
    assert [j.get("type") for j in net("traffic_light").iter("junction") if j.get("id") == "c"] == [
        "traffic_light"
    ]
    assert len(list(net("traffic_light").iter("tlLogic"))) == 1
    assert net("lefthand").get("lefthand") == "true"
    assert _root(cached_net("gzip", tmp_path_factory)).tag == "net"
    functions = [e.get("function") for e in net("sidewalks_crossings").iter("edge")]
    assert "crossing" in functions and "walkingarea" in functions
    functions = [e.get("function") for e in net("sidewalks_no_walkingareas").iter("edge")]
    assert "crossing" not in functions and "walkingarea" not in functions
    sidewalks = [ln for ln in net("sidewalks_no_walkingareas").iter("lane") if ln.get("allow")]
    assert sidewalks and all(ln.get("allow") == "pedestrian" for ln in sidewalks)
    assert not [e for e in net("no_internal").iter("edge") if e.get("function") == "internal"]
