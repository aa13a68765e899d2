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
computed alone gets exactly the numbers it gets inside a batch of a million.
"""

from __future__ import annotations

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


def _cholesky(a: FloatArray, rel_tol: float) -> tuple[list[list[FloatArray]], BoolArray]:
    """Lower Cholesky factor of a batch of SPD matrices laid out (p, p, n): L[i][j] of shape (n,).

    ``ok`` is False where a pivot falls below ``rel_tol`` times its diagonal entry (the matrix
    is singular or not positive definite); such entries are computed with a unit pivot and must
    not be used.
    """
    p = a.shape[0]
    low: list[list[FloatArray]] = [[np.zeros(0)] * p for _ in range(p)]
    ok = np.ones(a.shape[2], dtype=bool)
    for j in range(p):
        s = a[j, j]
        for k in range(j):
            s = s - low[j][k] * low[j][k]
        good = s > rel_tol * a[j, j]
        ok &= good
        d = np.sqrt(np.where(good, s, 1.0))
        low[j][j] = d
        for i in range(j + 1, p):
            s = a[i, j]
            for k in range(j):
                s = s - low[i][k] * low[j][k]
            low[i][j] = s / d
    return low, ok


def _forward(low: list[list[FloatArray]], b: list[FloatArray]) -> list[FloatArray]:
    """Solve L z = b."""
    z: list[FloatArray] = []
    for i in range(len(b)):
        s = b[i]
        for k in range(i):
            s = s - low[i][k] * z[k]
        z.append(s / low[i][i])
    return z


def _backward(low: list[list[FloatArray]], z: list[FloatArray]) -> list[FloatArray]:
    """Solve L^T x = z."""
    p = len(z)
    x: list[FloatArray] = [np.zeros(0)] * p
    for i in reversed(range(p)):
        s = z[i]
        for k in range(i + 1, p):
            s = s - low[k][i] * x[k]
        x[i] = s / low[i][i]
    return x


class RegressionOracle:
    """The paper's regression oracle; see ``RegressionOracleConfig`` for the open choices.

    Features of an observation of arm a with reward y: ``[1] + (lag_1..lag_m) + [O_a]``, lags
    being the m most recent observed rewards before it (most recent first); all rewards are
    divided by ``scale``. State: the per-arm mean statistics plus the normal equations
    ``xtx`` (n, p, p), ``xty`` (n, p), ``yty`` (n,), the number of fitted ``rows`` (n,), the lag
    buffer ``lag`` (n, m) and how many of its entries are filled, ``filled`` (n,).
    """

    REL_TOL = 1e-10

    def __init__(self, config: RegressionOracleConfig, arm_values: tuple[float, ...]) -> None:
        self.config = config
        self.arm_values = arm_values
        self._mean = MeanOracle(MeanOracleConfig(), arm_values)
        self._values = np.asarray(arm_values, dtype=np.float64)
        self._icpt = 1 if config.intercept else 0
        self.n_coef = self._icpt + config.lags + 1
        penalty = np.full(self.n_coef, config.ridge)
        penalty[: self._icpt] = 0.0
        self._penalty = penalty

    @property
    def n_arms(self) -> int:
        return len(self.arm_values)

    def init(self, n: int) -> State:
        p, m = self.n_coef, self.config.lags
        state = self._mean.init(n)
        state.update(
            xtx=np.zeros((n, p, p)),
            xty=np.zeros((n, p)),
            yty=np.zeros(n),
            rows=np.zeros(n, dtype=np.int64),
            lag=np.zeros((n, m)),
            filled=np.zeros(n, dtype=np.int64),
        )
        return state

    def _features(self, lag: FloatArray, arm_value: FloatArray) -> FloatArray:
        parts = [np.ones((lag.shape[0], self._icpt)), lag, arm_value[:, None]]
        return np.concatenate(parts, axis=1)

    def update(self, state: State, arms: IntArray, rewards: FloatArray, observed: BoolArray) -> State:
        m = self.config.lags
        new = self._mean.update(state, arms, rewards, observed)
        y = rewards / self.config.scale
        x = self._features(state["lag"], self._values[arms])
        use = observed if self.config.padding == "zero" else observed & (state["filled"] >= m)
        new["xtx"] = np.where(use[:, None, None], state["xtx"] + x[:, :, None] * x[:, None, :], state["xtx"])
        new["xty"] = np.where(use[:, None], state["xty"] + x * y[:, None], state["xty"])
        new["yty"] = np.where(use, state["yty"] + y * y, state["yty"])
        new["rows"] = state["rows"] + use
        shifted = np.concatenate([y[:, None], state["lag"][:, : m - 1]], axis=1) if m else state["lag"]
        new["lag"] = np.where(observed[:, None], shifted, state["lag"])
        new["filled"] = np.minimum(state["filled"] + observed, m)
        return new

    def fold(self, arms: IntArray, rewards: FloatArray, observed: BoolArray) -> State:
        n = arms.shape[0]
        m, p = self.config.lags, self.n_coef
        state = self._mean.fold(arms, rewards, observed)
        fit = self.init(n)
        for b in range(n):
            idx = np.flatnonzero(observed[b])
            y = rewards[b, idx] / self.config.scale
            k = y.shape[0]
            padded = np.concatenate([np.zeros(m), y])
            # lagmat[j, i] = y[j - 1 - i], zero where that index is negative.
            lagmat = np.stack([padded[m - 1 - i : m - 1 - i + k] for i in range(m)], axis=1)
            lagmat = lagmat.reshape(k, m)
            x = self._features(lagmat, self._values[arms[b, idx]])
            use = np.ones(k, bool) if self.config.padding == "zero" else np.arange(k) >= m
            xu, yu = x[use], y[use]
            if xu.shape[0]:
                fit["xtx"][b] = np.cumsum(xu[:, :, None] * xu[:, None, :], axis=0)[-1]
                fit["xty"][b] = np.cumsum(xu * yu[:, None], axis=0)[-1]
                fit["yty"][b] = np.cumsum(yu * yu)[-1]
            fit["rows"][b] = xu.shape[0]
            recent = padded[::-1][:m] if m else np.zeros(0)
            fit["lag"][b] = recent
            fit["filled"][b] = min(k, m)
        for key in ("xtx", "xty", "yty", "rows", "lag", "filled"):
            state[key] = fit[key]
        return state

    def estimate(self, state: State, with_stderr: bool = False) -> Estimate:
        p, n_arms = self.n_coef, self.n_arms
        mean = self._mean.estimate(state, with_stderr)
        a = state["xtx"] + self._penalty[:, None] * np.eye(p)
        a_t = np.ascontiguousarray(np.moveaxis(a, 0, -1))  # (p, p, n): contiguous batch vectors
        b_t = np.ascontiguousarray(state["xty"].T)
        low, ok = _cholesky(a_t, self.REL_TOL)
        beta = _backward(low, _forward(low, list(b_t)))
        if self.config.ridge == 0.0:
            ok &= state["rows"] > p
        # prediction for arm a: shared part (intercept + lags) + beta_O * O_a, times scale.
        shared = np.zeros(a_t.shape[2])
        lag = state["lag"]
        if self._icpt:
            shared = shared + beta[0]
        for i in range(self.config.lags):
            shared = shared + beta[self._icpt + i] * lag[:, i]
        beta_o = beta[p - 1]
        value = np.stack([(shared + beta_o * v) * self.config.scale for v in self.arm_values], axis=1)
        stderr = dof = None
        if with_stderr:
            rows = state["rows"]
            resid_dof = rows - p
            # RSS = y'y - 2 b'beta + beta' A beta = y'y - b'beta at the exact solution.
            rss = state["yty"]
            for i in range(p):
                rss = rss - b_t[i] * beta[i]
            sigma2 = np.maximum(rss, 0.0) / np.where(resid_dof > 0, resid_dof, 1)
            cols = []
            for v in self.arm_values:
                x = [np.ones_like(shared)] * self._icpt + [lag[:, i] for i in range(self.config.lags)]
                x.append(np.full_like(shared, v))
                z = _forward(low, x)
                q = z[0] * z[0]
                for i in range(1, p):
                    q = q + z[i] * z[i]
                cols.append(np.sqrt(sigma2 * q) * self.config.scale)
            stderr = np.where((resid_dof > 0)[:, None], np.stack(cols, axis=1), np.inf)
            dof = np.repeat(resid_dof[:, None], n_arms, axis=1)
        if not ok.all():
            bad = ~ok
            if self.config.underdetermined == "min_norm":
                value = value.copy()
                value[bad] = self._min_norm_value(state, bad)
                fallback = value
            else:
                fallback = mean.value
            value = np.where(bad[:, None], fallback, value)
            if with_stderr:
                assert mean.stderr is not None and mean.dof is not None
                assert stderr is not None and dof is not None
                stderr = np.where(bad[:, None], mean.stderr, stderr)
                dof = np.where(bad[:, None], mean.dof, dof)
        return Estimate(value, stderr, dof, mean.count)

    def _min_norm_value(self, state: State, rows: BoolArray) -> FloatArray:
        """Minimum-norm least-squares predictions for the selected players, shape (r, K)."""
        a = state["xtx"][rows] + self._penalty[:, None] * np.eye(self.n_coef)
        pinv = np.linalg.pinv(a, hermitian=True)
        b = state["xty"][rows]
        beta = [sum((pinv[:, i, j] * b[:, j] for j in range(1, self.n_coef)), pinv[:, i, 0] * b[:, 0])
                for i in range(self.n_coef)]
        lag = state["lag"][rows]
        shared = np.zeros(a.shape[0])
        if self._icpt:
            shared = shared + beta[0]
        for i in range(self.config.lags):
            shared = shared + beta[self._icpt + i] * lag[:, i]
        return np.stack([(shared + beta[-1] * v) * self.config.scale for v in self.arm_values], axis=1)


Oracle = MeanOracle | RegressionOracle
