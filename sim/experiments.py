"""The paper's experiment grid: strategies, Table 5's parameters, and the cells built from them."""

from __future__ import annotations

from pydantic import TypeAdapter

from app.bandit import STRATEGIES as CORE_STRATEGIES
from app.bandit import (
    BanditConfig,
    MeanOracleConfig,
    OracleConfig,
    PoolingConfig,
    RegressionOracleConfig,
    StrategyConfig,
)
from sim.context import ContextModel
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
    "TUNED_PARAMETER",
    "cell",
    "paper_cells",
    "simulator",
]

# The paper's cell names: a core strategy kind (app.bandit.STRATEGIES), with "_reg" over the
# regression oracle, else over the mean oracle.
STRATEGIES = ("ucb1", "ucbt", "egreedy", "edecr", "egreedy_reg", "edecr_reg")
# Beyond the paper (python -m sim beyond): UCB over the regression oracle, Thompson sampling.
BEYOND = ("ucb1_reg", "ucbt_reg", "thompson", "thompson_reg")
# The one tuned parameter of a core strategy (Table 5 gives its value per simulator); a strategy
# kind that is absent here takes none.
TUNED_PARAMETER = {"ucb1": "c", "egreedy": "epsilon", "edecr": "epsilon", "thompson": "scale"}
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


def simulator(name: SimulatorName, reading: Reading = "window", integer: bool = True,
              heterogeneity: float = 0.0, context: ContextModel | None = None) -> Simulator:
    """One of the paper's simulators; ``context``: its contextual variant (sim/context.py)."""
    return Simulator(name, reading if name == "pattern" else "window", integer, heterogeneity=heterogeneity,
                     context=context)


_STRATEGY_CONFIG: TypeAdapter[StrategyConfig] = TypeAdapter(StrategyConfig)


def strategy_config(strategy: str, param: float | None) -> StrategyConfig:
    """The core's config of cell name ``strategy`` (a core strategy kind, "_reg" dropped)."""
    kind = strategy.removesuffix("_reg")
    if kind not in CORE_STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}")
    name = TUNED_PARAMETER.get(kind)
    if name is None:
        return _STRATEGY_CONFIG.validate_python({"kind": kind})
    if param is None:
        raise ValueError(f"{strategy} needs a parameter")
    return _STRATEGY_CONFIG.validate_python({"kind": kind, name: param})


def cell(
    strategy: str,
    sim: Simulator,
    forced: bool,
    param: float | None = None,
    regression: RegressionOracleConfig | None = None,
    name: str | None = None,
    min_propensity: float = 0.0,
    pooling: PoolingConfig | None = None,
) -> Cell:
    """A cell of ``strategy`` (one of STRATEGIES or BEYOND) in ``sim``; ``param`` defaults to
    Table 5's (Thompson: THOMPSON_SCALE); ``pooling``: learn across players (cohort mode)."""
    base = strategy.removesuffix("_reg")
    if param is None and base in TUNED_PARAMETER:
        param = THOMPSON_SCALE[sim.name] if base == "thompson" else TABLE5[sim.name][base]
    oracle: OracleConfig = (regression or RegressionOracleConfig.model_validate({})) if strategy.endswith("_reg") else MeanOracleConfig.model_validate({})
    config = BanditConfig(arm_values=ARM_VALUES, strategy=strategy_config(strategy, param), oracle=oracle,
                          forced_pulls=FORCED_PULLS[forced], min_propensity=min_propensity, pooling=pooling)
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
