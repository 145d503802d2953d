"""The structure grid's statistics on cases with a known answer (`simbench.bench.structure`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simbench.bench.report import number
from simbench.bench.report_markdown import fmt, fmt_ci
from simbench.bench.structure import (
    GridSpec,
    cell_noise,
    markdown,
    paired,
    pooled,
    rates,
    report_block,
)
from simbench.errors import ConfigError


def _rows(lrpd: np.ndarray, iid: np.ndarray, none: np.ndarray) -> list[dict]:
    rows = []
    for v, values in (("lrpd", lrpd), ("iid", iid), ("none", none)):
        for e, x in enumerate(values):
            rows.append({"episode": e, "variant": v, "score": x, "collision": 0, "offroad": 0})
    return rows


def test_paired_difference_a_constant_shift_is_exact() -> None:
    base = np.linspace(0.5, 0.9, 12)
    rows = _rows(base + 0.1, base, base)
    d = paired(rows, "lrpd", "iid", np.random.default_rng(0), 0.03)["score"]
    assert d["mean"] == pytest.approx(0.1) and d["n"] == 12
    assert d["ci95"][0] == pytest.approx(0.1) and d["ci95"][1] == pytest.approx(0.1)
    # every pair differs by the same: no spread to size an n by
    assert d["n_for_half_width"] is None
    # no collision in either variant: a rate interval keeps its width at 0 events (Newcombe),
    # and the n still exists, from the upper Wilson bound of the discordance rate
    tie = paired(rows, "iid", "none", np.random.default_rng(0), 0.03)["collision"]
    assert tie["mean"] == 0.0 and tie["ci95"][0] < 0.0 < tie["ci95"][1]
    assert tie["table"] == [0, 0, 0, 12] and tie["n_for_half_width"] > 12
    zero = rates(rows, "iid", np.random.default_rng(0))["collision"]
    assert zero["ci95"][0] == 0.0 and zero["ci95"][1] > 0.2  # 0 of 12: up to ≈ 24 %


def test_paired_n_needed_follows_the_normal_formula_and_the_ci_covers() -> None:
    rng = np.random.default_rng(1)
    base = rng.uniform(0.3, 0.9, 400)
    noise = rng.normal(0.0, 0.2, 400)
    rows = _rows(base + 0.05 + noise, base, base)
    d = paired(rows, "lrpd", "iid", np.random.default_rng(0), 0.03)["score"]
    sd = float(np.std(noise, ddof=1))
    assert d["sd"] == pytest.approx(sd)
    assert d["n_for_half_width"] == math.ceil((1.96 * sd / 0.03) ** 2)
    lo, hi = d["ci95"]
    assert lo < 0.05 < hi  # the true shift is inside
    assert hi - lo == pytest.approx(2 * 1.96 * sd / math.sqrt(400), rel=0.15)


def test_rates_skip_failed_episodes() -> None:
    rows = _rows(np.array([0.2, 0.4]), np.array([0.5, 0.5]), np.array([0.1, 0.3]))
    rows.append({"episode": 2, "variant": "lrpd", "failed": "reset"})
    r = rates(rows, "lrpd", np.random.default_rng(0))
    assert r["score"]["n"] == 2 and r["score"]["mean"] == pytest.approx(0.3)


def test_cell_noise_scales_every_sigma_and_sets_the_length_scale() -> None:
    base = cell_noise("correlated", 10.0, 1.0)
    loud = cell_noise("correlated", 2.0, 4.0)
    assert loud["along_line"]["length_scale"] == 2.0
    assert loud["along_line"]["sigma_normal0"] == pytest.approx(
        4.0 * base["along_line"]["sigma_normal0"]
    )
    assert loud["white"]["sigma"] == pytest.approx(4.0 * base["white"]["sigma"])
    assert loud["rigid"]["sigma_yaw"] == pytest.approx(4.0 * base["rigid"]["sigma_yaw"])


def test_report_block_and_table_of_one_cell() -> None:
    base = np.linspace(0.5, 0.9, 6)
    rows = _rows(base + 0.1, base, base - 0.05)
    rng = np.random.default_rng(0)
    cell = {
        "scenario": "correlated",
        "length_scale": 10.0,
        "amplitude": 4.0,
        "episodes": 6,
        "rates": {v: rates(rows, v, rng) for v in ("lrpd", "iid", "none")},
        "paired": {
            f"{a}-{b}": paired(rows, a, b, rng, 0.03)
            for a, b in (("lrpd", "iid"), ("iid", "none"), ("lrpd", "none"))
        },
        "wall_s": 1.0,
    }
    block = report_block({"cells": [cell], "half_width": 0.03, "episode_s": 10.0}, number)
    assert "wall_s" not in block["cells"][0]  # nothing machine-dependent in report.json
    assert block["cells"][0]["paired"]["lrpd-iid"]["score"]["mean"] == pytest.approx(0.1)
    table = "\n".join(markdown(block, fmt, fmt_ci))
    assert "| correlated | 10 | ×4 | 6 |" in table and "+0.100 [+0.100, +0.100]" in table
    assert block["pooled"]["lrpd-iid"]["score"]["cells"] == 1 and "Pooled over the cells" in table


def test_pooled_is_the_stratified_mean_with_the_within_cell_spread() -> None:
    rng = np.random.default_rng(3)
    cells = []
    for shift in (0.1, 0.3):
        base = rng.uniform(0.4, 0.9, 50)
        rows = _rows(base + shift + rng.normal(0.0, 0.05, 50), base, base)
        contrasts = (("lrpd", "iid"), ("iid", "none"), ("lrpd", "none"))
        cells.append({"paired": {f"{a}-{b}": paired(rows, a, b, rng, 0.03) for a, b in contrasts}})
    p = pooled(cells)["lrpd-iid"]["score"]
    d = [c["paired"]["lrpd-iid"]["score"] for c in cells]
    assert p["mean"] == pytest.approx((d[0]["mean"] + d[1]["mean"]) / 2)
    assert p["mean"] == pytest.approx(0.2, abs=0.02) and p["cells"] == 2 and p["n"] == 100
    se = math.sqrt(d[0]["sd"] ** 2 / 50 + d[1]["sd"] ** 2 / 50) / 2
    assert p["ci95"][1] - p["ci95"][0] == pytest.approx(2 * 1.96 * se)
    assert pooled(cells)["iid-none"]["score"]["mean"] == 0.0
    # rates pool their 2 × 2 tables: 0 collisions in 100 pairs still has a two-sided interval
    col = pooled(cells)["lrpd-iid"]["collision"]
    assert col["mean"] == 0.0 and col["n"] == 100 and col["ci95"][0] < 0.0 < col["ci95"][1]
    assert col["ci95"][1] < 0.05


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"scenarios": ()}, "scenarios is empty"),
        ({"episodes": 1}, "episodes"),
        ({"amplitudes": (0.0,)}, "amplitude"),
        ({"half_width": 0.0}, "half_width"),
    ],
)
def test_grid_spec_is_validated(change, match) -> None:
    spec = {
        "scenarios": ("correlated",),
        "length_scales": (0.0,),
        "amplitudes": (1.0,),
        "episodes": 4,
        "episode_s": 5.0,
        **change,
    }
    with pytest.raises(ConfigError, match=match):
        GridSpec(**spec)
