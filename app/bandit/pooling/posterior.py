"""The pooled posterior: a prior combined with each player's own observations, for a batch
(``posterior``) and for one player (``posterior_one``, the same bits), and the forced phase's
threshold with a prior (``forced_threshold``)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from app.bandit.config import BanditConfig
from app.bandit.contextual import ContextualRegressionOracle, stack_cov
from app.bandit.estimates import Estimate, PlayerEstimate, PlayerState, State, _row_sum
from app.bandit.linalg import _backward, _cholesky, _cholesky_floats, _dot, _forward
from app.bandit.mean import MeanOracle
from app.bandit.pooling.fit import _levels
from app.bandit.pooling.prior import PriorBatch
from app.bandit.regression import RegressionOracle

__all__ = ["forced_threshold", "posterior", "posterior_one"]


# --- the posterior ------------------------------------------------------------------------------


def posterior(
    oracle: MeanOracle | RegressionOracle, state: State, est: Estimate, prior: PriorBatch, with_stderr: bool,
    context: Any = None,
) -> Estimate:
    """The posterior estimate of every row: the pooled numbers where the prior is usable, the
    oracle's own ``est`` (bit for bit) elsewhere; ``context`` (n, c): today's, for a contextual
    regression oracle (any other ignores it)."""
    if isinstance(oracle, RegressionOracle):
        return _regression_posterior(oracle, state, est, prior, with_stderr, context)
    if prior.model != "levels":
        return _effects_posterior(state, est, prior, with_stderr)
    a = prior.arrays
    count = state["count"]
    seen = count > 0
    safe_n = np.where(seen, count, 1)
    tau2, sigma2 = a["tau2"], a["sigma2"]
    ok = prior.usable[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        m = _levels(state["sum"], count, a["mean"])[:, None] + a["mean"]  # the player's prior means
        shrink = np.where(seen, sigma2 / (sigma2 + count * tau2), 1.0)
        ybar = state["sum"] / safe_n
        value = np.where(ok, np.where(seen, shrink * m + (1.0 - shrink) * ybar, m), est.value)
        if not with_stderr:
            return Estimate(value, None, None, est.count)
        assert est.stderr is not None and est.dof is not None
        se = np.sqrt(shrink * tau2 + shrink * shrink * a["mean_var"])
    stderr = np.where(ok, se, est.stderr)
    dof = np.where(ok, a["players"] - 1, est.dof)
    return Estimate(value, stderr, dof, est.count)


def _effects_posterior(state: State, est: Estimate, prior: PriorBatch, with_stderr: bool) -> Estimate:
    """The "effects" (and "arms", s^2 = 0) model's posterior of theta_ia = m_a + alpha_i + d_ia
    (docs/pooling.md, "Personalization"):

        w_a = 1 / (tau^2 + sigma_a^2 / n_a)  (0 without pulls),  z_a = ybar_a - m_a
        alpha = s^2 sum_a w_a z_a / (1 + s^2 sum_a w_a)      (the level's posterior mean)
        k_a = tau^2 w_a,  value_a = m_a + (1 - k_a) alpha + k_a z_a
        stderr_a^2 = (1 - k_a)^2 V_a + (1 - k_a) tau^2,  noise_a = sigma_a

    (s^2 the level variance; sums over the arms left to right). The stderr leaves out the level's
    own uncertainty, which every arm of the player shares (as the "levels" model does): it does
    not bear on which arm is best, and counted in it made the knowledge gradient and UCB explore
    arms whose difference from the best one was already known."""
    a = prior.arrays
    count = state["count"]
    seen = count > 0
    safe_n = np.where(seen, count, 1)
    tau2, sigma2, level_var, mean = a["tau2"], a["sigma2"], a["level_var"][:, None], a["mean"]
    ok = prior.usable[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(seen, 1.0 / (tau2 + sigma2 / safe_n), 0.0)
        z = np.where(seen, state["sum"] / safe_n - mean, 0.0)
        denom = 1.0 + level_var * _row_sum(w)[:, None]
        level = level_var * _row_sum(w * z)[:, None] / denom
        share = tau2 * w
        value = np.where(ok, mean + (1.0 - share) * level + share * z, est.value)
        if not with_stderr:
            return Estimate(value, None, None, est.count)
        assert est.stderr is not None and est.dof is not None
        keep = 1.0 - share
        se = np.sqrt(keep * keep * a["mean_var"] + keep * tau2)
    stderr = np.where(ok, se, est.stderr)
    dof = np.where(ok, a["players"] - 1, est.dof)
    noise = np.where(ok, np.sqrt(sigma2) + np.zeros_like(se), np.nan)
    return Estimate(value, stderr, dof, est.count, noise=noise)


def _regression_posterior(
    oracle: RegressionOracle, state: State, est: Estimate, prior: PriorBatch, with_stderr: bool, context: Any
) -> Estimate:
    p, scale = oracle.n_coef, oracle.config.scale
    a = prior.arrays
    lam, coef = a["lam"], a["coef"]
    mat: list[list[Any]] = [[np.zeros(0)] * p for _ in range(p)]
    for k, (i, j) in enumerate(oracle._tri):
        mat[i][j] = state["xtx"][k]
    for i in range(p):
        mat[i][i] = mat[i][i] + lam[:, i]
    rhs = [state["xty"][i] + lam[:, i] * coef[:, i] for i in range(p)]
    low, good = _cholesky(mat, oracle.REL_TOL)
    beta = _backward(low, _forward(low, rhs))
    use = prior.usable & good
    lag = state["lag"]
    n = lag.shape[0]
    today: list[Any] = []  # today's context columns, each (n,) (contextual oracle)
    if isinstance(oracle, ContextualRegressionOracle):  # every arm's features in today's context
        ctx = oracle.context_of(context, n)
        today = [ctx[:, j] for j in range(oracle.n_context)]
        xs = oracle.arm_x(lag, ctx)
        pred = np.stack([_dot(x, beta) * scale for x in xs], axis=1)
    else:
        xs = [oracle._features(lag, np.full(n, v)) for v in oracle.arm_values]
        pred = oracle._predict(beta, lag)
    value = np.where(use[:, None], pred, est.value)
    if not with_stderr:
        return Estimate(value, None, None, est.count)
    assert est.stderr is not None and est.dof is not None
    sigma = np.sqrt(a["sigma2"])
    cols = []
    for x in xs:
        z = _forward(low, x)
        cols.append(sigma * np.sqrt(_dot(z, z)) * scale)
    dof = a["players"] - 1
    stderr = np.where(use[:, None], np.stack(cols, axis=1), est.stderr)
    dofs = np.where(use[:, None], dof[:, None], est.dof)
    # one observation's standard deviation (the knowledge gradient's noise): sigma, for every arm
    noise = np.where(use[:, None], (sigma * scale)[:, None] + np.zeros_like(stderr), np.nan)
    g, g_se = beta[p - 1] * scale, sigma / low[p - 1][p - 1] * scale
    if isinstance(oracle, ContextualRegressionOracle):
        if oracle.has_arm_cov:  # indicator arm effects: the contrasts' scale matrix under the prior
            cov = stack_cov(oracle.arm_cov(low, a["sigma2"], today, np.zeros(n)), use)
            assert est.arm_cov is not None and est.effect_dof is not None
            return Estimate(value, stderr, dofs, est.count, None, None, np.where(use, dof, est.effect_dof),
                            noise=noise, arm_cov=np.where(use[:, None, None], cov, est.arm_cov))
        if not oracle.has_effect:
            return Estimate(value, stderr, dofs, est.count, noise=noise)
        if oracle.n_coef - 1 != oracle._o:  # interactions: gamma = w'beta in today's context
            gamma, q = oracle.slope(beta, low, today, np.zeros(n), np.ones(n))
            g, g_se = gamma * scale, sigma * np.sqrt(q) * scale
    effect = np.where(use, g, 0.0 if est.effect is None else est.effect)
    effect_se = np.where(use, g_se, np.inf if est.effect_stderr is None else est.effect_stderr)
    effect_dof = np.where(use, dof, 0 if est.effect_dof is None else est.effect_dof)
    return Estimate(value, stderr, dofs, est.count, effect, effect_se, effect_dof, noise)


def posterior_one(
    oracle: MeanOracle | RegressionOracle, state: PlayerState, prior: PriorBatch, with_stderr: bool,
    context: Any = None,
) -> PlayerEstimate:
    """``posterior`` for one player's ``PlayerState`` and a one-row ``PriorBatch``: the batch
    code's operations in its order on Python floats, so the bits of the player's row in any
    batch (tests/core/test_pooling.py pins it)."""
    if not bool(prior.usable[0]):
        return _own_one(oracle, state, with_stderr, context)
    row = prior.row
    if isinstance(oracle, RegressionOracle):
        return _regression_posterior_one(oracle, state, row, with_stderr, context)
    if prior.model != "levels":
        return _effects_posterior_one(state, row, with_stderr)
    count: list[int] = state["count"]
    total: list[float] = state["sum"]
    mean, tau2, sigma2, mean_var = row["mean"], row["tau2"], row["sigma2"], row["mean_var"]
    k = len(count)
    # _levels: sum_a (S_ia - n_ia m_a) / n_i, each sum left to right over the arms
    n_i = count[0]
    resid = total[0] - count[0] * mean[0]
    for a in range(1, k):
        n_i = n_i + count[a]
        resid = resid + (total[a] - count[a] * mean[a])
    level = resid / (n_i if n_i > 0 else 1)
    value: list[float] = []
    stderr: list[float] = []
    for a in range(k):
        m = level + mean[a]
        n = count[a]
        shrink = sigma2[a] / (sigma2[a] + n * tau2[a]) if n > 0 else 1.0
        value.append(shrink * m + (1.0 - shrink) * (total[a] / n) if n > 0 else m)
        if with_stderr:
            stderr.append(math.sqrt(shrink * tau2[a] + shrink * shrink * mean_var[a]))
    if not with_stderr:
        return PlayerEstimate(value, None, None, count)
    return PlayerEstimate(value, stderr, [int(x) - 1 for x in row["players"]], count)


def _effects_posterior_one(state: PlayerState, row: dict[str, Any], with_stderr: bool) -> PlayerEstimate:
    """``_effects_posterior`` for one player, the batch's operations in its order on floats."""
    count: list[int] = state["count"]
    total: list[float] = state["sum"]
    mean, tau2, sigma2, mean_var = row["mean"], row["tau2"], row["sigma2"], row["mean_var"]
    level_var: float = row["level_var"]
    k = len(count)
    w = [1.0 / (tau2[a] + sigma2[a] / count[a]) if count[a] > 0 else 0.0 for a in range(k)]
    z = [total[a] / count[a] - mean[a] if count[a] > 0 else 0.0 for a in range(k)]
    sw, swz = w[0], w[0] * z[0]
    for a in range(1, k):
        sw = sw + w[a]
        swz = swz + w[a] * z[a]
    denom = 1.0 + level_var * sw
    level = level_var * swz / denom
    value: list[float] = []
    stderr: list[float] = []
    for a in range(k):
        share = tau2[a] * w[a]
        value.append(mean[a] + (1.0 - share) * level + share * z[a])
        if with_stderr:
            keep = 1.0 - share
            stderr.append(math.sqrt(keep * keep * mean_var[a] + keep * tau2[a]))
    if not with_stderr:
        return PlayerEstimate(value, None, None, count)
    noise = [math.sqrt(s) for s in sigma2]
    return PlayerEstimate(value, stderr, [int(x) - 1 for x in row["players"]], count, noise=noise)


def _own_one(oracle: MeanOracle | RegressionOracle, state: PlayerState, with_stderr: bool,
             context: Any) -> PlayerEstimate:
    """The oracle's own estimate (a contextual one in today's ``context``)."""
    if isinstance(oracle, ContextualRegressionOracle):
        return oracle.estimate_one(state, with_stderr, context)
    return oracle.estimate_one(state, with_stderr)


def _regression_posterior_one(
    oracle: RegressionOracle, state: PlayerState, row: dict[str, Any], with_stderr: bool, context: Any
) -> PlayerEstimate:
    p, scale = oracle.n_coef, oracle.config.scale
    lam, coef = row["lam"], row["coef"]
    xtx: list[float] = state["xtx"]
    xty: list[float] = state["xty"]
    mat = [[0.0] * p for _ in range(p)]
    for k, (i, j) in enumerate(oracle._tri):
        mat[i][j] = xtx[k]
    for i in range(p):
        mat[i][i] = mat[i][i] + lam[i]
    rhs = [xty[i] + lam[i] * coef[i] for i in range(p)]
    low, good = _cholesky_floats(mat, oracle.REL_TOL)
    if not good:
        return _own_one(oracle, state, with_stderr, context)
    beta = _backward(low, _forward(low, rhs))
    lag: list[float] = state["lag"]
    today: list[float] = []
    if isinstance(oracle, ContextualRegressionOracle):
        today = oracle.context_one(context)
        xs = oracle.arm_x_one(lag, today)
        value = [_dot(x, beta) * scale for x in xs]
    else:
        head = [1.0] * oracle._icpt + list(lag)
        xs = [[*head, v] for v in oracle.arm_values]
        value = oracle._predict_cols(beta, lag)
    count: list[int] = state["count"]
    if not with_stderr:
        return PlayerEstimate(value, None, None, count)
    sigma = math.sqrt(row["sigma2"])
    stderr = []
    for x in xs:
        z = _forward(low, x)
        stderr.append(sigma * math.sqrt(_dot(z, z)) * scale)
    dof = int(row["players"]) - 1
    noise = [sigma * scale + 0.0] * len(value)
    g, g_se = beta[p - 1] * scale, sigma / low[p - 1][p - 1] * scale
    if isinstance(oracle, ContextualRegressionOracle):
        if oracle.has_arm_cov:  # as the batch
            cov = oracle.arm_cov(low, row["sigma2"], today, 0.0)
            return PlayerEstimate(value, stderr, [dof] * len(value), count, None, None, dof, noise=noise, arm_cov=cov)
        if not oracle.has_effect:
            return PlayerEstimate(value, stderr, [dof] * len(value), count, noise=noise)
        if oracle.n_coef - 1 != oracle._o:  # interactions, as the batch
            gamma, q = oracle.slope(beta, low, today, 0.0, 1.0)
            g, g_se = gamma * scale, sigma * math.sqrt(q) * scale
    return PlayerEstimate(value, stderr, [dof] * len(value), count, g, g_se, dof, noise)


def forced_threshold(default: int, config: BanditConfig, prior: PriorBatch) -> Any:
    """The forced phase's pulls per arm, per row (shape (n or 1, 1)): the config's
    ``forced_pulls`` where the row has a prior, else ``default`` (the policy's)."""
    return np.where(prior.usable, config.forced_pulls, default)[:, None]
