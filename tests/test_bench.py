"""`simbench bench` without running it: journal, presets, report schema, intervals, bad input."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from simbench.bench.closed_loop import compact, map_source, shared_env_config, variant_env_config
from simbench.bench.journal import JOURNAL_NAME, StageJournal, spec_hash
from simbench.bench.presets import MAP_MATTERS_VARIANTS, PRESETS, get_preset, public_presets
from simbench.bench.reference import model_card
from simbench.bench.report import number, validate_report
from simbench.bench.stages import (
    bench_scenario,
    derive_seed,
    map_predictor_config,
    mapper_config,
    predictor_config,
)
from simbench.cli import main
from simbench.config import first_difference
from simbench.env.rollouts.rollout import REPORTED
from simbench.errors import ConfigError, DataError, InputFileError


def run_cli(args: list[str], capsys) -> tuple[int, str]:
    try:
        code = main(args)
    except SystemExit as stop:  # refused by the argument parser itself
        code = stop.code
    return code, capsys.readouterr().err


def assert_one_line_error(code: int, err: str, pattern: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("simbench: error: ") and pattern in lines[0], err


# --- journal --------------------------------------------------------------------------------
def test_journal_records_stages_and_survives_reopen(tmp_path: Path) -> None:
    root = tmp_path / "out"
    j = StageJournal.open(root, {"preset": "test", "seed": 1})
    work = j.begin("eval/x", "h1", resumable=False)
    work.parent.mkdir(parents=True, exist_ok=True)
    work.write_text("result")
    j.finish("eval/x", "h1", "eval/x.json", {"n": 1})
    assert (root / "eval/x.json").read_text() == "result"
    assert not work.exists()
    again = StageJournal.open(root, {"preset": "test", "seed": 1})
    assert again.is_done("eval/x", "h1", "eval/x.json")
    assert not again.is_done("eval/x", "h2", "eval/x.json")  # another spec: redo
    (root / "eval/x.json").unlink()
    assert not again.is_done("eval/x", "h1", "eval/x.json")  # output gone: redo


def test_journal_keeps_resumable_work_only_for_the_same_spec(tmp_path: Path) -> None:
    j = StageJournal.open(tmp_path / "out", {"preset": "test", "seed": 0})
    work = j.begin("mapper/lrpd", "h1", resumable=True)
    work.mkdir()
    (work / "checkpoint").write_text("partial")
    kept = j.begin("mapper/lrpd", "h1", resumable=True)
    assert (kept / "checkpoint").read_text() == "partial"
    fresh = j.begin("mapper/lrpd", "h2", resumable=True)
    assert not fresh.exists()


def test_journal_refuses_another_preset_or_seed(tmp_path: Path) -> None:
    StageJournal.open(tmp_path, {"preset": "test", "seed": 0})
    with pytest.raises(DataError, match="seed = 0, not 5"):
        StageJournal.open(tmp_path, {"preset": "test", "seed": 5})
    with pytest.raises(DataError, match="preset = 'test', not 'quick'"):
        StageJournal.open(tmp_path, {"preset": "quick", "seed": 0})


def test_journal_refuses_foreign_and_unwritable_directories(tmp_path: Path) -> None:
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(InputFileError, match="holds no bench journal"):
        StageJournal.open(tmp_path / "foreign", {"preset": "test", "seed": 0})
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputFileError, match="not a directory"):
        StageJournal.open(tmp_path / "file", {"preset": "test", "seed": 0})
    with pytest.raises(InputFileError, match="not writable"):
        StageJournal.open(tmp_path / "file" / "sub", {"preset": "test", "seed": 0})


def test_corrupted_journal_is_a_one_line_error(tmp_path: Path) -> None:
    StageJournal.open(tmp_path, {"preset": "test", "seed": 0})
    (tmp_path / JOURNAL_NAME).write_text("{not json")
    with pytest.raises(DataError, match="unreadable bench journal"):
        StageJournal.open(tmp_path, {"preset": "test", "seed": 0})


def test_spec_hash_is_order_independent_and_sensitive() -> None:
    assert spec_hash({"a": 1, "b": [1, 2]}) == spec_hash({"b": [1, 2], "a": 1})
    assert spec_hash({"a": 1}) != spec_hash({"a": 1.5})


# --- presets and configs --------------------------------------------------------------------
def test_presets_and_unknown_preset() -> None:
    assert public_presets() == ["quick", "default", "paper"]
    assert PRESETS["test"].hidden
    with pytest.raises(ConfigError, match="unknown preset 'huge'; choose one of quick"):
        get_preset("huge")


def test_configs_apply_the_preset_overrides() -> None:
    p = get_preset("quick")
    cfg = mapper_config(p, "lrpd")
    assert cfg.model.head == "lrpd"
    assert cfg.model.d_model == p.mapper_model["d_model"]
    assert cfg.train.epochs == p.mapper_train["epochs"]
    assert cfg.train.num_threads == p.threads
    pred = predictor_config(p, "lrpd", seed=7)
    assert pred.model.map_rank == cfg.model.rank  # the LRPD factor's columns must line up
    # the Gaussian heads' maps enter through the gauge-invariant covariance features
    assert pred.model.map_uncertainty == "invariant"
    assert pred.model.map_encoder == "segments" and pred.model.lane_anchor
    assert predictor_config(p, "gt", seed=7).model.map_uncertainty == "none"
    assert pred.train.seed == 7
    # the map-matters predictors: the preset's overrides, then their own
    mm = map_predictor_config(p, "observation-diag", seed=7)
    assert mm.model.map_uncertainty == "invariant"
    assert mm.model.embed_dim == p.predictor_model["embed_dim"]
    assert mm.model.max_agents == p.map_predictor_model["max_agents"]
    assert mm.train.epochs == p.map_predictor_train["epochs"]
    assert mm.train.seed == 7


def test_bench_scenario_overrides_only_what_it_says() -> None:
    p = get_preset("test")
    sc = bench_scenario(p, scenes=3, seed=11, length_scale=2.5)
    assert sc.dataset.scenes == 3 and sc.seed == 11
    assert sc.noise["along_line"]["length_scale"] == 2.5
    assert sc.traffic.params["duration_s"] == p.scene_s
    assert sc.road.params["num_blocks"] == p.num_blocks
    base = bench_scenario(p, scenes=3, seed=11)
    assert base.noise["along_line"]["length_scale"] == 10.0  # the correlated scenario's ℓ
    wide = bench_scenario(p, scenes=3, seed=11, bev=p.map_patch)
    bev = wide.patch.bev
    assert (bev.x_min, bev.x_max, bev.y_min, bev.y_max) == p.map_patch
    assert wide.noise == base.noise and wide.road == base.road


def test_derived_seeds_are_stable_and_distinct() -> None:
    # The values the bench's datasets and reference models were made with, whatever the
    # process (no `hash()`, which Python salts per process): a change would silently make
    # other datasets and refuse every reference.
    assert derive_seed(0, "data/val") == 3491342375
    assert derive_seed(1, "data/val") == 2924799375
    assert derive_seed(0, "data/sweep") == 1295517402
    seeds = {derive_seed(s, label) for s in (0, 1) for label in ("data/val", "data/sweep")}
    assert len(seeds) == 4


# --- report schema --------------------------------------------------------------------------
def _row(m_ap: float, nll: float | None) -> dict:
    keys = ("nll", "cov_only_nll", "coverage90", "ks", "energy_score", "mean_error_to_noise")
    return {"mAP": m_ap, **{k: None if nll is None else nll for k in keys}}


def _report() -> dict:
    pm = {"ego": 1.0, "all": 2.0}
    pt = {**pm, "turning": 3.0}
    loop = {"collision_rate": 0.0, "offroad_rate": 0.5, "score": 0.7, "episodes": 2}
    return {
        "mapping": {
            "det": {**_row(0.1, None), "energy_score": 1.0, "mean_error_to_noise": 1.1},
            "iid-laplace": _row(0.2, 3.0),
            "lrpd": _row(0.3, 2.0),
        },
        "mapping_reference": {
            "observation": {
                "mAP": 0.97,
                "nll_true": -60.0,
                "nll_diagonal": -8.0,
                "nll_lrpd": -58.0,
                "ks_true": 0.01,
                "ks_diagonal": 0.4,
                "coverage90_true": 0.9,
                "coverage90_diagonal": 0.7,
            }
        },
        "prediction": {
            v: {"minADE6": pm, "minFDE6": pm, "MR": pm}
            for v in ("none", "gt", "det", "iid-laplace", "lrpd", "constant_velocity")
        },
        "map_matters": {
            "rows": {
                v: {"minADE6": dict(pt), "minFDE6": dict(pt)}
                for v in (*MAP_MATTERS_VARIANTS, "gt-shift", "gt-wrong", "constant_velocity")
            },
            "gt_gain_percent": {"minADE6": dict(pt), "minFDE6": dict(pt)},
            "count": {"ego": 3, "all": 9, "turning": 2},
        },
        "closed_loop": {v: dict(loop) for v in ("gt", "det", "iid-laplace", "lrpd")},
        "sweep": [{"length_scale": 0.0}],
        "structure": {
            "cells": [
                {
                    "scenario": "correlated",
                    "length_scale": 10.0,
                    "amplitude": 1.0,
                    "episodes": 2,
                    "rates": {v: {} for v in ("lrpd", "iid", "none")},
                    "paired": {},
                }
            ],
            "pooled": {},
            "half_width": 0.03,
            "episode_s": 1.5,
        },
        "preset": "test",
        "seed": 0,
    }


def test_validate_report_accepts_the_schema_and_rejects_deviations() -> None:
    validate_report(_report())
    bad = []
    r = _report()
    r["extra"] = 1
    bad.append(r)
    r = _report()
    r["mapping"]["lrpd"]["nll"] = None  # only det may lack a density
    bad.append(r)
    r = _report()
    del r["mapping_reference"]["observation"]["nll_true"]  # the sensor's rows are required
    bad.append(r)
    r = _report()
    del r["prediction"]["constant_velocity"]
    bad.append(r)
    r = _report()
    del r["prediction"]["none"]  # Table II's no-map row is part of the schema
    bad.append(r)
    r = _report()
    r["closed_loop"]["gt"]["episodes"] = 0
    bad.append(r)
    r = _report()
    r["prediction"]["gt"]["MR"] = {"ego": 1.0}
    bad.append(r)
    r = _report()
    del r["map_matters"]["rows"]["none"]  # Table II(a)'s no-map row too
    bad.append(r)
    r = _report()
    del r["structure"]["cells"][0]["rates"]["none"]  # Table IV's uncertainty-blind control
    bad.append(r)
    r = _report()
    r["map_matters"]["rows"]["gt"]["minADE6"]["turning"] = float("nan")
    bad.append(r)
    for r in bad:
        with pytest.raises(DataError, match="report.json schema"):
            validate_report(r)


def test_number_rounds_and_drops_non_finite() -> None:
    assert number(0.123456789) == 0.123457
    assert number(float("nan")) is None and number(None) is None
    assert number(3) == 3 and isinstance(number(True), int)


# --- closed loop ----------------------------------------------------------------------------
def test_closed_loop_variants_and_compact_summary() -> None:
    from simbench.env.rollouts.rollout import RolloutSpec, summarize

    p = get_preset("test")
    assert map_source(p, "gt") == "oracle" and map_source(p, "lrpd") == "observation-lrpd"
    cfg = variant_env_config(p, "iid-laplace", Path("runs/pred"), None)
    assert cfg["map_uncertainty"] == "diag" and cfg["predictor_run"] == "runs/pred"
    shared = shared_env_config(p, map_rank=2, length_scale=3.0)
    assert shared["noise"]["along_line"]["length_scale"] == 3.0 and shared["map_rank"] == 2
    spec = RolloutSpec(variants=(("iid-laplace", {}), ("lrpd", {})), episodes=2, seed=3)
    rows = [
        {"variant": v, "episode": e, "reason": "time_limit", **dict.fromkeys(REPORTED, 0.5)}
        for e in range(2)
        for v in ("iid-laplace", "lrpd")
    ]
    rows[3]["collision"], rows[3]["score"], rows[3]["reason"] = 1.0, 0.0, "collision"
    summary = summarize(rows, spec, baseline="iid-laplace")["variants"]
    lrpd = compact(summary["lrpd"], "iid-laplace")
    assert lrpd["episodes"] == 2 and lrpd["collision_rate"] == 0.75
    assert lrpd["collision_rate_ci95"][0] <= 0.75 <= lrpd["collision_rate_ci95"][1]
    assert lrpd["minus_iid-laplace"]["score"]["mean"] == pytest.approx(-0.25)
    assert lrpd["reasons"] == {"collision": 1, "time_limit": 1}
    assert compact(summary["iid-laplace"], "iid-laplace")["minus_iid-laplace"] == {}


# --- references -----------------------------------------------------------------------------
def test_first_difference_names_the_key_path() -> None:
    a = {"config": {"model": {"d_model": 32, "rank": 6}}, "seed": 0}
    b = copy.deepcopy(a)
    assert first_difference(a, b) is None
    b["config"]["model"]["rank"] = 4
    assert first_difference(a, b) == "config.model.rank"
    assert first_difference({"x": [1, 2]}, {"x": [1, 3]}) == "x[1]"


def test_model_card_names_the_command_and_metrics() -> None:
    meta = {
        "name": "mapper-lrpd",
        "preset": "quick",
        "description": "The lrpd head.",
        "command": "simbench bench --preset quick --seed 0 --make-reference",
        "simbench_version": "0.1.0",
        "recipe": {"train_data": {"scenario": {"name": "correlated", "seed": 5,
                                               "dataset": {"scenes": 12}}}},
        "recipe_sha256": "ab" * 32,
        "weights_sha256": "cd" * 32,
        "weights_bytes": 1234,
        "metrics": {"mAP": 0.25, "nll": None},
        "validation": "bench seed 0, 100 keyframes",
    }  # fmt: skip
    card = model_card(meta)
    assert "simbench bench --preset quick --seed 0 --make-reference" in card
    assert "| mAP | 0.2500 |" in card and "| nll | n/a |" in card
    assert "12 scenes" in card


# --- bad input through the CLI --------------------------------------------------------------
def test_cli_unknown_preset(capsys, tmp_path: Path) -> None:
    code, err = run_cli(["bench", "--preset", "huge", "--out", str(tmp_path / "o")], capsys)
    assert_one_line_error(code, err, "unknown preset 'huge'")


def test_cli_unwritable_out(capsys, tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    out = tmp_path / "file" / "bench"
    code, err = run_cli(["bench", "--preset", "test", "--out", str(out)], capsys)
    assert_one_line_error(code, err, "is below the file")


def test_cli_missing_reference_for_quick(capsys, tmp_path: Path) -> None:
    args = ["bench", "--preset", "quick", "--out", str(tmp_path / "o")]
    code, err = run_cli([*args, "--reference-dir", str(tmp_path / "none")], capsys)
    assert_one_line_error(code, err, "missing reference checkpoint")
    assert "--make-reference" in err
    assert not (tmp_path / "o").exists()  # refused before touching the disk


def test_cli_bad_seed_and_device(capsys, tmp_path: Path) -> None:
    code, err = run_cli(
        ["bench", "--preset", "test", "--seed", "-1", "--out", str(tmp_path)], capsys
    )
    assert_one_line_error(code, err, "--seed: must be an integer >= 0")
    code, err = run_cli(
        ["bench", "--preset", "test", "--device", "tpu9", "--out", str(tmp_path / "d")], capsys
    )
    assert_one_line_error(code, err, "--device")


def test_two_benches_never_share_an_out_directory(tmp_path: Path) -> None:
    from simbench.bench.journal import locked
    from simbench.bench.runner import run_bench

    with locked(tmp_path / "out"), pytest.raises(DataError, match="another `simbench bench`"):
        run_bench("test", tmp_path / "out", reference_root=tmp_path / "none", log=print)


def test_prediction_rows_report_best_of_k_not_the_most_probable_mode() -> None:
    from simbench.bench.report import _prediction_row

    cell = {"ego": 1.0, "all": 2.0}
    worse = {"ego": 5.0, "all": 6.0}
    r = {"minADE1": worse, "minADE6": cell, "minFDE1": worse, "minFDE6": cell, "MR": cell}
    row = _prediction_row(r)
    assert row["minADE6"] == cell and row["minFDE6"] == cell
