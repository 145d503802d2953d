"""The env's per-process road cache: one build per road, a changed network file read again."""

from __future__ import annotations

import shutil
from pathlib import Path

from simbench.env.roads import cached_build
from simbench.roads.source import make_road_source
from tests.sumo_nets import build_lefthand, build_plain


def test_a_file_network_is_built_once_and_again_after_it_changes(tmp_path: Path) -> None:
    net = tmp_path / "city.net.xml"
    shutil.copy(build_plain(tmp_path / "a"), net)
    source = make_road_source("sumo", {"generator": "file", "net_file": str(net)})
    first = cached_build(source, 3)
    assert cached_build(source, 3) is first  # the same road: the cached build
    shutil.copy(build_lefthand(tmp_path / "b"), net)  # same path, other contents
    second = cached_build(source, 3)
    assert second is not first
    # left-hand traffic mirrors the lanes: another drivable area
    assert not second.road_map.drivable_area.equals(first.road_map.drivable_area)
