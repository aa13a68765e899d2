"""next-arm's plausible-date window on both databases, with the app's clock under the test's control."""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient

from tests.service.conftest import ADMIN, Api, assert_problem

CREATED = dt.datetime(2026, 3, 10, 23, 30, tzinfo=dt.UTC)  # late in the UTC day


class Clock:
    """The app's now; tests move it."""

    def __init__(self, now: dt.datetime) -> None:
        self.now = now

    def __call__(self) -> dt.datetime:
        return self.now

    def at(self, day: str, hour: int = 12) -> None:
        self.now = dt.datetime.fromisoformat(day).replace(hour=hour, tzinfo=dt.UTC)


def iso(day: dt.date, shift: int = 0) -> str:
    return (day + dt.timedelta(days=shift)).isoformat()


@pytest.fixture
def clock() -> Clock:
    return Clock(CREATED)


@pytest.fixture
def start(make_client: Callable[..., TestClient], clock: Clock) -> Callable[..., Api]:
    """An app on the test's clock (settings overrides as keyword arguments)."""
    return lambda **settings: Api(make_client(clock=clock, **settings))


def real_experiment(api: Api, **fields: Any) -> tuple[int, dict[str, str]]:
    return api.experiment_with_key(calendar="real", **fields)


def _history(api: Api, key: dict[str, str], player: str) -> list[dict[str, Any]]:
    r = api.c.get(f"/players/{player}/history", headers=key)
    assert r.status_code == 200, r.text
    return r.json()["items"]  # type: ignore[no-any-return]


def test_window_edges_with_the_default_settings(start: Callable[..., Api], clock: Clock) -> None:
    api = start()
    _, key = real_experiment(api)  # created 2026-03-10 (UTC)
    clock.at("2026-04-01", hour=0)
    today = clock.now.date()
    assert api.next_arm(key, "ahead1", iso(today, 1)).status_code == 201
    body = assert_problem(api.next_arm(key, "ahead2", iso(today, 2)), 422, "date_out_of_range")
    assert (body["earliest_date"], body["latest_date"]) == ("2026-03-03", "2026-04-02")
    assert "2026-03-03" in body["detail"] and "2026-04-02" in body["detail"] and iso(today, 2) in body["detail"]
    assert api.next_arm(key, "behind7", "2026-03-03").status_code == 201  # creation date - 7
    assert_problem(api.next_arm(key, "behind8", "2026-03-02"), 422, "date_out_of_range")
    default = api.next_arm(key, "no-date")
    assert default.status_code == 201 and default.json()["date"] == today.isoformat()


def test_today_in_every_time_zone_is_accepted(start: Callable[..., Api], clock: Clock) -> None:
    api = start()
    _, key = real_experiment(api)
    clock.now = dt.datetime(2026, 3, 20, 23, 59, tzinfo=dt.UTC)
    # UTC+14 is already on 03-21; UTC-12 is on 03-20.
    assert api.next_arm(key, "kiribati", "2026-03-21").status_code == 201
    assert api.next_arm(key, "baker-island", "2026-03-20").status_code == 201
    # The clock's own time zone does not matter: "today" is the UTC date.
    clock.now = dt.datetime(2026, 3, 21, 8, 0, tzinfo=dt.timezone(dt.timedelta(hours=10)))  # 03-20 22:00 UTC
    assert_problem(api.next_arm(key, "far", "2026-03-22"), 422, "date_out_of_range")


def test_a_mistyped_date_is_refused_and_writes_nothing(start: Callable[..., Api], clock: Clock) -> None:
    api = start()
    _, key = real_experiment(api)
    for typo in ("9999-12-31", "0001-01-01", "2207-03-10"):
        assert_problem(api.next_arm(key, "newcomer", typo), 422, "date_out_of_range")
    assert_problem(api.c.get("/players/newcomer", headers=key), 404, "player_not_found")  # not even created
    first = api.next_arm(key, "walker", "2026-03-10").json()
    assert_problem(api.next_arm(key, "walker", "9999-12-31"), 422, "date_out_of_range")
    assert _history(api, key, "walker") == [first]
    summary = api.c.get("/players/walker", headers=key).json()
    assert summary["decisions"] == 1 and summary["latest_date"] == "2026-03-10"
    # The player is not locked out: the real next day is day 2.
    assert api.next_arm(key, "walker", "2026-03-11").json()["day"] == 2


def test_a_non_iso_date_keeps_its_validation_error(start: Callable[..., Api]) -> None:
    api = start()
    _, key = real_experiment(api)
    for bad in ("2026-02-30", "20260310", "2026-3-10", 20260310, "2026-03-10T00:00:00"):
        r = api.c.post("/players/p/next-arm", json={"date": bad}, headers=key)
        assert_problem(r, 422, "validation_error")


def test_the_deployment_settings_set_the_window(start: Callable[..., Api], clock: Clock) -> None:
    api = start(max_days_ahead=3, max_days_behind=0)
    _, key = real_experiment(api)
    clock.at("2026-03-15")
    assert api.next_arm(key, "a", "2026-03-18").status_code == 201
    body = assert_problem(api.next_arm(key, "b", "2026-03-19"), 422, "date_out_of_range")
    assert (body["earliest_date"], body["latest_date"]) == ("2026-03-10", "2026-03-18")
    assert api.next_arm(key, "c", "2026-03-10").status_code == 201
    assert_problem(api.next_arm(key, "d", "2026-03-09"), 422, "date_out_of_range")


def test_an_experiment_overrides_the_deployment_and_patch_applies_at_once(
    start: Callable[..., Api], clock: Clock
) -> None:
    api = start()
    exp_id, key = real_experiment(api, max_days_ahead=0, max_days_behind=0)
    clock.at("2026-03-12")
    assert api.next_arm(key, "a", "2026-03-12").status_code == 201
    assert_problem(api.next_arm(key, "b", "2026-03-13"), 422, "date_out_of_range")
    assert api.next_arm(key, "c", "2026-03-10").status_code == 201
    assert_problem(api.next_arm(key, "d", "2026-03-09"), 422, "date_out_of_range")

    r = api.c.patch(f"/experiments/{exp_id}", json={"max_days_ahead": 30, "max_days_behind": 60}, headers=ADMIN)
    assert r.status_code == 200, r.text
    out = r.json()
    assert (out["max_days_ahead"], out["max_days_behind"], out["version"]) == (30, 60, 1)  # no new version
    assert api.next_arm(key, "e", "2026-04-11").status_code == 201
    assert api.next_arm(key, "f", "2026-01-09").status_code == 201
    assert_problem(api.next_arm(key, "g", "2026-04-12"), 422, "date_out_of_range")

    r = api.c.patch(f"/experiments/{exp_id}", json={"max_days_ahead": None}, headers=ADMIN)
    assert r.json()["max_days_ahead"] is None and r.json()["max_days_behind"] == 60  # the deployment's again
    assert api.next_arm(key, "h", "2026-03-13").status_code == 201
    assert_problem(api.next_arm(key, "i", "2026-03-14"), 422, "date_out_of_range")


def test_a_virtual_calendar_accepts_every_date(start: Callable[..., Api]) -> None:
    api = start()
    _, key = api.experiment_with_key(calendar="virtual")
    assert api.next_arm(key, "p", "0001-01-01").json()["day"] == 1
    assert api.next_arm(key, "p", "9999-12-31").json()["day"] == 2
    assert api.next_arm(key, "q", "9999-12-31").status_code == 201
    # real -> virtual and back, at once (no new version)
    _, real_key = real_experiment(api)
    assert_problem(api.next_arm(real_key, "r", "1999-01-01"), 422, "date_out_of_range")
    rid = api.c.get("/experiments", headers=ADMIN).json()["items"][-1]["id"]
    assert api.c.patch(f"/experiments/{rid}", json={"calendar": "virtual"}, headers=ADMIN).json()["version"] == 1
    assert api.next_arm(real_key, "r", "1999-01-01").status_code == 201
    api.c.patch(f"/experiments/{rid}", json={"calendar": "real"}, headers=ADMIN)
    assert_problem(api.next_arm(real_key, "s", "1999-01-01"), 422, "date_out_of_range")


def test_a_decided_date_is_answered_again_when_outside_the_window(start: Callable[..., Api], clock: Clock) -> None:
    """A backend retrying an earlier request keeps its answer; the window guards new decisions."""
    api = start()
    exp_id, key = real_experiment(api)
    early = api.next_arm(key, "p", "2026-03-04").json()  # creation - 6
    late = api.next_arm(key, "q", "2026-03-11").json()  # today + 1
    api.c.patch(f"/experiments/{exp_id}", json={"max_days_ahead": 0, "max_days_behind": 0}, headers=ADMIN)
    again = api.next_arm(key, "p", "2026-03-04")
    assert again.status_code == 200 and again.json() == early
    again = api.next_arm(key, "q", "2026-03-11")
    assert again.status_code == 200 and again.json() == late
    # The same dates are refused for a player who has no decision for them.
    assert_problem(api.next_arm(key, "other", "2026-03-04"), 422, "date_out_of_range")
    assert_problem(api.next_arm(key, "other", "2026-03-11"), 422, "date_out_of_range")
    # Days later, yesterday's request still answers.
    clock.at("2026-03-12")
    assert api.next_arm(key, "q", "2026-03-11").json() == late


def test_experiment_date_fields_defaults_and_validation(start: Callable[..., Api]) -> None:
    api = start()
    exp = api.c.post(
        "/experiments",
        json={"name": "plain", "arms": [{"name": "A", "value": 0}, {"name": "B", "value": 1}],
              "strategy": {"kind": "ucbt"}},
        headers=ADMIN,
    ).json()
    assert (exp["calendar"], exp["max_days_ahead"], exp["max_days_behind"]) == ("real", None, None)
    assert api.c.get(f"/experiments/{exp['id']}", headers=ADMIN).json()["calendar"] == "real"
    for change in ({"calendar": "lunar"}, {"calendar": None}, {"max_days_ahead": -1}, {"max_days_behind": 3661},
                   {"max_days_ahead": "2"}, {"max_days_ahead": 1.5}):
        r = api.c.patch(f"/experiments/{exp['id']}", json=change, headers=ADMIN)
        assert_problem(r, 422, "validation_error")
        r = api.c.post("/experiments", json={**exp, "name": "x", **change}, headers=ADMIN)
        assert r.status_code == 422, (change, r.text)
    after = api.c.get(f"/experiments/{exp['id']}", headers=ADMIN).json()
    assert (after["calendar"], after["max_days_ahead"], after["max_days_behind"]) == ("real", None, None)


def test_the_openapi_document_states_the_rule(start: Callable[..., Api]) -> None:
    api = start(max_days_ahead=2, max_days_behind=9)
    doc = api.c.get("/openapi.json").json()
    op = doc["paths"]["/players/{player_id}/next-arm"]["post"]
    assert "date_out_of_range" in op["description"] and "max_days_ahead 2" in op["description"]
    assert "max_days_behind 9" in op["description"] and "virtual" in op["description"]
    assert "date_out_of_range" in op["responses"]["422"]["description"]
    props = doc["components"]["schemas"]["ExperimentCreate"]["properties"]
    assert props["calendar"]["enum"] == ["real", "virtual"] and props["calendar"]["default"] == "real"
    assert "STRIDE_MAX_DAYS_AHEAD" in str(props["max_days_ahead"])
    assert "STRIDE_MAX_DAYS_BEHIND" in str(props["max_days_behind"])
    assert "today in UTC" in props["calendar"]["description"]
