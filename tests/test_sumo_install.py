"""The SUMO installation (`simbench.sumo_install`) and the one SUMO command line."""

from __future__ import annotations

import os
from importlib import metadata
from pathlib import Path

import pytest

from simbench.errors import MissingDependencyError
from simbench.sumo_install import package_sumo_home, sumo_env, sumo_tool, sumo_version
from simbench.traffic.sumo_connection import sumo_command


@pytest.mark.parametrize("name", ["sumo", "netconvert", "netgenerate"])
def test_programs_come_from_the_eclipse_sumo_package(name):
    home = package_sumo_home()
    assert home is not None
    path = Path(sumo_tool(name))
    assert path == home / "bin" / name and os.access(path, os.X_OK)


def test_a_missing_program_is_a_missing_dependency(monkeypatch):
    monkeypatch.setenv("PATH", "")
    with pytest.raises(MissingDependencyError, match="no-such-sumo-tool was not found"):
        sumo_tool("no-such-sumo-tool")


def test_children_get_a_sumo_home(monkeypatch):
    monkeypatch.delenv("SUMO_HOME", raising=False)
    assert sumo_env()["SUMO_HOME"] == str(package_sumo_home())
    monkeypatch.setenv("SUMO_HOME", "/elsewhere")
    assert sumo_env()["SUMO_HOME"] == "/elsewhere"


def test_the_version_names_each_package_unless_they_agree():
    versions = {d: metadata.version(d) for d in ("eclipse-sumo", "libsumo")}
    if len(set(versions.values())) == 1:
        assert sumo_version() == versions["libsumo"]
    else:
        assert sumo_version() == ", ".join(f"{d} {v}" for d, v in versions.items())


def test_the_command_line_states_the_collision_action():
    cmd = sumo_command(
        "net.xml",
        step_length=0.1,
        seed=7,
        time_to_teleport=-1.0,
        lane_change_duration=2.0,
        collision_action="none",
    )
    options = dict(zip(cmd[1::2], cmd[2::2]))
    assert cmd[0] == "sumo" and len(cmd) % 2 == 1
    assert options["--net-file"] == "net.xml" and options["--seed"] == "7"
    assert options["--step-length"] == "0.1" and options["--time-to-teleport"] == "-1"
    assert options["--collision.action"] == "none"
    with pytest.raises(ValueError, match="collision_action"):
        sumo_command(
            "net.xml",
            step_length=0.1,
            seed=7,
            time_to_teleport=-1.0,
            lane_change_duration=2.0,
            collision_action="explode",
        )
