"""The load run's phases against one server: warm-up, the ramp to the ceiling, the sustained
phase and the overload steps (see the package docstring for what each measures)."""

from __future__ import annotations

import asyncio
import math
import secrets
from dataclasses import asdict, dataclass, field
from typing import Any

from sim.load.generators import Generators
from sim.load.options import LoadOptions, log
from sim.load.report import keeps_up, summarize
from sim.load.results import PhaseResult
from sim.load.sampling import PhaseRunner
from sim.replay.client import StrideClient
from sim.replay.runner import experiment_body

__all__ = ["Ramp", "experiment_config", "ramp", "run_load"]


def experiment_config() -> Any:
    """The pattern simulator's epsilon-greedy + regression cell with forced exploration."""
    from app.bandit import BanditConfig, EGreedyConfig, RegressionOracleConfig
    from sim.simulators import ARM_VALUES

    return BanditConfig(arm_values=ARM_VALUES, strategy=EGreedyConfig(epsilon=0.03),
                        oracle=RegressionOracleConfig.model_validate({}), forced_pulls=4)


@dataclass
class Ramp:
    """The ramp's steps and what they found: the ceiling, its step, the first saturated step."""

    steps: list[dict[str, Any]] = field(default_factory=list)
    ceiling: float = 0.0
    best: PhaseResult | None = None
    saturated: PhaseResult | None = None


def _ramp_line(rate: float, p: PhaseResult, ok: bool) -> str:
    return (f"  ramp {rate:7.1f}/s: {p.achieved_cycles_per_s:7.1f} cycles/s, p99 "
            f"{p.latency_ms['cycle'].get('p99')} ms, errors {p.errors}, server CPU "
            f"{p.server.get('cpu_percent')}% (+{p.server.get('run_queue_wait_percent')}% waiting; loop "
            f"runnable {p.server.get('loop_runnable_percent')}%), "
            f"generator CPU {p.generator.get('cpu_percent')}%, machine {p.machine.get('busy_percent')}% "
            f"-> {'ok' if ok else 'saturated'}")


async def ramp(run: PhaseRunner, o: LoadOptions, pause: float) -> Ramp:
    """Rates ``start_rate * ramp_factor**i`` up to the first step that does not keep up, then
    ``refine`` geometric bisections between the last rate that kept up and it."""
    out = Ramp()
    ok_rate, bad_rate = 0.0, math.inf
    rate = o.start_rate
    refining = 0
    for _ in range(64):  # bounded: the rate grows geometrically to max_rate, then a few bisections
        p = await run.phase(f"ramp@{rate:g}", rate, o.step_duration, grace=max(2.0, o.step_duration))
        ok = keeps_up(p, o)
        out.steps.append({**p.as_dict(), "keeps_up": ok})
        log(o, _ramp_line(rate, p, ok))
        if ok:
            ok_rate = max(ok_rate, rate)
            if p.achieved_cycles_per_s > out.ceiling:
                out.ceiling, out.best = p.achieved_cycles_per_s, p
        else:
            bad_rate = min(bad_rate, rate)
            if out.saturated is None or rate < out.saturated.offered_rate:
                out.saturated = p
            await asyncio.sleep(pause)  # let the saturated step's backlog clear
        if bad_rate == math.inf:
            if rate >= o.max_rate:
                break
            rate = min(o.max_rate, rate * o.ramp_factor)
            continue
        if ok_rate <= 0:  # the first step was already too fast: step down
            if rate / o.ramp_factor < 1.0:
                break
            rate = round(rate / o.ramp_factor, 1)
            continue
        if refining >= o.refine:
            break
        refining += 1
        rate = round(math.sqrt(ok_rate * bad_rate), 1)
    if out.ceiling <= 0:
        out.ceiling = o.start_rate / o.ramp_factor
    return out


async def _sustained_and_overload(run: PhaseRunner, o: LoadOptions, ceiling: float,
                                  pause: float) -> tuple[PhaseResult, list[PhaseResult]]:
    await asyncio.sleep(1.0)
    sustained_rate = round(o.sustain_fraction * ceiling, 1)
    s = await run.phase("sustained", sustained_rate, o.duration)
    log(o, f"  sustained {sustained_rate}/s for {o.duration:g} s: p99 {s.latency_ms['next_arm'].get('p99')} ms "
           f"(next-arm), errors {s.errors}, server CPU {s.server.get('cpu_percent')}%")
    overload: list[PhaseResult] = []
    for m in o.overload:
        await asyncio.sleep(pause)
        p = await run.phase(f"overload x{m:g}", round(m * ceiling, 1), o.step_duration, grace=o.timeout + 2)
        overload.append(p)
        log(o, f"  overload x{m:g} ({p.offered_rate}/s): statuses {dict(p.statuses)}, shed p99 "
               f"{p.shed_latency_ms.get('p99')} ms")
    return s, overload


async def run_load(url: str, admin_key: str, options: LoadOptions, root_pid: int | None = None,
                   postgres: bool = False) -> dict[str, Any]:
    """Ramp, sustained and overload phases against the server at ``url``."""
    async with StrideClient(url, key=admin_key, concurrency=4) as admin:
        exp = await admin.create_experiment(
            experiment_body(f"load {secrets.token_hex(4)}", experiment_config(), seed=1))
        key = await admin.create_key(int(exp["id"]), label="load")
    o = options
    gens = Generators(url, key, o, secrets.token_hex(3))
    run = PhaseRunner(gens, o, root_pid, postgres)
    try:
        await run.phase("warmup", o.start_rate, o.warmup)
        pause = min(2.0, 2 * o.step_duration)
        found = await ramp(run, o, pause)
        s, overload = await _sustained_and_overload(run, o, found.ceiling, pause)
    finally:
        gens.close()
    return {
        "options": asdict(o),
        "summary": summarize(o, found.ceiling, found.best, found.saturated, s, overload),
        "ramp": found.steps,
        "sustained": s.as_dict(),
        "overload": [p.as_dict() for p in overload],
    }
