"""Oracles: estimators of each arm's expected reward from the observed history.

An oracle is a set of pure functions over an explicit state (a dict of arrays whose leading axis
is the batch of players or runs):

- ``init(n) -> state``
- ``update(state, arms, rewards, observed) -> state``: add one day's observation per player;
  shapes (n,), (n,), (n,) bool. Players with ``observed`` False are left unchanged.
- ``fold(arms, rewards, observed) -> state``: the state after a whole history, shapes (n, T);
  bit-for-bit equal to T calls of ``update`` (the service rebuilds state from its log with it).
- ``estimate(state, with_stderr) -> Estimate``: per-arm value and its uncertainty, shape (n, K).

Arithmetic is elementwise over the batch (no BLAS, no reductions across the batch), so a player
computed alone gets exactly the numbers it gets inside a batch of a million. The regression
oracle's small linear algebra (Cholesky factor and triangular solves) runs on one player's
numbers as Python floats when the batch has one player, as the service always does: the same
code and the same IEEE-754 operations (+, -, *, / and square root are correctly rounded in both
numpy and Python), so the same bits, at a fraction of the cost of size-1 numpy calls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from app.bandit.config import MeanOracleConfig, RegressionOracleConfig

__all__ = ["Estimate", "MeanOracle", "Oracle", "RegressionOracle", "State"]

State = dict[str, npt.NDArray[Any]]
FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class Estimate:
    """Per-arm estimates, each of shape (n, K).

    ``value``: expected reward (+inf for an arm with no usable observation, so that any
    strategy tries it first). ``stderr``: standard error of ``value`` (+inf where undefined),
    or None when not asked for. ``dof``: degrees of freedom behind ``stderr``.
    ``count``: observed pulls per arm.
    """

    value: FloatArray
    stderr: FloatArray | None
    dof: IntArray | None
    count: IntArray


def _onehot(arms: IntArray, n_arms: int, observed: BoolArray) -> BoolArray:
    return (arms[..., None] == np.arange(n_arms)) & observed[..., None]


class MeanOracle:
    """Per-arm sample mean; stderr = s_a / sqrt(n_a) with the sample standard deviation s_a."""

    def __init__(self, config: MeanOracleConfig, arm_values: tuple[float, ...]) -> None:
        self.config = config
        self.arm_values = arm_values

    @property
    def n_arms(self) -> int:
        return len(self.arm_values)

    def init(self, n: int) -> State:
        k = self.n_arms
        return {
            "count": np.zeros((n, k), dtype=np.int64),
            "sum": np.zeros((n, k)),
            "sumsq": np.zeros((n, k)),
        }

    def update(self, state: State, arms: IntArray, rewards: FloatArray, observed: BoolArray) -> State:
        hit = _onehot(arms, self.n_arms, observed)
        r = rewards[:, None]
        return {
            "count": state["count"] + hit,
            "sum": np.where(hit, state["sum"] + r, state["sum"]),
            "sumsq": np.where(hit, state["sumsq"] + r * r, state["sumsq"]),
        }

    def fold(self, arms: IntArray, rewards: FloatArray, observed: BoolArray) -> State:
        n, t = arms.shape
        if t == 0:
            return self.init(n)
        hit = _onehot(arms, self.n_arms, observed)
        r = np.where(hit, rewards[:, :, None], 0.0)
        # cumsum is a sequential left-to-right sum, the same additions update() performs.
        return {
            "count": hit.sum(axis=1, dtype=np.int64),
            "sum": np.cumsum(r, axis=1)[:, -1],
            "sumsq": np.cumsum(r * r, axis=1)[:, -1],
        }

    def estimate(self, state: State, with_stderr: bool = False) -> Estimate:
        count = state["count"]
        seen = count > 0
        safe_n = np.where(seen, count, 1)
        mean = state["sum"] / safe_n
        value = np.where(seen, mean, np.inf)
        if not with_stderr:
            return Estimate(value, None, None, count)
        two = count > 1
        var = np.maximum(state["sumsq"] - state["sum"] * mean, 0.0) / np.where(two, count - 1, 1)
        stderr = np.where(two, np.sqrt(var / safe_n), np.inf)
        return Estimate(value, stderr, count - 1, count)


# The helpers below take either (n,) arrays or, for a batch of one, Python floats (see the module
# docstring); ``Vec`` is either.
Vec = Any


def _pivot(good: Vec, s: Vec) -> Vec:
    """sqrt(s) where ``good``, else 1."""
    if isinstance(s, float):
        return math.sqrt(s) if good else 1.0
    return np.sqrt(np.where(good, s, 1.0))


def _cholesky(a: list[list[Vec]], rel_tol: float) -> tuple[list[list[Vec]], Vec]:
    """Lower Cholesky factor of a batch of SPD matrices given as a[i][j] (i >= j), each (n,).

    ``ok`` is False where a pivot falls below ``rel_tol`` times its diagonal entry (the matrix
    is singular or not positive definite); such entries are computed with a unit pivot and must
    not be used.
    """
    p = len(a)
    low: list[list[Vec]] = [[0.0] * p for _ in range(p)]
    ok: Vec = True if isinstance(a[0][0], float) else np.ones(a[0][0].shape[0], dtype=bool)
    for j in range(p):
        s = a[j][j]
        for k in range(j):
            s = s - low[j][k] * low[j][k]
        good = s > rel_tol * a[j][j]
        ok = ok & good
        d = _pivot(good, s)
        low[j][j] = d
        for i in range(j + 1, p):
            s = a[i][j]
            for k in range(j):
                s = s - low[i][k] * low[j][k]
            low[i][j] = s / d
    return low, ok


def _forward(low: list[list[Vec]], b: list[Vec]) -> list[Vec]:
    """Solve L z = b."""
    z: list[Vec] = []
    for i in range(len(b)):
        s = b[i]
        for k in range(i):
            s = s - low[i][k] * z[k]
        z.append(s / low[i][i])
    return z


def _backward(low: list[list[Vec]], z: list[Vec]) -> list[Vec]:
    """Solve L^T x = z."""
    p = len(z)
    x: list[Vec] = [0.0] * p
    for i in reversed(range(p)):
        s = z[i]
        for k in range(i + 1, p):
            s = s - low[k][i] * x[k]
        x[i] = s / low[i][i]
    return x


def _dot(a: list[Vec], b: list[Vec]) -> Vec:
    total = a[0] * b[0]
    for i in range(1, len(a)):
        total = total + a[i] * b[i]
    return total


class RegressionOracle:
    """The paper's regression oracle; see ``RegressionOracleConfig`` for the open choices.

    Features of an observation of arm a with reward y: ``[1] + (lag_1..lag_m) + [O_a]``, lags
    being the m most recent observed rewards before it (most recent first); all rewards are
    divided by ``scale``. State: the per-arm mean statistics plus

    - ``xtx`` (p(p+1)/2, n): the lower triangle of X'X, packed row by row (entry (i, j), i >= j,
      at i(i+1)/2 + j), and ``xty`` (p, n): X'y. These two are stored feature-major (batch axis
      last), the one exception to the batch-first layout: every operation on them is
      elementwise over the batch, and contiguous batch vectors make that several times faster;
    - ``yty`` (n,), the number of fitted ``rows`` (n,), the lag buffer ``lag`` (n, m) and the
      number of its entries filled so far, ``filled`` (n,).
    """

    REL_TOL = 1e-10
    BATCH_LAST = frozenset({"xtx", "xty"})

    def __init__(self, config: RegressionOracleConfig, arm_values: tuple[float, ...]) -> None:
        self.config = config
        self.arm_values = arm_values
        self._mean = MeanOracle(MeanOracleConfig(), arm_values)
        self._values = np.asarray(arm_values, dtype=np.float64)
        self._icpt = 1 if config.intercept else 0
        p = self.n_coef = self._icpt + config.lags + 1
        self._tri = [(i, j) for i in range(p) for j in range(i + 1)]
        self._tri_i = np.array([i for i, _ in self._tri])
        self._tri_j = np.array([j for _, j in self._tri])

    @property
    def n_arms(self) -> int:
        return len(self.arm_values)

    def init(self, n: int) -> State:
        p, m = self.n_coef, self.config.lags
        state = self._mean.init(n)
        state.update(
            xtx=np.zeros((len(self._tri), n)),
            xty=np.zeros((p, n)),
            yty=np.zeros(n),
            rows=np.zeros(n, dtype=np.int64),
            lag=np.zeros((n, m)),
            filled=np.zeros(n, dtype=np.int64),
        )
        return state

    def _features(self, lag: FloatArray, arm_value: FloatArray) -> list[FloatArray]:
        """The p feature vectors, each of shape (n,), for lags (n, m) and arm values (n,)."""
        ones = [np.ones(lag.shape[0])] if self._icpt else []
        return [*ones, *(lag[:, i] for i in range(self.config.lags)), arm_value]

    def update(self, state: State, arms: IntArray, rewards: FloatArray, observed: BoolArray) -> State:
        m = self.config.lags
        new = self._mean.update(state, arms, rewards, observed)
        y = rewards / self.config.scale
        x = self._features(state["lag"], self._values[arms])
        use = observed if self.config.padding == "zero" else observed & (state["filled"] >= m)
        everyone = bool(use.all())
        xtx, xty = np.empty_like(state["xtx"]), np.empty_like(state["xty"])
        for k, (i, j) in enumerate(self._tri):
            xtx[k] = state["xtx"][k] + x[i] * x[j]
        for i in range(self.n_coef):
            xty[i] = state["xty"][i] + x[i] * y
        yty = state["yty"] + y * y
        if not everyone:
            xtx = np.where(use, xtx, state["xtx"])
            xty = np.where(use, xty, state["xty"])
            yty = np.where(use, yty, state["yty"])
        new.update(xtx=xtx, xty=xty, yty=yty, rows=state["rows"] + use)
        if m:
            shifted = np.concatenate([y[:, None], state["lag"][:, : m - 1]], axis=1)
            new["lag"] = shifted if bool(observed.all()) else np.where(observed[:, None], shifted, state["lag"])
        else:
            new["lag"] = state["lag"]
        new["filled"] = np.minimum(state["filled"] + observed, m)
        return new

    def fold(self, arms: IntArray, rewards: FloatArray, observed: BoolArray) -> State:
        n = arms.shape[0]
        m = self.config.lags
        state = self._mean.fold(arms, rewards, observed)
        fit = self.init(n)
        for b in range(n):
            idx = np.flatnonzero(observed[b])
            y = rewards[b, idx] / self.config.scale
            k = y.shape[0]
            padded = np.concatenate([np.zeros(m), y])
            # lagmat[r, i] = y[r - 1 - i], zero where that index is negative.
            lagmat = np.stack([padded[m - 1 - i : m - 1 - i + k] for i in range(m)], axis=1).reshape(k, m)
            x = np.stack(self._features(lagmat, self._values[arms[b, idx]]), axis=1)
            use = np.ones(k, bool) if self.config.padding == "zero" else np.arange(k) >= m
            xu, yu = x[use], y[use]
            if xu.shape[0]:
                # cumsum adds row by row, the same additions update() performs.
                fit["xtx"][:, b] = np.cumsum(xu[:, self._tri_i] * xu[:, self._tri_j], axis=0)[-1]
                fit["xty"][:, b] = np.cumsum(xu * yu[:, None], axis=0)[-1]
                fit["yty"][b] = np.cumsum(yu * yu)[-1]
            fit["rows"][b] = xu.shape[0]
            fit["lag"][b] = padded[::-1][:m]
            fit["filled"][b] = min(k, m)
        for key in ("xtx", "xty", "yty", "rows", "lag", "filled"):
            state[key] = fit[key]
        return state

    def _matrix(self, state: State) -> list[list[FloatArray]]:
        """X'X (+ the ridge penalty off the intercept) as a[i][j], i >= j."""
        p = self.n_coef
        a: list[list[FloatArray]] = [[np.zeros(0)] * p for _ in range(p)]
        for k, (i, j) in enumerate(self._tri):
            a[i][j] = state["xtx"][k]
        if self.config.ridge:
            for i in range(self._icpt, p):
                a[i][i] = a[i][i] + self.config.ridge
        return a

    def _predict(self, beta: list[FloatArray], lag: FloatArray) -> FloatArray:
        """Predictions for every arm, (n, K): (intercept + lag part + beta_O * O_a) * scale."""
        shared = beta[0] if self._icpt else np.zeros(lag.shape[0])
        for i in range(self.config.lags):
            shared = shared + beta[self._icpt + i] * lag[:, i]
        beta_o = beta[self.n_coef - 1]
        return np.stack([(shared + beta_o * v) * self.config.scale for v in self.arm_values], axis=1)

    def estimate(self, state: State, with_stderr: bool = False) -> Estimate:
        p = self.n_coef
        mean = self._mean.estimate(state, with_stderr)
        # One player (the service): the same arithmetic on Python floats, see the module docstring.
        one = state["yty"].shape[0] == 1
        a: list[list[Vec]] = self._matrix(state)
        xty: list[Vec] = list(state["xty"])
        if one:
            a = [[float(v[0]) if j <= i else 0.0 for j, v in enumerate(row)] for i, row in enumerate(a)]
            xty = [float(v[0]) for v in xty]
        low, ok = _cholesky(a, self.REL_TOL)
        beta = _backward(low, _forward(low, xty))
        if one:
            ok = np.array([ok])
            beta_arrays = [np.array([b]) for b in beta]
        else:
            beta_arrays = beta
        if self.config.ridge == 0.0:
            ok &= state["rows"] > p
        value = self._predict(beta_arrays, state["lag"])
        stderr: FloatArray | None = None
        dof: IntArray | None = None
        if with_stderr:
            resid_dof = state["rows"] - p
            rss = state["yty"] - _dot(xty, beta)  # y'y - b'beta at the solution
            sigma2 = np.maximum(rss, 0.0) / np.where(resid_dof > 0, resid_dof, 1)
            lag = state["lag"]
            cols = []
            for v in self.arm_values:
                features: list[Vec] = self._features(lag, np.full(lag.shape[0], v))
                if one:
                    features = [float(f[0]) for f in features]
                z = _forward(low, features)
                cols.append(np.sqrt(sigma2 * _dot(z, z)) * self.config.scale)
            stderr = np.where((resid_dof > 0)[:, None], np.stack(cols, axis=1), np.inf)
            dof = np.repeat(resid_dof[:, None], self.n_arms, axis=1)
        bad = ~ok
        if bad.any():
            if self.config.underdetermined == "min_norm":
                value = value.copy()
                value[bad] = self._min_norm_value(state, bad)
            else:
                value = np.where(bad[:, None], mean.value, value)
            if stderr is not None and dof is not None:
                assert mean.stderr is not None and mean.dof is not None
                stderr = np.where(bad[:, None], mean.stderr, stderr)
                dof = np.where(bad[:, None], mean.dof, dof)
        return Estimate(value, stderr, dof, mean.count)

    def _min_norm_value(self, state: State, rows: BoolArray) -> FloatArray:
        """Minimum-norm least-squares predictions for the selected players, shape (r, K)."""
        p = self.n_coef
        a = np.zeros((int(rows.sum()), p, p))
        for k, (i, j) in enumerate(self._tri):
            a[:, i, j] = a[:, j, i] = state["xtx"][k][rows]
        a += np.diag([0.0] * self._icpt + [self.config.ridge] * (p - self._icpt))
        pinv = np.asarray(np.linalg.pinv(a, hermitian=True), dtype=np.float64)
        b = [state["xty"][i][rows] for i in range(p)]
        beta = [_dot([pinv[:, i, j] for j in range(p)], b) for i in range(p)]
        return self._predict(beta, state["lag"][rows])


Oracle = MeanOracle | RegressionOracle
