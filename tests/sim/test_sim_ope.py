"""sim ope: the truth's closed form, estimators on engine logs, coverage, and the CLI."""

import json
from pathlib import Path

import numpy as np
import pytest

from app.bandit import BanditConfig, EGreedyConfig, RegressionOracleConfig, UCBTConfig
from app.bandit.ope import LoggedDecisions, evaluate, target_view
from sim.__main__ import main
from sim.engine import Cell, trajectories
from sim.experiments import cell, simulator
from sim.ope import calendar_contexts, expected_rewards, parse_config, run_ope, score
from sim.simulators import ARM_HIGH, ARM_LOW, ARM_VALUES

EGREEDY_REG = BanditConfig(arm_values=ARM_VALUES, strategy=EGreedyConfig(epsilon=0.11),
                           oracle=RegressionOracleConfig(lags=7))


@pytest.mark.parametrize("integer", [True, False])
def test_expected_rewards_match_the_mean_over_the_adjustment(integer: bool) -> None:
    sim = simulator("stationary", integer=integer)
    steps = np.array([0.0, 2.6, 7.3, 57.1, 8000.7, 31_234.5])
    u = (np.arange(400_000) + 0.5) / 400_000  # midpoint rule over U ~ U[0, 1)
    for a in range(3):
        raw = steps[:, None] * (1.0 + ARM_LOW[a] + (ARM_HIGH[a] - ARM_LOW[a]) * u)
        brute = (np.rint(raw) if integer else raw).mean(axis=1)
        np.testing.assert_allclose(expected_rewards(sim, steps)[:, a], brute, atol=1e-4)


@pytest.mark.parametrize("integer", [True, False])
def test_expected_rewards_with_an_offset_of_the_ranges(integer: bool) -> None:
    sim = simulator("stationary", integer=integer)
    steps = np.array([0.0, 7.3, 8000.7, 31_234.5])
    offset = np.array([[0.0, 0.15, -0.06], [0.1, -0.2, 0.0], [0.3, 0.0, -0.1], [-0.05, 0.02, 0.4]])
    u = (np.arange(400_000) + 0.5) / 400_000
    for a in range(3):
        raw = steps[:, None] * (1.0 + ARM_LOW[a] + offset[:, a:a + 1] + (ARM_HIGH[a] - ARM_LOW[a]) * u)
        brute = (np.rint(raw) if integer else raw).mean(axis=1)
        np.testing.assert_allclose(expected_rewards(sim, steps, offset)[:, a], brute, atol=1e-4)


def _engine_log(config: BanditConfig, n: int, seed: int) -> LoggedDecisions:
    tr = trajectories(Cell("log", simulator("pattern"), config), seed, np.arange(n))
    return LoggedDecisions(tr.arms, tr.rewards, np.ones(tr.arms.shape, dtype=bool), tr.propensity, tr.probabilities)


def test_target_equal_to_logging_gives_the_logged_mean() -> None:
    log = _engine_log(EGREEDY_REG, 300, 5)
    view = target_view(EGREEDY_REG, log)
    np.testing.assert_array_equal(view.probabilities, log.probabilities)  # the engine's own distributions
    ev = evaluate(log, EGREEDY_REG)
    assert ev.ips is not None and ev.snips is not None and ev.logged is not None and ev.dr is not None
    assert ev.ips.estimate == pytest.approx(ev.logged.estimate, rel=1e-13)
    assert ev.snips.estimate == pytest.approx(ev.logged.estimate, rel=1e-13)
    assert ev.ips.se == pytest.approx(ev.logged.se, rel=1e-9)
    assert ev.ess == pytest.approx(300 * 70)


def test_unfloored_forced_phase_does_not_support_a_longer_one() -> None:
    # The logging policy's forced phase (one pull per arm) gives an arm already pulled probability 0;
    # UCBT pulls every arm twice first, so on those days it is not identifiable from this log.
    log = _engine_log(EGREEDY_REG, 100, 5)
    ucbt = BanditConfig(arm_values=ARM_VALUES, strategy=UCBTConfig())
    ev = evaluate(log, ucbt)
    assert ev.ips is None and ev.dr is None and ev.dm is not None
    assert 0 < (ev.unsupported_share or 0) <= 2 / 70 + 1e-12
    floored = ucbt.model_copy(update={"min_propensity": 0.05})
    assert evaluate(_engine_log(floored, 100, 5), ucbt).identifiable


@pytest.mark.slow
def test_intervals_cover_the_truth() -> None:
    # 100 repeats of 400 players, fixed seed: coverage within a binomial band around 95 %.
    sim = simulator("stationary")
    logging = BanditConfig(arm_values=ARM_VALUES, strategy=UCBTConfig(), min_propensity=0.05)
    targets = [cell("ucb1", sim, False).config, cell("egreedy", sim, False).config]
    result = run_ope(sim, logging, targets, players=400, repeats=100, seed=11)
    for sums, truth in zip(result.sums, result.truth, strict=True):
        scored = score(sums, truth, 400)
        for name in ("ips", "snips", "dr"):
            s = scored["estimators"][name]
            assert 0.88 <= s["coverage"] <= 0.99, (name, s)
            # IPS and DR are exactly unbiased; 4 SE for six correlated checks at one seed.
            assert abs(s["bias"]) < 4 * s["bias_se"], (name, s)
        assert scored["estimators"]["dr"]["rmse"] <= scored["estimators"]["ips"]["rmse"]


@pytest.mark.slow
def test_intervals_cover_the_truth_with_unavailable_arms() -> None:
    # As above with each arm unavailable on 20 %, 10 %, 30 % of the days: the logging policy and
    # every target decide among the day's available arms (the truth on the same sets).
    sim = simulator("stationary")
    logging = BanditConfig(arm_values=ARM_VALUES, strategy=UCBTConfig(), min_propensity=0.05)
    targets = [cell("ucb1", sim, False).config, cell("egreedy", sim, False).config]
    result = run_ope(sim, logging, targets, players=200, repeats=100, seed=11, unavailable=(0.2, 0.1, 0.3))
    for sums, truth in zip(result.sums, result.truth, strict=True):
        scored = score(sums, truth, 200)
        assert scored["unsupported_share"] == 0
        for name in ("ips", "snips", "dr"):
            s = scored["estimators"][name]
            assert 0.88 <= s["coverage"] <= 0.99, (name, s)
            assert abs(s["bias"]) < 4 * s["bias_se"], (name, s)


def test_unavailable_arms_are_in_the_log_and_the_targets() -> None:
    from sim.ope import simulated_log

    log, _ = simulated_log(simulator("pattern"), EGREEDY_REG, 5, np.arange(50), unavailable=(0.3, 0.0, 0.3))
    assert log.available is not None and not log.available.all()
    assert (np.take_along_axis(log.available, log.arms[:, :, None], axis=2)).all()
    view = target_view(EGREEDY_REG, log)
    np.testing.assert_array_equal(view.probabilities, log.probabilities)  # the logging policy on its sets
    assert (view.probabilities[~log.available] == 0).all()


def test_parse_config_names_and_json(tmp_path: Path) -> None:
    sim = simulator("pattern")
    name, config = parse_config("ucb1", sim)
    assert name == "ucb1" and config == cell("ucb1", sim, False).config
    path = tmp_path / "c.json"
    path.write_text('{"strategy": {"kind": "ucbt"}, "min_propensity": 0.05}')
    name, config = parse_config(str(path), sim)
    assert name == "ucbt f=0.05" and config.min_propensity == 0.05 and config.arm_values == ARM_VALUES
    with pytest.raises(ValueError, match="arms"):
        parse_config('{"strategy": {"kind": "ucbt"}, "arm_values": [0, 1]}', sim)


def test_cli_smoke(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ope.json"
    logging = '{"strategy": {"kind": "egreedy", "epsilon": 0.11}, "oracle": {"kind": "regression", "lags": 7}}'
    assert main(["ope", "--simulator", "stationary", "--logging", logging, "--target", "ucb1",
                 "--players", "40", "--repeats", "3", "--seed", "1", "--json", str(out), "--no-progress"]) == 0
    doc = json.loads(out.read_text())
    assert {"truth", "estimators", "targets", "logging"} <= set(doc)
    assert set(doc["estimators"]) == {"ips", "snips", "dr", "dm"}
    for s in doc["estimators"].values():
        assert {"bias", "rmse", "coverage"} <= set(s) and 0 <= s["coverage"] <= 1 and s["rmse"] >= abs(s["bias"])
    assert 7000 < doc["truth"] < 11000
    assert "ucb1" in capsys.readouterr().out


def test_cli_unfloored_logging_and_one_repeat(tmp_path: Path) -> None:
    out = tmp_path / "one.json"
    assert main(["ope", "--simulator", "pattern", "--logging", "ucb1", "--target", "ucb1", "--target", "egreedy",
                 "--players", "10", "--repeats", "1", "--json", str(out), "--no-progress"]) == 0
    same, other = json.loads(out.read_text())["targets"]  # strict JSON: no NaN
    assert same["estimators"]["ips"]["identifiable"] and same["estimators"]["ips"]["bias_se"] is None
    assert same["ess"] == 700 and same["unsupported_share"] == 0
    # UCB1 gives every non-maximising arm 0: epsilon-greedy's exploration has no support.
    assert other["unsupported_share"] > 0.5 and not other["estimators"]["dr"]["identifiable"]
    assert other["estimators"]["dm"]["identifiable"]


def test_cli_refuses_an_invalid_config(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["ope", "--simulator", "stationary", "--logging", '{"strategy": {"kind": "ucbt"}, '
                 '"min_propensity": 0.5}', "--target", "ucb1", "--players", "5", "--repeats", "1"]) == 2
    assert "min_propensity" in capsys.readouterr().err


CONTEXT_ORACLE = RegressionOracleConfig.model_validate({
    "lags": 7, "ridge": 0.01, "arm_effects": "indicator", "interactions": ["weekend"],
    "context": [{"name": "weekend", "kind": "binary", "missing": False},
                {"name": "temp", "kind": "numeric", "low": -3, "high": 3}]})


def test_a_contextual_target_is_computed_in_each_days_context() -> None:
    from sim.ope import encode_contexts

    sim = simulator("pattern")
    logging = BanditConfig(arm_values=ARM_VALUES, strategy=UCBTConfig(), min_propensity=0.05)
    target = BanditConfig(arm_values=ARM_VALUES, strategy=EGreedyConfig(epsilon=0.11), oracle=CONTEXT_ORACLE)
    log = _engine_log(logging, 20, 3)
    values = calendar_contexts(3, np.arange(20))
    ctx = encode_contexts(target, values)
    assert ctx is not None and ctx.shape == (20, 70, 3)
    with pytest.raises(ValueError, match="context"):
        target_view(target, log)  # a target with features needs the contexts
    view = target_view(target, log, context=ctx)
    blind = target_view(target, log, context=encode_contexts(target, [[None] * 70] * 20))
    assert not np.array_equal(view.probabilities, blind.probabilities)
    # each position equals the core's single-player path on that player's history and contexts
    from app.bandit import Policy

    policy = Policy(target)
    for i in (0, 7, 19):
        for t in (3, 30, 69):
            state = policy.fold_one(log.arms[i, :t].tolist(), log.rewards[i, :t].tolist(), [True] * t,
                                    [policy.encode_context(v) for v in values[i][:t]])
            want = policy.decide_one(state, t + 1, 0.0, 0.0, [0.5] * 3, context=policy.encode_context(values[i][t]))
            np.testing.assert_allclose(view.probabilities[i, t], want.probabilities, rtol=0, atol=1e-12)
    assert sim.horizon == 70


@pytest.mark.slow
def test_intervals_cover_the_truth_for_contextual_targets() -> None:
    # The coverage band for targets deciding in each day's context (the stream above: the
    # simulator's rewards do not depend on it, the targets' decisions do), 100 repeats of 200.
    sim = simulator("stationary")
    logging = BanditConfig(arm_values=ARM_VALUES, strategy=UCBTConfig(), min_propensity=0.05)
    targets = [BanditConfig(arm_values=ARM_VALUES, strategy=EGreedyConfig(epsilon=0.11), oracle=CONTEXT_ORACLE),
               BanditConfig(arm_values=ARM_VALUES, strategy=UCBTConfig(),
                            oracle=CONTEXT_ORACLE.model_copy(update={"arm_effects": "value"}))]
    result = run_ope(sim, logging, targets, players=200, repeats=100, seed=12, contexts=calendar_contexts)
    for sums, truth in zip(result.sums, result.truth, strict=True):
        scored = score(sums, truth, 200)
        assert scored["unsupported_share"] == 0
        for name in ("ips", "snips", "dr"):
            s = scored["estimators"][name]
            assert 0.88 <= s["coverage"] <= 0.99, (name, s)
            assert abs(s["bias"]) < 4 * s["bias_se"], (name, s)


def test_cli_contexts_reach_a_contextual_target(tmp_path: Path) -> None:
    out = tmp_path / "ope.json"
    target = json.dumps({"name": "ctx", "strategy": {"kind": "egreedy", "epsilon": 0.11},
                         "oracle": CONTEXT_ORACLE.model_dump(mode="json")})
    logging = '{"strategy": {"kind": "ucbt"}, "min_propensity": 0.05}'
    args = ["ope", "--simulator", "stationary", "--logging", logging, "--target", target, "--players", "30",
            "--repeats", "2", "--seed", "4", "--no-progress"]
    assert main(args) == 2  # a target with features and no stream
    assert main([*args, "--contexts", "calendar", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["contexts"] == "calendar" and doc["targets"][0]["estimators"]["ips"]["identifiable"]


SIM_FEATURES = [{"name": "weekend", "kind": "binary", "missing": False},
                {"name": "weather", "kind": "numeric", "low": -3, "high": 3, "missing": 0.0},
                {"name": "rain", "kind": "binary", "missing": False}]
SIM_ORACLE = RegressionOracleConfig.model_validate({"lags": 7, "ridge": 0.01, "arm_effects": "indicator",
                                                    "interactions": ["weekend", "weather"], "context": SIM_FEATURES})


def test_a_contextual_simulators_log_truth_and_targets() -> None:
    from sim.context import ContextModel
    from sim.ope import simulated_log

    sim = simulator("pattern", context=ContextModel())
    logging = BanditConfig(arm_values=ARM_VALUES, strategy=EGreedyConfig(epsilon=0.2), oracle=SIM_ORACLE,
                           min_propensity=0.05)
    ids = np.arange(400)
    log, mu = simulated_log(sim, logging, 8, ids)
    # the truth's expected rewards include the day's moderation: the logged rewards average to them
    got = np.take_along_axis(mu, log.arms[..., None], axis=2)[..., 0]
    resid = (log.rewards - got).mean(axis=1)
    assert abs(resid.mean()) < 4 * resid.std(ddof=1) / np.sqrt(resid.size)
    plain, _ = simulated_log(simulator("pattern"), BanditConfig(arm_values=ARM_VALUES, strategy=UCBTConfig(),
                                                                min_propensity=0.05), 8, ids)
    assert not np.array_equal(mu, expected_rewards(sim, sim.streams(8, ids)[0].T))  # moderation moves them
    # the logging policy as a target, in the simulator's contexts: the engine's own distributions
    result = run_ope(sim, logging, [logging], players=100, repeats=2, seed=8)
    view_sums = result.sums[0]
    assert view_sums.weight.sum() == pytest.approx(view_sums.decisions.sum(), rel=1e-12)
    with pytest.raises(ValueError, match="own contexts"):
        run_ope(sim, logging, [logging], players=10, repeats=1, seed=8, contexts=calendar_contexts)
    assert plain.arms.shape == log.arms.shape


@pytest.mark.slow
def test_intervals_cover_the_truth_in_the_contextual_simulator() -> None:
    # The contextual stationary simulator: rewards depend on the day's context, the logging policy
    # (floored UCBT, no features) and the targets (features, indicator effects, interactions) see it.
    from sim.context import ContextModel

    sim = simulator("stationary", context=ContextModel())
    logging = BanditConfig(arm_values=ARM_VALUES, strategy=UCBTConfig(), min_propensity=0.05)
    targets = [BanditConfig(arm_values=ARM_VALUES, strategy=EGreedyConfig(epsilon=0.11), oracle=SIM_ORACLE)]
    result = run_ope(sim, logging, targets, players=200, repeats=100, seed=13)
    scored = score(result.sums[0], result.truth[0], 200)
    assert scored["unsupported_share"] == 0
    for name in ("ips", "snips", "dr"):
        s = scored["estimators"][name]
        assert 0.88 <= s["coverage"] <= 0.99, (name, s)
        assert abs(s["bias"]) < 4 * s["bias_se"], (name, s)
