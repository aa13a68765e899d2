"""The OpenAPI document works with generated clients: openapi-python-client generates every
operation and schema without a warning, and its client alone drives the live service over
loopback HTTP (no hand-written request); errors are read through its generated Problem model.
A second generator (datamodel-code-generator) builds models of every schema that accept the
live service's answers, and openapi-generator's own validation finds no issue."""

from __future__ import annotations

import datetime as dt
import importlib
import json
import pkgutil
import shutil
import subprocess
import sys
from http import HTTPStatus
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from sim.harness.server import ServerProcess

START = dt.date(2026, 3, 2)
DAYS = 70
PLAYERS = ("runner-1", "walker-2")
DOCUMENT_PATH = Path(__file__).resolve().parents[2] / "docs" / "openapi.json"
DOCUMENT = json.loads(DOCUMENT_PATH.read_text())


def _steps(player: int, day: int, arm: int) -> int:
    return 4000 + 900 * arm + 37 * day + 500 * player


def _operations(client: ModuleType) -> dict[str, ModuleType]:
    """The generated endpoint modules by name (one per operationId), whatever their tag folder."""
    api = importlib.import_module(f"{client.__name__}.api")
    found = [info.name for info in pkgutil.walk_packages(api.__path__, api.__name__ + ".") if not info.ispkg]
    return {name.rsplit(".", 1)[-1]: importlib.import_module(name) for name in found}


def _api(client: ModuleType, operation: str) -> Any:
    return _operations(client)[operation]


def _problem(client: ModuleType, response: Any, status: int, code: str) -> Any:
    """The response's body, as the generated client parsed it: its Problem model."""
    assert response.status_code == status, response.content
    assert response.headers["content-type"].startswith("application/problem+json")
    problem = response.parsed
    assert isinstance(problem, client.models.Problem), problem
    assert (problem.status, problem.code) == (status, code), problem
    assert problem.type_ == f"urn:stride:problem:{code}" and problem.title
    return problem


@pytest.fixture(scope="module")
def admin(stride_client: ModuleType, stride_server: ServerProcess) -> Any:
    with stride_client.AuthenticatedClient(base_url=stride_server.url, token=stride_server.admin_key) as c:
        yield c


@pytest.fixture(scope="module")
def experiment(stride_client: ModuleType, admin: Any) -> Any:
    m = stride_client.models
    body = m.ExperimentCreate(
        name="generated-client",
        arms=[m.Arm(name="A", value=-0.2), m.Arm(name="B", value=-0.1), m.Arm(name="C", value=0.0)],
        strategy=m.EGreedyConfig(epsilon=0.11),
        oracle=m.RegressionOracleConfig(lags=7),
        seed=5,
        calendar=m.ExperimentCreateCalendar.VIRTUAL,  # 70 study days on made-up dates
    )
    r = _api(stride_client, "create_experiment").sync_detailed(client=admin, body=body)
    assert r.status_code == HTTPStatus.CREATED, r.content
    assert isinstance(r.parsed, m.ExperimentOut)
    return r.parsed


@pytest.mark.slow
def test_every_operation_and_schema_is_generated(stride_client: ModuleType) -> None:
    operations = [op["operationId"] for ops in DOCUMENT["paths"].values() for op in ops.values()]
    generated = _operations(stride_client)
    assert sorted(generated) == sorted(operations)
    assert all(callable(module.sync_detailed) for module in generated.values())
    models = set(stride_client.models.__all__)
    assert set(DOCUMENT["components"]["schemas"]) <= models, set(DOCUMENT["components"]["schemas"]) - models


def test_seventy_days_for_two_players(stride_client: ModuleType, admin: Any, experiment: Any,
                                      stride_server: ServerProcess) -> None:
    m = stride_client.models
    assert experiment.version == 1 and [a.name for a in experiment.arms] == ["A", "B", "C"]
    assert isinstance(experiment.oracle, m.RegressionOracleConfig) and experiment.oracle.lags == 7
    create_key = _api(stride_client, "create_key")
    bare = create_key.sync_detailed(experiment.id, client=admin)  # no body at all
    labelled = create_key.sync_detailed(experiment.id, client=admin, body=m.ApiKeyCreate(label="game build 7"))
    assert bare.status_code == labelled.status_code == HTTPStatus.CREATED, (bare.content, labelled.content)
    assert bare.parsed.label is None and labelled.parsed.label == "game build 7"
    assert bare.parsed.role == labelled.parsed.role == m.ApiKeyCreatedRole.CLIENT
    listed = _api(stride_client, "list_keys").sync(experiment.id, client=admin)
    assert {k.id: k.label for k in listed} == {bare.parsed.id: None, labelled.parsed.id: "game build 7"}

    next_arm = _api(stride_client, "next_arm")
    post_reward = _api(stride_client, "post_reward")
    posted: dict[str, dict[int, int]] = {p: {} for p in PLAYERS}
    with stride_client.AuthenticatedClient(base_url=stride_server.url, token=bare.parsed.key) as game:
        for day in range(DAYS):
            date = START + dt.timedelta(days=day)
            for i, player in enumerate(PLAYERS):
                r = next_arm.sync_detailed(player, client=game, body=m.NextArmRequest(date=date))
                assert r.status_code == HTTPStatus.CREATED, r.content
                d = r.parsed
                assert (d.player_id, d.day, d.date, d.config_version) == (player, day + 1, date, 1)
                assert 0 < d.propensity <= 1 and d.arm.name == experiment.arms[d.arm.index].name
                steps = _steps(i, day + 1, d.arm.index)
                rr = post_reward.sync_detailed(player, client=game,
                                               body=m.RewardRequest(decision_id=d.decision_id, steps=steps))
                assert rr.status_code == HTTPStatus.CREATED and rr.parsed.status == m.RewardOutStatus.STORED
                posted[player][d.day] = steps
        again = next_arm.sync_detailed(PLAYERS[0], client=game, body=m.NextArmRequest(date=date))
        assert again.status_code == HTTPStatus.OK and again.parsed.day == DAYS  # the same decision

        get_history = _api(stride_client, "get_history")
        for player in PLAYERS:
            seen: dict[int, int] = {}
            after = 0
            while after is not None:
                page = get_history.sync(player, client=game, after_day=after, limit=30)
                assert isinstance(page, m.HistoryPage) and len(page.items) <= 30
                seen.update({item.day: item.steps for item in page.items})
                after = page.next_after_day
            assert seen == posted[player]
        summary = _api(stride_client, "get_player").sync(PLAYERS[1], client=game)
        assert (summary.decisions, summary.rewarded, summary.latest_day) == (DAYS, DAYS, DAYS)

        revoke = _api(stride_client, "revoke_key")
        assert revoke.sync_detailed(experiment.id, bare.parsed.id, client=admin).status_code == HTTPStatus.NO_CONTENT
        denied = next_arm.sync_detailed(PLAYERS[0], client=game)
        _problem(stride_client, denied, 401, "revoked_key")


def test_errors_are_read_through_the_generated_problem_model(
    stride_client: ModuleType, admin: Any, experiment: Any, stride_server: ServerProcess
) -> None:
    m = stride_client.models
    key = _api(stride_client, "create_key").sync(experiment.id, client=admin).key
    next_arm = _api(stride_client, "next_arm")
    post_reward = _api(stride_client, "post_reward")
    with stride_client.AuthenticatedClient(base_url=stride_server.url, token=key) as game:
        decision = next_arm.sync(
            "errors-1", client=game, body=m.NextArmRequest(date=START)
        )
        assert isinstance(decision, m.DecisionOut)
        invalid = post_reward.sync_detailed(
            "errors-1", client=game, body=m.RewardRequest(decision_id=decision.decision_id, steps=-1)
        )
        problem = _problem(stride_client, invalid, 422, "validation_error")
        assert [issue.loc for issue in problem.errors] == [["body", "steps"]]
        assert all(isinstance(issue, m.ValidationIssue) for issue in problem.errors)
        stored = post_reward.sync_detailed(
            "errors-1", client=game, body=m.RewardRequest(decision_id=decision.decision_id, steps=5000)
        )
        assert stored.status_code == HTTPStatus.CREATED
        conflict = post_reward.sync_detailed(
            "errors-1", client=game, body=m.RewardRequest(decision_id=decision.decision_id, steps=5001)
        )
        _problem(stride_client, conflict, 409, "reward_conflict")
        unknown = post_reward.sync_detailed(
            "errors-1", client=game, body=m.RewardRequest(decision_id="dec_unknown", steps=1)
        )
        _problem(stride_client, unknown, 404, "decision_not_found")
        earlier = next_arm.sync_detailed(
            "errors-1", client=game, body=m.NextArmRequest(date=START - dt.timedelta(days=1))
        )
        _problem(stride_client, earlier, 409, "date_before_latest")
        forbidden = _api(stride_client, "list_experiments").sync_detailed(client=game)
        _problem(stride_client, forbidden, 403, "role_forbidden")
    missing = _api(stride_client, "get_experiment").sync_detailed(2**62, client=admin)
    _problem(stride_client, missing, 404, "experiment_not_found")
    with stride_client.Client(base_url=stride_server.url) as anonymous:
        _problem(stride_client, next_arm.sync_detailed("errors-1", client=anonymous), 401, "unauthorized")
    with stride_client.AuthenticatedClient(base_url=stride_server.url, token="sta_not_a_key") as stranger:
        _problem(stride_client, next_arm.sync_detailed("errors-1", client=stranger), 401, "invalid_key")


def test_second_generators_models_accept_the_live_answers(
    document_models: ModuleType, stride_client: ModuleType, admin: Any, experiment: Any,
    stride_server: ServerProcess,
) -> None:
    """datamodel-code-generator's models of every schema, fed the live service's answers (as
    fetched by the generated client) and a request body of each kind."""
    assert set(DOCUMENT["components"]["schemas"]) <= set(vars(document_models))
    dm = document_models
    fetched = _api(stride_client, "get_experiment").sync_detailed(experiment.id, client=admin)
    assert dm.ExperimentOut.model_validate_json(fetched.content).id == experiment.id
    created = _api(stride_client, "create_key").sync_detailed(experiment.id, client=admin)
    assert dm.ApiKeyCreated.model_validate_json(created.content).key == created.parsed.key
    with stride_client.AuthenticatedClient(base_url=stride_server.url, token=created.parsed.key) as game:
        decision = _api(stride_client, "next_arm").sync_detailed("models-1", client=game)
        parsed = dm.DecisionOut.model_validate_json(decision.content)
        assert parsed.decision_id == decision.parsed.decision_id
        page = _api(stride_client, "get_history").sync_detailed("models-1", client=game)
        assert [i.decision_id for i in dm.HistoryPage.model_validate_json(page.content).items] == [parsed.decision_id]
        missing = _api(stride_client, "get_player").sync_detailed("nobody", client=game)
        assert missing.status_code == HTTPStatus.NOT_FOUND
        assert dm.Problem.model_validate_json(missing.content).code == "player_not_found"
    request = dm.ExperimentCreate.model_validate(
        {"name": "x", "arms": [{"name": "A", "value": 0}, {"name": "B", "value": 1}],
         "strategy": {"kind": "ucbt", "confidence": 0.95}}
    )
    assert request.oracle is None and isinstance(request.strategy, dm.UCBTConfig)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("java") is None, reason="openapi-generator needs a Java runtime (17+)")
def test_openapi_generator_finds_no_issue() -> None:
    """openapi-generator (the jar bundled by the openapi-generator-cli package) validates the document."""
    result = subprocess.run(
        [str(Path(sys.executable).with_name("openapi-generator-cli")), "validate", "-i", str(DOCUMENT_PATH)],
        capture_output=True, text=True, timeout=300, check=False,
    )
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    assert result.returncode == 0, lines
    assert lines == [f"Validating spec ({DOCUMENT_PATH})", "No validation issues detected."], lines
