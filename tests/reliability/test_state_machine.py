"""A stateful model test (hypothesis RuleBasedStateMachine) of next-arm, rewards,
duplicates, conflicts, new days, erasure and access from another experiment, against an in-memory
model of what the service promises, through the live server on both databases.

The model: per experiment, per player, the list of decisions (date, id, day, arm, steps). Each
rule predicts the exact status (and code) and the content of the answer; the histories are
compared with the model by a rule and at the end of every run."""

from __future__ import annotations

import datetime as dt
import os
import uuid
from dataclasses import dataclass, field

import httpx
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
    run_state_machine_as_test,
)

from sim.harness.api import START_DATE, LiveServer, admin_headers, bearer, egreedy_experiment, is_problem

FULL = os.environ.get("STRIDE_RELIABILITY_FULL") == "1"
PLAYERS = ["p1", "p2", "p3"]
EXPS = [0, 1]


@dataclass
class Dec:
    date: dt.date
    id: str
    day: int
    arm: int
    steps: int | None = None
    delivered: bool | None = None


@dataclass
class Exp:
    id: int
    key: str
    players: dict[str, list[Dec]] = field(default_factory=dict)


class ServiceModel(RuleBasedStateMachine):
    base_url = ""

    def __init__(self) -> None:
        super().__init__()
        self.api = httpx.Client(base_url=self.base_url, timeout=30)
        self.exps: list[Exp] = []
        self.steps_taken = 0

    @initialize()
    def make_experiments(self) -> None:
        for i in EXPS:
            r = self.api.post("/experiments", json=egreedy_experiment(f"sm-{uuid.uuid4().hex}-{i}", seed=i),
                              headers=admin_headers())
            assert r.status_code == 201, r.text
            exp_id = int(r.json()["id"])
            r = self.api.post(f"/experiments/{exp_id}/keys", json={}, headers=admin_headers())
            assert r.status_code == 201
            self.exps.append(Exp(exp_id, r.json()["key"]))

    def teardown(self) -> None:
        try:
            if self.exps:
                self.check_all_histories()
        finally:
            self.api.close()

    # --- helpers ------------------------------------------------------------------------------

    def _expect(self, r: httpx.Response, status: int, code: str | None = None) -> None:
        assert r.status_code == status, (r.request.method, r.request.url.path, r.request.content, r.status_code, r.text)
        if status >= 400:
            assert is_problem(r), r.text
            if code is not None:
                assert r.json()["code"] == code, r.text

    def _all_decisions(self) -> list[tuple[int, str, Dec]]:
        return [(e, p, d) for e, ex in enumerate(self.exps) for p, ds in ex.players.items() for d in ds]

    # --- rules --------------------------------------------------------------------------------

    @rule(e=st.sampled_from(EXPS), player=st.sampled_from(PLAYERS), offset=st.integers(0, 12),
          available=st.one_of(st.none(), st.lists(st.sampled_from(["arm0", "arm1", "arm2"]), min_size=1, max_size=3)))
    def next_arm(self, e: int, player: str, offset: int, available: list[str] | None) -> None:
        ex = self.exps[e]
        date = START_DATE + dt.timedelta(days=offset)
        body: dict[str, object] = {"date": date.isoformat()}
        if available is not None:
            body["available_arms"] = available
        r = self.api.post(f"/players/{player}/next-arm", json=body, headers=bearer(ex.key))
        decs = ex.players.get(player, [])
        known = next((d for d in decs if d.date == date), None)
        if known is not None:
            self._expect(r, 200)
            body = r.json()
            assert (body["decision_id"], body["day"], body["arm"]["index"]) == (known.id, known.day, known.arm)
            assert body["steps"] == known.steps
        elif decs and date < decs[-1].date:
            self._expect(r, 409, "date_before_latest")
        else:
            self._expect(r, 201)
            body = r.json()
            assert body["day"] == len(decs) + 1 and body["date"] == date.isoformat() and body["steps"] is None
            assert body["decision_id"] not in {d.id for _, _, d in self._all_decisions()}
            if available is not None and set(available) != {"arm0", "arm1", "arm2"}:
                assert body["arm"]["name"] in available and body["available_arms"] == sorted(set(available))
            ex.players.setdefault(player, []).append(Dec(date, body["decision_id"], body["day"], body["arm"]["index"]))

    @rule(data=st.data(), e=st.sampled_from(EXPS), player=st.sampled_from(PLAYERS),
          steps=st.one_of(st.integers(0, 30), st.integers(0, 1_000_000)), replace=st.booleans())
    def reward(self, data: st.DataObject, e: int, player: str, steps: int, replace: bool) -> None:
        ex = self.exps[e]
        candidates = [d.id for _, _, d in self._all_decisions()] + ["dec_" + uuid.uuid4().hex]
        dec_id = data.draw(st.sampled_from(candidates), label="decision")
        r = self.api.post(f"/players/{player}/rewards", json={"decision_id": dec_id, "steps": steps, "replace": replace},
                          headers=bearer(ex.key))
        mine = next((d for d in ex.players.get(player, []) if d.id == dec_id), None)
        if mine is None:  # another player's, another experiment's, or no such decision
            self._expect(r, 404)
            assert r.json()["code"] in ("decision_not_found", "player_not_found")
        elif mine.steps is None:
            self._expect(r, 201)
            assert r.json()["status"] == "stored"
            mine.steps = steps
        elif mine.steps == steps:
            self._expect(r, 200)
            assert r.json()["status"] == "unchanged"
        elif replace:
            self._expect(r, 200)
            assert r.json()["status"] == "replaced"
            mine.steps = steps
        else:
            self._expect(r, 409, "reward_conflict")

    @rule(data=st.data(), e=st.sampled_from(EXPS), player=st.sampled_from(PLAYERS), delivered=st.booleans(),
          replace=st.booleans())
    def delivery(self, data: st.DataObject, e: int, player: str, delivered: bool, replace: bool) -> None:
        ex = self.exps[e]
        candidates = [d.id for _, _, d in self._all_decisions()] + ["dec_" + uuid.uuid4().hex]
        dec_id = data.draw(st.sampled_from(candidates), label="decision")
        r = self.api.post(f"/players/{player}/decisions/{dec_id}/delivery",
                          json={"delivered": delivered, "replace": replace}, headers=bearer(ex.key))
        mine = next((d for d in ex.players.get(player, []) if d.id == dec_id), None)
        if mine is None:
            self._expect(r, 404, "decision_not_found")
        elif mine.delivered is None:
            self._expect(r, 201)
            mine.delivered = delivered
        elif mine.delivered == delivered:
            self._expect(r, 200)
            assert r.json()["status"] == "unchanged"
        elif replace:
            self._expect(r, 200)
            assert r.json()["status"] == "replaced"
            mine.delivered = delivered
        else:
            self._expect(r, 409, "delivery_conflict")

    @rule(e=st.sampled_from(EXPS), player=st.sampled_from(PLAYERS),
          bad=st.sampled_from(['{"decision_id": "%s", "steps": NaN}', '{"decision_id": "%s", "steps": Infinity}',
                               '{"decision_id": "%s", "steps": -1}', '{"decision_id": "%s", "steps": 1.5}',
                               '{"decision_id": "%s", "steps": 10.0}', '{"decision_id": "%s", "steps": "10"}',
                               '{"decision_id": "%s", "steps": true}', '{"decision_id": "%s"}',
                               '{"decision_id": "%s", "steps": 1, "extra": 1}', '{"decision_id": "%s", "steps": 1e309}',
                               '{"decision_id": "%s", "steps": 1000001}', '[', '{"decision_id": "%s", "steps": null}']))
    def invalid_reward(self, e: int, player: str, bad: str) -> None:
        ex = self.exps[e]
        decs = ex.players.get(player, [])
        dec_id = decs[-1].id if decs else "dec_" + uuid.uuid4().hex
        body = bad % dec_id if "%s" in bad else bad
        r = self.api.post(f"/players/{player}/rewards", content=body.encode(),
                          headers=bearer(ex.key) | {"content-type": "application/json"})
        self._expect(r, 422)  # nothing changes in the model

    @rule(e=st.sampled_from(EXPS), player=st.sampled_from(PLAYERS))
    def erase(self, e: int, player: str) -> None:
        ex = self.exps[e]
        r = self.api.delete(f"/players/{player}", headers=bearer(ex.key))
        if player in ex.players:
            self._expect(r, 204)
            del ex.players[player]
        else:
            self._expect(r, 404, "player_not_found")

    @rule(e=st.sampled_from(EXPS), player=st.sampled_from(PLAYERS))
    def summary(self, e: int, player: str) -> None:
        ex = self.exps[e]
        r = self.api.get(f"/players/{player}", headers=bearer(ex.key))
        decs = ex.players.get(player)
        if decs is None:
            self._expect(r, 404, "player_not_found")
            return
        self._expect(r, 200)
        body = r.json()
        assert body["experiment_id"] == ex.id
        assert body["decisions"] == len(decs) and body["rewarded"] == sum(d.steps is not None for d in decs)
        assert body["latest_day"] == (decs[-1].day if decs else None)
        recent_ids = [d["decision_id"] for d in body["recent"]]
        assert recent_ids == [d.id for d in reversed(decs)][: len(recent_ids)]

    @rule(e=st.sampled_from(EXPS), player=st.sampled_from(PLAYERS), limit=st.integers(1, 4))
    def history_page(self, e: int, player: str, limit: int) -> None:
        self._check_history(e, player, limit)

    @precondition(lambda self: bool(self.exps))
    @invariant()
    def no_leak_between_experiments(self) -> None:
        # Cheap invariant: the two experiments never share a decision id.
        ids = [{d.id for ds in ex.players.values() for d in ds} for ex in self.exps]
        assert not (ids[0] & ids[1])

    def _check_history(self, e: int, player: str, limit: int = 100) -> None:
        ex = self.exps[e]
        decs = ex.players.get(player)
        items: list[dict] = []
        after = 0
        while True:
            r = self.api.get(f"/players/{player}/history", params={"limit": limit, "after_day": after},
                             headers=bearer(ex.key))
            if decs is None:
                self._expect(r, 404, "player_not_found")
                return
            self._expect(r, 200)
            page = r.json()
            assert len(page["items"]) <= limit
            items += page["items"]
            if page["next_after_day"] is None:
                break
            after = page["next_after_day"]
        got = [(it["date"], it["decision_id"], it["day"], it["arm"]["index"], it["steps"], it["delivered"])
               for it in items]
        want = [(d.date.isoformat(), d.id, d.day, d.arm, d.steps, d.delivered) for d in decs]
        assert got == want, (e, player, got, want)

    def check_all_histories(self) -> None:
        for e in EXPS:
            for player in PLAYERS:
                self._check_history(e, player)


@pytest.mark.slow
def test_service_matches_the_model(server: LiveServer) -> None:
    ServiceModel.base_url = server.base_url
    run_state_machine_as_test(
        ServiceModel,
        settings=settings(
            max_examples=300 if FULL else 20,
            stateful_step_count=40 if FULL else 25,
            deadline=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
            derandomize=not FULL,
            database=None,
        ),
    )

