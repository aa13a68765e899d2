"""The contrast cubature's accuracy (app.bandit.cubature) against a finer rule of the same kind.

``python docs/scripts/cubature_accuracy.py [--cases 12] [--reference 18] [--arms 3 4 5 6] [--points K:N ...]``

For K = 3..6 it draws scale matrices of two kinds, (a) random (A A' with rows scaled by
exp(N(0, spread^2)), spread 0.3 / 1 / 2, nu from 1 to 1,000) and (b) regression-like (the
contrast block sigma^2 D (X'X + 0.01 I)^-1 D' of 70 observations of an intercept, a binary and a
numeric feature, the arm indicators and the binary x arm interaction, with unbalanced pulls
drawn from a Dirichlet(0.7) so that some arms have none, today's binary feature 0 or 1), and
prints the largest and median absolute error of the production rule (``POINTS[K]`` lattice
points) against the same code on 2^reference points, with the range of the scale matrices'
condition numbers (``--points 5:32768`` measures another rule size for K = 5). A
self-convergence figure: the t tables' own error (about 1e-7) is common to
both; tests/core/test_cubature.py checks against independent references.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

import app.bandit.cubature as cubature


def _random(rng: np.random.Generator, k: int, spread: float) -> tuple[Any, Any, int]:
    a = rng.normal(size=(k, k)) * np.exp(rng.normal(size=k) * spread)[:, None]
    cov = a @ a.T
    d = np.eye(k) - np.eye(k)[[0] * k]
    mu = rng.normal(size=k) * np.sqrt(np.diag(cov)).mean()
    return mu, d @ cov @ d.T, int(rng.choice([1, 3, 10, 60, 1000]))


def _regression(rng: np.random.Generator, k: int) -> tuple[Any, Any, int]:
    n = 70
    arms = rng.choice(k, n, p=rng.dirichlet(np.ones(k) * 0.7))
    ctx = np.stack([rng.random(n) < 0.3, rng.normal(size=n)], 1).astype(float)
    ind = (arms[:, None] == np.arange(1, k)[None]).astype(float)
    x = np.concatenate([np.ones((n, 1)), ctx, ind, ctx[:, :1] * ind], 1)
    inv = np.linalg.inv(x.T @ x + 0.01 * np.eye(x.shape[1]))
    w = float(rng.random() < 0.5)
    d = np.zeros((k, x.shape[1]))
    d[1:, 3 : 2 + k] = np.eye(k - 1)
    d[1:, 2 + k :] = w * np.eye(k - 1)
    c = d @ inv @ d.T * 0.09
    mu = rng.normal(size=k) * 0.3 * np.sqrt(np.diag(c)[1:].mean())
    return mu, c, n - x.shape[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=12)
    ap.add_argument("--reference", type=int, default=18)
    ap.add_argument("--arms", type=int, nargs="*", default=[3, 4, 5, 6])
    ap.add_argument("--points", nargs="*", default=[], help="K:N, the rule's points for K arms")
    args = ap.parse_args()
    for item in args.points:
        k, n = item.split(":")
        cubature.POINTS[int(k)] = int(n)
    rng = np.random.default_rng(20261220)
    for kind in ("random", "regression"):
        for k in (3, 4, 5, 6):
            cases = [_random(rng, k, (0.3, 1.0, 2.0)[i % 3]) if kind == "random" else _regression(rng, k)
                     for i in range(args.cases)]  # drawn for every K: the same cases whatever --arms
            if k not in args.arms:
                continue
            mu = np.array([c[0] for c in cases])
            cov = np.array([c[1] for c in cases])
            nu = np.array([c[2] for c in cases])
            got = cubature.contrast_probabilities(mu, cov, nu, 1.0)
            keep = cubature.POINTS[k]
            cubature.POINTS[k] = 2**args.reference
            try:
                ref = cubature.contrast_probabilities(mu, cov, nu, 1.0)
            finally:
                cubature.POINTS[k] = keep
            err = np.abs(got - ref).max(axis=1)
            cond = [np.linalg.cond(c[1:, 1:]) for c in cov]
            print(f"{kind:10s} K={k} points={keep:6d}: max {err.max():.1e}, median {np.median(err):.1e} "
                  f"(condition numbers {min(cond):.0f}-{max(cond):.0f})")


if __name__ == "__main__":
    main()
