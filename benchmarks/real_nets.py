"""Every self-built test network of tests/sumo_nets.py through the whole toolchain (issue 15).

For each network: map counts per class and the parse time (first read, then the cached
read), `simbench generate` wall time for a small dataset on it (SUMO traffic), the
`simbench inspect` exactness result, and the oracle-map closed-loop `simbench rollout`
(collision and off-road rates over the episodes, failed episodes, end reasons), both with
traffic of --density vehicles per lane-km. The scenario
of each network names it by a path relative to the scenario file. Then the first and the
cached builds of a city-sized file network (an 840-edge netgenerate grid). Prints one JSON
object per network as it finishes, then {"nets": [...], "city_read": {...}} and, with
--table, a markdown table.

    python benchmarks/real_nets.py [--nets plain,lane_gaps] [--scenes 2] [--episodes 20]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # tests.sumo_nets: the builders live with the tests

import numpy as np  # noqa: E402

from simbench.roads.source import make_road_source  # noqa: E402
from simbench.roads.sumo import (  # noqa: E402
    SumoRoadConfig,
    read_net,
    read_net_file_cached,
    run_netgenerate,
)
from tests.sumo_nets import BUILDERS  # noqa: E402

SCENARIO = """name = "{name}"
seed = 0

[road]
source = "sumo"

[road.sumo]
generator = "file"
net_file = "{net_file}"

[traffic]
backend = "sumo"

[traffic.sumo]
duration_s = {duration}
vehicles_per_lane_km = {density}

[dataset]
scenes_per_shard = 1

[noise.white]
enabled = true
sigma = 0.03

[noise.along_line]
enabled = true
length_scale = 10.0

[noise.rigid]
enabled = true
"""


def simbench(args: list[str], timeout: float) -> tuple[subprocess.CompletedProcess[str], float]:
    """Run `python -m simbench ARGS`; (the finished process, wall seconds)."""
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "simbench", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )
    return done, round(time.perf_counter() - start, 2)


def _error(done: subprocess.CompletedProcess[str]) -> str:
    lines = [ln for ln in done.stderr.splitlines() if ln.strip()]
    return lines[-1] if lines else f"exit status {done.returncode}"


def measure(name: str, workdir: Path, args: argparse.Namespace) -> dict:
    net = BUILDERS[name](workdir / "net")
    start = time.perf_counter()
    road_map = read_net(net)
    first_s = time.perf_counter() - start
    read_net_file_cached(net)
    start = time.perf_counter()
    read_net_file_cached(net)
    cached_s = time.perf_counter() - start
    scenario = workdir / "scenario.toml"
    rel = os.path.relpath(net, scenario.parent)
    text = SCENARIO.format(name=name, net_file=rel, duration=args.duration, density=args.density)
    scenario.write_text(text)
    row: dict[str, Any] = {
        "net": name,
        "counts": {k: s["count"] for k, s in road_map.stats().items()},
        "lane_km": round(sum(ln.length for ln in road_map.lane_graph.lanes) / 1000.0, 3),
        "read_s": round(first_s, 3),
        "cached_read_s": round(cached_s, 4),
    }
    data = workdir / "data"
    gen_args = ["generate", "--scenario", str(scenario), "--out", str(data)]
    done, row["generate_s"] = simbench([*gen_args, "--scenes", str(args.scenes)], 1800)
    if done.returncode != 0:
        row["generate_error"] = _error(done)
    else:
        done, _ = simbench(["inspect", str(data), "--json"], 600)
        if done.returncode != 0:
            row["inspect_error"] = _error(done)
        else:
            report = json.loads(done.stdout)
            ex = report["exactness"]
            row["inspect"] = {
                "keyframes": report["keyframes"],
                "agents": report["counts"]["agents"],
                "exactness": ex["status"],
                "ks_pvalue": round(ex["ks_pvalue"], 4),
            }
    roll_args = ["rollout", "--scenario", str(scenario), "--map-source", "oracle"]
    roll_args += ["--episodes", str(args.episodes), "--json"]
    roll_args += ["--param", f"traffic={{vehicles_per_lane_km={args.density}}}"]
    done, row["rollout_s"] = simbench(roll_args, 3600)
    if done.returncode != 0:
        row["rollout_error"] = _error(done)
    else:
        summary = json.loads(done.stdout)
        oracle = summary["variants"]["oracle"]
        metrics = oracle["metrics"]
        row["rollout"] = {
            "episodes": metrics["collision"]["n"],
            "failed": len(summary.get("failed_episodes", {})),
            "collision": round(metrics["collision"]["mean"], 3),
            "offroad": round(metrics["offroad"]["mean"], 3),
            "reasons": oracle.get("reasons", {}),
        }
    return row


def city_read(workdir: Path) -> dict:
    """First and cached build of a city-sized net: a 15 x 15 netgenerate grid, 2 lanes per
    direction, traffic lights (840 edges)."""
    net = workdir / "grid15.net.xml"
    config = SumoRoadConfig(
        generator="grid", grid_number=15, lanes=2, junction_type="traffic_light"
    )
    run_netgenerate(config, net, 1)
    source = make_road_source("sumo", {"generator": "file", "net_file": str(net)})
    times = []
    for seed in range(3):
        start = time.perf_counter()
        source.build(workdir, np.random.default_rng(seed))
        times.append(round(time.perf_counter() - start, 4))
    return {"net": "grid15", "edges": 840, "bytes": net.stat().st_size, "build_s": times}


def table(rows: list[dict]) -> str:
    head = (
        "| net | divider | ped_crossing | boundary | centerline | read s (cached) | generate s "
        "| inspect | rollout episodes (failed) | collision | off-road | end reasons |"
    )
    out = [head, "|" + "---|" * 12]
    for r in rows:
        c = r["counts"]
        ins = r.get("inspect")
        ins_text = (
            f"{ins['exactness']} (p {ins['ks_pvalue']}, {ins['keyframes']} kf)"
            if ins
            else r.get("generate_error") or r.get("inspect_error", "")
        )
        ro = r.get("rollout")
        if ro:
            roll = [f"{ro['episodes']} ({ro['failed']})", str(ro["collision"]), str(ro["offroad"])]
            roll.append(", ".join(f"{k} {v}" for k, v in sorted(ro["reasons"].items())))
        else:
            roll = [r.get("rollout_error", ""), "", "", ""]
        cells = [
            r["net"],
            *(str(c[k]) for k in ("divider", "ped_crossing", "boundary", "centerline")),
            f"{r['read_s']} ({r['cached_read_s']})",
            str(r["generate_s"]),
            ins_text,
            *roll,
        ]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nets", default=",".join(BUILDERS), help="comma-separated builders")
    parser.add_argument("--scenes", type=int, default=2, help="scenes per dataset")
    parser.add_argument("--episodes", type=int, default=20, help="oracle rollout episodes")
    parser.add_argument("--duration", type=float, default=20.0, help="scene length, seconds")
    parser.add_argument("--density", type=float, default=20.0, help="traffic, vehicles per lane-km")
    parser.add_argument("--table", action="store_true", help="also print a markdown table")
    args = parser.parse_args()
    names = [n for n in args.nets.split(",") if n]
    unknown = [n for n in names if n not in BUILDERS]
    if unknown:
        parser.error(f"unknown net {unknown[0]!r}; choose from {', '.join(BUILDERS)}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="simbench-real-nets-") as tmp:
        for name in names:
            row = measure(name, Path(tmp) / name, args)
            print(json.dumps(row, sort_keys=True), flush=True)
            rows.append(row)
        city = city_read(Path(tmp))
    print(json.dumps({"nets": rows, "city_read": city}, sort_keys=True))
    if args.table:
        print(table(rows))


if __name__ == "__main__":
    main()
