"""The paper's experiment grid: strategies, Table 5's parameters, and the cells built from them."""

from __future__ import annotations

from app.bandit import (
    BanditConfig,
    EDecrConfig,
    EGreedyConfig,
    MeanOracleConfig,
    OracleConfig,
    RegressionOracleConfig,
    StrategyConfig,
    ThompsonConfig,
    UCB1Config,
    UCBTConfig,
)
from sim.engine import Cell
from sim.simulators import ARM_VALUES, Reading, Simulator, SimulatorName

__all__ = [
    "BEYOND",
    "FIG5_C",
    "FORCED_PULLS",
    "SIMULATORS",
    "STRATEGIES",
    "TABLE5",
    "THOMPSON_SCALE",
    "cell",
    "paper_cells",
    "simulator",
]

STRATEGIES = ("ucb1", "ucbt", "egreedy", "edecr", "egreedy_reg", "edecr_reg")
# Beyond the paper (python -m sim beyond): UCB over the regression oracle, Thompson sampling.
BEYOND = ("ucb1_reg", "ucbt_reg", "thompson", "thompson_reg")
SIMULATORS: tuple[SimulatorName, ...] = ("stationary", "pattern")
# Section IV-B: "no forced exploration" is one pull per arm, "forced" four.
FORCED_PULLS = {False: 1, True: 4}
# Table 5 (inputs of the experiments): UCB1's C, epsilon-greedy's and epsilon-decreasing's epsilon.
TABLE5: dict[SimulatorName, dict[str, float]] = {
    "stationary": {"ucb1": 2500.0, "egreedy": 0.11, "edecr": 0.7},
    "pattern": {"ucb1": 1600.0, "egreedy": 0.03, "edecr": 1.0},
}
# Thompson's posterior scale, chosen with `python -m sim tune` as Table 5's values were
# (docs/reproduction.md); ucb1_reg uses Table 5's C.
THOMPSON_SCALE: dict[SimulatorName, float] = {"stationary": 0.5, "pattern": 0.25}
# Fig. 5: UCBT against UCB1 with a tuned and a poorly tuned C, stationary simulator.
FIG5_C = (1600.0, 10000.0)


def simulator(name: SimulatorName, reading: Reading = "window", integer: bool = True) -> Simulator:
    return Simulator(name, reading if name == "pattern" else "window", integer)


def strategy_config(strategy: str, param: float | None) -> StrategyConfig:
    base = strategy.removesuffix("_reg")
    if base == "ucbt":
        return UCBTConfig.model_validate({})
    if base == "thompson":
        return ThompsonConfig.model_validate({} if param is None else {"scale": param})
    if param is None:
        raise ValueError(f"{strategy} needs a parameter")
    if base == "ucb1":
        return UCB1Config(c=param)
    if base == "egreedy":
        return EGreedyConfig(epsilon=param)
    if base == "edecr":
        return EDecrConfig(epsilon=param)
    raise ValueError(f"unknown strategy {strategy!r}")


def cell(
    strategy: str,
    sim: Simulator,
    forced: bool,
    param: float | None = None,
    regression: RegressionOracleConfig | None = None,
    name: str | None = None,
    min_propensity: float = 0.0,
) -> Cell:
    """A cell of ``strategy`` (one of STRATEGIES or BEYOND) in ``sim``; ``param`` defaults to
    Table 5's (Thompson: THOMPSON_SCALE)."""
    base = strategy.removesuffix("_reg")
    if param is None and base == "thompson":
        param = THOMPSON_SCALE[sim.name]
    elif param is None and base != "ucbt":
        param = TABLE5[sim.name][base]
    oracle: OracleConfig = (regression or RegressionOracleConfig.model_validate({})) if strategy.endswith("_reg") else MeanOracleConfig.model_validate({})
    config = BanditConfig(arm_values=ARM_VALUES, strategy=strategy_config(strategy, param), oracle=oracle,
                          forced_pulls=FORCED_PULLS[forced], min_propensity=min_propensity)
    return Cell(name or strategy, sim, config)


def paper_cells(
    reading: Reading = "window", integer: bool = True, regression: RegressionOracleConfig | None = None
) -> list[Cell]:
    """The 24 cells of Tables 3 and 4, in (simulator, forced, strategy) order."""
    return [
        cell(s, simulator(name, reading, integer), forced, regression=regression)
        for name in SIMULATORS
        for forced in (False, True)
        for s in STRATEGIES
    ]


def fig5_cells(integer: bool = True) -> list[Cell]:
    """UCB1 with Fig. 5's two values of C, stationary simulator, no forced exploration."""
    sim = simulator("stationary", integer=integer)
    return [cell("ucb1", sim, False, param=c, name=f"ucb1_c{c:g}") for c in FIG5_C]
