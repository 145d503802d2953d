"""Config loading, registries, scene persistence and CLI error handling."""

from dataclasses import dataclass, field

import numpy as np
import pytest

from simbench.cli import main
from simbench.config import check_range, from_dict
from simbench.errors import ConfigError, RegistryError
from simbench.registry import Registry
from simbench.scenario import scenario_from_dict
from simbench.traffic import Scene, Tracks
from tests.test_geometry_patch import _straight_map


@dataclass(frozen=True)
class Inner:
    sigma: float = 0.1

    def __post_init__(self):
        check_range("noise.white.sigma", self.sigma, 0.0, 10.0)


@dataclass(frozen=True)
class Outer:
    white: Inner = field(default_factory=Inner)
    rho: float = 0.5
    kinds: tuple[str, ...] = ("a",)


def test_from_dict_nested_and_errors():
    cfg = from_dict(Outer, {"white": {"sigma": 2}, "kinds": ["x", "y"]}, "noise")
    assert cfg.white.sigma == 2.0 and cfg.kinds == ("x", "y")
    with pytest.raises(ConfigError, match=r"unknown key 'sigm' in \[noise.white\]"):
        from_dict(Outer, {"white": {"sigm": 2}}, "noise")
    with pytest.raises(ConfigError, match=r"noise.white.sigma = -1.0 is out of range"):
        from_dict(Outer, {"white": {"sigma": -1}}, "noise")
    with pytest.raises(ConfigError, match="noise.rho must be a number"):
        from_dict(Outer, {"rho": "high"}, "noise")


def test_registry_rejects_unknown_and_duplicates():
    reg: Registry[int] = Registry("widget")
    reg.add("a", 1)
    with pytest.raises(RegistryError, match="duplicate widget name 'a'"):
        reg.add("a", 2)
    with pytest.raises(RegistryError, match="unknown widget 'b'; known: a"):
        reg.get("b")


def test_scenario_rejects_unknown_tables():
    s = scenario_from_dict({"road": {"source": "sumo", "sumo": {"generator": "grid"}}})
    assert s.road.source == "sumo" and s.road.params == {"generator": "grid"}
    with pytest.raises(ConfigError, match="unknown table or key 'roads'"):
        scenario_from_dict({"roads": {}})
    with pytest.raises(ConfigError, match="unknown key 'procedural'"):
        scenario_from_dict({"road": {"source": "sumo", "procedural": {}}})
    with pytest.raises(ConfigError, match="patch.num_points"):
        scenario_from_dict({"patch": {"num_points": 1}})


def _scene() -> Scene:
    t = np.arange(30) * 0.1
    pos = np.stack(
        [np.stack([10 * t, np.full_like(t, 3.5)], -1), np.stack([5 * t, -3.5 + 0 * t], -1)]
    )
    tracks = Tracks(
        ids=("ego", "car"),
        position=pos,
        heading=np.zeros((2, 30)),
        velocity=np.stack([np.tile([10.0, 0.0], (30, 1)), np.tile([5.0, 0.0], (30, 1))]),
        size=np.array([[4.5, 1.9], [4.0, 1.8]]),
        agent_type=np.zeros(2, np.int8),
        valid=np.ones((2, 30), bool),
    )
    return Scene(_straight_map(), tracks, ego_index=0, metadata={"seed": 3})


def test_scene_round_trip_is_byte_identical(tmp_path):
    scene = _scene()
    scene.save(tmp_path / "a.npz")
    loaded = Scene.load(tmp_path / "a.npz")
    loaded.save(tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    np.testing.assert_array_equal(loaded.tracks.position, scene.tracks.position)
    assert loaded.road_map.stats() == scene.road_map.stats()
    assert loaded.road_map.drivable_area.equals(scene.road_map.drivable_area)
    assert loaded.metadata == {"seed": 3}


def test_tracks_shape_validation():
    with pytest.raises(ConfigError, match="tracks.heading must have shape"):
        Tracks(
            ("a",),
            np.zeros((1, 5, 2)),
            np.zeros((1, 4)),
            np.zeros((1, 5, 2)),
            np.ones((1, 2)),
            np.zeros(1, np.int8),
            np.ones((1, 5), bool),
        )


@pytest.mark.parametrize(
    "argv, message",
    [
        (["roads", "stats", "--source", "no-such-source"], "unknown road source 'no-such-source'"),
        (["roads", "show", "--out", "/no/such/dir/a.png"], "output directory does not exist"),
        (["roads", "stats", "--scenario", "/no/such.toml"], "config file not found"),
        (["roads", "stats", "--param", "novalue"], "--param expects KEY=VALUE"),
    ],
)
def test_cli_user_errors_exit_2_with_one_line(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_cli_malformed_toml(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[road\nsource = 1")
    assert main(["roads", "stats", "--scenario", str(bad)]) == 2
    assert "malformed TOML" in capsys.readouterr().err
