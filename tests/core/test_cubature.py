"""Thompson over correlated arms (app.bandit.cubature): the probabilities against exact values,
1-D and 2-D adaptive quadrature (scipy.integrate.quad, in x-space: a different method from the
lattice), and Monte Carlo; the draw's frequencies against the probabilities; the bits of a row
independent of its batch."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy import integrate, special, stats

import app.bandit.cubature as cubature
from app.bandit.cubature import MAX_ARMS, contrast_draw, contrast_probabilities, lattice

U_LOW = 2.0**-33


def _contrast_cov(cov: np.ndarray) -> np.ndarray:
    """The arms' covariance (K, K) as the scale matrix of Y_a - Y_1 (row and column 1 zero)."""
    k = cov.shape[0]
    d = np.eye(k) - np.eye(k)[[0] * k]
    out: np.ndarray = d @ cov @ d.T
    return out


def _case(rng: np.random.Generator, k: int, spread: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    a = rng.normal(size=(k, k)) * np.exp(rng.normal(size=k) * spread)[:, None]
    cov = a @ a.T
    mu = rng.normal(size=k) * np.sqrt(np.diag(cov)).mean()
    return mu, cov


def _probabilities(mu: np.ndarray, cov: np.ndarray, nu: int, scale: float = 1.0) -> np.ndarray:
    out: np.ndarray = contrast_probabilities(mu[None, :], _contrast_cov(cov)[None], np.array([nu]), scale)[0]
    return out


def _bivariate_orthant(b: np.ndarray, s: np.ndarray, nu: int) -> float:
    """P(X_1 <= b_1, X_2 <= b_2), X ~ t_nu(0, s), by quad over x_1 of its density times the
    conditional t CDF of X_2 (nu + 1 dof)."""
    s1 = np.sqrt(s[0, 0])
    cond = np.sqrt(s[1, 1] - s[0, 1] ** 2 / s[0, 0])

    const = special.gammaln((nu + 1) / 2) - special.gammaln(nu / 2) - 0.5 * np.log(nu * np.pi)

    def f(x: float) -> float:
        z = x / s1
        dens = np.exp(const - (nu + 1) / 2 * np.log1p(z * z / nu)) / s1
        mean = s[0, 1] / s[0, 0] * x
        return float(dens * special.stdtr(nu + 1, (b[1] - mean) / (cond * np.sqrt((nu + z * z) / (nu + 1)))))

    value, _ = integrate.quad(f, -np.inf, b[0], epsabs=1e-12, epsrel=1e-12, limit=500)
    return float(value)


def test_two_arms_are_the_t_cdf() -> None:
    rng = np.random.default_rng(0)
    for nu in (1, 2, 5, 30, 500):
        mu, cov = _case(rng, 2, 1.0)
        p = _probabilities(mu, cov, nu)
        sd = np.sqrt(cov[0, 0] + cov[1, 1] - 2 * cov[0, 1])
        exact = special.stdtr(nu, (mu[1] - mu[0]) / sd)
        assert abs(p[1] - exact) <= 1e-6 and p.sum() == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize("nu", [1, 3, 12, 60, 400])
def test_three_arms_against_quadrature(nu: int) -> None:
    """K = 3: every arm's bivariate t orthant by adaptive quadrature, within 1e-6 (random
    covariances, including strongly correlated contrasts)."""
    rng = np.random.default_rng(nu)
    for spread in (0.3, 1.0, 2.0):
        mu, cov = _case(rng, 3, spread)
        p = _probabilities(mu, cov, nu)
        ref = []
        for a in range(3):
            o = [b for b in range(3) if b != a]
            d = np.zeros((2, 3))
            d[[0, 1], o] = 1.0
            d[:, a] = -1.0
            ref.append(_bivariate_orthant(mu[a] - mu[o], d @ cov @ d.T, nu))
        ref_arr = np.array(ref) / sum(ref)
        assert np.abs(p - ref_arr).max() <= 1e-6, (spread, p, ref_arr)


def _exchangeable(delta: np.ndarray, nu: int) -> float:
    """P(arm a best) when the arms' draws are mu + sigma Z / r (Z iid normal, r = sqrt(W / nu),
    W chi2_nu): E_r[integral phi(z) prod_b Phi(z + delta_b r) dz], delta_b = (mu_a - mu_b) / sigma;
    the inner integral (smooth in z) by 200-point Gauss-Hermite, the outer by adaptive quadrature."""
    z, wz = np.polynomial.hermite_e.hermegauss(200)
    wz = wz / np.sqrt(2 * np.pi)

    def inner(r: float) -> float:
        return float(wz @ np.prod(special.ndtr(z[:, None] + delta[None, :] * r), axis=1))

    value, _ = integrate.quad(lambda w: stats.chi2.pdf(w, nu) * inner(np.sqrt(w / nu)), 0, np.inf,
                              epsabs=1e-11, epsrel=1e-10, limit=200)
    return float(value)


@pytest.mark.parametrize("k", [4, 5, 6])
def test_equicorrelated_against_quadrature(k: int) -> None:
    """Exchangeable arms (equicorrelated contrasts, correlation 1/2, shared term and all) with
    unequal locations: within 1e-6 of a 2-D adaptive quadrature."""
    rng = np.random.default_rng(k)
    nu, sigma, rho = 7, 0.8, 0.3
    mu = rng.normal(size=k) * 0.7
    cov = sigma**2 * ((1 - rho) * np.eye(k) + rho)
    p = _probabilities(mu, cov, nu)
    s = sigma * np.sqrt(1 - rho)
    ref = np.array([_exchangeable((mu[a] - np.delete(mu, a)) / s, nu) for a in range(k)])
    assert abs(ref.sum() - 1.0) < 1e-8
    assert np.abs(p - ref).max() <= 1e-6, (p, ref)


def _mc(mu: np.ndarray, cov: np.ndarray, nu: int, n: int, rng: np.random.Generator) -> np.ndarray:
    z = rng.standard_normal((n, len(mu))) @ np.linalg.cholesky(cov).T
    y = mu + z / np.sqrt(rng.chisquare(nu, (n, 1)) / nu)
    out: np.ndarray = np.bincount(np.argmax(y, axis=1), minlength=len(mu)) / n
    return out


@pytest.mark.slow
@pytest.mark.parametrize("k", [3, 4, 5, 6])
def test_against_monte_carlo(k: int) -> None:
    """10^6 draws of the arms' multivariate t (numpy's normals and chi-squares) per random
    covariance: every arm's frequency within 5 standard errors of its probability."""
    rng = np.random.default_rng(100 + k)
    n = 10**6
    for nu in (2, 15, 200):
        mu, cov = _case(rng, k)
        p = _probabilities(mu, cov, nu)
        f = _mc(mu, cov, nu, n, rng)
        se = np.sqrt(np.maximum(p * (1 - p), 1e-12) / n)
        assert (np.abs(f - p) <= 5 * se + 1e-9).all(), (nu, p, f)


@pytest.mark.slow
@pytest.mark.parametrize("k", [2, 3, 4, 5, 6])
def test_the_draw_has_the_probabilities(k: int) -> None:
    """``contrast_draw`` over 10^6 rows of uniforms (one estimate): the chosen arms' frequencies
    within 5 standard errors of ``contrast_probabilities`` (the scale option included)."""
    rng = np.random.default_rng(200 + k)
    n = 10**6
    mu, cov = _case(rng, k)
    nu, scale = 6, 1.5
    c = _contrast_cov(cov)
    p = _probabilities(mu, cov, nu, scale)
    u = np.clip(rng.random((n, k)), U_LOW, 1 - U_LOW)
    arms = contrast_draw(np.repeat(mu[None], n, 0), np.repeat(c[None], n, 0), np.full(n, nu), scale, u,
                         rng.random(n))
    f = np.bincount(arms, minlength=k) / n
    se = np.sqrt(p * (1 - p) / n)
    assert (np.abs(f - p) <= 5 * se).all(), (p, f)


@pytest.mark.parametrize("seed", [0, 4])
def test_the_refinement_reaches_the_finest_rule(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """K = 6, nu = 3, ill-conditioned contrasts (condition numbers 10^3 - 10^4), where the first
    three rules (up to 4 ``START`` points) are more than 1e-6 from the finest rule (``CAP``
    points): the refined rows within 1e-7 of the finest."""
    mu, cov = _case(np.random.default_rng(seed), 6, 1.0)
    args = (mu[None], _contrast_cov(cov)[None], np.array([3]), 1.0)
    p = contrast_probabilities(*args)
    with monkeypatch.context() as mp:
        mp.setitem(cubature.START, 6, cubature.CAP // 4)
        finest = contrast_probabilities(*args)
    with monkeypatch.context() as mp:
        mp.setattr(cubature, "CAP", 4 * cubature.START[6])
        first = contrast_probabilities(*args)
    assert np.abs(first - finest).max() > 1e-6
    assert np.abs(p - finest).max() <= 1e-7, (p, finest)


def _ill_conditioned(seed: int, k: int, cond: float) -> tuple[np.ndarray, np.ndarray]:
    """Random contrasts (scale matrix of Y_a - Y_1) whose smallest eigenvalue is the largest over ``cond``."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(k, k)) * np.exp(rng.normal(size=k))[:, None]
    c = _contrast_cov(a @ a.T)
    vals, vecs = np.linalg.eigh(c[1:, 1:])
    vals[0] = vals[-1] / cond
    c[1:, 1:] = (vecs * vals) @ vecs.T
    return rng.normal(size=k) * np.sqrt(np.diag(c)[1:]).mean(), c


def _genz_bretz(b: np.ndarray, s: np.ndarray) -> list[int]:
    """The constraints' order: each the one of smallest limit given the earlier at their truncated means."""
    order: list[int] = []
    means: list[float] = []
    while len(order) < len(b):
        best = (np.inf, -1, 0.0)
        for i in sorted(set(range(len(b))) - set(order)):
            coef = np.linalg.solve(s[np.ix_(order, order)], s[order, i]) if order else np.zeros(0)
            mean = float(coef @ np.array(means)) if order else 0.0
            sd = float(np.sqrt(s[i, i] - s[i, order] @ coef))
            lim = (b[i] - mean) / sd
            if lim < best[0]:
                best = (lim, i, mean - sd * np.exp(stats.norm.logpdf(lim) - stats.norm.logcdf(lim)))
        order.append(best[1])
        means.append(best[2])
    return order


def _scale_mixture(mu: np.ndarray, c: np.ndarray, nu: int, shift: int) -> np.ndarray:
    """Every arm's orthant probability as E_r[Phi_S(r b)] (r = sqrt(chi2_nu / nu)): the r integral by
    composite Gauss-Legendre (8 panels of 12 nodes between r's 1e-15 and 1 - 1e-15 quantiles), the
    Gaussian orthant by separation of variables (scipy's normal CDF and quantile) on a randomly
    shifted 2^13-point lattice: no t function, no table."""
    k = len(mu)
    lo, hi = np.sqrt(stats.chi2.ppf([1e-15, 1.0 - 1e-15], nu) / nu)
    x, w = np.polynomial.legendre.leggauss(12)
    edges = np.linspace(lo, hi, 9)
    half = np.diff(edges)[:, None] / 2
    r = ((edges[1:] + edges[:-1])[:, None] / 2 + half * x).ravel()
    wr = (half * w).ravel() * stats.chi.pdf(r * np.sqrt(nu), nu) * np.sqrt(nu)
    n = 2**13
    z = np.array(cubature.GENERATOR[: k - 2], dtype=np.float64)[:, None]
    pts = (np.arange(n)[None, :] * z / n + np.random.default_rng(shift).random((k - 2, 1))) % 1.0
    u = pts**3 * (10 - 15 * pts + 6 * pts * pts)
    jac = np.prod(30 * pts * pts * (1 - pts) ** 2, axis=0)
    out = []
    for a in range(k):
        o = [b for b in range(k) if b != a]
        d = np.zeros((k - 1, k))
        d[np.arange(k - 1), o] = 1.0
        d[:, a] = -1.0
        s = d @ c @ d.T
        order = _genz_bretz(mu[a] - mu[o], s)
        lim, low = (mu[a] - mu[o])[order], np.linalg.cholesky(s[np.ix_(order, order)])
        e = special.ndtr(r[:, None] * lim[0] / low[0, 0]) * np.ones(n)
        prod = e * jac
        ys: list[np.ndarray] = []
        for j in range(1, k - 1):
            ys.append(special.ndtri(np.clip(u[j - 1] * e, 1e-300, 1.0 - 2.0**-53)))
            e = special.ndtr((r[:, None] * lim[j] - sum(low[j, i] * ys[i] for i in range(j))) / low[j, j])
            prod = prod * e
        out.append(wr @ prod.mean(axis=1))
    return np.array(out)


@pytest.mark.parametrize(("seed", "cond", "nu", "bound"), [(1, 1e4, 3, 1e-6), (2, 1e4, 10, 1e-6), (0, 1e3, 60, 1e-6),
                                                           (0, 1e4, 1, 5e-6)])
def test_six_arms_ill_conditioned_against_a_scale_mixture(seed: int, cond: float, nu: int, bound: float) -> None:
    """K = 6, contrasts of condition number 1e3-1e4, against the normal scale mixture (two shifts,
    which agree within 5e-7): within 1e-6 for these nu = 3, 10, 60; the nu = 1 row beyond the
    1e-6 (the documented limit: rows with nu = 1 or 3 and condition numbers of 1e3 and more can be
    off by more, measured to 1.3e-5) within its measured bound."""
    mu, c = _ill_conditioned(seed, 6, cond)
    one, two = _scale_mixture(mu, c, nu, 1), _scale_mixture(mu, c, nu, 2)
    assert np.abs(one - two).max() <= 5e-7
    err = np.abs(contrast_probabilities(mu[None], c[None], np.array([nu]), 1.0)[0] - (one + two) / 2).max()
    assert err <= bound, err


@pytest.mark.parametrize("k", [3, 5])
def test_a_row_has_the_same_bits_in_any_batch(k: int) -> None:
    rng = np.random.default_rng(k)
    cases = [_case(rng, k, 1.0) for _ in range(6)]
    mu = np.array([m for m, _ in cases])
    cov = np.array([_contrast_cov(c) for _, c in cases])
    nu = np.array([1, 4, 9, 30, 80, 1000])
    u = np.clip(rng.random((6, k)), U_LOW, 1 - U_LOW)
    pick = rng.random(6)
    p = contrast_probabilities(mu, cov, nu, 1.3)
    arms = contrast_draw(mu, cov, nu, 1.3, u, pick)
    assert np.abs(p.sum(axis=1) - 1.0).max() < 1e-15
    order = rng.permutation(6)
    assert contrast_probabilities(mu[order], cov[order], nu[order], 1.3).tobytes() == p[order].tobytes()
    for i in range(6):
        one = contrast_probabilities(mu[i : i + 1], cov[i : i + 1], nu[i : i + 1], 1.3)
        assert one.tobytes() == p[i : i + 1].tobytes()
        assert contrast_draw(mu[i : i + 1], cov[i : i + 1], nu[i : i + 1], 1.3, u[i : i + 1], pick[i : i + 1])[0] == arms[i]


def test_a_point_mass_chooses_among_the_largest() -> None:
    """sigma = 0 (every contrast's scale zero): the arms of the largest value share 1, the draw
    picks among them by u_pick."""
    mu = np.array([[1.0, 2.0, 2.0, 0.5]])
    cov = np.zeros((1, 4, 4))
    p = contrast_probabilities(mu, cov, np.array([5]), 1.0)
    assert p.tolist() == [[0.0, 0.5, 0.5, 0.0]]
    arms: Any = [int(contrast_draw(mu, cov, np.array([5]), 1.0, np.full((1, 4), 0.5), np.array([q]))[0])
                 for q in (0.1, 0.9)]
    assert arms == [1, 2]


def test_lattice_and_limits() -> None:
    w, weight = lattice(1024, 3)
    assert w.shape == (3, 1024) and ((w >= 0) & (w <= 1)).all()
    assert weight.sum() == pytest.approx(1.0, abs=1e-5)  # the periodizing Jacobian integrates to 1
    # the embedded rules: the 2n-point rule is the n-point one and its odd points
    odd, odd_weight = lattice(1024, 3, odd=True)
    both = np.concatenate([w, odd], axis=1)
    w2, weight2 = lattice(2048, 3)
    assert sorted(map(tuple, both.T.tolist())) == sorted(map(tuple, w2.T.tolist()))
    assert sorted(np.concatenate([weight, odd_weight]) / 2) == pytest.approx(sorted(weight2), rel=1e-12)
    with pytest.raises(ValueError, match="at most 6 arms"):
        contrast_probabilities(np.zeros((1, MAX_ARMS + 1)), np.zeros((1, 7, 7)), np.array([3]), 1.0)
