"""Fitting the population prior from a batch of players' oracle states (``fit_prior``,
``fit_priors``): the method-of-moments estimators of the package docstring, with order-free sums
over the players."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from app.bandit.config import BanditConfig, PoolingConfig
from app.bandit.contextual import regression_oracle
from app.bandit.estimates import BoolArray, FloatArray, State
from app.bandit.linalg import _backward, _cholesky, _dot, _forward
from app.bandit.pooling.prior import Prior
from app.bandit.regression import RegressionOracle

__all__ = ["BACKFIT", "fit_prior", "fit_priors"]

_DEFAULT = PoolingConfig.model_validate({})


# --- sums over players ------------------------------------------------------------------------

BACKFIT = 4  # backfitting sweeps of the mean oracle's player levels and arm means


def _psum(x: FloatArray) -> FloatArray:
    """Sum over the last axis (the players of each group) of the terms sorted ascending, added
    left to right: the bits depend on the multiset of terms only."""
    return np.add.accumulate(np.sort(x, axis=-1), axis=-1)[..., -1]


def _arm_sum(x: Any) -> Any:
    """Sum over the last axis (the arms) left to right, arm by arm."""
    total = x[..., 0]
    for a in range(1, x.shape[-1]):
        total = total + x[..., a]
    return total


def _dersimonian_laird(y: FloatArray, v: FloatArray, valid: BoolArray, total: Callable[[FloatArray], FloatArray],
                       expand: Callable[[FloatArray], FloatArray]) -> tuple[FloatArray, ...]:
    """(m, tau2, V) from estimates y with variances v; ``total`` sums terms over the players (and
    whatever else is pooled), ``expand`` broadcasts its result back against the terms.

    Invalid entries contribute nothing. Where fewer than 2 are valid the result is NaN.
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        y = np.where(valid, y, 0.0)
        v = np.where(valid, v, 1.0)
        w = np.where(valid, 1.0 / v, 0.0)
        s1 = total(w)
        s2 = total(w * w)
        m_fe = total(w * y) / s1
        dev = y - expand(m_fe)
        q = total(np.where(valid, w * dev * dev, 0.0))
        k = total(valid.astype(np.float64))
        denom = s1 - s2 / s1
        tau2 = np.maximum((q - (k - 1)) / denom, 0.0)
        tau2 = np.where((k >= 2) & (denom > 0.0), tau2, np.nan)
        ws = np.where(valid, 1.0 / (v + expand(tau2)), 0.0)
        s1s = total(ws)
        m = total(ws * y) / s1s
        return m, tau2, 1.0 / s1s


def _last(t: FloatArray) -> FloatArray:
    return t[..., None]


def _players_last(x: Any, group: int) -> Any:
    """A batch-first (n, J) state entry as (G, J, group): groups of players, players last."""
    return np.ascontiguousarray(x.reshape(x.shape[0] // group, group, x.shape[1]).transpose(0, 2, 1))


# --- fitting ------------------------------------------------------------------------------------


def fit_prior(config: BanditConfig, state: State) -> Prior | None:
    """The prior estimated from a batch of players' oracle states (one row per player, as
    ``Policy(config).fold`` / ``update`` give them); None when there are too few data."""
    n = state["count"].shape[0]
    if n == 0:
        return None
    return fit_priors(config, state, n)[0]


def fit_priors(config: BanditConfig, state: State, group: int) -> list[Prior | None]:
    """``fit_prior`` of each group of ``group`` consecutive rows (the row count a multiple of it):
    the same bits as ``fit_prior`` on that group's rows alone."""
    n = state["count"].shape[0]
    if group < 1 or n % group:
        raise ValueError("the batch must hold whole groups")
    pooling = config.pooling or _DEFAULT
    if config.oracle.kind == "mean":
        if pooling.model != "levels":
            return _fit_mean_effects(state, group, pooling.min_players, pooling.model == "effects")
        return _fit_mean(state, group, pooling.min_players)
    oracle = regression_oracle(config.oracle, config.arm_values)  # type: ignore[arg-type]
    if pooling.coefficients == "residuals":
        from app.bandit.pooling.residuals import fit_residuals  # it builds on this module's sums

        return fit_residuals(oracle, state, group, pooling.min_players)
    return _fit_regression(oracle, state, group, pooling.min_players, pooling.coefficients == "identified")


def _levels(total: Any, count: Any, mean: Any) -> Any:
    """Each player's level alpha_i: the mean of its rewards less their arms' means,
    sum_a (S_ia - n_ia m_a) / n_i (0 without observations); arms on the last axis, ``mean``
    broadcasting against ``total``."""
    n_i = _arm_sum(count)
    return _arm_sum(total - count * mean) / np.where(n_i > 0, n_i, 1)


def _canonical(state: State, group: int) -> tuple[FloatArray, ...]:
    """The mean oracle's (count, sum, sumsq) as float (N, G, K) arrays, each group's players in a
    canonical order, so that the order they came in is lost: sorted on the sum of their sums of
    squares, players of equal key by their rows' contents (equal rows are interchangeable)."""
    n, k = state["count"].shape
    rows = np.concatenate([state["count"].astype(np.float64), state["sum"], state["sumsq"]], axis=1)
    key = _arm_sum(state["sumsq"]).reshape(-1, group)
    offsets = (np.arange(n // group) * group)[:, None]
    order = (np.argsort(key, axis=1, kind="stable") + offsets).ravel()
    sorted_key = key.ravel()[order].reshape(-1, group)
    tied = np.flatnonzero((sorted_key[:, 1:] == sorted_key[:, :-1]).ravel())
    if tied.size:  # equal keys: fine if the rows are equal too (bit for bit), else order by content
        pos = (tied // (group - 1)) * group + tied % (group - 1)
        bits = rows.view(np.uint64)
        if (bits[order[pos]] != bits[order[pos + 1]]).any():
            groups = np.arange(n) // group
            order = np.lexsort([*(bits[:, j] for j in reversed(range(3 * k))), groups])
    x = np.ascontiguousarray(rows.take(order, axis=0).reshape(n // group, group, 3 * k).transpose(1, 0, 2))
    return x[..., :k], x[..., k : 2 * k], x[..., 2 * k :]


def _ssum(x: FloatArray) -> FloatArray:
    """Sum over axis 0 (the players, in canonical order), row after row: (N, G, J) -> (G, J).

    numpy adds the rows of a C-contiguous array one after the other, the same operations
    whatever G, unless the trailing axes collapse to a single element (then it may sum pairwise);
    such a sum is taken beside a column of zeros."""
    if x[0].size == 1:
        return np.add.reduce(np.concatenate([x, np.zeros_like(x)], axis=-1), axis=0)[..., :1]
    return np.add.reduce(x, axis=0)


def _arm_means(total: FloatArray, count: FloatArray, n_a: FloatArray, n_i: FloatArray) -> FloatArray:
    """m_a (G, K) by backfitting y = alpha_i + m_a: the arms' means given the players' levels and
    back, ``BACKFIT`` sweeps from the pooled arm means, then shifted so that the levels average 0
    over the observations."""
    mean = _ssum(total) / n_a
    for _ in range(BACKFIT):
        alpha = _levels(total, count, mean)
        mean = _ssum(total - count * alpha[..., None]) / n_a
    shift = _ssum((n_i * _levels(total, count, mean))[..., None])[:, 0] / n_i.sum(axis=0)
    return mean + shift[:, None]


class _Moments:
    """The mean oracle's per-player, per-arm moments of a batch in canonical order (N, G, K):
    counts, sums, the players' means and sums of squared deviations, and their sums over players."""

    def __init__(self, count: FloatArray, total: FloatArray, sumsq: FloatArray) -> None:
        self.count, self.total = count, total
        self.seen = count > 0
        self.safe_n = np.where(self.seen, count, 1)
        self.ybar = total / self.safe_n
        ss = np.where(count > 1, np.maximum(sumsq - total * self.ybar, 0.0), 0.0)
        self.n_a = count.sum(axis=0)  # (G, K) whole numbers: exact
        self.n_i = _arm_sum(count)  # (N, G)
        self.dof_a = (count - 1).clip(0).sum(axis=0)
        self.ss_a = _ssum(ss)

    @classmethod
    def of(cls, state: State, group: int) -> _Moments:
        return cls(*_canonical(state, group))


def _mean_priors(m: _Moments, min_players: int, mean: FloatArray, tau2: FloatArray, var_m: FloatArray,
                 sigma2: FloatArray, extra: Callable[[int], dict[str, Any]]) -> list[Prior | None]:
    """The mean oracle's prior of each group (``extra(g)``: the model's own parameters), or None
    where an arm has fewer than ``min_players`` players or a non-finite or non-positive estimate."""
    k = m.seen.sum(axis=0)
    good = (k >= min_players) & (sigma2 > 0.0) & np.isfinite(sigma2) & np.isfinite(mean) & np.isfinite(tau2)
    good &= np.isfinite(var_m) & (var_m > 0.0)
    usable = good.all(axis=-1)
    players = (m.n_i > 0).sum(axis=0)
    observations = m.n_a.sum(axis=-1)
    out: list[Prior | None] = []
    for g in range(usable.shape[0]):
        if not usable[g]:
            out.append(None)
            continue
        params = {
            "oracle": "mean",
            "mean": mean[g].tolist(),
            "tau2": tau2[g].tolist(),
            "mean_var": var_m[g].tolist(),
            "sigma2": sigma2[g].tolist(),
            "players": [int(x) for x in k[g].tolist()],
            **extra(g),
        }
        out.append(Prior(params, int(players[g]), int(observations[g])))
    return out


def _fit_mean(state: State, group: int, min_players: int) -> list[Prior | None]:
    m = _Moments.of(state, group)
    count, total, seen, safe_n, n_a, n_i = m.count, m.total, m.seen, m.safe_n, m.n_a, m.n_i
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        sigma2 = m.ss_a / m.dof_a  # (G, K)
        sigma2_all = _arm_sum(m.ss_a) / m.dof_a.sum(axis=-1)  # (G,)
        mean = _arm_means(total, count, n_a, n_i)
        # Each arm's contrast with the player's other observations, and its sampling variance.
        resid = total - count * mean
        others = n_i[..., None] - count
        safe_o = np.where(others > 0, others, 1)
        contrast = resid / safe_n - (_arm_sum(resid)[..., None] - resid) / safe_o
        var = sigma2 / safe_n + sigma2_all[:, None] / safe_o
        # one spread for all arms: every (player, arm) contrast of the group
        _, tau, _ = _dersimonian_laird(contrast, var, seen & (others > 0), lambda x: _arm_sum(_ssum(x)),
                                       lambda t: t[:, None])
        tau2 = np.repeat(tau[:, None], count.shape[-1], axis=1)  # (G, K)
        w = np.where(seen, 1.0 / (sigma2 / safe_n + tau2), 0.0)
        var_m = 1.0 / _ssum(w)
    return _mean_priors(m, min_players, mean, tau2, var_m, sigma2, lambda g: {})


def _fit_mean_effects(state: State, group: int, min_players: int, with_levels: bool) -> list[Prior | None]:
    """The "effects" model (``with_levels``) and the "arms" model (no level): y_iat = m_a +
    alpha_i + d_ia + e, alpha_i ~ (0, s^2), d_ia ~ (0, tau^2) (docs/pooling.md, "Personalization").

    - sigma_a^2: the pooled within-player variance of arm a; an arm no player has pulled twice
      takes the value pooled over the arms, and before any player has pulled any arm twice, the
      spread of single observations about their arm's mean (an upper reading);
    - m_a: the backfitted means of the "levels" model, then re-weighted as a random-effects mean
      (each player's z_ia = ybar_ia - m_a with weight 1 / (e_ia + T), e_ia = sigma_a^2 / n_ia);
    - T = s^2 + tau^2: DerSimonian-Laird on every (player, arm) z_ia with variance e_ia;
    - s^2 = Cov(z_ia, z_ir) over the players' arms a other than their most pulled arm r (weights
      1 / ((T + e_ia)(T + e_ir))): the two means' noise is independent, so the products estimate
      the level variance without a noise correction; clipped to [0, T]; 0 in the "arms" model;
    - tau^2 = T - s^2; a spread without enough terms to estimate it is 0 (the first days' prior
      pools the arm means alone).
    """
    m = _Moments.of(state, group)
    count, total, seen, safe_n, ybar, n_a, n_i = m.count, m.total, m.seen, m.safe_n, m.ybar, m.n_a, m.n_i
    dof_a, ss_a = m.dof_a, m.ss_a
    n_arms = count.shape[-1]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        sigma2_all = _arm_sum(ss_a) / dof_a.sum(axis=-1)  # (G,)
        # Before any player has two pulls of an arm: the spread of single observations about
        # their arm's pooled mean, an upper reading of sigma^2 (it holds the players' spread too).
        first = _ssum(total) / n_a
        dev = np.where(seen, ybar - first, 0.0)
        single = _arm_sum(_ssum(np.where(seen, dev * dev, 0.0))) / (_arm_sum(seen.sum(axis=0)) - n_arms)
        sigma2_all = np.where(dof_a.sum(axis=-1) > 0, sigma2_all, single)
        sigma2 = np.where(dof_a > 0, ss_a / dof_a, sigma2_all[:, None])
        mean = _arm_means(total, count, n_a, n_i)
        z = np.where(seen, ybar - mean, 0.0)
        e = sigma2 / safe_n
        every = lambda x: _arm_sum(_ssum(x))  # noqa: E731 - a sum over players and arms
        _, total_var, _ = _dersimonian_laird(z, e, seen, every, lambda t: t[:, None])
        total_var = np.where(np.isfinite(total_var), total_var, 0.0)
        # The arms' means re-weighted as a random-effects mean: each player's mean counts with
        # 1 / (e_ia + T), so a player who pulls an arm often (because it suits it) weighs at most
        # 1 / T, not its number of pulls (the selection the players' own choices bring in).
        w = np.where(seen, 1.0 / (e + total_var[:, None]), 0.0)
        mean = mean + _ssum(w * z) / _ssum(w)
        z = np.where(seen, ybar - mean, 0.0)
        # s_alpha^2 = Cov(z_ia, z_ir) over players, r the player's most pulled arm, a != r: the
        # noise of the two means is independent, so the products need no correction for it.
        ref = np.argmax(count, axis=-1)[..., None]  # the first of ties
        z_ref = np.take_along_axis(z, ref, axis=-1)
        e_ref = np.take_along_axis(e, ref, axis=-1)
        pair = seen & (np.arange(n_arms) != ref)
        t = total_var[:, None]
        wp = np.where(pair, 1.0 / ((t + e) * (t + e_ref)), 0.0)
        level_var = every(wp * z * z_ref) / every(wp)
        level_var = np.clip(np.where(np.isfinite(level_var), level_var, 0.0), 0.0, total_var)
        if not with_levels:
            level_var = np.zeros_like(total_var)
        tau2 = total_var - level_var
        var_m = 1.0 / _ssum(w)
    model = "effects" if with_levels else "arms"
    tau2_a = np.repeat(tau2[:, None], n_arms, axis=1)  # one spread for all arms, (G, K)
    return _mean_priors(m, min_players, mean, tau2_a, var_m, sigma2,
                        lambda g: {"model": model, "level_var": float(level_var[g])})


def _fit_regression(oracle: RegressionOracle, state: State, group: int, min_players: int,
                    identified: bool = False) -> list[Prior | None]:
    """Each coefficient's b_j, tau_j^2, V_j by DerSimonian-Laird over the players' own fits.

    ``identified`` (``PoolingConfig.coefficients``): player i's coefficient j counts where its
    data determine it, data share 1 - r |P A^-1 e_j|^2 / (A^-1)_jj >= 1/2 (A = X'X + r P, P the
    penalized coordinates, r the oracle's ridge: the share of the coefficient's variance that the
    rows rather than the penalty account for), instead of only players with every coefficient;
    a group with too few such players gets ``_stacked``'s prior."""
    p = oracle.n_coef
    low, ok = _cholesky(oracle._matrix(state), oracle.REL_TOL)
    xty = list(state["xty"])
    beta = _backward(low, _forward(low, xty))
    resid_dof = state["rows"] - p
    ridge = oracle.config.ridge
    if ridge == 0.0:
        ok = ok & (state["rows"] > p)
    rss = np.maximum(state["yty"] - _dot(xty, beta), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s2 = rss / np.where(resid_dof > 0, resid_dof, 1)
    valid = ok & (resid_dof > 0) & (s2 > 0.0)
    n = valid.shape[0]
    unit = [np.zeros(n) for _ in range(p)]
    inv_diag = []
    share = []
    for j in range(p):  # (A^-1)_jj = |L^-1 e_j|^2
        e = list(unit)
        e[j] = np.ones(n)
        z = _forward(low, e)
        inv_diag.append(_dot(z, z))
        if identified:
            col = _backward(low, z)  # A^-1 e_j
            pen = np.zeros(n)
            for i in range(oracle._icpt, p):
                pen = pen + col[i] * col[i]
            with np.errstate(divide="ignore", invalid="ignore"):
                share.append(1.0 - ridge * pen / inv_diag[j])
    y = np.stack(beta, axis=1)  # (n, p)
    g_count = n // group
    if identified:  # every player's variances with the group's pooled residual variance
        with np.errstate(divide="ignore", invalid="ignore"):
            pooled = _psum(np.where(valid, rss, 0.0).reshape(g_count, group)) / np.where(
                valid, resid_dof, 0).reshape(g_count, group).sum(axis=1)
        s2 = np.where(valid, np.repeat(pooled, group), s2)
    v = s2[:, None] * np.stack(inv_diag, axis=1)
    cols = valid[:, None] & np.isfinite(y) & np.isfinite(v) & (v > 0.0)
    if identified:
        cols = cols & (np.stack(share, axis=1) >= 0.5)
        every = valid
    else:
        every = cols.all(axis=1)
        cols = cols & every[:, None]
    m, tau2, var_b = _dersimonian_laird(_players_last(y, group), _players_last(v, group), _players_last(cols, group),
                                        _psum, _last)
    used = every.reshape(g_count, group)
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma2 = _psum(np.where(used, rss.reshape(g_count, group), 0.0)) / np.where(
            used, resid_dof.reshape(g_count, group), 0).sum(axis=1)
    k = _players_last(cols, group).sum(axis=-1).min(axis=-1) if identified else used.sum(axis=1)
    spread = tau2 + var_b
    usable = (k >= min_players) & (sigma2 > 0.0) & np.isfinite(sigma2)
    usable &= (np.isfinite(m) & np.isfinite(spread) & (spread > 0.0)).all(axis=1)
    rows = np.where(used, state["rows"].reshape(g_count, group), 0).sum(axis=1)
    stacked = _stacked(oracle, state, group, min_players) if identified and not usable.all() else None
    out: list[Prior | None] = []
    for g in range(g_count):
        if not usable[g]:
            out.append(None if stacked is None else stacked[g])
            continue
        params = {
            "oracle": "regression",
            "coef": m[g].tolist(),
            "tau2": tau2[g].tolist(),
            "coef_var": var_b[g].tolist(),
            "sigma2": float(sigma2[g]),
            "players": int(k[g]),
        }
        out.append(Prior(params, int(k[g]), int(rows[g])))
    return out



def _ridge_fit(a: list[list[Any]], rhs: list[Any], yty: Any, n_rows: Any, g_count: int, rel_tol: float
               ) -> tuple[Any, list[Any], Any, Any]:
    """Per group: the solution of the (lower-triangle) system ``a`` beta = ``rhs``, whether its
    factor is usable, the residual variance s^2 = (y'y - rhs'beta)+ / (rows - q) and each
    coefficient's variance s^2 (a^-1)_jj (g_count groups, q = len(rhs))."""
    q = len(rhs)
    low, ok = _cholesky(a, rel_tol)
    beta = _backward(low, _forward(low, rhs))
    inv_diag = []
    for j in range(q):
        e = [np.zeros(g_count) for _ in range(q)]
        e[j] = np.ones(g_count)
        z = _forward(low, e)
        inv_diag.append(_dot(z, z))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        s2 = np.maximum(yty - _dot(rhs, beta), 0.0) / np.where(n_rows > q, n_rows - q, 1)
        var = s2[:, None] * np.stack(inv_diag, axis=1)
    return ok, beta, s2, var

def _stacked(oracle: RegressionOracle, state: State, group: int, min_players: int) -> list[Prior | None]:
    """The prior of a group before its players have fits of their own: the fit of every player's
    rows stacked (X'X, X'y, y'y summed over the players) on the intercept and arm columns alone,
    b_J its coefficients, V_J = s^2 (A_J^-1)_jj, s^2 its residual variance; the lags' b = 0 with
    V = s^2 / ridge (lambda = the oracle's ridge: the player's own rows alone decide them; the
    lags of the first rows are padding, which a stacked fit would read as a level); no spread
    (tau^2 = 0). None where fewer than ``min_players`` players have rows, the rows do not exceed
    the columns or A_J is singular."""
    p, lags, icpt = oracle.n_coef, oracle.config.lags, oracle._icpt
    cols = [j for j in range(p) if not icpt <= j < icpt + lags]
    q = len(cols)
    pos = {pair: k for k, pair in enumerate(oracle._tri)}
    xtx = _psum(_players_last(np.stack([state["xtx"][pos[(i, j)]] for a, i in enumerate(cols) for j in cols[: a + 1]],
                                       axis=1), group))  # (G, q(q+1)/2)
    xty = _psum(_players_last(np.stack([state["xty"][j] for j in cols], axis=1), group))  # (G, q)
    yty = _psum(_players_last(state["yty"][:, None], group))[:, 0]
    rows = state["rows"].reshape(-1, group)
    n_rows, players = rows.sum(axis=1), (rows > 0).sum(axis=1)
    g_count = yty.shape[0]
    a: list[list[Any]] = [[np.zeros(0)] * q for _ in range(q)]
    k = 0
    for i in range(q):
        for j in range(i + 1):
            a[i][j] = xtx[:, k] + (oracle.config.ridge if i == j and cols[i] >= icpt + lags else 0.0)
            k += 1
    ok, beta, s2, var_j = _ridge_fit(a, [xty[:, j] for j in range(q)], yty, n_rows, g_count, oracle.REL_TOL)
    with np.errstate(divide="ignore", invalid="ignore"):
        var_lag = s2 / oracle.config.ridge
    good = ok & (players >= min_players) & (n_rows > q) & (s2 > 0.0) & np.isfinite(s2)
    good &= (np.isfinite(var_j) & (var_j > 0.0)).all(axis=1) & np.isfinite(var_lag)
    out: list[Prior | None] = []
    for g in range(g_count):
        if not good[g]:
            out.append(None)
            continue
        coef, coef_var = [0.0] * p, [float(var_lag[g])] * p
        for k, j in enumerate(cols):
            coef[j], coef_var[j] = float(beta[k][g]), float(var_j[g, k])
        params = {"oracle": "regression", "coef": coef, "tau2": [0.0] * p, "coef_var": coef_var,
                  "sigma2": float(s2[g]), "players": int(players[g]), "fit": "stacked"}
        out.append(Prior(params, int(players[g]), int(n_rows[g])))
    return out
