"""Resumable rollouts (issue 16): `simbench rollout --out` journals every finished episode; a
killed run started again runs only the missing episodes and writes the same bytes."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from simbench.cli import main
from simbench.env.rollouts.journal import journal_path

SMALL = [
    "-p", 'road_source="procedural"', "-p", "road_params={num_blocks=2}", "-p", "road_seed=0",
    "-p", "traffic={warmup_s=3.5, insertion_rate=1.0}", "-p", "max_agents=4",
    "-p", "max_map_elements=8", "-p", "map_rank=2", "-p", "num_modes=2",
]  # fmt: skip
EPISODES = 4


def _argv(out: Path, *extra: str) -> list[str]:
    return ["rollout", "--episodes", str(EPISODES), "--episode-s", "1.0", "--json",
            "--map-source", "oracle", "--map-source", "observation-iid", *SMALL, "--out",
            str(out), *extra]  # fmt: skip


@pytest.mark.slow
def test_a_killed_rollout_resumes_to_the_bytes_of_an_uninterrupted_one(tmp_path, capsys):
    whole = tmp_path / "whole.json"
    table = tmp_path / "whole.csv"
    assert main(_argv(whole, "--csv", str(table))) == 0
    assert not journal_path(whole).exists()  # removed once the results are written
    episodes = json.loads(whole.read_text())["episodes"]
    with open(table, newline="") as f:
        rows = list(csv.DictReader(f))  # the tidy table: one row per episode and variant
    assert len(rows) == len(episodes) == 2 * EPISODES
    for row, ep in zip(rows, episodes, strict=True):
        assert (int(row["episode"]), row["variant"]) == (ep["episode"], ep["variant"])
        for key in ("score", "collision", "progress_m"):
            assert (float(row[key]) if row[key] else None) == ep.get(key)

    resumed = tmp_path / "resumed.json"
    journal = journal_path(resumed)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "simbench", *_argv(resumed)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.monotonic() + 1800  # a generous cap: a loaded machine is slow
    while time.monotonic() < deadline and proc.poll() is None:
        if journal.exists() and journal.read_bytes().count(b"\n") >= 2:  # header + 1 episode
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    finished = journal.read_bytes().count(b"\n") - 1
    assert 1 <= finished < EPISODES and not resumed.exists()
    with open(journal, "ab") as f:
        f.write(b'{"episode": 3, "rows": [{"vari')  # torn by the kill: dropped, run again

    capsys.readouterr()
    assert main(_argv(resumed)) == 0
    assert resumed.read_bytes() == whole.read_bytes()
    assert not journal.exists()


def test_a_journal_of_another_rollout_is_a_one_line_error(tmp_path, capsys):
    out = tmp_path / "r.json"
    journal_path(out).write_text('{"fingerprint": {"seed": 99}}\n')
    capsys.readouterr()
    assert main(_argv(out)) == 2
    err = capsys.readouterr().err.strip()
    assert "journal of a rollout with a different" in err and err.count("\n") == 0
