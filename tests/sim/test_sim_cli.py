import json
import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image

from sim.__main__ import main
from sim.engine import CellResult
from sim.experiments import STRATEGIES, fig5_cells, paper_cells
from sim.report import gap, verdicts

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["reproduce", "--runs", "4096", "--seed", "2", "--out", str(out), "--workers", "1",
                 "--no-progress"]) == 0
    return out


@pytest.mark.slow
def test_results_json_schema(reproduced: Path) -> None:
    doc = json.loads((reproduced / "results.json").read_text())
    assert set(doc) == {"runs", "seed", "horizon", "cells"}
    assert (doc["runs"], doc["seed"], doc["horizon"]) == (4096, 2, 70)
    assert len(doc["cells"]) == 24
    keys = {(c["simulator"], c["forced"], c["strategy"]) for c in doc["cells"]}
    assert keys == {(s, f, x) for s in ("stationary", "pattern") for f in (False, True) for x in STRATEGIES}
    for c in doc["cells"]:
        assert set(c) == {"simulator", "forced", "strategy", "overall", "overall_se", "last7", "last7_se"}
        assert 7000 < c["overall"] < 10000 and 7000 < c["last7"] < 10500
        assert 0 < c["overall_se"] < c["last7_se"] < 100


def test_report_and_figures(reproduced: Path) -> None:
    report = (reproduced / "report.md").read_text()
    for heading in ("## Table 3", "## Table 4", "## The paper's claims", "estimated"):
        assert heading in report
    assert report.count("**holds**") + report.count("**does not hold**") >= 10
    pngs = sorted(reproduced.glob("*.png"))
    assert [p.name for p in pngs] == sorted([
        "fig1_stationary_steps.png", "fig2_pattern_steps.png", "fig3_stationary_daily.png",
        "fig4_pattern_daily.png", "fig5_ucbt_vs_ucb1.png"])
    for p in pngs:
        assert p.read_bytes()[:8] == PNG_MAGIC
        img = image.imread(p)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400
        assert img[..., :3].std() > 0.01  # not a blank canvas
    daily = json.loads((reproduced / "daily.json").read_text())
    assert len(daily["cells"]) == 26 and all(len(c["daily"]) == 70 for c in daily["cells"])


def test_table1_json(tmp_path: Path) -> None:
    out = tmp_path / "t1.json"
    assert main(["table1", "--days", "50000", "--seed", "1", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert set(doc) == {"days", "seed", "kept", "eliminated", "pvalues"}
    assert doc["eliminated"] == ["lag5"]
    assert set(doc["kept"]) == set(doc["pvalues"]) == {"lag1", "lag2", "lag3", "lag4", "lag6", "lag7"}
    assert all(p < 0.001 for p in doc["pvalues"].values())


def test_bench_json(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    assert main(["bench", "--runs", "4096", "--repeat", "1", "--workers", "1", "--strategies", "ucb1,edecr_reg",
                 "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["runs"] == 4096 and set(doc["decisions_per_s"]) == {"ucb1", "edecr_reg"}
    assert all(v > 0 for v in doc["decisions_per_s"].values())


def test_tune_picks_the_best_of_its_grid(tmp_path: Path) -> None:
    out = tmp_path / "tune.json"
    assert main(["tune", "--runs", "4096", "--simulator", "stationary", "--workers", "1", "--no-progress",
                 "--grid-c", "100,2500", "--grid-egreedy", "0.11,0.9", "--grid-edecr", "0.7", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())["simulators"]["stationary"]
    for s, entry in doc.items():
        best = max(entry["overall"], key=entry["overall"].get)
        assert float(best) == entry["best"], s
    # epsilon = 0.9 explores almost always: far below 0.11 (about 300 steps at 4096 runs, SE ~ 13).
    assert doc["egreedy"]["best"] == 0.11


def test_gap_in_combined_standard_errors() -> None:
    # se_paper = 10 * sqrt(250_000 / 1e6) = 5; combined sqrt(100 + 25).
    assert math.isclose(gap(9010.0, 10.0, 9000.0, 250_000), 10 / math.sqrt(125))


def _fake(cells: list, overall: dict[str, float]) -> list[CellResult]:
    return [CellResult(c, 1000, np.full(70, overall[c.name]), overall[c.name], 1.0,
                       overall[c.name] + (20 if c.config.forced_pulls > 1 else 0), 1.0) for c in cells]


def test_verdicts_follow_the_numbers() -> None:
    good = {"ucb1": 9000, "ucbt": 8990, "egreedy": 8980, "edecr": 8985, "egreedy_reg": 9100, "edecr_reg": 9090}
    v = {x.claim: x.holds for x in verdicts(_fake(paper_cells(), good))}
    assert v["Regression variants beat the other four strategies (stationary simulator)"]
    assert v["Forced exploration raises last-7 rewards (generally)"]
    bad = {**good, "egreedy_reg": 8950}
    v = {x.claim: x.holds for x in verdicts(_fake(paper_cells(), bad), _fake(fig5_cells(), {"ucb1_c1600": 1, "ucb1_c10000": 1}))}
    assert not v["Regression variants beat the other four strategies (pattern simulator)"]
    assert v["UCBT beats UCB1 with a poorly tuned C = 10000 (stationary)"]
