"""The paper's figures from our results (matplotlib, Agg backend, PNG)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from scipy import stats

from sim.engine import CellResult
from sim.experiments import SIMULATORS, STRATEGIES, simulator
from sim.report import LABELS
from sim.simulators import BLOCK, GAMMA_SCALE, GAMMA_SHAPE, Reading

__all__ = ["daily_figure", "steps_figure", "ucb_figure", "write_figures"]


def _days(r: CellResult) -> np.ndarray:
    return np.arange(1, r.daily.size + 1)


def daily_figure(path: Path, results: Sequence[CellResult], sim: str) -> None:
    """Figs. 3-4: average reward by day per strategy, without (above) and with forced exploration."""
    fig, axes = plt.subplots(2, 1, figsize=(7, 7), sharex=True, sharey=True)
    for ax, forced in zip(axes, (False, True), strict=True):
        for s in STRATEGIES:
            r = next(r for r in results if r.cell.simulator.name == sim and r.cell.name == s
                     and (r.cell.config.forced_pulls > 1) == forced)
            ax.plot(_days(r), r.daily, label=LABELS[s], lw=1.2)
        ax.set_title(f"{sim} step simulator, {'forced' if forced else 'no forced'} exploration")
        ax.set_ylabel("average reward (steps)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=2)
    axes[1].set_xlabel("day")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def ucb_figure(path: Path, ucbt: CellResult, ucb1: Sequence[CellResult]) -> None:
    """Fig. 5: UCBT against UCB1 with a tuned and a poorly tuned C, stationary simulator."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for r in (ucbt, *ucb1):
        label = "UCBT" if r is ucbt else f"UCB1 C={r.cell.config.strategy.c:g}"  # type: ignore[union-attr]
        ax.plot(_days(r), r.daily, label=label, lw=1.2)
    ax.set_xlabel("day")
    ax.set_ylabel("average reward (steps)")
    ax.set_title("UCBT vs UCB1, stationary step simulator, no forced exploration")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def steps_figure(path: Path, name: str, seed: int, reading: Reading = "window", blocks: int = 2) -> None:
    """Figs. 1-2 without the Mechanical Turk data: base-step histogram vs the Gamma(2.8, 3100) pdf."""
    steps = simulator(name, reading).range_streams(seed, 0, blocks * BLOCK)[0].ravel()  # type: ignore[arg-type]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(steps, bins=120, range=(0, 40_000), density=True, alpha=0.6,
            label=f"{name} simulator ({steps.size:,} days)")
    x = np.linspace(1, 40_000, 400)
    ax.plot(x, stats.gamma.pdf(x, GAMMA_SHAPE, scale=GAMMA_SCALE), "k", lw=1.5,
            label=f"Gamma(k={GAMMA_SHAPE}, theta={GAMMA_SCALE:g}) pdf")
    ax.set_xlabel("daily steps")
    ax.set_ylabel("density")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_figures(
    out: Path, results: Sequence[CellResult], extra: Sequence[CellResult], seed: int, reading: Reading
) -> list[str]:
    """Write every figure into ``out``; returns their file names."""
    names = []
    for num, sim in zip((3, 4), SIMULATORS, strict=True):
        names.append(f"fig{num}_{sim}_daily.png")
        daily_figure(out / names[-1], results, sim)
    if extra:
        ucbt = next(r for r in results if r.cell.simulator.name == "stationary" and r.cell.name == "ucbt"
                    and r.cell.config.forced_pulls == 1)
        names.append("fig5_ucbt_vs_ucb1.png")
        ucb_figure(out / names[-1], ucbt, extra)
    for num, sim in zip((1, 2), SIMULATORS, strict=True):
        names.append(f"fig{num}_{sim}_steps.png")
        steps_figure(out / names[-1], sim, seed, reading)
    return names
