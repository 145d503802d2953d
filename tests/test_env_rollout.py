"""Paired rollouts: statistics, worker-count independence, the `simbench rollout` CLI."""

from __future__ import annotations

import json
import multiprocessing

import numpy as np
import pytest

from simbench.cli import main
from simbench.env.rollouts.rollout import (
    REPORTED,
    RolloutSpec,
    episode_seeds,
    format_table,
    jsonable,
    run_rollouts,
    summarize,
    variant_config,
)
from simbench.errors import ConfigError
from simbench.metrics.intervals import bootstrap_ci, wilson_interval

TINY = {
    "road_source": "procedural",
    "road_params": {"num_blocks": 2},
    "episode_s": 1.5,
    "traffic": {"warmup_s": 3.5, "insertion_rate": 1.0},
    "max_agents": 4,
    "max_map_elements": 12,
    "map_rank": 4,
    "num_modes": 2,
}


def test_variant_names_map_to_env_configs():
    assert variant_config("observation-iid") == {
        "map_estimator": "observation",
        "map_uncertainty": "diag",
    }
    assert variant_config("mapper:/runs/m1")["mapper_run"] == "/runs/m1"
    with pytest.raises(ConfigError, match="unknown map source 'mapper:'"):
        variant_config("mapper:")
    with pytest.raises(ConfigError, match="duplicate variants"):
        RolloutSpec(variants=(("oracle", {}), ("oracle", {})))
    a, b = episode_seeds(0, 3), episode_seeds(0, 4)
    assert a != b and a == episode_seeds(0, 3)


def test_bootstrap_and_paired_summary():
    rng = np.random.default_rng(0)
    lo, hi = bootstrap_ci(np.r_[np.zeros(50), np.ones(50)], rng)
    assert 0.38 < lo < 0.5 < hi < 0.62
    spec = RolloutSpec(variants=(("observation-iid", {}), ("observation-lrpd", {})), episodes=40)
    results = []
    for e in range(40):
        base = {**{m: 0.5 for m in REPORTED}, "collision": 0.0}
        results.append({"variant": "observation-iid", "episode": e, "reason": "time_limit", **base})
        better = {**base, "score": 0.5 + 0.1 + 0.01 * (e % 3), "collision": float(e % 10 == 0)}
        results.append(
            {"variant": "observation-lrpd", "episode": e, "reason": "time_limit", **better}
        )
    summary = summarize(results, spec)
    assert summary["baseline"] == "observation-iid" and summary["failed_episodes"] == {}
    # A simulator failure in one variant drops that episode from every variant.
    failed = [{"variant": "observation-lrpd", "episode": 40, "failed": "SUMO died"}]
    failed.append({"variant": "observation-iid", "episode": 40, "reason": "time_limit", **base})
    dropped = summarize(results + failed, RolloutSpec(variants=spec.variants, episodes=41))
    assert dropped["failed_episodes"] == {"40": "observation-lrpd: SUMO died"}
    assert dropped["variants"]["observation-iid"]["metrics"]["score"]["n"] == 40
    diff = summary["variants"]["observation-lrpd"]["paired_minus_observation-iid"]["score"]
    assert diff["mean"] == pytest.approx(0.11, abs=0.005)
    assert 0.1 <= diff["ci95"][0] <= diff["mean"] <= diff["ci95"][1] <= 0.12
    col = summary["variants"]["observation-lrpd"]["metrics"]["collision"]
    assert col["mean"] == pytest.approx(0.1) and col["n"] == 40
    assert col["ci95"] == pytest.approx(list(wilson_interval(4, 40)))
    # no collision in 40 episodes: an interval up to ≈ 9 %, not [0, 0]
    zero = summary["variants"]["observation-iid"]["metrics"]["collision"]
    assert zero["ci95"][0] == 0.0 and 0.08 < zero["ci95"][1] < 0.1
    d_col = summary["variants"]["observation-lrpd"]["paired_minus_observation-iid"]["collision"]
    assert d_col["ci95"][0] < 0.0 < 0.1 < d_col["ci95"][1]  # 4 discordant of 40 pairs
    assert "observation-lrpd" in format_table(summary)


@pytest.mark.slow
def test_rollouts_are_paired_and_identical_for_any_number_of_workers(tmp_path, capsys):
    sources = ["oracle", "observation-iid"]
    spec = RolloutSpec(
        variants=tuple((s, variant_config(s)) for s in sources),
        env_config={"scenario": "correlated", "forecaster": "constant_velocity", **TINY},
        episodes=2,
        seed=5,
    )
    one = run_rollouts(spec, workers=1)
    assert [(r["episode"], r["variant"]) for r in one] == [
        (0, "oracle"),
        (0, "observation-iid"),
        (1, "oracle"),
        (1, "observation-iid"),
    ]
    # Paired: both variants of an episode ran from the same seeds.
    assert one[0]["env_seed"] == one[1]["env_seed"] != one[2]["env_seed"]
    out = tmp_path / "roll.json"
    params = [  # TINY as TOML values
        'road_source="procedural"',
        "road_params={num_blocks = 2}",
        "traffic={warmup_s = 3.5, insertion_rate = 1.0}",
        "max_agents=4",
        "max_map_elements=12",
        "map_rank=4",
        "num_modes=2",
    ]
    argv = ["rollout", "--episodes", "2", "--workers", "2", "--seed", "5", "--episode-s", "1.5"]
    for s in sources:
        argv += ["--map-source", s]
    for p in params:
        argv += ["--param", p]
    assert main([*argv, "--json", "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed["variants"]) == set(sources) and printed["episodes"] == 2
    two = json.loads(out.read_text())["episodes"]
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]  # noqa: E731
    assert json.dumps(strip(jsonable(one)), sort_keys=True) == json.dumps(
        strip(two), sort_keys=True
    )
    assert multiprocessing.active_children() == []


def test_cli_errors_are_one_line(capsys):
    assert main(["rollout", "--map-source", "psychic", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("simbench: error: unknown map source 'psychic'") and "\n" not in err
    assert main(["rollout", "--episodes", "0"]) == 2
    assert "--episodes" in capsys.readouterr().err


def test_summary_pairs_skip_metrics_missing_in_either_episode() -> None:
    from types import SimpleNamespace

    from simbench.env.rollouts.rollout import summarize

    rows = [
        {"episode": e, "variant": v, "reason": "time_limit", **dict.fromkeys(REPORTED, 1.0)}
        for e in range(3)
        for v in ("a", "b")
    ]
    rows[1]["forecast_minADE"] = None  # episode 0 of "b" scored no forecast
    rows[2]["forecast_minADE"] = 3.0  # episode 1 of "a"
    spec = SimpleNamespace(variants=[("a", None), ("b", None)], seed=0)
    out = summarize(rows, spec, baseline="a")["variants"]
    assert out["b"]["metrics"]["forecast_minADE"]["n"] == 2
    paired = out["b"]["paired_minus_a"]["forecast_minADE"]
    assert paired["n"] == 2 and paired["mean"] == -1.0  # (1 - 3) and (1 - 1), episode 0 dropped


def _failing_first_starts(monkeypatch: pytest.MonkeyPatch, failures: int) -> list[int]:
    """Make the SUMO backend's first `failures` starts fail as a dense network's do (every
    traffic draw blocked); returns the list of start calls, for the assertions."""
    from simbench.env.backends.base import SimulatorError
    from simbench.env.backends.sumo import SumoBackend

    calls: list[int] = []
    real = SumoBackend.start

    def start(self, *args, **kwargs):
        calls.append(len(calls))
        if len(calls) <= failures:
            raise SimulatorError("no traffic draw out of 5 could start an episode (test)")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(SumoBackend, "start", start)
    return calls


def test_a_failed_first_reset_does_not_break_the_next_episode(monkeypatch):
    # Issue 15: gymnasium's passive checker kept no data from the failed first reset, and the
    # next episode's first step raised TypeError in it.
    calls = _failing_first_starts(monkeypatch, failures=1)
    spec = RolloutSpec(
        variants=(("oracle", variant_config("oracle")),),
        env_config={"scenario": "correlated", **TINY},
        episodes=2,
        seed=5,
    )
    rows = run_rollouts(spec, workers=1)
    assert len(calls) == 2
    assert "failed" in rows[0] and "failed" not in rows[1] and rows[1]["steps"] == 15
    assert summarize(rows, spec)["failed_episodes"] == {"0": f"oracle: {rows[0]['failed']}"}


def test_a_rollout_whose_every_episode_failed_is_a_one_line_error(monkeypatch, capsys, tmp_path):
    _failing_first_starts(monkeypatch, failures=10)
    argv = ["rollout", "--map-source", "oracle", "--episodes", "2", "--episode-s", "1.5"]
    argv += ["--param", 'road_source="procedural"', "--param", "road_params={num_blocks = 2}"]
    argv += ["--param", "traffic={warmup_s = 3.5, insertion_rate = 1.0}"]
    out = tmp_path / "roll.json"
    assert main([*argv, "--json", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("simbench: error: every episode failed (2 of 2)") and "\n" not in err
    assert "episode 0 (oracle): no traffic draw" in err and not out.exists()
