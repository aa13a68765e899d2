"""Checks of the simulators themselves: Table 1's regression and the burn-in measurement."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import stats

from sim.simulators import HORIZON, Simulator

__all__ = ["LagFit", "backward_elimination", "burn_in_profile", "lag_ols"]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class LagFit:
    """OLS with intercept of S_t on the kept lags: coefficients and two-sided t-test p-values."""

    lags: tuple[int, ...]
    intercept: float
    coef: dict[int, float]
    pvalues: dict[int, float]
    eliminated: tuple[int, ...]


def lag_ols(series: FloatArray, lags: tuple[int, ...], max_lag: int = 7) -> tuple[float, dict[int, float], dict[int, float]]:
    """OLS of ``series[t]`` on 1 and ``series[t - l]`` for l in ``lags``, over t = max_lag..end.

    Returns (intercept, coef by lag, p-value by lag) with p from the t statistic with n - p
    degrees of freedom.
    """
    y = series[max_lag:]
    n = y.size
    x = np.column_stack([np.ones(n)] + [series[max_lag - lag : series.size - lag] for lag in lags])
    beta, *_ = np.linalg.lstsq(x, y, rcond=None)
    resid = y - x @ beta
    dof = n - x.shape[1]
    sigma2 = resid @ resid / dof
    cov = sigma2 * np.linalg.inv(x.T @ x)
    tstat = beta / np.sqrt(np.diag(cov))
    p = 2.0 * stats.t.sf(np.abs(tstat), dof)
    return float(beta[0]), {lag: float(b) for lag, b in zip(lags, beta[1:], strict=True)}, {
        lag: float(q) for lag, q in zip(lags, p[1:], strict=True)
    }


def backward_elimination(series: FloatArray, max_lag: int = 7, alpha: float = 0.05) -> LagFit:
    """Section III-B: drop the least significant lag until every remaining p-value is < alpha."""
    lags = tuple(range(1, max_lag + 1))
    eliminated: list[int] = []
    while True:
        icpt, coef, p = lag_ols(series, lags, max_lag)
        worst = max(lags, key=lambda lag: p[lag])
        if p[worst] < alpha or len(lags) == 1:
            return LagFit(lags, icpt, coef, p, tuple(eliminated))
        eliminated.append(worst)
        lags = tuple(lag for lag in lags if lag != worst)


def burn_in_profile(
    seed: int, n_blocks: int, burn_ins: tuple[int, ...], reference: int, horizon: int = HORIZON, n_ref: int = 4
) -> list[tuple[int, float, float]]:
    """How far a run's window mean is from stationarity after ``b`` burn-in days.

    Runs the AR process from Gamma primes over ``n_blocks`` blocks of runs; for each b returns
    (b, mean over runs of (the window mean starting after b days minus the reference), its
    standard error). The reference of a run is the mean of its ``n_ref`` consecutive windows
    starting after ``reference`` days; sharing runs between the two cancels most of the noise.
    """
    sim = Simulator("pattern", horizon=reference + n_ref * horizon, burn_in=0)
    steps = np.concatenate([sim.block(seed, b)[0] for b in range(n_blocks)], axis=1)
    ref = steps[reference:].mean(axis=0)
    rows = []
    for b in burn_ins:
        d = steps[b : b + horizon].mean(axis=0) - ref
        rows.append((b, float(d.mean()), float(d.std(ddof=1) / np.sqrt(d.size))))
    return rows
