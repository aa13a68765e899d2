"""``python -m sim ope``: off-policy estimates of a target policy against the truth in simulation.

N players x 70 days are logged with the logging policy in the engine (``trajectories``, which
carries every decision's full distribution), the core's estimators (``app.bandit.ope``) evaluate
each target on them, and the simulator gives the exact value of the same estimand.

Truth. Given the day's base steps S (the simulator's own draw for that run and day; for the
pattern simulator the AR process's value), arm a's reward is rint(S (1 + low_a + (high_a -
low_a) U)) with U uniform and independent of the arm chosen, so its conditional expectation
mu(a | S) is known exactly (``expected_rewards``). The logging arm is drawn given the history
only, independently of S, so at each logged decision the target's one-step value is
sum_a pi(a | H) mu(a | S). Per repeat (N players) its mean over the decisions is the *sample*
value; the *population* value, which the player-clustered intervals estimate, is its expectation
over players, computed as the mean over all R x N players (its Monte Carlo error is reported).

Repeat r is the players with run ids [r N, (r + 1) N) of one engine seed, so repeats are
independent draws and the run is the same whatever the chunk size.

With ``--unavailable P1,P2,..`` each arm is unavailable on a day with its probability
(``sim.field``, reproducible from the seed): the logging policy decides among the available arms,
the log carries each decision's available set, and every target's distribution (estimators and
truth alike) is computed on that set, as the service's evaluation does.

With ``contexts`` (``run_ope``; a ``ContextStream``: each run's context values per day, feature
name -> value as next-arm takes them) every target with context features is computed at each
logged decision in that day's context, encoded under the target's own features
(``encode_contexts``), as the service's evaluation reads stored contexts; the truth uses the same
distributions. A stream reaches the targets only (the engine's logging policy does not see it:
one with context features is refused by the core there). ``--contexts calendar`` is
``calendar_contexts``, a simple stream whose values do not change the simulator's rewards (a
check of the estimators with targets that decide in context).

With ``--contexts simulator`` the simulator is its contextual variant (``sim.context``: weekend,
weather and rain scale the base steps and move the arms' ranges per player): the engine passes
each day's context to a logging policy with features, every target with features is computed
in it (``sim.context.encode_days`` under the target's features), and the truth's expected
rewards include the day's moderation of the arms' ranges (``expected_rewards``'s offset).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError
from tqdm import tqdm

from app.bandit import BanditConfig, Policy
from app.bandit.config import ContextFeature, RegressionOracleConfig
from app.bandit.ope import LoggedDecisions, PlayerSums, player_sums, summarise, target_view
from sim.context import ContextModel, encode_days
from sim.engine import Cell, trajectories
from sim.experiments import SIMULATORS, STRATEGIES, cell, simulator
from sim.field import Field
from sim.simulators import ARM_HIGH, ARM_LOW, ARM_VALUES, Simulator

__all__ = ["CONTEXT_STREAMS", "ESTIMATORS", "ContextStream", "OpeRun", "add_ope_command", "calendar_contexts",
           "concat_sums", "encode_contexts", "expected_rewards", "parse_config", "run_ope", "simulated_log"]

FloatArray = npt.NDArray[np.float64]
ContextValues = dict[str, Any] | None
ContextStream = Callable[[int, npt.NDArray[np.int64]], Sequence[Sequence[ContextValues]]]
"""(seed, run ids) -> for each run, its context values on each day (None: none given)."""
ESTIMATORS = ("ips", "snips", "dr", "dm")
DEFAULT_CHUNK = 8192


def _rint_integral(y: FloatArray) -> FloatArray:
    """An antiderivative of rint(x) = floor(x + 1/2) (a.e.), evaluated at x = y - 1/2:
    G(y) = n (n - 1) / 2 + n (y - n), n = floor(y), the integral of floor from 0 to y."""
    n = np.floor(y)
    return n * (n - 1.0) / 2.0 + n * (y - n)


def expected_rewards(sim: Simulator, steps: FloatArray, offset: FloatArray | None = None) -> FloatArray:
    """E[reward of arm a | base steps S] for every arm, shape steps.shape + (K,).

    The reward is S (1 + r), r uniform on [low_a, high_a] (moved by ``offset``, shape
    steps.shape + (K,): the player's shift and the day's context moderation, where the simulator
    has them), rounded to an integer when the simulator rounds: then the mean of rint over the
    interval, exactly (by the antiderivative of rint), else S (1 + (low_a + high_a) / 2).
    """
    s = steps[..., None]
    move = 0.0 if offset is None else offset
    lo, hi = s * (1.0 + ARM_LOW + move), s * (1.0 + ARM_HIGH + move)
    if not sim.integer:
        return (lo + hi) / 2.0
    width = hi - lo
    safe = np.where(width > 0, width, 1.0)
    mean = (_rint_integral(hi + 0.5) - _rint_integral(lo + 0.5)) / safe
    return np.where(width > 0, mean, np.rint(lo))


def parse_config(text: str, sim: Simulator) -> tuple[str, BanditConfig]:
    """A CONFIG_JSON (inline, or a path to a JSON file) or a paper strategy name -> (label, config).

    The JSON is an experiment's decision config without arms and seed: ``{"strategy": {...},
    "oracle": {...}, "forced_pulls": k, "min_propensity": f}`` (the last two optional), plus an
    optional ``"name"`` label; the arms are the simulator's. A name from ``sim.experiments``'
    STRATEGIES is that paper cell (Table 5's parameter, no forced exploration).
    """
    if text in STRATEGIES:
        return text, cell(text, sim, False).config
    raw = text if text.lstrip().startswith("{") else Path(text).read_text()
    body = json.loads(raw)
    if not isinstance(body, dict):
        raise ValueError("a config must be a JSON object")
    body = dict(body)
    name = str(body.pop("name", "") or _label(body))
    for key in ("arm_values", "arms", "seed"):
        if key in body:
            raise ValueError(f"{key!r} is not part of a CONFIG_JSON (the arms are the simulator's)")
    return name, BanditConfig.model_validate({"arm_values": ARM_VALUES, **body})


def _label(body: dict[str, Any]) -> str:
    strategy = body.get("strategy", {})
    oracle = body.get("oracle", {}).get("kind", "mean")
    floor = body.get("min_propensity", 0)
    kind = strategy.get("kind", "?") if isinstance(strategy, dict) else "?"
    return f"{kind}{'_reg' if oracle == 'regression' else ''}{f' f={floor:g}' if floor else ''}"


@dataclass(frozen=True)
class OpeRun:
    """Per-player totals of every target over all R x N players, and each player's truth sum."""

    sums: list[PlayerSums]
    truth: list[FloatArray]


def simulated_log(sim: Simulator, logging: BanditConfig, seed: int, ids: npt.NDArray[np.int64],
                  unavailable: tuple[float, ...] = ()) -> tuple[LoggedDecisions, FloatArray]:
    """The logging policy's decisions for runs ``ids`` in the engine, and each run's expected
    reward per arm and day (the simulator's truth: with the players' shifts and, in a contextual
    simulator, the day's moderation of the arms' ranges), for the estimators and their scoring;
    ``unavailable``: each arm's daily probability of being unavailable (none: every arm)."""
    field = Field(unavailable=unavailable) if unavailable else None
    tr = trajectories(Cell("logging", sim, logging, field), seed, ids)
    log = LoggedDecisions(tr.arms, tr.rewards, np.ones(tr.arms.shape, dtype=bool), tr.propensity, tr.probabilities,
                          available=tr.available)
    steps, _ = sim.streams(seed, ids)  # a contextual simulator's: scaled by the day's context
    offset = None
    shifts, moderation = sim.shifts(seed, ids), sim.moderation(sim.contexts(seed, ids))
    if shifts is not None or moderation is not None:
        offset = np.zeros((ids.size, sim.horizon, len(ARM_VALUES)))
        if shifts is not None:
            offset += shifts[:, None, :]
        if moderation is not None:
            offset += moderation.transpose(1, 0, 2)
    return log, expected_rewards(sim, steps.T, offset)


def calendar_contexts(seed: int, ids: npt.NDArray[np.int64], horizon: int = 70) -> list[list[ContextValues]]:
    """A simple context stream reproducible from (seed, run): ``weekend`` (each run starts on a
    uniform weekday; days 6 and 7 of each week), ``temp`` uniform on [-3, 3] rounded to 0.5,
    missing on 10 % of the days, and no context at all on 5 %. Independent of the simulator's
    streams (its own generator per run), so the rewards do not depend on it."""
    out: list[list[ContextValues]] = []
    for i in ids:
        rng = np.random.default_rng([seed, int(i), 25])
        start, temp = int(rng.integers(7)), rng.uniform(-3, 3, horizon)
        gone, none = rng.random(horizon), rng.random(horizon)
        out.append([None if none[t] < 0.05 else {"weekend": (start + t) % 7 in (5, 6),
                                                 "temp": None if gone[t] < 0.1 else float(np.round(temp[t] * 2) / 2)}
                    for t in range(horizon)])
    return out


CONTEXT_STREAMS: dict[str, ContextStream] = {"calendar": calendar_contexts}


def encode_contexts(config: BanditConfig, values: Sequence[Sequence[ContextValues]]) -> FloatArray | None:
    """The runs' daily context values as ``config``'s columns, (n, T, c) (``Policy.encode_context``,
    each distinct set of values once); None for a config without context features."""
    policy = Policy(config)
    if not policy.context_columns:
        return None
    n, horizon = len(values), len(values[0]) if values else 0
    out = np.empty((n, horizon, policy.context_columns))
    seen: dict[tuple[tuple[str, Any], ...], list[float]] = {}
    for i, run in enumerate(values):
        for t, v in enumerate(run):
            key = () if v is None else tuple(sorted(v.items()))
            columns = seen.get(key)
            if columns is None:
                columns = seen[key] = policy.encode_context(v)
            out[i, t] = columns
    return out


def _features(config: BanditConfig) -> tuple[ContextFeature, ...]:
    oracle = config.oracle
    return oracle.context if isinstance(oracle, RegressionOracleConfig) else ()


def concat_sums(parts: list[PlayerSums]) -> PlayerSums:
    """Per-player sums of several batches of players, as one."""
    return PlayerSums(**{f: np.concatenate([getattr(p, f) for p in parts]) for f in PlayerSums.__dataclass_fields__})


def run_ope(sim: Simulator, logging: BanditConfig, targets: Sequence[BanditConfig], players: int, repeats: int,
            seed: int, chunk: int = DEFAULT_CHUNK, progress: bool = False,
            unavailable: tuple[float, ...] = (), contexts: ContextStream | None = None) -> OpeRun:
    """Log ``repeats`` x ``players`` players and evaluate every target on them, chunk by chunk;
    ``contexts``: the runs' daily contexts, for targets with context features (module docstring);
    a contextual simulator (``sim.context``) gives its own instead, to the logging policy too.

    The direct model's value for a player without history is the mean logged reward of the
    player's repeat (what an analyst with that repeat's data has).
    """
    if contexts is not None and sim.context is not None:
        raise ValueError("a contextual simulator has its own contexts: no other stream")
    total = players * repeats
    per_chunk = max(1, chunk // players) * players  # whole repeats per chunk
    sums: list[list[PlayerSums]] = [[] for _ in targets]
    truth: list[list[FloatArray]] = [[] for _ in targets]
    with tqdm(total=total, unit="player", unit_scale=True, file=sys.stderr, disable=not progress) as bar:
        for first in range(0, total, per_chunk):
            ids = np.arange(first, min(first + per_chunk, total), dtype=np.int64)
            log, mu = simulated_log(sim, logging, seed, ids, unavailable)
            per_player = log.rewards.mean(axis=1).reshape(-1, players)
            fallback = np.repeat(per_player.mean(axis=1), players)
            values = contexts(seed, ids) if contexts is not None else None
            days = sim.contexts(seed, ids)  # a contextual simulator's own (h, n) per feature
            for k, target in enumerate(targets):
                encoded = None if values is None else encode_contexts(target, values)
                if days is not None and Policy(target).context_columns:
                    encoded = encode_days(_features(target), days).transpose(1, 0, 2)
                view = target_view(target, log, fallback, context=encoded)
                sums[k].append(player_sums(log, view))
                truth[k].append(((view.probabilities * mu).sum(axis=2) * log.used).sum(axis=1))
            bar.update(ids.size)
    return OpeRun([concat_sums(s) for s in sums], [np.concatenate(t) for t in truth])


def _mean_se(x: FloatArray) -> tuple[float, float]:
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(x.size)) if x.size > 1 else math.nan


def score(sums: PlayerSums, truth: FloatArray, players: int) -> dict[str, Any]:
    """Truth and, per estimator, bias, RMSE and 95 % coverage over the repeats of one target."""
    repeats = sums.decisions.size // players
    decisions = float(sums.decisions.sum())
    population = math.fsum(truth.tolist()) / decisions
    per_player = truth / np.maximum(sums.decisions, 1)
    sample = np.array([truth[r * players:(r + 1) * players].sum() / sums.decisions[r * players:(r + 1) * players].sum()
                       for r in range(repeats)])
    evals = [summarise(sums.take(slice(r * players, (r + 1) * players))) for r in range(repeats)]
    out: dict[str, Any] = {
        "truth": population,
        "truth_mc_se": float(per_player.std(ddof=1) / math.sqrt(per_player.size)) if per_player.size > 1 else math.nan,
        "truth_sample": {"mean": float(sample.mean()), "sd": float(sample.std(ddof=1)) if repeats > 1 else math.nan},
        "ess": _mean_se(np.array([e.ess for e in evals]))[0],
        "unsupported_share": float(np.mean([e.unsupported_share or 0.0 for e in evals])),
        "estimators": {},
    }
    for name in ESTIMATORS:
        got = [getattr(e, name) for e in evals]
        if any(g is None for g in got):
            out["estimators"][name] = {"identifiable": False, "repeats_identifiable": sum(g is not None for g in got)}
            continue
        est = np.array([g.estimate for g in got])
        se = np.array([g.se for g in got])
        low, high = np.array([g.ci95[0] for g in got]), np.array([g.ci95[1] for g in got])
        err = est - population
        out["estimators"][name] = {
            "identifiable": True,
            "bias": float(err.mean()),
            # mean(est - population) = mean(est - sample value): its error is that of the latter
            "bias_se": float((est - sample).std(ddof=1) / math.sqrt(repeats)) if repeats > 1 else math.nan,
            "rmse": float(np.sqrt(np.mean(err**2))),
            "coverage": float(np.mean((low <= population) & (population <= high))),
            "rmse_sample": float(np.sqrt(np.mean((est - sample) ** 2))),
            "coverage_sample": float(np.mean((low <= sample) & (sample <= high))),
            "mean_se": float(se.mean()),
            "sd": float(est.std(ddof=1)) if repeats > 1 else math.nan,
        }
    return out


def cmd_ope(a: argparse.Namespace) -> int:
    own = a.contexts == "simulator"  # the simulator's contextual variant (sim.context)
    sim = simulator(a.simulator, integer=not a.continuous, context=ContextModel() if own else None)
    try:
        log_name, logging = parse_config(a.logging, sim)
        targets = [parse_config(t, sim) for t in a.target]
    except (ValueError, OSError, ValidationError) as exc:
        print(f"python -m sim ope: invalid config: {exc}", file=sys.stderr)
        return 2
    if not a.contexts and any(Policy(c).context_columns for _, c in targets):
        print("python -m sim ope: a target has context features: give a daily context stream (--contexts)",
              file=sys.stderr)
        return 2
    if a.unavailable and len(a.unavailable) != logging.n_arms:
        print(f"python -m sim ope: --unavailable needs one probability per arm ({logging.n_arms})", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    result = run_ope(sim, logging, [c for _, c in targets], a.players, a.repeats, a.seed, a.chunk,
                     progress=not a.no_progress and sys.stderr.isatty(), unavailable=a.unavailable,
                     contexts=CONTEXT_STREAMS[a.contexts] if a.contexts and not own else None)
    elapsed = time.perf_counter() - t0
    doc: dict[str, Any] = {
        "simulator": a.simulator, "players": a.players, "repeats": a.repeats, "seed": a.seed,
        "horizon": sim.horizon, "logging": {"name": log_name, **logging.model_dump(mode="json")},
        "seconds": round(elapsed, 1), "unavailable": list(a.unavailable), "contexts": a.contexts, "targets": [],
    }
    print(f"{a.simulator} simulator, logging {log_name}: {a.repeats} repeats x {a.players:,} players x "
          f"{sim.horizon} days in {elapsed:.1f} s; bias / RMSE / coverage of the 95 % interval")
    for (name, config), sums, truth in zip(targets, result.sums, result.truth, strict=True):
        entry = {"name": name, "target": config.model_dump(mode="json"), **score(sums, truth, a.players)}
        doc["targets"].append(entry)
        cols = "  ".join(
            f"{e}: {s['bias']:+7.1f} {s['rmse']:6.1f} {s['coverage']:5.3f}" if s["identifiable"] else f"{e}: not identifiable"
            for e, s in entry["estimators"].items())
        print(f"  {name:16} truth {entry['truth']:8.1f}  ess {entry['ess']:8.0f}  {cols}")
    if len(targets) == 1:
        doc["truth"], doc["estimators"] = doc["targets"][0]["truth"], doc["targets"][0]["estimators"]
    if a.json:
        Path(a.json).write_text(json.dumps(_finite(doc), indent=2, allow_nan=False) + "\n")
    return 0


def _finite(x: Any) -> Any:
    """NaN (a standard error from one repeat or one player) as JSON null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return x


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError("must be a positive integer")
    return value


def add_ope_command(sub: Any) -> None:
    """Register ``ope`` on the ``python -m sim`` subparsers."""
    p = sub.add_parser("ope", help="off-policy estimates (IPS, SNIPS, DR) of target policies against the truth")
    p.add_argument("--simulator", choices=SIMULATORS, required=True)
    p.add_argument("--logging", required=True, metavar="CONFIG_JSON",
                   help="the logging policy: a JSON config (inline or a file) or a paper strategy name")
    p.add_argument("--target", required=True, action="append", metavar="CONFIG_JSON",
                   help="a target policy, as --logging; repeat for several (evaluated on the same logs)")
    p.add_argument("--players", type=_positive, default=1000)
    p.add_argument("--repeats", type=_positive, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk", type=_positive, default=DEFAULT_CHUNK, help="players per batch (memory)")
    p.add_argument("--continuous", action="store_true", help="real-valued rewards instead of integer steps")
    p.add_argument("--unavailable", type=lambda s: tuple(float(x) for x in s.split(",")), default=(),
                   metavar="P1,P2,..", help="each arm's probability of being unavailable on a day (sim.field)")
    p.add_argument("--contexts", choices=[*sorted(CONTEXT_STREAMS), "simulator"],
                   help="the day's context for configs with context features: a stream for the targets only "
                        "(calendar), or the simulator's contextual variant (simulator: sim.context; its rewards "
                        "depend on the context and the logging policy may decide in it too)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json")
    p.set_defaults(func=cmd_ope)
