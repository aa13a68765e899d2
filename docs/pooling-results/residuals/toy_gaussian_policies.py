"""The idealized per-player problem of the pattern simulator at h = 0.2, to see what an index policy
could earn with correct beliefs (docs/pooling.md, "Lag-adjusted arm effects").

Each player's effect of A and B relative to C is (c_a - c_C + d_a - d_C) * 8254 (the AR process's
mean base steps), d ~ U(-0.2, 0.2); beliefs: independent normals with the true mean and variance of
those effects, C known; each pull of an arm observes its effect plus N(0, sigma^2) noise (sigma:
3673, the 7-lag AR residual; 4107, the 1-lag one; 5200, about the stationary simulator's), 69 days
(day 2 on). Prints the mean daily gain over always-C (days 1-70, day 1 counted as C).

    python docs/pooling-results/residuals/toy_gaussian_policies.py
"""

import math

import numpy as np
from scipy.stats import norm

S = 8254.0
N = 200_000
rng = np.random.default_rng(1)


def play(sigma: float, bonus, tscale: float = 1.0, horizon: int = 69) -> float:
    d = rng.uniform(-0.2, 0.2, (N, 3))
    eff = (np.array([-0.1, 0.0, 0.1]) + d) * S
    eff = eff - eff[:, [2]]
    mu = np.tile([-0.2 * S, -0.1 * S, 0.0], (N, 1))
    v = np.tile(np.array([2.0, 2.0, 1e-9]) * 0.04 / 3 * S * S * tscale, (N, 1))
    total = 0.0
    i = np.arange(N)
    for t in range(horizon):
        left = horizon - t
        a = np.argmax(mu + bonus(mu, v, sigma, left), axis=1)
        y = eff[i, a] + rng.normal(0.0, sigma, N)
        total += eff[i, a].mean()
        vv = v[i, a]
        k = vv / (vv + sigma**2)
        mu[i, a] += k * (y - mu[i, a])
        v[i, a] = vv * (1 - k)
    return total / 70


def _rival_gap(mu):
    best = np.sort(mu, axis=1)
    other = np.where(mu == best[:, [2]], best[:, [1]], best[:, [2]])
    return np.abs(mu - other)


def kg_star(pulls: tuple[int, ...]):
    def bonus(mu, v, sigma, left):
        gap, out = _rival_gap(mu), np.zeros_like(mu)
        for m in pulls:
            if m >= left:
                break
            s = v / np.sqrt(v + sigma**2 / m)
            z = -gap / np.maximum(s, 1e-9)
            out = np.maximum(out, (left - m) / m * s * (z * norm.cdf(z) + norm.pdf(z)))
        return out
    return bonus


def bayes_ucb(q):
    return lambda mu, v, sigma, left: np.sqrt(v) * q(left)


if __name__ == "__main__":
    for sigma in (3673.0, 4107.0, 5200.0):
        print(f"sigma {sigma:.0f}: KG {play(sigma, kg_star((1,))):.1f}, "
              f"KG(*) {play(sigma, kg_star((1, 2, 3, 5, 8, 12, 20, 30, 45))):.1f}, "
              f"KG(*) believing twice the spread {play(sigma, kg_star((1, 2, 3, 5, 8, 12, 20, 30, 45)), 2.0):.1f}, "
              f"Bayes-UCB 1-1/L {play(sigma, bayes_ucb(lambda L: norm.ppf(1 - 1 / (L + 1)))):.1f}, "
              f"Bayes-UCB sqrt(log(L/2)) {play(sigma, bayes_ucb(lambda L: math.sqrt(max(math.log(L / 2), 0)))):.1f}")
