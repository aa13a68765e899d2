"""The regression oracle's lag-adjusted random-effects prior (``PoolingConfig.coefficients``
"residuals"; docs/pooling.md, "Lag-adjusted arm effects").

With indicator arm effects, an intercept and ``padding: "skip"`` (every fitted row has its lags),
for each group of players:

- the **stacked fit**: b = (sum_i X_i'X_i + r P)^-1 sum_i X_i'y_i over every player's rows (r the
  oracle's ridge, P the non-intercept coordinates), its residual variance s^2 and the
  coefficients' variances s^2 (A^-1)_jj: the population's intercept, lags and arm effects;
- each player's **lag-adjusted residual sums** per arm, from its own X'X and X'y and the
  population's lag coefficients alone: S_ia = sum_{t: a_t = a} (y_t - sum_k b_k lag_kt), n_ia its
  rows; z_ia = S_ia / n_ia (the player's level on arm a with the drift its lags explain taken out);
- sigma^2: the pooled within-(player, arm) variance of those residuals, sum_i (RSS_i - sum_a
  S_ia^2 / n_ia) / sum_i (rows_i - arms_i) (the stacked s^2, an upper reading, before any player
  has two rows of an arm);
- the **intercept's** random-effects mean, spread and variance by DerSimonian-Laird on the
  players' reference-arm levels z_ir (variance sigma^2 / n_ir);
- each **arm effect's** random-effects mean and variance by DerSimonian-Laird on the players'
  contrasts c_ia = z_ia - z_ir (variance sigma^2 (1 / n_ia + 1 / n_ir)), and **one spread for all
  arm effects**, DerSimonian-Laird on every contrast less its arm's mean;
- the lags: the stacked fit's, no spread (every player shares the dynamics).

A random-effects part estimated from fewer than ``min_players`` players (or not at all) takes the
stacked fit's coefficient and variance with no spread. The prior is the regression prior of
``fit.py`` (coef, tau2, coef_var, sigma2, players; ``"fit": "residuals"``), so the posterior is the
ridge fit toward it; the sums over players are ``fit._psum``'s, so its bits depend on the set of
players only.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from app.bandit.estimates import FloatArray, State
from app.bandit.pooling.fit import _arm_sum, _dersimonian_laird, _last, _players_last, _psum, _ridge_fit
from app.bandit.pooling.prior import Prior
from app.bandit.regression import RegressionOracle

__all__ = ["fit_residuals"]


def _group_sum(x: FloatArray, group: int) -> FloatArray:
    """(n,) per player -> (G,) per group, order-free."""
    return _psum(x.reshape(-1, group))


def fit_residuals(oracle: RegressionOracle, state: State, group: int, min_players: int) -> list[Prior | None]:
    p, lags = oracle.n_coef, oracle.config.lags
    lag_cols = list(range(1, 1 + lags))
    arm_cols = list(range(1 + lags, p))
    pos = {pair: k for k, pair in enumerate(oracle._tri)}

    def xx(i: int, j: int) -> Any:
        return state["xtx"][pos[(max(i, j), min(i, j))]]

    xty = state["xty"]
    n = xty.shape[1]
    g_count = n // group
    # --- the stacked fit
    sxx = _psum(_players_last(np.ascontiguousarray(state["xtx"].T), group))  # (G, p(p+1)/2)
    sxy = _psum(_players_last(np.ascontiguousarray(xty.T), group))  # (G, p)
    syy = _group_sum(state["yty"], group)
    rows = state["rows"]
    n_rows = rows.reshape(-1, group).sum(axis=1)
    ridge = oracle.config.ridge
    mat: list[list[Any]] = [[np.zeros(0)] * p for _ in range(p)]
    for k, (i, j) in enumerate(oracle._tri):
        mat[i][j] = sxx[:, k] + (ridge if i == j and i >= 1 else 0.0)
    ok, b, s2, stacked_var = _ridge_fit(mat, [sxy[:, j] for j in range(p)], syy, n_rows, g_count,
                                        oracle.REL_TOL)  # stacked_var (G, p)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # --- each player's lag-adjusted residual sums per arm (the population's lags only)
        bl = {k: np.repeat(b[k], group) for k in lag_cols}
        sums, counts = [], []
        for j in arm_cols:
            s_j = xty[j]
            for k in lag_cols:
                s_j = s_j - xx(j, k) * bl[k]
            sums.append(s_j)
            counts.append(xx(j, j))
        s_all = xty[0]
        for k in lag_cols:
            s_all = s_all - xx(0, k) * bl[k]
        n_ref = rows - _arm_sum(np.stack(counts, axis=-1)) if counts else rows.astype(np.float64)
        s_ref = s_all - _arm_sum(np.stack(sums, axis=-1)) if sums else s_all
        # residual sum of squares about the lag prediction, and its within-(player, arm) part
        rss = state["yty"]
        for k in lag_cols:
            rss = rss - 2.0 * bl[k] * xty[k]
        for k in lag_cols:
            for m in lag_cols:
                rss = rss + bl[k] * bl[m] * xx(k, m)
        between = np.where(n_ref > 0, s_ref * s_ref / np.where(n_ref > 0, n_ref, 1), 0.0)
        seen = (n_ref > 0).astype(np.int64)
        for s_j, n_j in zip(sums, counts, strict=True):
            between = between + np.where(n_j > 0, s_j * s_j / np.where(n_j > 0, n_j, 1), 0.0)
            seen = seen + (n_j > 0)
        within = np.where(rows > 0, np.maximum(rss - between, 0.0), 0.0)
        dof = np.where(rows > 0, rows - seen, 0)
        dof_g = dof.reshape(-1, group).sum(axis=1)
        sigma2 = np.where(dof_g > 0, _group_sum(within, group) / np.where(dof_g > 0, dof_g, 1), s2)
        sig = np.repeat(sigma2, group)
        # --- the intercept: the players' reference-arm levels
        safe_ref = np.where(n_ref > 0, n_ref, 1)
        z_ref = s_ref / safe_ref
        m0, tau0, v0 = _dersimonian_laird(_players_last(z_ref[:, None], group),
                                          _players_last((sig / safe_ref)[:, None], group),
                                          _players_last((n_ref > 0)[:, None], group), _psum, _last)
        k0 = (n_ref > 0).reshape(-1, group).sum(axis=1)
        # --- the arms' pooled means of every observation: the prior before the lagged rows identify
        # the arm effects, and the arms' noise ratios (effects multiply the steps: an arm's noise
        # scales with its level)
        scale = oracle.config.scale
        cnt = state["count"].astype(np.float64)
        n_obs = np.stack([_group_sum(cnt[:, a], group) for a in range(cnt.shape[1])], axis=1)  # (G, K)
        tot = np.stack([_group_sum(state["sum"][:, a], group) for a in range(cnt.shape[1])], axis=1) / scale
        tsq = np.stack([_group_sum(state["sumsq"][:, a], group) for a in range(cnt.shape[1])], axis=1) / (scale * scale)
        players = (_arm_sum(cnt) > 0).reshape(-1, group).sum(axis=1)  # players with observations
        arm_players = np.stack([(cnt[:, a] > 0).reshape(-1, group).sum(axis=1) for a in range(cnt.shape[1])], axis=1)
        safe_obs = np.where(n_obs > 0, n_obs, 1)
        mbar = tot / safe_obs
        s2m = _arm_sum(np.maximum(tsq - tot * mbar, 0.0)) / (_arm_sum(n_obs) - cnt.shape[1])
        # --- the arm effects: each arm's contrast with the reference arm
        c = np.stack([s_j / np.where(n_j > 0, n_j, 1) - z_ref for s_j, n_j in zip(sums, counts, strict=True)], axis=1)
        ref = oracle.config.reference_arm
        arm_of = [a for a in range(cnt.shape[1]) if a != ref]
        ratio = [np.repeat(mbar[:, a] / mbar[:, ref], group) for a in arm_of]  # sigma_a / sigma_ref
        v = np.stack([sig * (r * r / np.where(n_j > 0, n_j, 1) + 1.0 / safe_ref) for n_j, r in zip(counts, ratio, strict=True)],
                     axis=1)
        valid = np.stack([(n_j > 0) & (n_ref > 0) for n_j in counts], axis=1)
        cl, vl, ok_l = _players_last(c, group), _players_last(v, group), _players_last(valid, group)
        # each arm effect's mean over the players who pulled it, every player once (weights by
        # precision would count most the players who kept the arm because it suits them)
        k_arm = ok_l.sum(axis=-1)  # (G, J)
        cz = np.where(ok_l, cl, 0.0)
        m_arm = _psum(cz) / k_arm
        dev = np.where(ok_l, cl - m_arm[..., None], 0.0)
        v_arm = _psum(dev * dev) / (k_arm * (k_arm - 1.0))
        # one spread for all arm effects: DerSimonian-Laird on every contrast less its arm's mean
        _, tau_arm, _ = _dersimonian_laird(cl - m_arm[..., None], vl, ok_l, lambda x: _arm_sum(_psum(x)),
                                           lambda t: t[:, None, None])
        row_players = np.stack([(n_j > 0).reshape(-1, group).sum(axis=1) for n_j in counts], axis=1) if counts else None
    out: list[Prior | None] = []
    for g in range(g_count):
        lagged = bool(ok[g]) and n_rows[g] > p
        noise = float(sigma2[g]) if lagged else float(s2m[g])
        coef = [float(x[g]) for x in b] if lagged else [0.0] * p
        coef_var = [float(x) for x in stacked_var[g]] if lagged else [noise / ridge] * p
        tau2 = [0.0] * p
        if k0[g] >= min_players and np.isfinite(m0[g, 0]) and np.isfinite(tau0[g, 0]):
            coef[0], tau2[0], coef_var[0] = float(m0[g, 0]), float(tau0[g, 0]), float(v0[g, 0])
        elif not lagged:
            coef[0], coef_var[0] = float(mbar[g, ref]), noise / float(safe_obs[g, ref])
        spread = float(tau_arm[g]) if k_arm[g].sum() >= min_players and np.isfinite(tau_arm[g]) else 0.0
        for a, j in enumerate(arm_cols):
            if k_arm[g, a] >= min_players and np.isfinite(m_arm[g, a]) and np.isfinite(v_arm[g, a]):
                coef[j], coef_var[j] = float(m_arm[g, a]), float(v_arm[g, a])
            elif not lagged or row_players is None or row_players[g, a] < min_players:
                arm = arm_of[a]
                coef[j] = float(mbar[g, arm] - mbar[g, ref])
                coef_var[j] = noise * (1.0 / float(safe_obs[g, arm]) + 1.0 / float(safe_obs[g, ref]))
            tau2[j] = spread
        good = bool((arm_players[g] >= min_players).all()) and noise > 0.0
        good = good and bool(np.isfinite(noise)) and all(np.isfinite(coef))
        good = good and all(np.isfinite(t + w) and t + w > 0.0 for t, w in zip(tau2, coef_var, strict=True))
        if not good:
            out.append(None)
            continue
        params = {"oracle": "regression", "coef": coef, "tau2": tau2, "coef_var": coef_var,
                  "sigma2": noise, "players": int(arm_players[g].min()), "fit": "residuals"}
        out.append(Prior(params, int(players[g]), int(n_obs[g].sum())))
    return out
