"""Learning across players: empirical-Bayes population priors (partial pooling).

A ``Prior`` is estimated from a batch of players' oracle states (``fit_prior``) and combined with
each player's own observations (``posterior``); the policy (``Policy.decide(..., prior=...)``)
then hands the posterior's value, stderr and degrees of freedom to the strategy in place of the
oracle's. The model (random effects, method of moments) is documented in docs/pooling.md; in
short:

**Mean oracle.** Per arm a, player i's mean mu_ia ~ N(m_a, tau_a^2) and its rewards
~ N(mu_ia, sigma_a^2). From the players with n_ia >= 1 pulls of a (k_a of them; sample mean
ybar_ia, within-player sum of squares SS_ia):

- sigma_a^2 = sum_i SS_ia / sum_i (n_ia - 1)  (the pooled within-player variance);
- DerSimonian-Laird on the ybar_ia with variances v_ia = sigma_a^2 / n_ia, weights w = 1 / v:
  m_FE = sum w ybar / sum w, Q = sum w (ybar - m_FE)^2,
  tau_a^2 = max(0, (Q - (k_a - 1)) / (sum w - sum w^2 / sum w)),
  then w* = 1 / (v + tau_a^2), m_a = sum w* ybar / sum w*, V_a = 1 / sum w* (m_a's variance).

Player i's posterior of mu_ia: with B = sigma_a^2 / (sigma_a^2 + n_ia tau_a^2) (1 without pulls),
value = B m_a + (1 - B) ybar_ia, stderr^2 = B tau_a^2 + B^2 V_a, dof = k_a - 1.

**Regression oracle.** Each coefficient j of the players' own fits (players whose fit is used
and has residual degrees of freedom; estimate beta_ij, sampling variance
v_ij = s_i^2 (X_i'X_i)^-1_jj) goes through the same DerSimonian-Laird estimator, giving b_j,
tau_j^2 and V_j; sigma^2 is the pooled residual variance sum RSS_i / sum (rows_i - p). The
player's posterior is the ridge fit toward b with the penalty lambda_j = sigma^2 / (tau_j^2 + V_j)
on coefficient j: beta = (X'X + diag lambda)^-1 (X'y + lambda b), stderr of an arm's prediction
sigma * sqrt(x' (X'X + diag lambda)^-1 x), dof = k - 1 (the players behind the prior).

**Exact sums.** Every sum over players is taken over its terms sorted ascending, added left to
right, so a prior's bits depend on the set of players only, never on their order; groups of rows
(``fit_priors``) are fitted independently with the same operations, so a group's prior is the
prior of that group alone, bit for bit.

An arm (mean oracle) or the whole fit (regression oracle) with fewer than
``PoolingConfig.min_players`` players, or a degenerate spread, is not usable: there the player's
own estimate is kept, bit for bit. With a prior usable for every arm the forced phase needs only
the config's ``forced_pulls`` (a strategy's ``min_pulls`` exists to make its own posterior
proper, which the prior already is).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.bandit.config import BanditConfig, PoolingConfig
from app.bandit.estimates import BoolArray, Estimate, FloatArray, IntArray, PlayerEstimate, PlayerState, State
from app.bandit.linalg import _backward, _cholesky, _dot, _forward
from app.bandit.mean import MeanOracle
from app.bandit.regression import RegressionOracle

__all__ = ["Prior", "PriorBatch", "as_batch", "fit_prior", "fit_priors", "forced_threshold", "posterior", "posterior_one"]

_DEFAULT = PoolingConfig()


@dataclass(frozen=True)
class Prior:
    """A population prior: what a snapshot stores.

    ``params``: the estimated parameters, JSON types only (``"oracle"`` names the oracle kind;
    mean oracle: per-arm lists ``mean``, ``tau2``, ``mean_var``, ``sigma2``, ``players`` (k_a),
    ``usable``; regression oracle: per-coefficient lists ``coef``, ``tau2``, ``coef_var`` in the
    oracle's scaled units, and ``sigma2``, ``players``, ``usable``). ``players``: players that
    contributed; ``observations``: their observed rewards.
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


def _psum(x: FloatArray) -> FloatArray:
    """Sum over axis 1 (the players of each group) of the terms sorted ascending, left to right."""
    return np.add.accumulate(np.sort(x, axis=1), axis=1)[:, -1]


def _dersimonian_laird(y: FloatArray, v: FloatArray, valid: BoolArray) -> tuple[FloatArray, ...]:
    """(m, tau2, V) per group and column from estimates y with variances v, shapes (G, N, J).

    Invalid entries contribute nothing. Entries where fewer than 2 are valid come out as NaN.
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        y = np.where(valid, y, 0.0)
        w = np.where(valid, 1.0 / np.where(valid, v, 1.0), 0.0)
        s1 = _psum(w)
        s2 = _psum(w * w)
        m_fe = _psum(w * y) / s1
        dev = y - m_fe[:, None, :]
        q = _psum(np.where(valid, w * dev * dev, 0.0))
        k = valid.sum(axis=1)
        denom = s1 - s2 / s1
        tau2 = np.maximum((q - (k - 1)) / denom, 0.0)
        tau2 = np.where((k >= 2) & (denom > 0.0), tau2, np.nan)
        ws = np.where(valid, 1.0 / (np.where(valid, v, 1.0) + tau2[:, None, :]), 0.0)
        s1s = _psum(ws)
        m = _psum(ws * y) / s1s
        return m, tau2, 1.0 / s1s


def _groups(state: State, key: str, group: int) -> FloatArray:
    """A batch-first state entry reshaped to (G, group, ...)."""
    x = state[key]
    return x.reshape(x.shape[0] // group, group, *x.shape[1:])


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


def _fit_mean(state: State, group: int, min_players: int) -> list[Prior | None]:
    count = _groups(state, "count", group)
    total = _groups(state, "sum", group)
    sumsq = _groups(state, "sumsq", group)
    seen = count > 0
    safe_n = np.where(seen, count, 1)
    ybar = total / safe_n
    ss = np.where(count > 1, np.maximum(sumsq - total * ybar, 0.0), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma2 = _psum(ss) / (count - 1).clip(0).sum(axis=1)
        m, tau2, var_m = _dersimonian_laird(ybar, sigma2[:, None, :] / safe_n, seen)
    k = seen.sum(axis=1)
    usable = (k >= min_players) & (sigma2 > 0.0) & np.isfinite(sigma2) & np.isfinite(m) & np.isfinite(tau2)
    usable &= np.isfinite(var_m) & (var_m > 0.0)
    players = seen.any(axis=2).sum(axis=1)
    observations = count.sum(axis=(1, 2))
    out: list[Prior | None] = []
    for g in range(count.shape[0]):
        if not usable[g].any():
            out.append(None)
            continue
        ok = usable[g]
        params = {
            "oracle": "mean",
            "mean": np.where(ok, m[g], 0.0).tolist(),
            "tau2": np.where(ok, tau2[g], 0.0).tolist(),
            "mean_var": np.where(ok, var_m[g], 0.0).tolist(),
            "sigma2": np.where(ok, sigma2[g], 0.0).tolist(),
            "players": k[g].tolist(),
            "usable": ok.tolist(),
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
    shape = (g_count, group, p)
    m, tau2, var_b = _dersimonian_laird(y.reshape(shape), v.reshape(shape), cols.reshape(shape))
    used = every.reshape(g_count, group)
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma2 = _psum(np.where(used, rss.reshape(g_count, group), 0.0)[:, :, None])[:, 0] / np.where(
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
            "usable": True,
        }
        out.append(Prior(params, int(k[g]), int(rows[g])))
    return out


# --- priors per row -----------------------------------------------------------------------------


@dataclass(frozen=True)
class PriorBatch:
    """Priors per row of a batch, as arrays whose leading axis is 1 (one prior for every row) or
    the batch's n. ``usable`` (., J): per arm (mean oracle) or per row (regression, J = 1);
    ``all_usable`` (.,): every arm has its prior (the forced phase then needs only the config's
    ``forced_pulls``)."""

    oracle: str
    arrays: dict[str, Any]
    usable: BoolArray
    all_usable: BoolArray

    @classmethod
    def of(cls, config: BanditConfig, priors: Sequence[Prior | None], repeat: int = 1) -> PriorBatch:
        """Row r gets ``priors[r // repeat]`` (None: no prior, the row decides unpooled)."""
        kind = config.oracle.kind
        if kind == "mean":
            width, keys = config.n_arms, ("mean", "tau2", "mean_var", "sigma2", "players")
        else:
            width = RegressionOracle(config.oracle, config.arm_values).n_coef  # type: ignore[arg-type]
            keys = ("coef", "tau2", "coef_var", "sigma2", "players")
        rows: dict[str, list[Any]] = {key: [] for key in keys}
        usable: list[Any] = []
        for prior in priors:
            if prior is None:
                for key in keys:
                    scalar = kind == "regression" and key in ("sigma2", "players")
                    rows[key].append((0 if key == "players" else 0.0) if scalar else [0] * width if key == "players"
                                     else [0.0] * width)
                usable.append([False] * (width if kind == "mean" else 1))
                continue
            params = prior.params
            if params.get("oracle") != kind:
                raise ValueError(f"a prior of the {params.get('oracle')!r} oracle for a {kind!r} oracle")
            for key in keys:
                value = params[key]
                if key in ("coef", "tau2", "coef_var", "mean", "mean_var") or (key == "sigma2" and kind == "mean"):
                    if len(value) != width:
                        raise ValueError(f"prior {key!r} has {len(value)} entries, the config {width}")
                rows[key].append(value)
            usable.append(list(params["usable"]) if kind == "mean" else [bool(params["usable"])])
        arrays = {key: np.repeat(np.array(v, dtype=np.int64 if key == "players" else np.float64), repeat, axis=0)
                  for key, v in rows.items()}
        ok = np.repeat(np.array(usable, dtype=bool), repeat, axis=0)
        if kind == "regression":
            with np.errstate(divide="ignore", invalid="ignore"):
                spread = arrays["tau2"] + arrays["coef_var"]
                arrays["lam"] = np.where(ok, arrays["sigma2"][:, None] / np.where(ok, spread, 1.0), 0.0)
        return cls(kind, arrays, ok, ok.all(axis=1))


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
    m, tau2, sigma2 = a["mean"], a["tau2"], a["sigma2"]
    ok = prior.usable
    with np.errstate(divide="ignore", invalid="ignore"):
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
    use = prior.usable[:, 0] & good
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


_INT_KEYS = frozenset({"count", "rows", "filled"})


def _state_of_one(state: PlayerState) -> State:
    """One player's ``PlayerState`` as a batch ``State`` of one row (the batch layout)."""
    out: State = {}
    for key, v in state.items():
        dtype = np.int64 if key in _INT_KEYS else np.float64
        if key in RegressionOracle.BATCH_LAST:
            out[key] = np.array(v, dtype=dtype).reshape(-1, 1)
        elif key == "lag":
            out[key] = np.array(v, dtype=dtype).reshape(1, -1)
        else:
            out[key] = np.array([v], dtype=dtype)
    return out


def posterior_one(
    oracle: MeanOracle | RegressionOracle, state: PlayerState, prior: PriorBatch, with_stderr: bool
) -> PlayerEstimate:
    """``posterior`` for one player: the batch code on a batch of one (elementwise, so the bits
    of the player's row in any batch)."""
    batch = _state_of_one(state)
    est = posterior(oracle, batch, oracle.estimate(batch, with_stderr), prior, with_stderr)
    count = [int(c) for c in est.count[0].tolist()]
    value = est.value[0].tolist()
    if not with_stderr:
        return PlayerEstimate(value, None, None, count)
    assert est.stderr is not None and est.dof is not None
    stderr, dof = est.stderr[0].tolist(), [int(d) for d in est.dof[0].tolist()]
    if est.effect is None:
        return PlayerEstimate(value, stderr, dof, count)
    assert est.effect_stderr is not None and est.effect_dof is not None
    return PlayerEstimate(value, stderr, dof, count, float(est.effect[0]), float(est.effect_stderr[0]),
                          int(est.effect_dof[0]))


def forced_threshold(default: int, config: BanditConfig, prior: PriorBatch) -> Any:
    """The forced phase's pulls per arm, per row (shape (n or 1, 1)): the config's
    ``forced_pulls`` where the prior covers every arm, else ``default`` (the policy's)."""
    return np.where(prior.all_usable, config.forced_pulls, default)[:, None]
