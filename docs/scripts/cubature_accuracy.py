"""The contrast cubature's accuracy (app.bandit.cubature) against an independent reference.

``python docs/scripts/cubature_accuracy.py [--cases 12] [--arms 3 4 5 6] [--kinds random regression singular]
[--reference 16] [--shifts 8] [--method mixture|t] [--nodes 16] [--rows]
[--caps 17 18] [--only 0 3] [--dof 4]``

For K = 3..6 it draws scale matrices of three kinds, (a) random (A A' with rows scaled by
exp(N(0, spread^2)), spread 0.3 / 1 / 2, nu from 1 to 1,000), (b) regression-like (the contrast
block sigma^2 D (X'X + 0.01 I)^-1 D' of 70 observations of an intercept, a binary and a numeric
feature, the arm indicators and the binary x arm interaction, with unbalanced pulls drawn from a
Dirichlet(0.7) so that some arms have none, today's binary feature 0 or 1) and (c) ill-conditioned
(random ones made nearly singular: the smallest eigenvalue of the contrasts to arm 1 set to
the largest over 10^3 to 10^5), and prints
the largest and median absolute error of ``contrast_probabilities`` against the reference, with
the reference's own largest standard error, the range of the scale matrices' condition numbers
and the production call's CPU time per row (one row a call, after a first call has built the
tables' rows).

The reference is computed here, independently of the production code's tables and rule, for
every arm's orthant probability, by one of two methods. ``--method mixture`` (the default): the
multivariate t as a scale mixture of normals, P(X <= b) = E_r[Phi_S(r b)], r = sqrt(W / nu), W
chi-square with nu dof; the r integral by composite 12-point Gauss-Legendre over ``--nodes``
panels between r's 1e-15 and 1 - 1e-15 quantiles (with chi's density as the weight), the
Gaussian orthant Phi_S at every node by Genz's separation of variables with scipy's normal CDF
and quantile (``special.ndtr``, ``ndtri``). ``--method t``: Genz's separation of variables for the t
directly, with scipy's exact t CDF and quantile (``special.stdtr``, ``stdtrit``): the production
method with exact functions, whose lattice error, for K = 6 with small nu and ill-conditioned
scale matrices, is far larger than the mixture's (standard errors of 1e-5 against 1e-7 to 1e-9
at the same lattice). Both: the constraints in Genz and Bretz's order (computed here by Schur
complements, then numpy's Cholesky factor), averaged over ``--shifts`` random shifts of the
2^reference-point lattice; the standard error is the shifts' spread over sqrt(shifts).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
from scipy import special, stats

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


def _singular(rng: np.random.Generator, k: int) -> tuple[Any, Any, int]:
    mu, c, nu = _random(rng, k, 1.0)
    vals, vecs = np.linalg.eigh(c[1:, 1:])
    vals[0] = vals[-1] * 10.0 ** -rng.uniform(3, 5)
    c[1:, 1:] = (vecs * vals) @ vecs.T
    return mu, c, nu


def _case(kind: str, rng: np.random.Generator, k: int, i: int) -> tuple[Any, Any, int]:
    if kind == "random":
        return _random(rng, k, (0.3, 1.0, 2.0)[i % 3])
    return _regression(rng, k) if kind == "regression" else _singular(rng, k)


def reference(mu: Any, cov: Any, nu: int, log2n: int, shifts: int, rng: np.random.Generator,
              method: str = "mixture", panels: int = 16) -> tuple[Any, Any]:
    """Every arm's probability and its standard error (see the module docstring)."""
    k = len(mu)
    r, wr = _chi_rule(nu, panels)
    n = 2**log2n
    base = np.arange(n, dtype=np.float64)[None, :] * np.array(cubature.GENERATOR[: k - 2], dtype=np.float64)[:, None] / n
    est = np.zeros((shifts, k))
    for shift in range(shifts):
        x = (base + rng.random((k - 2, 1))) % 1.0
        w = x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
        jac = np.prod(30.0 * x * x * (1.0 - x) ** 2, axis=0)
        for a in range(k):
            o = [b for b in range(k) if b != a]
            d = np.zeros((k - 1, k))
            d[np.arange(k - 1), o] = 1.0
            d[:, a] = -1.0
            if method == "t":
                est[shift, a] = _weighted(mu[a] - mu[o], d @ cov @ d.T, nu, w, jac)
            else:
                est[shift, a] = _mixture(mu[a] - mu[o], d @ cov @ d.T, r, wr, w, jac)
    return est.mean(0), est.std(0, ddof=1) / np.sqrt(shifts)


def _ordered(b: Any, s: Any) -> tuple[Any, Any]:
    """The constraints reordered, at each step the one with the smallest limit conditional on the
    earlier ones at their standard normal means below their limits (Genz and Bretz's rule, here
    by Schur complements of s, one orthant at a time)."""
    order: list[int] = []
    means: list[float] = []
    rest = list(range(len(b)))
    while rest:
        best, pick, mean_pick = np.inf, rest[0], 0.0
        for i in rest:
            if order:
                coef = np.linalg.solve(s[np.ix_(order, order)], s[order, i])
                mean, var = float(coef @ np.array(means)), float(s[i, i] - s[i, order] @ coef)
            else:
                mean, var = 0.0, float(s[i, i])
            lim = (b[i] - mean) / np.sqrt(max(var, 1e-300))
            if lim < best:
                best, pick, mean_pick, sd = lim, i, mean, np.sqrt(max(var, 1e-300))
        order.append(pick)
        rest.remove(pick)
        means.append(mean_pick - sd * np.exp(stats.norm.logpdf(best) - stats.norm.logcdf(best)))
    return b[order], s[np.ix_(order, order)]


def _weighted(b: Any, s: Any, nu: int, w: Any, jac: Any) -> float:
    """P(X <= b), X ~ t_nu(0, s) (m dims): the separation of variables' integrand at the
    periodized points ``w`` (m - 1, N) times their Jacobian ``jac``, averaged."""
    b, s = _ordered(b, s)
    low = np.linalg.cholesky(s)
    m = len(b)
    e = special.stdtr(nu, b[0] / low[0, 0]) * np.ones(w.shape[1])
    prod = e * jac
    ys: list[Any] = []
    ss = 0.0
    for k in range(1, m):
        u = np.clip(w[k - 1] * e, 1e-100, 1.0 - 2.0**-53)
        y = special.stdtrit(nu + k - 1, u) * np.sqrt((nu + ss) / (nu + k - 1))
        ys.append(y)
        ss = ss + y * y
        c = b[k] - sum(low[k, j] * ys[j] for j in range(k))
        e = special.stdtr(nu + k, c / (low[k, k] * np.sqrt((nu + ss) / (nu + k))))
        prod = prod * e
    return float(prod.mean())


def _chi_rule(nu: int, panels: int) -> tuple[Any, Any]:
    """Nodes and weights for E over r = sqrt(W / nu), W ~ chi2_nu: composite 12-point Gauss-Legendre
    between r's 1e-15 and 1 - 1e-15 quantiles, times chi's density."""
    lo, hi = np.sqrt(stats.chi2.ppf([1e-15, 1.0 - 1e-15], nu) / nu)
    x, w = np.polynomial.legendre.leggauss(12)
    edges = np.linspace(lo, hi, panels + 1)
    half = (edges[1:] - edges[:-1])[:, None] / 2
    r = ((edges[1:] + edges[:-1])[:, None] / 2 + half * x).ravel()
    return r, (half * w).ravel() * stats.chi.pdf(r * np.sqrt(nu), nu) * np.sqrt(nu)


def _mixture(b: Any, s: Any, r: Any, wr: Any, w: Any, jac: Any) -> float:
    """P(X <= b), X ~ t_nu(0, s): the r rule's weighted sum of the Gaussian orthants Phi_s(r b),
    each by separation of variables at the periodized points ``w`` (m - 1, N) times ``jac``."""
    b, s = _ordered(b, s)
    low = np.linalg.cholesky(s)
    c = r[:, None] * b[None, :]  # the limits at every node, (nodes, m)
    e = special.ndtr(c[:, :1] / low[0, 0]) * np.ones(w.shape[1])
    prod = e * jac
    ys: list[Any] = []
    for k in range(1, len(b)):
        ys.append(special.ndtri(np.clip(w[k - 1] * e, 1e-300, 1.0 - 2.0**-53)))
        e = special.ndtr((c[:, k : k + 1] - sum(low[k, j] * ys[j] for j in range(k))) / low[k, k])
        prod = prod * e
    return float(wr @ prod.mean(axis=1))


def _with_cap(cap: int, mu: Any, cov: Any, nu: Any) -> Any:
    """The production probabilities, one row a call, with ``cubature.CAP`` set to ``cap``."""
    old = cubature.CAP
    cubature.CAP = cap
    try:
        return np.array([cubature.contrast_probabilities(mu[i : i + 1], cov[i : i + 1], nu[i : i + 1], 1.0)[0]
                         for i in range(len(mu))])
    finally:
        cubature.CAP = old


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=12)
    ap.add_argument("--arms", type=int, nargs="*", default=[3, 4, 5, 6])
    ap.add_argument("--reference", type=int, default=16)
    ap.add_argument("--shifts", type=int, default=8)
    ap.add_argument("--rows", action="store_true", help="also print every case: nu, condition number, error, SE")
    ap.add_argument("--only", type=int, nargs="*", help="only these cases (indices; the others drawn all the same)")
    ap.add_argument("--dof", type=int, help="every case's nu replaced by this")
    ap.add_argument("--caps", type=int, nargs="*", default=[],
                    help="also the errors with CAP = 2^c points for each c (with --rows; K = 6's rule beyond 2^16 "
                         "uses GENERATOR outside the sizes it was built for)")
    ap.add_argument("--method", choices=["mixture", "t"], default="mixture")
    ap.add_argument("--nodes", type=int, default=16, help="the mixture's Gauss-Legendre panels (12 nodes each)")
    ap.add_argument("--kinds", nargs="*", default=["random", "regression", "singular"])
    args = ap.parse_args()
    rng = np.random.default_rng(20261220)
    ref_rng = np.random.default_rng(1)
    for kind in ("random", "regression", "singular"):
        for k in (3, 4, 5, 6):
            cases = [_case(kind, rng, k, i) for i in range(args.cases)]  # drawn for every K: the same cases whatever --arms
            if k not in args.arms or kind not in args.kinds:
                continue
            cases = [cases[i] for i in args.only] if args.only is not None else cases
            cases = [(m, c, args.dof) for m, c, _ in cases] if args.dof else cases
            mu = np.array([c[0] for c in cases])
            cov = np.array([c[1] for c in cases])
            nu = np.array([c[2] for c in cases])
            cubature.contrast_probabilities(mu, cov, nu, 1.0)  # the tables' rows for these dofs, built first
            t0 = time.process_time()
            got = np.array([cubature.contrast_probabilities(mu[i : i + 1], cov[i : i + 1], nu[i : i + 1], 1.0)[0]
                            for i in range(len(cases))])
            ms = (time.process_time() - t0) / len(cases) * 1e3
            refs = [reference(mu[i], cov[i], int(nu[i]), args.reference, args.shifts, ref_rng, args.method, args.nodes)
                    for i in range(len(cases))]
            ref = np.array([r[0] for r in refs])
            se = np.array([r[1] for r in refs])
            err = np.abs(got - ref).max(axis=1)
            cond = [np.linalg.cond(c[1:, 1:]) for c in cov]
            print(f"{kind:10s} K={k}: max {err.max():.1e}, median {np.median(err):.1e} (reference SE <= "
                  f"{se.max():.1e}; condition numbers {min(cond):.0f}-{max(cond):.0e}; {ms:.1f} ms CPU a row)",
                  flush=True)
            capped = {c: _with_cap(2**c, mu, cov, nu) for c in args.caps}
            for i in range(len(cases)) if args.rows else ():
                more = "".join(f", CAP 2^{c} {np.abs(capped[c][i] - ref[i]).max():.1e}" for c in args.caps)
                print(f"    nu {nu[i]:4d}  condition {cond[i]:.1e}  error {err[i]:.1e}  (SE {se[i].max():.0e}){more}",
                      flush=True)


if __name__ == "__main__":
    main()
