"""Thompson sampling's logged distribution is the posterior's argmax probability.

Independent t posteriors (mean oracle): against adaptive quadrature (scipy.integrate.quad, a
different method: x-space, many breakpoints) and against 10^7 posterior draws. Regression
posterior: against 10^7 draws of the coefficients from the multivariate t (so the arms' shared,
correlated predictions are drawn jointly), and the arms between the extreme O_a never chosen.
"""

from __future__ import annotations

import itertools

import numpy as np
import pydantic
import pytest
from scipy import integrate, special

from app.bandit import BanditConfig, Policy, ThompsonConfig
from app.bandit.thompson import coefficient_sign, independent_t

DRAWS = 10**7


def _pdf(nu: float, z: float) -> float:
    return float(np.exp(special.gammaln((nu + 1) / 2) - special.gammaln(nu / 2) - 0.5 * np.log(nu * np.pi)
                        - (nu + 1) / 2 * np.log1p(z * z / nu)))


def _quad(m: np.ndarray, s: np.ndarray, d: np.ndarray) -> np.ndarray:
    k = len(m)
    qs = (-1e9, -1e6, -1e4, -1e3, -100, -30, -10, -5, -3, -2, -1, -0.5, 0, 0.5, 1, 2, 3, 5, 10, 30, 100, 1e3, 1e4, 1e6, 1e9)
    edges = [-np.inf, *sorted({float(m[c] + s[c] * q) for c in range(k) for q in qs}), np.inf]
    out = []
    for a in range(k):
        def g(x: float, a: int = a) -> float:
            v = _pdf(d[a], (x - m[a]) / s[a]) / s[a]
            for b in range(k):
                if b != a:
                    v *= special.stdtr(d[b], (x - m[b]) / s[b])
            return v

        out.append(sum(integrate.quad(g, lo, hi, epsabs=1e-15, epsrel=1e-13, limit=200)[0]
                       for lo, hi in itertools.pairwise(edges)))
    return np.array(out)


def _states(count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Posteriors like a 70-day study's: 3 arms, 2..69 pulls each, step-count means and spreads."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        n = rng.integers(2, 70, 3)
        out.append((8000 + rng.normal(0, 800, 3), rng.uniform(1000, 6000, 3) / np.sqrt(n), n - 1))
    return out


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
def test_independent_t_matches_quadrature_to_1e6() -> None:
    worst = 0.0
    for m, s, d in _states(40, 11):
        got = independent_t(m[None], s[None], d[None])[0]
        worst = max(worst, float(np.abs(got - _quad(m, s, d)).max()))
    assert worst < 1e-6, worst


@pytest.mark.parametrize("case", [
    ((8000.0, 8400.0, 7900.0), (500.0, 900.0, 300.0), (9, 3, 20)),
    ((8000.0, 8000.0, 8000.0), (400.0, 400.0, 400.0), (1, 1, 60)),  # Cauchy posteriors
    ((8224.0, 8727.0, 8337.0), (113.0, 19.0, 43.0), (21, 32, 65)),  # a tail probability ~1e-4
])
def test_independent_t_matches_monte_carlo(case: tuple[tuple[float, ...], ...]) -> None:
    m, s, d = (np.array(x, dtype=np.float64) for x in case)
    got = independent_t(m[None], s[None], d[None].astype(np.int64))[0]
    rng = np.random.default_rng(3)
    counts = np.zeros(3)
    for _ in range(10):
        draws = m + s * rng.standard_t(d, size=(DRAWS // 10, 3))
        counts += np.bincount(draws.argmax(axis=1), minlength=3)
    freq = counts / DRAWS
    se = np.sqrt(np.maximum(got * (1 - got), 1e-12) / DRAWS)
    assert np.all(np.abs(freq - got) < 5 * se + 1e-6), (freq, got)


@pytest.mark.slow
def test_regression_posterior_matches_monte_carlo_of_the_coefficients() -> None:
    """A fitted regression oracle's distribution == argmax frequencies of predictions made with
    coefficient vectors drawn from the multivariate-t posterior (arms correlated through beta)."""
    arm_values = (-0.2, -0.1, 0.0, -0.2)
    cfg = BanditConfig(arm_values=arm_values, strategy={"kind": "thompson", "scale": 1.5},
                       oracle={"kind": "regression", "lags": 2})
    policy = Policy(cfg)
    rng = np.random.default_rng(8)
    t = 14
    arms = rng.integers(0, 4, (1, t))
    rewards = np.rint(6000 + 800 * np.asarray(arm_values)[arms] * 10 + rng.normal(0, 1500, (1, t)))
    state = policy.fold(arms, rewards, np.ones((1, t), dtype=bool))
    est = policy.oracle.estimate(state, with_stderr=True)
    assert est.effect_dof is not None and int(est.effect_dof[0]) == t - 4
    got = policy.strategy.distribution(est, arm_values)[0]  # type: ignore[union-attr]
    # The posterior from scratch: X, y as the oracle builds them (intercept, 2 zero-padded lags, O).
    y = rewards[0] / 10_000.0
    o = np.asarray(arm_values)[arms[0]]
    lag1, lag2 = np.r_[0.0, y[:-1]], np.r_[0.0, 0.0, y[:-2]]
    x = np.column_stack([np.ones(t), lag1, lag2, o])
    beta, rss = np.linalg.lstsq(x, y, rcond=None)[:2]
    nu = t - 4
    cov = 1.5**2 * rss[0] / nu * np.linalg.inv(x.T @ x)
    features = np.array([[1.0, y[-1], y[-2], v] for v in arm_values])
    counts = np.zeros(4)
    for _ in range(10):
        z = rng.multivariate_normal(np.zeros(4), cov, size=DRAWS // 10)
        draws = beta + z / np.sqrt(rng.chisquare(nu, size=(DRAWS // 10, 1)) / nu)
        pred = draws @ features.T
        top = pred.max(axis=1, keepdims=True)
        ties = pred == top
        counts += (ties / ties.sum(axis=1, keepdims=True)).sum(axis=0)
    freq = counts / DRAWS
    se = np.sqrt(np.maximum(got * (1 - got), 1e-12) / DRAWS)
    assert np.all(np.abs(freq - got) < 5 * se + 1e-6), (freq, got)
    assert got[1] == 0.0 and got[0] == got[3] and got[2] > 0  # the middle arm: never; tied extremes share


def test_coefficient_sign_closed_form() -> None:
    p = coefficient_sign(np.array([2.0, -1.0, 0.0, 5.0]), np.array([1.0, 1.0, 1.0, 0.0]), np.array([5, 5, 5, 5]),
                         1.0, (0.0, 1.0, 2.0))
    up = special.stdtr(5, 2.0)
    np.testing.assert_allclose(p[0], [1 - up, 0.0, up], rtol=1e-15)
    np.testing.assert_allclose(p[2], [0.5, 0.0, 0.5], rtol=1e-15)
    np.testing.assert_array_equal(p[3], [0.0, 0.0, 1.0])  # zero posterior spread: certain
    same = coefficient_sign(np.array([2.0]), np.array([1.0]), np.array([5]), 1.0, (0.3, 0.3))
    np.testing.assert_array_equal(same[0], [0.5, 0.5])


def test_unknown_arms_are_tried_first_and_point_masses() -> None:
    p = independent_t(np.array([[1.0, np.inf, 3.0], [5.0, 5.0, 4.0]]), np.array([[1.0, np.inf, 1.0], [0.0, 0.0, 0.0]]),
                      np.array([[3, 0, 3], [4, 4, 4]]))
    np.testing.assert_array_equal(p[0], [0.0, 1.0, 0.0])
    np.testing.assert_allclose(p[1], [0.5, 0.5, 0.0], atol=1e-7)


@pytest.mark.parametrize("bad", [{"scale": 0.0}, {"scale": -1.0}, {"min_pulls": 1}, {"scale": "1"}, {"scale": float("nan")}])
def test_invalid_thompson_config(bad: dict[str, object]) -> None:
    with pytest.raises(pydantic.ValidationError):
        ThompsonConfig.model_validate({"kind": "thompson", **bad})
