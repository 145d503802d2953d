"""`simbench bench --preset test` end to end: the report, determinism, resume, references.

The hidden `test` preset runs every real stage (SUMO scenes, mapper and predictor training,
exports, evaluation, closed-loop episodes, plots) on a few keyframes with tiny models.
"""

from __future__ import annotations

import json

import pytest

from simbench.bench import stages
from simbench.bench.journal import JOURNAL_NAME
from simbench.bench.presets import HEADS, MAP_MATTERS_VARIANTS, TABLE2_VARIANTS, get_preset
from simbench.bench.reference import REFERENCE_FILE
from simbench.bench.report import REPORT_KEYS, validate_report
from simbench.bench.runner import BenchPlan, run_bench
from simbench.cli import main
from simbench.errors import DataError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# Every test here reads one complete bench run (about a minute on 2 cores).
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    """One complete run of the test preset that also writes reference checkpoints."""
    root = tmp_path_factory.mktemp("bench")
    result = run_bench(
        "test",
        root / "out",
        seed=0,
        make_reference=True,
        reference_root=root / "reference",
        progress=False,
        log=lambda _: None,
    )
    return root, result


def test_report_schema_and_content(first_run) -> None:
    root, result = first_run
    report_dir = root / "out" / "report"
    assert not (root / "out" / ".work").exists()  # nothing half-done is left behind
    report = json.loads((report_dir / "report.json").read_text())
    assert report == result.report
    validate_report(report)
    assert tuple(sorted(report)) == tuple(sorted(REPORT_KEYS))
    assert report["preset"] == "test" and report["seed"] == 0
    preset = get_preset("test")
    # The det head has no density; the probabilistic heads have every metric.
    assert report["mapping"]["det"]["nll"] is None
    for head in ("iid-laplace", "lrpd"):
        row = report["mapping"][head]
        keys = ("nll", "cov_only_nll", "coverage90", "ks", "energy_score")
        assert all(isinstance(row[k], float) for k in keys)
        assert 0.0 <= row["coverage90"] <= 1.0 and 0.0 <= row["ks"] <= 1.0
    ref = report["mapping_reference"]["observation"]
    assert 0.0 <= ref["mAP"] <= 1.0 and ref["nll_true"] <= ref["nll_diagonal"]
    for row in report["mapping"].values():
        assert 0.0 <= row["mAP"] <= 1.0
    for v, row in report["prediction"].items():
        assert row["minFDE6"]["all"] >= 0.0 and 0.0 <= row["MR"]["ego"] <= 1.0, v
    for row in report["closed_loop"].values():
        assert row["episodes"] == preset.episodes
        assert 0.0 <= row["collision_rate"] <= 1.0 and 0.0 <= row["score"] <= 1.0
    assert [r["length_scale"] for r in report["sweep"]] == list(preset.sweep_length_scales)
    for row in report["sweep"]:
        assert set(row["closed_loop"]) == {"iid-laplace", "lrpd"}
        assert set(row["mapping"]) == set(HEADS)
    block = report["map_matters"]
    assert set(block["rows"]) == {
        *MAP_MATTERS_VARIANTS,
        "gt-shift",
        "gt-wrong",
        "constant_velocity",
    }
    assert block["count"]["all"] > 0 and block["rows"]["gt"]["minADE6"]["all"] > 0.0
    grid = report["structure"]
    cells = preset.structure.cells
    assert [(c["scenario"], c["length_scale"], c["amplitude"]) for c in grid["cells"]] == cells
    for c in grid["cells"]:
        assert c["episodes"] == preset.structure.episodes
        for v in ("lrpd", "iid", "none"):
            assert 0.0 <= c["rates"][v]["score"]["mean"] <= 1.0
        d = c["paired"]["lrpd-iid"]["score"]
        assert d["n"] == preset.structure.episodes and d["ci95"][0] <= d["mean"] <= d["ci95"][1]
    md = (report_dir / "report.md").read_text()
    titles = ("Table I", "Table II", "Table II(a)", "Table III", "Table IV", "Sweep")
    for title in (*titles, "observation-lrpd"):
        assert title in md
    pngs = ("samples.png", "sweep_nll.png", "sweep_forecast.png", "sweep_safety.png")
    for png in (*pngs, "structure_grid.png"):
        data = (report_dir / png).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000, png
        assert f"]({png})" in md


def test_reference_checkpoints_are_complete(first_run) -> None:
    root, result = first_run
    # every predictor of Table II, the no-map one and Table II(a)'s included
    names = [f"mapper-{h}" for h in HEADS] + [f"predictor-{v}" for v in TABLE2_VARIANTS]
    names += [f"predictor-map-{v}" for v in MAP_MATTERS_VARIANTS]
    assert sorted(p.name for p in result.references) == sorted(names)
    for name in names:
        ref = root / "reference" / "test" / name
        meta = json.loads((ref / REFERENCE_FILE).read_text())
        assert meta["preset"] == "test" and "--make-reference" in meta["command"]
        assert (ref / "model.safetensors").stat().st_size < 1_000_000
        card = (ref / "MODEL_CARD.md").read_text()
        assert meta["command"] in card
    # A later plan finds all of them and trains nothing.
    plan = BenchPlan(
        get_preset("test"), root / "plan", 0, "cpu", False, root / "reference", progress=False
    )
    assert sorted(plan.references) == sorted(names)
    assert "data/train" not in plan.stages and "data/map-train" not in plan.stages
    assert plan.stages["mapper/lrpd"].spec["kind"] == "reference"
    # Remaking references reuses the ones whose recipe still matches: nothing to train.
    remake = BenchPlan(
        get_preset("test"), root / "remake", 0, "cpu", True, root / "reference", progress=False
    )
    assert sorted(remake.references) == sorted(names)
    assert all(remake.stages[s].spec["kind"] == "reference" for s in ("predictor/map-gt",))


def test_mismatched_or_damaged_reference_is_refused(first_run, tmp_path, capsys) -> None:
    import shutil

    root, _ = first_run
    refs = tmp_path / "reference"
    shutil.copytree(root / "reference", refs)
    meta_path = refs / "test" / "mapper-lrpd" / REFERENCE_FILE
    meta = json.loads(meta_path.read_text())
    meta["recipe"]["config"]["model"]["d_model"] = 999
    meta["recipe_sha256"] = "0" * 64
    meta_path.write_text(json.dumps(meta))
    code = main(
        ["bench", "--preset", "test", "--out", str(tmp_path / "o"), "--reference-dir", str(refs)]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "does not match preset 'test'" in err and "config.model.d_model" in err
    weights = refs / "test" / "predictor-gt" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-8])
    shutil.rmtree(refs / "test" / "mapper-lrpd")
    with pytest.raises(DataError, match="damaged"):
        BenchPlan(get_preset("test"), tmp_path / "p", 0, "cpu", False, refs, progress=False)


def test_interrupted_run_resumes_and_reproduces_the_report(first_run, tmp_path, monkeypatch):
    """A run killed during the predictor stages resumes without redoing finished stages and
    ends with exactly the report of the uninterrupted run (which trained the same models)."""
    root, first = first_run
    out = tmp_path / "out"
    real = stages.train_predictor

    def interrupted(config, data, maps, work, progress):
        if config.name == "predictor-lrpd":
            work.mkdir(parents=True, exist_ok=True)
            raise KeyboardInterrupt
        return real(config, data, maps, work, progress)

    monkeypatch.setattr(stages, "train_predictor", interrupted)
    kwargs = {"reference_root": tmp_path / "none", "progress": False, "log": lambda _: None}
    with pytest.raises(KeyboardInterrupt):
        run_bench("test", out, seed=0, **kwargs)
    done = set(json.loads((out / JOURNAL_NAME).read_text())["stages"])
    assert {"mapper/lrpd", "predictor/gt", "predictor/iid-laplace"} <= done
    assert "predictor/lrpd" not in done and "report" not in done

    monkeypatch.setattr(stages, "train_predictor", real)
    second = run_bench("test", out, seed=0, **kwargs)
    assert set(second.skipped) == done
    assert "predictor/lrpd" in second.ran and "report" in second.ran
    again = (out / "report" / "report.json").read_bytes()
    assert again == (root / "out" / "report" / "report.json").read_bytes()
    assert json.loads(again) == first.report

    third = run_bench("test", out, seed=0, **kwargs)
    assert third.ran == [] and third.report == first.report
