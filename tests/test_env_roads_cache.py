"""The env's per-process road cache: one build per road, a changed network file read again."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from simbench.env.backends.roads import cached_build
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


def test_a_rollout_journal_refuses_a_changed_network(tmp_path: Path) -> None:
    from simbench.env.rollouts.journal import RolloutJournal, rollout_fingerprint
    from simbench.env.rollouts.rollout import RolloutSpec
    from simbench.errors import ConfigError

    net = tmp_path / "city.net.xml"
    shutil.copy(build_plain(tmp_path / "a"), net)
    scenario = tmp_path / "city.toml"
    scenario.write_text(
        '[road]\nsource = "sumo"\n[road.sumo]\ngenerator = "file"\nnet_file = "city.net.xml"\n'
    )
    spec = RolloutSpec(variants=(("gt", {"map_estimator": "oracle"}),),
                       env_config={"scenario": str(scenario)})  # fmt: skip
    first = rollout_fingerprint(spec)
    assert list(first["inputs"]) == [str(net.resolve())]  # relative to the scenario file
    RolloutJournal.open(tmp_path / "run.progress.jsonl", first)
    shutil.copy(build_lefthand(tmp_path / "b"), net)
    second = rollout_fingerprint(spec)
    assert second["inputs"] != first["inputs"]
    with pytest.raises(ConfigError):
        RolloutJournal.open(tmp_path / "run.progress.jsonl", second)
    # built-in roads read no file: their fingerprint has no inputs
    assert "inputs" not in rollout_fingerprint(RolloutSpec(variants=(("gt", {}),)))
