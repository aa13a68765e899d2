import numpy as np
import pytest

from sim.analysis import backward_elimination
from sim.simulators import (
    ARM_HIGH,
    ARM_LOW,
    BLOCK,
    GAMMA_SCALE,
    GAMMA_SHAPE,
    PATTERN_BETA,
    PATTERN_C,
    Simulator,
    ar_process,
)

SIMS = [Simulator("stationary"), Simulator("pattern"), Simulator("pattern", "literal")]


def test_stationary_moments() -> None:
    steps, adjust = Simulator("stationary").range_streams(3, 0, 2 * BLOCK)
    x = steps.ravel()
    mean, var = GAMMA_SHAPE * GAMMA_SCALE, GAMMA_SHAPE * GAMMA_SCALE**2
    # SE of the mean sqrt(var/n); of the variance ~ var * sqrt((2 + 6/k) / n) for a Gamma(k).
    assert abs(x.mean() - mean) < 4 * np.sqrt(var / x.size)
    assert abs(x.var() - var) < 4 * var * np.sqrt((2 + 6 / GAMMA_SHAPE) / x.size)
    u = adjust.ravel()
    assert u.min() >= 0.0 and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 4 * np.sqrt(1 / 12 / u.size)


def test_pattern_window_mean_matches_an_independent_long_run_estimate() -> None:
    runs = Simulator("pattern").range_streams(5, 0, 4 * BLOCK)[0]
    window = runs.mean(axis=0)  # per-run 70-day means: independent across runs
    # Independent estimate: other seed, 4096 streams each run 1000 days past a 1000-day burn-in.
    long = Simulator("pattern", horizon=1000, burn_in=1000).block(6, 0)[0].mean(axis=0)
    se = np.hypot(window.std(ddof=1) / np.sqrt(window.size), long.std(ddof=1) / np.sqrt(long.size))
    assert abs(window.mean() - long.mean()) < 4 * se
    assert runs.min() >= 0.0


@pytest.mark.slow
def test_literal_reading_starts_away_from_stationarity() -> None:
    lit = Simulator("pattern", "literal").range_streams(7, 0, 16 * BLOCK)[0]
    win = Simulator("pattern").range_streams(7, 0, 16 * BLOCK)[0]
    first = lit[:7].ravel()  # days 1-7 are Gamma(2.8, 3100) draws
    var = GAMMA_SHAPE * GAMMA_SCALE**2
    assert abs(first.mean() - GAMMA_SHAPE * GAMMA_SCALE) < 4 * np.sqrt(var / first.size)
    lm, wm = lit.mean(axis=0), win.mean(axis=0)
    se = np.hypot(lm.std(ddof=1), wm.std(ddof=1)) / np.sqrt(lm.size)
    # Gamma primes (mean 8680) sit above the AR process's stationary mean: the literal runs'
    # 70-day mean stays higher than the stationary windows'.
    assert lm.mean() - wm.mean() > 3 * se


def test_ar_process_recursion_by_hand() -> None:
    prime = np.array([[1000.0], [2000.0], [3000.0], [4000.0], [5000.0], [6000.0], [7000.0]])
    noise = np.array([[5000.0], [6000.0]])
    out = ar_process(prime, noise, np.random.default_rng(0))
    lags = [7000.0, 6000.0, 5000.0, 4000.0, 3000.0, 2000.0, 1000.0]  # lag 1 first
    s8 = PATTERN_C + sum(b * x for b, x in zip(PATTERN_BETA, lags, strict=True)) + 5000.0
    s9 = PATTERN_C + sum(b * x for b, x in zip(PATTERN_BETA, [s8, *lags[:-1]], strict=True)) + 6000.0
    np.testing.assert_allclose(out[:, 0], [s8, s9], rtol=1e-12)


def test_ar_process_redraws_negative_days() -> None:
    prime = np.zeros((7, 1000))
    noise = np.zeros((3, 1000))  # C + 0 < 0: every day must be redrawn until non-negative
    out = ar_process(prime, noise, np.random.default_rng(1))
    assert (out >= 0.0).all()
    assert (out[0] > 0.0).all()


@pytest.mark.parametrize("sim", SIMS, ids=lambda s: f"{s.name}-{s.reading}")
def test_block_contract(sim: Simulator) -> None:
    seed = 11
    first, n = BLOCK - 100, 300  # straddles a block boundary
    steps, adjust = sim.range_streams(seed, first, n)
    assert steps.shape == adjust.shape == (sim.horizon, n)
    ids = [first + 299, first + 3, first + 150]  # any order, alone or together
    s2, u2 = sim.streams(seed, ids)
    np.testing.assert_array_equal(s2, steps[:, [299, 3, 150]])
    np.testing.assert_array_equal(u2, adjust[:, [299, 3, 150]])
    s3, _ = sim.streams(seed, [first + 150])
    np.testing.assert_array_equal(s3[:, 0], steps[:, 150])
    whole, _ = sim.block(seed, 0)
    np.testing.assert_array_equal(whole[:, first:], steps[:, :100])
    other, _ = sim.range_streams(seed + 1, first, n)
    assert not np.array_equal(other, steps)


def test_simulators_and_readings_have_distinct_streams() -> None:
    blocks = [s.block(1, 0)[1] for s in SIMS]
    assert not np.array_equal(blocks[0], blocks[1])
    assert not np.array_equal(blocks[1], blocks[2])


def test_rewards() -> None:
    sim = Simulator("stationary", integer=False)
    steps = np.full(6, 10_000.0)
    u = np.array([0.0, 0.5, 0.999, 0.0, 0.5, 0.999])
    arms = np.array([0, 1, 2, 2, 0, 1])
    r = sim.rewards(steps, u, arms) / steps - 1.0
    np.testing.assert_allclose(r, ARM_LOW[arms] + (ARM_HIGH[arms] - ARM_LOW[arms]) * u)
    rounded = Simulator("stationary").rewards(steps + 0.3, u, arms)
    np.testing.assert_array_equal(rounded, np.rint((steps + 0.3) * (1 + r)))


def test_table1_structure_on_a_short_stream() -> None:
    # Lag 5 has coefficient 0 in the generator; at 50k days the other six are far past p < 0.001.
    fit = backward_elimination(Simulator("pattern").stream(1, 50_000))
    assert fit.eliminated == (5,)
    assert fit.lags == (1, 2, 3, 4, 6, 7)
    assert max(fit.pvalues.values()) < 0.001
    for lag, b in zip(range(1, 8), PATTERN_BETA, strict=True):
        if lag != 5:
            assert abs(fit.coef[lag] - b) < 0.03
