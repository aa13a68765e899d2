import json
from pathlib import Path

import numpy as np
import pytest

from sim.__main__ import main
from sim.beyond import bound, paper_best
from sim.engine import trajectories
from sim.experiments import BEYOND, cell, simulator
from sim.paper import TABLE3_4
from sim.simulators import ARM_HIGH, ARM_LOW


def test_beyond_outputs(tmp_path: Path) -> None:
    assert main(["beyond", "--runs", "64", "--seed", "3", "--out", str(tmp_path), "--workers", "1",
                 "--no-progress"]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    assert set(doc["bound"]) == {"stationary", "pattern"}
    assert doc["fixed_arm"] == doc["bound"]  # players alike: the population's best arm is everyone's
    cells = doc["cells"]
    keys = {(c["simulator"], c["forced"], c["strategy"], c["min_propensity"]) for c in cells if not c["paper_best"]}
    assert keys == {(s, f, x, m) for s in ("stationary", "pattern") for f in (False, True) for x in BEYOND
                    for m in (0.0, 0.05)}
    for c in cells:
        assert {"simulator", "forced", "strategy", "min_propensity", "overall", "overall_se", "last7",
                "last7_se"} <= set(c)
        assert c["overall"] < doc["bound"][c["simulator"]] + 4 * doc["bound_detail"][c["simulator"]]["overall_se"] \
            + 4 * c["overall_se"]
    assert sum(c["paper_best"] for c in cells) == 2
    report = (tmp_path / "report.md").read_text()
    assert "Price of the floor" in report and "vs bound" in report and "population-best fixed arm" in report


def test_paper_best_is_the_printed_maximum() -> None:
    for sim in ("stationary", "pattern"):
        forced, strategy, printed = paper_best(sim)
        assert printed == max(v[0] for k, v in TABLE3_4.items() if k[0] == sim)
        assert TABLE3_4[(sim, forced, strategy)][0] == printed


def test_bound_plays_the_best_arm_on_the_engine_streams() -> None:
    sim = simulator("pattern")
    b = bound(sim, 5, 300)
    steps, adjust = sim.streams(5, np.arange(300))
    best = int(np.argmax(ARM_LOW + ARM_HIGH))
    rewards = np.stack([sim.rewards(steps[t], adjust[t], np.full(300, best)) for t in range(steps.shape[0])])
    np.testing.assert_allclose(b.overall, rewards.mean(), rtol=1e-12)
    # every strategy's mean reward is below it on the same runs (the best arm each day)
    tr = trajectories(cell("thompson_reg", sim, False, min_propensity=0.05), 5, np.arange(300))
    assert tr.rewards.mean() < b.overall
    assert (tr.probabilities >= 0.05).all()


@pytest.mark.slow
def test_beyond_reports_what_offline_spells_cost(tmp_path: Path) -> None:
    assert main(["beyond", "--runs", "64", "--seed", "3", "--out", str(tmp_path), "--workers", "1",
                 "--no-progress", "--offline-share", "0.1", "--spell-days", "3"]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    plain = [c for c in doc["cells"] if not c["offline_share"]]
    offline = [c for c in doc["cells"] if c["offline_share"] == 0.1]
    assert len(plain) == len(offline) == 34 and all(c["spell_days"] == 3 for c in offline)
    key = ("simulator", "forced", "strategy", "min_propensity", "paper_best")
    assert {tuple(c[k] for k in key) for c in plain} == {tuple(c[k] for k in key) for c in offline}
    assert any(a["overall"] != b["overall"] for a, b in zip(plain, offline, strict=True))
    report = (tmp_path / "report.md").read_text()
    assert "## Offline spells" in report and report.count("| stationary |") >= 17
