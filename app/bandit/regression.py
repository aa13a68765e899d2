"""The paper's regression oracle (see ``app.bandit.oracles`` for the oracle protocol and
``RegressionOracleConfig`` for the open choices)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from app.bandit.config import MeanOracleConfig, RegressionOracleConfig
from app.bandit.estimates import (
    BoolArray,
    Estimate,
    FloatArray,
    IntArray,
    PlayerEstimate,
    PlayerState,
    State,
    _maximum,
)
from app.bandit.linalg import Vec, _backward, _cholesky, _dot, _float_solver, _forward
from app.bandit.mean import MeanOracle

__all__ = ["RegressionOracle"]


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
        # _gram's layout: feature f of row r at data[base[f] + step[f] * r]; f = p is y.
        m = config.lags
        self._data_start = start = 1 + 2 * m
        self._data_head = np.array([1.0] + [0.0] * (2 * m))
        base = [0] * self._icpt + [start - 2 * (1 + i) for i in range(m)] + [start + 1, start]
        step = [0] * self._icpt + [2] * (m + 1) + [2]
        pairs = [*self._tri, *((i, p) for i in range(p)), (p, p)]  # X'X packed, X'y, y'y
        self._n_pairs = len(pairs)
        self._pair_base = (np.array([base[i] for i, _ in pairs]), np.array([base[j] for _, j in pairs]))
        self._pair_step = (np.array([step[i] for i, _ in pairs]), np.array([step[j] for _, j in pairs]))
        self._pair_idx: tuple[IntArray, IntArray] = (np.zeros((0, len(pairs)), np.int64),) * 2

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

    def rows(self, state: State, idx: IntArray) -> State:
        """The state of the rows ``idx`` (a copy); the ``BATCH_LAST`` entries hold the players on their last axis."""
        return {key: v[:, idx] if key in self.BATCH_LAST else v[idx] for key, v in state.items()}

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
        n, m, n_xtx = arms.shape[0], self.config.lags, len(self._tri)
        state = self._mean.fold(arms, rewards, observed)
        fit = self.init(n)
        for b in range(n):
            idx = np.flatnonzero(observed[b])
            k = idx.shape[0]
            data = self._gram_data(rewards[b, idx], arms[b, idx])
            sums, rows = self._gram(data, k)
            fit["xtx"][:, b] = sums[:n_xtx]
            fit["xty"][:, b] = sums[n_xtx:-1]
            fit["yty"][b] = sums[-1]
            fit["rows"][b] = rows
            fit["lag"][b] = data[self._data_start + 2 * k - 2 :: -2][:m]  # the last m, newest first
            fit["filled"][b] = min(k, m)
        for key in ("xtx", "xty", "yty", "rows", "lag", "filled"):
            state[key] = fit[key]
        return state

    def _gram_data(self, rewards: FloatArray, arms: IntArray) -> FloatArray:
        """``_gram``'s ``data`` for one player's observed rewards (unscaled) and their arms."""
        start = self._data_start
        data = np.empty(start + 2 * rewards.shape[0])
        data[:start] = self._data_head
        data[start::2] = rewards / self.config.scale
        data[start + 1 :: 2] = self._values[arms]
        return data

    def _gram(self, data: FloatArray, k: int) -> tuple[FloatArray, int]:
        """One player's sums of products over their k observations, and the number of rows fitted.

        ``data`` holds the player's observations interleaved after a fixed head:
        ``data[:S] = [1, 0, ..., 0]`` (S = 1 + 2m), ``data[S + 2r] = y_r`` (the r-th observed
        reward, scaled) and ``data[S + 2r + 1] = O`` of its arm, so that every feature of row r
        (1, lag i = y_{r-1-i} or a padding 0, O, and y) sits at a fixed offset plus 2r. The
        products of every pair are taken in one gather; the result is X'X packed, then X'y, then
        y'y (zeros when no row is fitted). ``fold`` (per player) and ``fold_one`` both use it.
        """
        start = self.config.lags if self.config.padding == "skip" else 0
        if k <= start:
            return np.zeros(self._n_pairs), 0
        first, second = self._pair_index(k)
        # accumulate (= cumsum) adds row by row, the same additions update() performs.
        sums = np.add.accumulate(data.take(first[start:k]) * data.take(second[start:k]), axis=0)[-1]
        return sums, k - start

    def _pair_index(self, k: int) -> tuple[IntArray, IntArray]:
        """Indices into ``data`` of both factors of every product, for rows 0..k-1 (or more)."""
        got = self._pair_idx
        if got[0].shape[0] < k:
            rows = np.arange(max(k, 2 * got[0].shape[0], 128))[:, None]
            got = (self._pair_base[0] + self._pair_step[0] * rows, self._pair_base[1] + self._pair_step[1] * rows)
            self._pair_idx = got  # one assignment: a concurrent reader sees the old or the new pair
        return got

    def fold_one(self, arms: Sequence[int], rewards: Sequence[float], observed: Sequence[bool]) -> PlayerState:
        """``fold`` for one player's history (sequences of length T), as a ``PlayerState``.

        The fit's sums come from ``_gram``, the very numpy code ``fold`` runs per player, so
        there is nothing to mirror: a Python-float version would run (p+1)(p+2)/2 products and
        additions per observation in the interpreter, slower than ``_gram``'s few numpy calls
        from the first observations on.
        """
        state = self._mean.fold_one(arms, rewards, observed)
        scale, values, m = self.config.scale, self.arm_values, self.config.lags
        # _gram_data's array built in Python (the same r / scale and arm values): cheaper than
        # from numpy arrays at the usual history lengths.
        data = self._data_head.tolist()
        for a, r, o in zip(arms, rewards, observed, strict=True):
            if o:
                data.append(r / scale)
                data.append(values[a])
        k = (len(data) - self._data_start) // 2
        sums, rows = self._gram(np.array(data, dtype=np.float64), k)
        flat = sums.tolist()
        n_xtx = len(self._tri)
        y_last = [data[self._data_start + 2 * (k - 1 - i)] for i in range(m)]  # padding 0 below k = m
        state.update(
            xtx=flat[:n_xtx],
            xty=flat[n_xtx:-1],
            yty=flat[-1],
            rows=rows,
            lag=y_last,
            filled=min(k, m),
        )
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

    def _predict_cols(self, beta: list[Vec], lags: list[Vec]) -> list[Vec]:
        """Per-arm predictions (intercept + lag part + beta_O * O_a) * scale, one Vec per arm."""
        shared: Vec = beta[0] if self._icpt else 0.0
        for i in range(self.config.lags):
            shared = shared + beta[self._icpt + i] * lags[i]
        beta_o = beta[self.n_coef - 1]
        return [(shared + beta_o * v) * self.config.scale for v in self.arm_values]

    def _predict(self, beta: list[FloatArray], lag: FloatArray) -> FloatArray:
        """Predictions for every arm, (n, K)."""
        cols = self._predict_cols(beta, [lag[:, i] for i in range(self.config.lags)])
        return np.stack(cols, axis=1)

    def estimate(self, state: State, with_stderr: bool = False) -> Estimate:
        p = self.n_coef
        mean = self._mean.estimate(state, with_stderr)
        xty: list[FloatArray] = list(state["xty"])
        low, ok = _cholesky(self._matrix(state), self.REL_TOL)
        beta = _backward(low, _forward(low, xty))
        if self.config.ridge == 0.0:
            ok &= state["rows"] > p
        value = self._predict(beta, state["lag"])
        stderr: FloatArray | None = None
        dof: IntArray | None = None
        effect: tuple[FloatArray, FloatArray, IntArray] | tuple[None, None, None] = (None, None, None)
        if with_stderr:
            resid_dof = state["rows"] - p
            rss = state["yty"] - _dot(xty, beta)  # y'y - b'beta at the solution
            sigma2 = np.maximum(rss, 0.0) / np.where(resid_dof > 0, resid_dof, 1)
            # Each arm's z = L^-1 x differs from the others' only in its last entry (the arms'
            # feature vectors differ only in O), so the leading p - 1 entries w are solved once:
            # the operations of _forward(low, x) and _dot(z, z), in their order (as estimate_one).
            lag = state["lag"]
            feats = self._features(lag, np.zeros(lag.shape[0]))
            w = _forward(low[: p - 1], feats[: p - 1])
            ww = _dot(w, w) if w else None
            cols = []
            for v in self.arm_values:
                t = np.full(lag.shape[0], v)
                for k in range(p - 1):
                    t = t - low[p - 1][k] * w[k]
                t = t / low[p - 1][p - 1]
                cols.append(np.sqrt(sigma2 * (t * t if ww is None else ww + t * t)) * self.config.scale)
            stderr = np.where((resid_dof > 0)[:, None], np.stack(cols, axis=1), np.inf)
            dof = np.repeat(resid_dof[:, None], self.n_arms, axis=1)
            # beta_O's posterior (flat prior): t with resid_dof, scale sigma * sqrt((X'X)^-1_OO)
            # = sigma / L_pp, O being the last coefficient.
            used = ok & (resid_dof > 0)
            effect = (
                np.where(used, beta[p - 1] * self.config.scale, 0.0),
                np.where(used, np.sqrt(sigma2) / low[p - 1][p - 1] * self.config.scale, np.inf),
                np.where(used, resid_dof, 0),
            )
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
        return Estimate(value, stderr, dof, mean.count, *effect)

    def estimate_one(self, state: PlayerState, with_stderr: bool = False) -> PlayerEstimate:
        """``estimate`` for one player's ``PlayerState``: its operations, in its order, on floats.

        The minimum-norm fallback (a pseudo-inverse: no elementwise formula to mirror) runs the
        batch code on the player's arrays.
        """
        p, icpt, scale, ridge = self.n_coef, self._icpt, self.config.scale, self.config.ridge
        rows: int = state["rows"]
        lag: list[float] = state["lag"]
        xty: list[float] = state["xty"]
        # Without a penalty the fit needs more rows than coefficients whatever the factor says,
        # so then (as the batch path discards it) the factor is not computed.
        ok = ridge != 0.0 or rows > p
        if ok:
            solve = _float_solver(p, icpt, ridge != 0.0, with_stderr)
            ok, beta, w, last = solve(state["xtx"], xty, [*([1.0] * icpt), *lag], ridge, self.REL_TOL)
        if not ok:
            mean = self._mean.estimate_one(state, with_stderr)
            if self.config.underdetermined == "min_norm":
                batch = {
                    "xtx": np.array(state["xtx"], dtype=np.float64)[:, None],
                    "xty": np.array(xty, dtype=np.float64)[:, None],
                    "lag": np.array([lag], dtype=np.float64),
                }
                value = self._min_norm_value(batch, np.ones(1, dtype=bool))[0].tolist()
            else:
                value = mean.value
            if with_stderr:
                return PlayerEstimate(value, mean.stderr, mean.dof, mean.count, 0.0, math.inf, 0)
            return PlayerEstimate(value, mean.stderr, mean.dof, mean.count)
        count: list[int] = state["count"]
        value = self._predict_cols(beta, lag)
        if not with_stderr:
            return PlayerEstimate(value, None, None, count)
        resid_dof = rows - p
        stderr = [math.inf] * self.n_arms
        effect, effect_se, effect_dof = 0.0, math.inf, 0
        if resid_dof > 0:
            rss = state["yty"] - _dot(xty, beta)  # y'y - b'beta at the solution
            sigma2 = _maximum(rss, 0.0) / resid_dof
            # The arms' feature vectors differ only in the last entry (O), so the first p - 1
            # entries of z = L^-1 x (w), and the running sum of their squares in z'z, are the
            # same numbers for every arm: computed once, then each arm's last entry and square.
            ww = _dot(w, w) if w else 0.0
            d = last[p - 1]
            for arm, v in enumerate(self.arm_values):
                t = v
                for k in range(p - 1):
                    t = t - last[k] * w[k]
                t = t / d
                stderr[arm] = math.sqrt(sigma2 * (ww + t * t if w else t * t)) * scale
            effect, effect_se, effect_dof = beta[p - 1] * scale, math.sqrt(sigma2) / d * scale, resid_dof
        return PlayerEstimate(value, stderr, [resid_dof] * self.n_arms, count, effect, effect_se, effect_dof)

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
