"""Learning across players: empirical-Bayes population priors (partial pooling).

A ``Prior`` is estimated from a batch of players' oracle states (``fit_prior``) and combined with
each player's own observations (``posterior``); the policy (``Policy.decide(..., prior=...)``)
then hands the posterior's value, stderr and degrees of freedom to the strategy in place of the
oracle's. The model (random effects, method of moments) is documented in docs/pooling.md; in
short:

**Mean oracle.** Random intercepts and random arm effects: player i's reward of arm a is
alpha_i + m_a + d_ia + noise, with the player's level alpha_i (common to its arms), the
population's arm mean m_a, the player's own arm effect d_ia ~ N(0, tau_a^2) and noise of variance
sigma_a^2. From each player's per-arm counts n_ia, means ybar_ia and sums of squares SS_ia:

- sigma_a^2 = sum_i SS_ia / sum_i (n_ia - 1), the pooled within-player variance;
- m_a and the levels by backfitting (``BACKFIT`` sweeps from the pooled arm means):
  alpha_i = sum_a n_ia (ybar_ia - m_a) / n_i, m_a = sum_i n_ia (ybar_ia - alpha_i) / sum_i n_ia,
  then shifted so that the levels average 0 over the observations;
- tau^2, one spread for all arms, by DerSimonian-Laird on every player's contrast of each arm
  with its other observations, c_ia = (ybar_ia - m_a) - sum_{b != a} n_ib (ybar_ib - m_b) /
  (n_i - n_ia), of sampling variance v_ia = sigma_a^2 / n_ia + sigma^2 / (n_i - n_ia) (sigma^2
  pooled over the arms): weights w = 1 / v, c_FE = sum w c / sum w, Q = sum w (c - c_FE)^2,
  tau^2 = max(0, (Q - (k - 1)) / (sum w - sum w^2 / sum w)), k the (player, arm) contrasts.
  A contrast's spread is that of d_ia less the player's other arms' effects, an upper reading
  of d's, so the prior errs on the side of the player's own data. One spread for all arms
  (rather than one per arm) keeps an arm that few players still pull from being read as
  having none, which would lock every player out of it;
- V_a = 1 / sum_i 1 / (sigma_a^2 / n_ia + tau_a^2), the variance of m_a.

Player i's posterior of arm a: the prior mean mu0_ia = alpha_i + m_a (alpha_i from the player's
own observations and the prior's m, 0 without any), B = sigma_a^2 / (sigma_a^2 + n_ia tau_a^2)
(1 without pulls of a), value = B mu0_ia + (1 - B) ybar_ia, stderr^2 = B tau_a^2 + B^2 V_a (the
uncertainty of the arm relative to the player's level, which is common to all arms and so does
not bear on which arm is best), dof = k_a - 1, k_a the players with pulls of a.

**Regression oracle.** Each coefficient j of the players' own fits (players whose fit is used
and has residual degrees of freedom; estimate beta_ij, sampling variance
v_ij = s_i^2 (X_i'X_i)^-1_jj) goes through the same DerSimonian-Laird estimator, giving b_j,
tau_j^2 and V_j; sigma^2 is the pooled residual variance sum RSS_i / sum (rows_i - p). The
player's posterior is the ridge fit toward b with the penalty lambda_j = sigma^2 / (tau_j^2 + V_j)
on coefficient j: beta = (X'X + diag lambda)^-1 (X'y + lambda b), stderr of an arm's prediction
sigma * sqrt(x' (X'X + diag lambda)^-1 x), dof = k - 1 (the players behind the prior).

**Order-free sums.** The mean oracle's fit first puts each group's players in a canonical order
(sorted on the contents of their state rows) and then adds over players row after row; the
regression oracle's fit adds each sum's terms sorted ascending, left to right. Either way a
prior's bits depend on the set of players only, never on their order, and groups of rows
(``fit_priors``) are fitted independently with the same operations, so a group's prior is the
prior of that group alone, bit for bit.

A prior needs every arm (every coefficient) estimated from at least ``PoolingConfig.min_players``
players, with a positive variance; else ``fit_prior`` gives None and decisions stay unpooled,
bit for bit. With a prior the forced phase needs only the config's ``forced_pulls`` (a
strategy's ``min_pulls`` exists to make its own posterior proper, which the prior already is).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from app.bandit.config import BanditConfig, PoolingConfig
from app.bandit.estimates import BoolArray, Estimate, FloatArray, PlayerEstimate, PlayerState, State
from app.bandit.linalg import _backward, _cholesky, _cholesky_floats, _dot, _forward
from app.bandit.mean import MeanOracle
from app.bandit.regression import RegressionOracle

__all__ = ["Prior", "PriorBatch", "as_batch", "fit_prior", "fit_priors", "forced_threshold", "posterior", "posterior_one"]

_DEFAULT = PoolingConfig.model_validate({})


@dataclass(frozen=True)
class Prior:
    """A population prior: what a snapshot stores.

    ``params``: the estimated parameters, JSON types only (``"oracle"`` names the oracle kind;
    mean oracle: per-arm lists ``mean`` (m_a), ``tau2``, ``mean_var`` (V_a), ``sigma2``,
    ``players`` (k_a); regression oracle: per-coefficient lists ``coef`` (b_j), ``tau2``,
    ``coef_var`` (V_j) in the oracle's scaled units, and ``sigma2``, ``players`` (k)).
    ``players``: players that contributed; ``observations``: their observed rewards.
    """

    params: dict[str, Any]
    players: int
    observations: int

    def to_json(self) -> str:
        """Canonical JSON (sorted keys); floats as their shortest round-tripping repr, so
        ``Prior.from_json(p.to_json()) == p`` with the same bits."""
        body = {"params": self.params, "players": self.players, "observations": self.observations}
        return json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)

    @classmethod
    def from_json(cls, text: str | bytes) -> Prior:
        body = json.loads(text)
        return cls(body["params"], int(body["players"]), int(body["observations"]))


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
        return _fit_mean(state, group, pooling.min_players)
    oracle = RegressionOracle(config.oracle, config.arm_values)  # type: ignore[arg-type]
    return _fit_regression(oracle, state, group, pooling.min_players)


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


def _fit_mean(state: State, group: int, min_players: int) -> list[Prior | None]:
    count, total, sumsq = _canonical(state, group)  # (N, G, K)
    seen = count > 0
    safe_n = np.where(seen, count, 1)
    ybar = total / safe_n
    ss = np.where(count > 1, np.maximum(sumsq - total * ybar, 0.0), 0.0)
    n_a = count.sum(axis=0)  # (G, K) whole numbers: exact
    n_i = _arm_sum(count)  # (N, G)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        dof_a = (count - 1).clip(0).sum(axis=0)
        ss_a = _ssum(ss)
        sigma2 = ss_a / dof_a  # (G, K)
        sigma2_all = _arm_sum(ss_a) / dof_a.sum(axis=-1)  # (G,)
        # Backfitting of y = alpha_i + m_a: the arms' means given the players' levels and back.
        mean = _ssum(total) / n_a
        for _ in range(BACKFIT):
            alpha = _levels(total, count, mean)
            mean = _ssum(total - count * alpha[..., None]) / n_a
        shift = _ssum((n_i * _levels(total, count, mean))[..., None])[:, 0] / n_i.sum(axis=0)
        mean = mean + shift[:, None]  # the levels average 0 over the observations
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
    k = seen.sum(axis=0)
    good = (k >= min_players) & (sigma2 > 0.0) & np.isfinite(sigma2) & np.isfinite(mean) & np.isfinite(tau2)
    good &= np.isfinite(var_m) & (var_m > 0.0)
    usable = good.all(axis=-1)
    players = (n_i > 0).sum(axis=0)
    observations = n_a.sum(axis=-1)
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
        }
        out.append(Prior(params, int(players[g]), int(observations[g])))
    return out


def _fit_regression(oracle: RegressionOracle, state: State, group: int, min_players: int) -> list[Prior | None]:
    p = oracle.n_coef
    low, ok = _cholesky(oracle._matrix(state), oracle.REL_TOL)
    xty = list(state["xty"])
    beta = _backward(low, _forward(low, xty))
    resid_dof = state["rows"] - p
    if oracle.config.ridge == 0.0:
        ok = ok & (state["rows"] > p)
    rss = np.maximum(state["yty"] - _dot(xty, beta), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s2 = rss / np.where(resid_dof > 0, resid_dof, 1)
    valid = ok & (resid_dof > 0) & (s2 > 0.0)
    n = valid.shape[0]
    unit = [np.zeros(n) for _ in range(p)]
    inv_diag = []
    for j in range(p):  # (A^-1)_jj = |L^-1 e_j|^2
        e = list(unit)
        e[j] = np.ones(n)
        z = _forward(low, e)
        inv_diag.append(_dot(z, z))
    y = np.stack(beta, axis=1)  # (n, p)
    v = s2[:, None] * np.stack(inv_diag, axis=1)
    g_count = n // group
    cols = valid[:, None] & np.isfinite(y) & np.isfinite(v) & (v > 0.0)
    every = cols.all(axis=1)
    cols = cols & every[:, None]
    m, tau2, var_b = _dersimonian_laird(_players_last(y, group), _players_last(v, group), _players_last(cols, group),
                                        _psum, _last)
    used = every.reshape(g_count, group)
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma2 = _psum(np.where(used, rss.reshape(g_count, group), 0.0)) / np.where(
            used, resid_dof.reshape(g_count, group), 0).sum(axis=1)
    k = used.sum(axis=1)
    spread = tau2 + var_b
    usable = (k >= min_players) & (sigma2 > 0.0) & np.isfinite(sigma2)
    usable &= (np.isfinite(m) & np.isfinite(spread) & (spread > 0.0)).all(axis=1)
    rows = np.where(used, state["rows"].reshape(g_count, group), 0).sum(axis=1)
    out: list[Prior | None] = []
    for g in range(g_count):
        if not usable[g]:
            out.append(None)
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


# --- priors per row -----------------------------------------------------------------------------


@dataclass(frozen=True)
class PriorBatch:
    """Priors per row of a batch: ``arrays`` with a leading axis of 1 (one prior for every row)
    or the batch's n; ``usable`` (1 or n,) False for a row without a prior (it decides unpooled).
    """

    oracle: str
    arrays: dict[str, Any]
    usable: BoolArray

    @cached_property
    def row(self) -> dict[str, Any]:
        """Row 0's arrays as Python floats and ints (lists per arm / coefficient), for
        ``posterior_one``; computed once per batch (the service caches a snapshot's batch)."""
        return {key: v[0].tolist() for key, v in self.arrays.items()}

    @classmethod
    def of(cls, config: BanditConfig, priors: Sequence[Prior | None], repeat: int = 1) -> PriorBatch:
        """Row r gets ``priors[r // repeat]`` (None: no prior, the row decides unpooled)."""
        kind = config.oracle.kind
        vectors: tuple[str, ...]
        scalars: tuple[str, ...]
        if kind == "mean":
            width, vectors, scalars = config.n_arms, ("mean", "tau2", "mean_var", "sigma2", "players"), ()
        else:
            width = RegressionOracle(config.oracle, config.arm_values).n_coef  # type: ignore[arg-type]
            vectors, scalars = ("coef", "tau2", "coef_var"), ("sigma2", "players")
        rows: dict[str, list[Any]] = {key: [] for key in (*vectors, *scalars)}
        for prior in priors:
            params = {} if prior is None else prior.params
            if prior is not None and params.get("oracle") != kind:
                raise ValueError(f"a prior of the {params.get('oracle')!r} oracle for a {kind!r} oracle")
            for key in vectors:
                value = params.get(key, [0] * width)
                if len(value) != width:
                    raise ValueError(f"prior {key!r} has {len(value)} entries, the config {width}")
                rows[key].append(value)
            for key in scalars:
                rows[key].append(params.get(key, 0))
        arrays = {key: np.repeat(np.array(v, dtype=np.int64 if key == "players" else np.float64), repeat, axis=0)
                  for key, v in rows.items()}
        usable = np.repeat(np.array([p is not None for p in priors], dtype=bool), repeat)
        if kind == "regression":
            with np.errstate(divide="ignore", invalid="ignore"):
                spread = arrays["tau2"] + arrays["coef_var"]
                arrays["lam"] = np.where(usable[:, None], arrays["sigma2"][:, None] / np.where(
                    usable[:, None], spread, 1.0), 0.0)
        return cls(kind, arrays, usable)


def as_batch(config: BanditConfig, prior: Prior | PriorBatch) -> PriorBatch:
    return prior if isinstance(prior, PriorBatch) else PriorBatch.of(config, [prior])


# --- the posterior ------------------------------------------------------------------------------


def posterior(
    oracle: MeanOracle | RegressionOracle, state: State, est: Estimate, prior: PriorBatch, with_stderr: bool
) -> Estimate:
    """The posterior estimate of every row: the pooled numbers where the prior is usable, the
    oracle's own ``est`` (bit for bit) elsewhere."""
    if isinstance(oracle, RegressionOracle):
        return _regression_posterior(oracle, state, est, prior, with_stderr)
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


def _regression_posterior(
    oracle: RegressionOracle, state: State, est: Estimate, prior: PriorBatch, with_stderr: bool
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
    value = np.where(use[:, None], oracle._predict(beta, state["lag"]), est.value)
    if not with_stderr:
        return Estimate(value, None, None, est.count)
    assert est.stderr is not None and est.dof is not None
    sigma = np.sqrt(a["sigma2"])
    lag = state["lag"]
    cols = []
    for v in oracle.arm_values:
        z = _forward(low, oracle._features(lag, np.full(lag.shape[0], v)))
        cols.append(sigma * np.sqrt(_dot(z, z)) * scale)
    dof = a["players"] - 1
    stderr = np.where(use[:, None], np.stack(cols, axis=1), est.stderr)
    dofs = np.where(use[:, None], dof[:, None], est.dof)
    effect = np.where(use, beta[p - 1] * scale, 0.0 if est.effect is None else est.effect)
    effect_se = np.where(use, sigma / low[p - 1][p - 1] * scale, np.inf if est.effect_stderr is None else est.effect_stderr)
    effect_dof = np.where(use, dof, 0 if est.effect_dof is None else est.effect_dof)
    return Estimate(value, stderr, dofs, est.count, effect, effect_se, effect_dof)


def posterior_one(
    oracle: MeanOracle | RegressionOracle, state: PlayerState, prior: PriorBatch, with_stderr: bool
) -> PlayerEstimate:
    """``posterior`` for one player's ``PlayerState`` and a one-row ``PriorBatch``: the batch
    code's operations in its order on Python floats, so the bits of the player's row in any
    batch (tests/core/test_pooling.py pins it)."""
    if not bool(prior.usable[0]):
        return oracle.estimate_one(state, with_stderr)
    row = prior.row
    if isinstance(oracle, RegressionOracle):
        return _regression_posterior_one(oracle, state, row, with_stderr)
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


def _regression_posterior_one(
    oracle: RegressionOracle, state: PlayerState, row: dict[str, Any], with_stderr: bool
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
        return oracle.estimate_one(state, with_stderr)
    beta = _backward(low, _forward(low, rhs))
    lag: list[float] = state["lag"]
    value = oracle._predict_cols(beta, lag)
    count: list[int] = state["count"]
    if not with_stderr:
        return PlayerEstimate(value, None, None, count)
    sigma = math.sqrt(row["sigma2"])
    head = [1.0] * oracle._icpt + list(lag)
    stderr = []
    for v in oracle.arm_values:
        z = _forward(low, [*head, v])
        stderr.append(sigma * math.sqrt(_dot(z, z)) * scale)
    dof = int(row["players"]) - 1
    return PlayerEstimate(value, stderr, [dof] * len(value), count, beta[p - 1] * scale,
                          sigma / low[p - 1][p - 1] * scale, dof)


def forced_threshold(default: int, config: BanditConfig, prior: PriorBatch) -> Any:
    """The forced phase's pulls per arm, per row (shape (n or 1, 1)): the config's
    ``forced_pulls`` where the row has a prior, else ``default`` (the policy's)."""
    return np.where(prior.usable, config.forced_pulls, default)[:, None]
