"""The dashboard in a real browser: headless Chromium (Debian's package) driven by Playwright
against a live server (uvicorn on loopback) holding a replayed experiment.

Signs in with the admin key, checks the charts are drawn from the report's data, the numbers shown
equal GET /experiments/{id}/report's, the evaluation form shows POST /experiments/{id}/evaluate's
result, the key stays in sessionStorage (no cookie, not in the URL), the CSP blocks other origins,
and the console stays clean; with an analyst key the study reads the same and the keys (which
the role cannot list) are hidden, with a client key the page refuses to sign in. Saves a screenshot (its path is printed; STRIDE_DASHBOARD_SCREENSHOT
names a second copy, e.g. docs/dashboard.png).
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.bandit import BanditConfig
from sim.engine import Cell
from sim.experiments import cell, simulator
from sim.harness.server import ServerProcess
from sim.replay.client import StrideClient
from sim.replay.faults import Faults
from sim.replay.runner import replay_cell

PLAYERS = 4
SEED = 20261216
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]


@pytest.fixture(scope="session")
def chromium() -> str:
    """Debian's Chromium, installed with apt-get where missing."""
    path = shutil.which("chromium")
    if path is None:
        try:
            subprocess.run(["apt-get", "install", "-y", "chromium"], check=True, capture_output=True, timeout=900)
        except (OSError, subprocess.SubprocessError) as exc:
            pytest.skip(f"BROWSER TEST NOT RUN: Debian's chromium is missing and `apt-get install -y chromium` failed: {exc}")
        path = shutil.which("chromium")
        if path is None:
            pytest.skip("BROWSER TEST NOT RUN: `apt-get install -y chromium` gave no chromium on PATH")
    return path


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    with ServerProcess() as s:
        yield s


def _cell() -> Cell:
    base = cell("egreedy_reg", simulator("pattern"), False)
    return Cell("egreedy_reg_f0.05", base.simulator,
                BanditConfig.model_validate({**base.config.model_dump(), "min_propensity": 0.05}))


@pytest.fixture(scope="module")
def experiment(server: ServerProcess) -> int:
    async def go() -> int:
        async with StrideClient(server.url, key=server.admin_key, concurrency=8) as client:
            result = await replay_cell(client, _cell(), n_players=PLAYERS, seed=SEED, faults=Faults(drop=0.15),
                                       name="dashboard study")
            return result.experiment_id

    return asyncio.run(go())


def _shows(text: str, value: float | None, digits: int) -> None:
    """``text`` is ``value`` rounded to ``digits`` decimals ("n/a" for none)."""
    if value is None:
        assert text == "n/a"
    else:
        assert abs(float(text) - value) <= 0.5 * 10**-digits + 1e-9, (text, value)


def _table(page: Any, selector: str) -> list[list[str]]:
    return page.eval_on_selector_all(
        f"{selector} tbody tr", "rows => rows.map(r => [...r.cells].map(c => c.textContent))"
    )


@pytest.mark.slow
def test_dashboard_in_chromium(chromium: str, server: ServerProcess, experiment: int, tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    admin = {"Authorization": f"Bearer {server.admin_key}"}
    report = httpx.get(f"{server.url}/experiments/{experiment}/report", headers=admin).json()
    [version] = report["versions"]
    days = version["days"]
    assert report["decisions"] > 0 and 0 < report["rewards"] < report["decisions"]
    page_response = httpx.get(f"{server.url}/dashboard")
    assert "default-src 'none'" in page_response.headers["content-security-policy"]

    console: list[str] = []
    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=chromium, headless=True, args=CHROMIUM_FLAGS,
            viewport={"width": 1280, "height": 1000},
        )
        try:
            page = context.new_page()
            page.on("console", lambda m: console.append(f"{m.type}: {m.text}") if m.type in ("error", "warning") else None)
            page.on("pageerror", lambda e: console.append(f"pageerror: {e}"))
            page.goto(f"{server.url}/dashboard")
            page.fill("#key", server.admin_key)
            page.click("#signin button")
            page.wait_for_selector("#chart-arms rect.bar")
            assert page.input_value("#experiment") == str(experiment)

            # the charts: one bar per arm and day, shares summing to 1; means and rates per day
            bars = page.eval_on_selector_all("#chart-arms rect.bar", "els => els.map(e => [+e.dataset.day, +e.dataset.arm, +e.dataset.value])")
            assert len(bars) == len(days) * len(version["arms"])
            for d in days:
                assert [v for day, _, v in bars if day == d["day"]] == pytest.approx(d["arm_shares"])
            means = page.eval_on_selector_all("#chart-steps circle.mean", "els => els.map(e => [+e.dataset.day, +e.dataset.value])")
            assert means == [[d["day"], pytest.approx(d["mean_steps"])] for d in days if d["mean_steps"] is not None]
            assert page.locator("#chart-steps line.interval").count() == len(means)
            rates = page.eval_on_selector_all("#chart-rewards circle.rate", "els => els.map(e => +e.dataset.value)")
            assert rates == pytest.approx([1 - d["missing_share"] for d in days])
            lows = page.eval_on_selector_all("#chart-propensity circle.min-propensity", "els => els.map(e => +e.dataset.value)")
            assert lows == pytest.approx([d["min_propensity"] for d in days])

            # the numbers shown equal the report's
            assert page.text_content("#summary dd[data-key=decisions]") == str(report["decisions"])
            assert page.text_content("#summary dd[data-key=rewards]") == str(report["rewards"])
            assert page.text_content("#summary dd[data-key=players]") == str(PLAYERS)
            shown_days = _table(page, "#days")
            assert len(shown_days) == len(days)
            for row, d in zip(shown_days, days, strict=True):
                assert row[:3] == [str(d["day"]), str(d["decisions"]), str(d["rewards"])]
                values = [d["missing_share"], d["mean_steps"], d["se"], *d["arm_shares"], d["min_propensity"], d["mean_propensity"]]
                digits = [3, 1, 1, *(3 for _ in d["arm_shares"]), 3, 3]
                for text, value, n in zip(row[3:], values, digits, strict=True):
                    _shows(text, value, n)
            shown_arms = _table(page, "#arms")
            assert [r[:3] for r in shown_arms] == [[a["name"], str(a["decisions"]), str(a["rewards"])] for a in report["arms"]]
            for row, a in zip(shown_arms, report["arms"], strict=True):
                _shows(row[3], a["mean_steps"], 1)
                _shows(row[4], a["se"], 1)

            # the evaluation form: the table shows the endpoint's estimates
            candidates = page.input_value("#candidates")
            page.click("#evaluate button")
            page.wait_for_selector("#evaluation tbody tr")
            body = {"candidates": json.loads(candidates), "version": version["version"]}
            evaluation = httpx.post(f"{server.url}/experiments/{experiment}/evaluate", json=body, headers=admin,
                                    timeout=60).json()
            shown = _table(page, "#evaluation")
            assert [row[0] for row in shown] == [c["name"] for c in evaluation["candidates"]]
            for row, c in zip(shown, evaluation["candidates"], strict=True):
                dr = c["dr"]
                estimate, interval = row[3].split(" [")
                low, high = interval.rstrip("]").split(", ")
                for text, value in ((estimate, dr["estimate"]), (low, dr["ci95"][0]), (high, dr["ci95"][1])):
                    _shows(text, value, 1)
            assert str(evaluation["decisions"]) in page.text_content("#evaluation-summary")

            # the key: in this tab's sessionStorage only
            assert page.evaluate("sessionStorage.getItem('stride.key')") == server.admin_key
            assert page.evaluate("document.cookie") == "" and context.cookies() == []
            assert server.admin_key not in page.url

            shot = tmp_path / "dashboard.png"
            page.screenshot(path=str(shot), full_page=True)
            print(f"dashboard screenshot: {shot}")
            if os.environ.get("STRIDE_DASHBOARD_SCREENSHOT"):
                shutil.copy(shot, os.environ["STRIDE_DASHBOARD_SCREENSHOT"])
            assert console == [], console

            # the CSP: a request to another origin is refused by the browser
            blocked = page.evaluate(
                """() => new Promise(resolve => {
                     document.addEventListener('securitypolicyviolation', e => resolve(e.violatedDirective));
                     fetch('http://127.0.0.2:9/').catch(() => {});
                   })"""
            )
            assert blocked == "connect-src"
        finally:
            context.close()


@pytest.mark.slow
def test_dashboard_with_an_analyst_key_hides_what_it_cannot_do(
    chromium: str, server: ServerProcess, experiment: int, tmp_path: Path
) -> None:
    from playwright.sync_api import sync_playwright

    admin = {"Authorization": f"Bearer {server.admin_key}"}
    made = {role: httpx.post(f"{server.url}/experiments/{experiment}/keys", json={"role": role}, headers=admin).json()
            for role in ("analyst", "client")}
    report = httpx.get(f"{server.url}/experiments/{experiment}/report", headers=admin).json()
    audit = httpx.get(f"{server.url}/experiments/{experiment}/audit", headers=admin).json()
    console: list[str] = []
    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=chromium, headless=True, args=CHROMIUM_FLAGS,
        )
        try:
            page = context.new_page()
            page.on("pageerror", lambda e: console.append(f"pageerror: {e}"))
            page.goto(f"{server.url}/dashboard")
            page.fill("#key", made["analyst"]["key"])
            page.click("#signin button")
            page.wait_for_selector("#chart-arms rect.bar")
            assert page.text_content("#summary dd[data-key=decisions]") == str(report["decisions"])
            assert f"analyst key {made['analyst']['id']}" in page.text_content("#whoami")
            assert page.is_visible("#evaluate-section") and page.is_visible("#audit-section")
            assert not page.is_visible("#keys-section")  # an analyst cannot list keys
            rows = _table(page, "#audit")
            assert [r[3] for r in rows] == [i["action"] for i in reversed(audit["items"])]
            assert rows[0][2] == "admin" and rows[0][3] == "key.create"
            page.click("#signout")

            page.fill("#key", made["client"]["key"])
            page.click("#signin button")
            # a selector, not wait_for_function: the page's CSP (script-src 'self') forbids the eval it needs
            page.wait_for_selector("#message:has-text('client key')")
            assert page.is_visible("#signin") and not page.is_visible("#main")
            assert page.evaluate("sessionStorage.getItem('stride.key')") is None
            assert console == [], console
        finally:
            context.close()


CONTEXT_FEATURES = [
    {"name": "weekend", "kind": "binary", "missing": False},
    {"name": "temp", "kind": "numeric", "low": -20, "high": 44},
    {"name": "weather", "kind": "categorical", "levels": ["sun", "rain"]},
]


@pytest.fixture(scope="module")
def context_experiment(server: ServerProcess) -> int:
    """A small experiment with context features, played over HTTP: each day's context sent with
    next-arm (some features or the whole context missing), most decisions rewarded."""
    admin = {"Authorization": f"Bearer {server.admin_key}"}
    body = {"name": "context study", "arms": [{"name": "A", "value": -0.2}, {"name": "B", "value": -0.1},
                                              {"name": "C", "value": 0.0}],
            "strategy": {"kind": "egreedy", "epsilon": 0.2}, "forced_pulls": 1, "min_propensity": 0.05,
            "oracle": {"kind": "regression", "lags": 0, "ridge": 0.01, "context": CONTEXT_FEATURES,
                       "arm_effects": "indicator", "interactions": ["weekend"]},
            "calendar": "virtual", "seed": 3}
    with httpx.Client(base_url=server.url, timeout=30) as c:
        exp = c.post("/experiments", json=body, headers=admin).json()
        key = {"Authorization": "Bearer " + c.post(f"/experiments/{exp['id']}/keys", json={}, headers=admin).json()["key"]}
        for day in range(1, 9):
            for p in range(3):
                ctx = None if (p + day) % 5 == 0 else {
                    "weekend": (p + day) % 3 == 0, "temp": [-20, 0, 15, 40, None][(p + day) % 5],
                    **({"weather": ["sun", "rain"][day % 2]} if day % 3 else {})}
                r = c.post(f"/players/q{p}/next-arm", json={"date": f"2026-03-{day:02d}", "context": ctx}, headers=key)
                assert r.status_code == 201, r.text
                if (p + day) % 4:
                    d = r.json()
                    steps = 2000 + 700 * d["arm"]["index"] + 40 * day
                    assert c.post(f"/players/q{p}/rewards", json={"decision_id": d["decision_id"], "steps": steps},
                                  headers=key).status_code == 201
    return int(exp["id"])


@pytest.mark.slow
def test_dashboard_shows_the_report_by_context_level(
    chromium: str, server: ServerProcess, experiment: int, context_experiment: int, tmp_path: Path
) -> None:
    from playwright.sync_api import sync_playwright

    admin = {"Authorization": f"Bearer {server.admin_key}"}
    report = httpx.get(f"{server.url}/experiments/{context_experiment}/report", headers=admin).json()
    assert [f["name"] for f in report["context"]] == ["weekend", "temp", "weather"]
    console: list[str] = []
    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=chromium, headless=True, args=CHROMIUM_FLAGS,
        )
        try:
            page = context.new_page()
            page.on("pageerror", lambda e: console.append(f"pageerror: {e}"))
            page.goto(f"{server.url}/dashboard")
            page.fill("#key", server.admin_key)
            page.click("#signin button")
            page.wait_for_selector("#summary dd[data-key=decisions]")
            page.select_option("#experiment", str(context_experiment))
            page.wait_for_selector("#context table[data-feature=weather] tbody tr")
            assert page.is_visible("#context-section")
            arms = [a["name"] for a in report["arms"]]
            for feature in report["context"]:
                selector = f"#context table[data-feature={feature['name']}]"
                head = page.eval_on_selector_all(f"{selector} thead th", "els => els.map(e => e.textContent)")
                assert head == ["Level", "Decisions", "Rewards", "Mean steps", "SE", *(f"share {a}" for a in arms),
                                *(f"mean {a}" for a in arms)]
                rows = _table(page, selector)
                assert [r[:3] for r in rows] == [[lv["level"], str(lv["decisions"]), str(lv["rewards"])]
                                                 for lv in feature["levels"]]
                for row, lv in zip(rows, feature["levels"], strict=True):
                    values = [lv["mean_steps"], lv["se"], *lv["arm_shares"], *lv["arm_mean_steps"]]
                    digits = [1, 1, *(3 for _ in lv["arm_shares"]), *(1 for _ in lv["arm_mean_steps"])]
                    for text, value, n in zip(row[3:], values, digits, strict=True):
                        _shows(text, value, n)
            # an experiment without features hides the section
            page.select_option("#experiment", str(experiment))
            page.wait_for_selector("#context-section", state="hidden")
            assert console == [], console
        finally:
            context.close()
