"""The regression oracle with the day's context (``RegressionOracleConfig.contextual``).

Features of an observation of arm a in context c (the encoded columns of ``app.bandit.context``):

    [1] + (lag_1..lag_m) + c + arm(a) + [c_j * arm(a)_k for j in the interactions' columns, k]

``arm(a)`` is ``[O_a]`` (``arm_effects="value"``) or the 0/1 indicators of the arms but
``reference_arm`` (``"indicator"``; by default arms 2..K). The fit is least squares (plus
``ridge`` off the intercept) over every past observation, each with the context of its own decision; the estimate of arm a is the fit at
today's lags and today's context. The state is the paper oracle's with p grown to the number of
features, plus the running factor of the normal matrix (the class docstring); ``update`` and ``fold`` take the observations' contexts, ``estimate`` today's.

A config with no context, value arm effects and no interactions never reaches this class: the
policy uses ``RegressionOracle`` itself, so those decisions are the paper oracle's bit for bit.

``fold`` is ``update`` day by day, ``fold_one`` and ``estimate_one`` the same operations in the
same order on Python floats (so a player's row of the batch, bit for bit).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from app.bandit.config import RegressionOracleConfig
from app.bandit.context import column_names, value_columns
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
from app.bandit.linalg import (
    _backward,
    _dot,
    _dots_shared,
    _forward,
    _quads_shared,
    _refactor,
    _refactor_floats,
    _rotate,
    _rotate_floats,
    _usable,
)
from app.bandit.regression import RegressionOracle

__all__ = ["ContextualRegressionOracle", "regression_oracle", "stack_cov"]


def _stack_cov(cov: list[list[Any]], used: BoolArray) -> FloatArray:
    """``arm_cov``'s entries (each (n,) or a float 0) as (n, K, K), zero where not ``used``."""
    k = len(cov)
    out = np.zeros((used.shape[0], k, k))
    for a in range(1, k):
        for b in range(1, k):
            out[:, a, b] = np.where(used, cov[a][b], 0.0)
    return out


stack_cov = _stack_cov


def regression_oracle(config: RegressionOracleConfig, arm_values: tuple[float, ...]) -> RegressionOracle:
    """The oracle of a regression config: the contextual one where ``config.contextual``, else the paper's."""
    return ContextualRegressionOracle(config, arm_values) if config.contextual else RegressionOracle(config, arm_values)


class ContextualRegressionOracle(RegressionOracle):
    """The regression oracle over lags, context and the arm (the module docstring). Its state also
    holds ``factor`` (batch axis last): the lower Cholesky factor of [[X'X + ridge, X'y], [y'X, .]],
    rows 0..p x columns 0..p-1 packed by rows (row p: z = L^-1 X'y, so beta = L'^-1 z). Each fitted
    row is rotated in (``linalg._rotate``, O(p^2)); at every ``REFACTOR_ROWS``-th fitted row it is
    computed afresh (``linalg._refactor``), so the single-player fold rotates at most 7 rows."""

    BATCH_LAST = frozenset({"xtx", "xty", "factor"})
    REFACTOR_ROWS = 8

    def __init__(self, config: RegressionOracleConfig, arm_values: tuple[float, ...]) -> None:
        super().__init__(config, arm_values)
        k = len(arm_values)
        self.n_context = len(column_names(config.context))
        self._inter = [j for name in config.interactions for j in value_columns(config.context, name)]
        arm_cols: list[list[float]] = (
            [[float(v)] for v in arm_values] if config.arm_effects == "value"
            else [[1.0 if a == b else 0.0 for b in range(k) if b != config.reference_arm] for a in range(k)]
        )
        self._arm_cols = arm_cols
        self._n_arm = len(arm_cols[0])
        p = self.n_coef = self._icpt + config.lags + self.n_context + self._n_arm * (1 + len(self._inter))
        self._tri = [(i, j) for i in range(p) for j in range(i + 1)]
        self._ftri = [(i, j) for i in range(p + 1) for j in range(min(i, p - 1) + 1)]  # the factor's packing
        # the factor's products: X'X packed, X'y, y'y (column p is y)
        pairs = [*self._tri, *((i, p) for i in range(p)), (p, p)]
        self._prod = (np.array([i for i, _ in pairs]), np.array([j for _, j in pairs]))
        # The effect fields (Thompson's sign rule) exist with value arm effects: arm a's features
        # differ from the others' only in O_a and c_j O_a, so its prediction is shared + gamma O_a with
        # gamma = beta_O + sum_j c_j beta_Oj, one linear combination w'beta of the coefficients.
        self._effect = config.arm_effects == "value"
        self._o = p - 1 - len(self._inter)  # beta_O's index (value arm effects)
        self._shared = p - self._n_arm * (1 + len(self._inter))  # the features every arm shares
        # refactored at every row without features (then the paper oracle's numbers bit for bit)
        self._every = self.REFACTOR_ROWS if config.contextual else 1
        self._arm_zero = [[v == 0.0 for v in cols] * (1 + len(self._inter)) for cols in arm_cols]

    # --- features -------------------------------------------------------------------------------

    def _check(self, context: Any, n: int) -> FloatArray:
        if context is None:
            if self.n_context:
                raise ValueError("this oracle has context features: pass each decision's context")
            return np.zeros((n, 0))
        ctx = np.asarray(context, dtype=np.float64)
        if ctx.shape[-1] != self.n_context:
            raise ValueError(f"context has {ctx.shape[-1]} columns, the oracle {self.n_context}")
        return ctx

    def _x(self, lag: FloatArray, ctx: FloatArray, arm: list[FloatArray]) -> list[FloatArray]:
        """The p feature vectors for lags (n, m), context (n, c) and the arm columns (each (n,))."""
        ones = [np.ones(lag.shape[0])] if self._icpt else []
        c = [ctx[:, j] for j in range(self.n_context)]
        inter = [c[j] * col for j in self._inter for col in arm]
        return [*ones, *(lag[:, i] for i in range(self.config.lags)), *c, *arm, *inter]

    def _x_one(self, lag: list[float], ctx: Sequence[float], arm: list[float]) -> list[float]:
        """``_x`` for one player on floats."""
        c = [float(v) for v in ctx]
        inter = [c[j] * col for j in self._inter for col in arm]
        return [*([1.0] * self._icpt), *lag, *c, *arm, *inter]

    def arm_x(self, lag: FloatArray, ctx: FloatArray) -> list[list[FloatArray]]:
        """Every arm's feature vectors at today's lags and context, [arm][feature] of (n,)."""
        n = lag.shape[0]
        return [self._x(lag, ctx, [np.full(n, v) for v in cols]) for cols in self._arm_cols]

    def arm_x_one(self, lag: list[float], ctx: Sequence[float]) -> list[list[float]]:
        """``arm_x`` for one player on floats."""
        return [self._x_one(lag, ctx, cols) for cols in self._arm_cols]

    @property
    def has_effect(self) -> bool:
        """Whether the estimates carry the effect fields (value arm effects)."""
        return self._effect

    @property
    def has_arm_cov(self) -> bool:
        """Whether the estimates carry ``arm_cov`` (indicator arm effects)."""
        return not self._effect

    def arm_cov(self, low: list[list[Any]], sigma2: Any, c: list[Any], zero: Any) -> list[list[Any]]:
        """With indicator arm effects: the arms' contrast scale matrix C_ab = sigma2 d_a' A^-1 d_b
        scale^2 (``app.bandit.cubature``; A = L L'), d_a arm a's columns in today's context
        columns ``c`` (arm 1's zero; the shared columns are zero in every d_a, so the solve runs on
        L's trailing block, the same numbers); batch (``zero``: an (n,) array) or one player (floats)."""
        start = self.n_coef - self._n_arm * (1 + len(self._inter))
        block = [row[start:] for row in low[start:]]
        zs = []
        for cols in self._arm_cols[1:]:
            zs.append(_forward(block, [*cols, *(c[j] * col for j in self._inter for col in cols)]))
        scale2 = self.config.scale * self.config.scale
        k = self.n_arms
        out: list[list[Any]] = [[zero] * k for _ in range(k)]
        for a in range(1, k):
            for b in range(1, a + 1):
                out[a][b] = out[b][a] = sigma2 * _dot(zs[a - 1], zs[b - 1]) * scale2
        return out

    def slope(self, beta: list[Any], low: list[list[Any]], c: list[Any], zero: Any, one: Any) -> tuple[Any, Any]:
        """With interactions: today's gamma = w'beta (w = e_O + sum_j c_j e_Oj, ``c`` today's context
        columns) and |L^-1 w|^2, the (X'X)^-1 quadratic form of w; batch (``zero``, ``one``: (n,)
        arrays) or one player (floats), the same operations."""
        o = self._o
        gamma = beta[o]
        w = [zero] * self.n_coef
        w[o] = one
        for k, j in enumerate(self._inter):
            gamma = gamma + c[j] * beta[o + 1 + k]
            w[o + 1 + k] = c[j]
        z = _forward(low, w)
        return gamma, _dot(z, z)

    def context_of(self, context: Any, n: int) -> FloatArray:
        """``context`` checked against the oracle's columns, (n, c) (None: only without features)."""
        return self._check(context, n)

    def context_one(self, context: Sequence[float] | None) -> list[float]:
        """One decision's context checked (None: only without features), as floats."""
        if context is None:
            if self.n_context:
                raise ValueError("this oracle has context features: pass the decision's context")
            return []
        if len(context) != self.n_context:
            raise ValueError(f"context has {len(context)} columns, the oracle {self.n_context}")
        return [float(v) for v in context]

    def _arm_batch(self, arms: IntArray) -> list[FloatArray]:
        table = np.asarray(self._arm_cols, dtype=np.float64)  # (K, n_arm)
        return [table[arms, k] for k in range(self._n_arm)]

    # --- state ----------------------------------------------------------------------------------

    def init(self, n: int) -> State:
        state = super().init(n)
        state["factor"] = np.zeros((len(self._ftri), n))  # the ridge's factor: sqrt(ridge) off the intercept
        state["factor"][[j * (j + 1) // 2 + j for j in range(self._icpt, self.n_coef)]] = math.sqrt(self.config.ridge)
        return state

    def _unpack(self, packed: Any) -> list[list[Any]]:
        """The factor's packed entries (arrays or floats) as rows 0..p of lists."""
        low: list[list[Any]] = [[0.0] * self.n_coef for _ in range(self.n_coef + 1)]
        for k, (i, j) in enumerate(self._ftri):
            low[i][j] = packed[k]
        return low

    def _augmented(self, xtx: Any, xty: Any) -> list[list[Any]]:
        """[[X'X + ridge, X'y]] as rows 0..p (a[i][j], j <= min(i, p - 1)), arrays or floats."""
        p, ridge = self.n_coef, self.config.ridge
        a: list[list[Any]] = [[0.0] * p for _ in range(p + 1)]
        for k, (i, j) in enumerate(self._tri):
            a[i][j] = xtx[k] + ridge if ridge and i == j and i >= self._icpt else xtx[k]
        a[p] = [xty[j] for j in range(p)]
        return a

    def update(self, state: State, arms: IntArray, rewards: FloatArray, observed: BoolArray,  # type: ignore[override]
               context: Any = None) -> State:
        m = self.config.lags
        ctx = self._check(context, arms.shape[0])
        new = self._mean.update(state, arms, rewards, observed)
        y = rewards / self.config.scale
        # column-major copies: contiguous feature columns make the products below faster
        x = self._x(np.asfortranarray(state["lag"]), np.asfortranarray(ctx), self._arm_batch(arms))
        use = observed if self.config.padding == "zero" else observed & (state["filled"] >= m)
        everyone = bool(use.all())
        fit_y = y
        if not everyone:  # rows not fitted add zeros: X'X, X'y and y'y keep their bits
            x = [np.where(use, v, 0.0) for v in x]
            fit_y = np.where(use, y, 0.0)
        xtx, xty = np.empty_like(state["xtx"]), np.empty_like(state["xty"])
        tmp = np.empty_like(y)
        for k, (i, j) in enumerate(self._tri):  # in place: old + x_i x_j
            np.add(state["xtx"][k], np.multiply(x[i], x[j], out=tmp), out=xtx[k])
        for i in range(self.n_coef):
            np.add(state["xty"][i], np.multiply(x[i], fit_y, out=tmp), out=xty[i])
        rows = state["rows"] + use
        factor = np.empty_like(state["factor"]) if self._every > 1 else state["factor"].copy()
        if self._every > 1:
            _rotate(self._unpack(state["factor"]), [*x, fit_y], None if everyone else use, self._unpack(factor))
        due = use & (rows % self._every == 0)
        if due.any():  # afresh from X'X and X'y where this is a REFACTOR_ROWS-th fitted row
            idx = slice(None) if due.all() else np.flatnonzero(due)
            fresh = _refactor(self._augmented(xtx[:, idx], xty[:, idx]), self.REL_TOL)
            for k, (i, j) in enumerate(self._ftri):
                factor[k, idx] = fresh[i][j]
        new.update(xtx=xtx, xty=xty, yty=state["yty"] + fit_y * fit_y, rows=rows, factor=factor)
        if m:
            shifted = np.concatenate([y[:, None], state["lag"][:, : m - 1]], axis=1)
            new["lag"] = np.where(observed[:, None], shifted, state["lag"])
        else:
            new["lag"] = state["lag"]
        new["filled"] = np.minimum(state["filled"] + observed, m)
        return new

    def fold(self, arms: IntArray, rewards: FloatArray, observed: BoolArray,  # type: ignore[override]
             context: Any = None) -> State:
        """``update`` day by day; ``context`` (n, T, c)."""
        n, t = arms.shape
        ctx = self._check(context, n) if context is not None or self.n_context else np.zeros((n, t, 0))
        state = self.init(n)
        for d in range(t):
            state = self.update(state, arms[:, d], rewards[:, d], observed[:, d], ctx[:, d])
        state.update(self._mean.fold(arms, rewards, observed))  # the mean statistics as fold_one's
        return state

    def fold_one(self, arms: Sequence[int], rewards: Sequence[float], observed: Sequence[bool],  # type: ignore[override]
                 context: Sequence[Sequence[float]] | None = None) -> PlayerState:
        """``fold`` for one player (``context``: T rows of c floats): the batch row's bits. The sums
        are one numpy accumulation over the fitted rows (the same additions in the same order);
        the factor is ``_refactor`` at the last multiple of ``REFACTOR_ROWS`` fitted rows, then the
        rows after it rotated in, on Python floats."""
        if context is None:
            if self.n_context:
                raise ValueError("this oracle has context features: pass each decision's context")
            context = [[] for _ in arms]
        state = self._mean.fold_one(arms, rewards, observed)
        m, scale, p = self.config.lags, self.config.scale, self.n_coef
        fitted: list[list[float]] = []  # [x, y] of every fitted row
        filled = 0
        lag = [0.0] * m
        for a, r, o, c in zip(arms, rewards, observed, context, strict=True):
            if len(c) != self.n_context:
                raise ValueError(f"context has {len(c)} columns, the oracle {self.n_context}")
            if not o:
                continue
            y = r / scale
            if self.config.padding == "zero" or filled >= m:
                fitted.append([*self._x_one(lag, c, self._arm_cols[a]), y])
            if m:
                lag = [y, *lag[: m - 1]]
            filled = min(filled + 1, m)
        k = len(fitted)
        rows = np.zeros((k + 1, p + 1))
        if k:
            rows[1:] = fitted
        # sums[r]: the sums over the first r fitted rows (row 0 zeros: 0 + the first product, as update)
        sums = np.add.accumulate(rows[:, self._prod[0]] * rows[:, self._prod[1]], axis=0)
        last, n_tri = k - k % self._every, len(self._tri)
        if last:
            at = sums[last].tolist()
            low = _refactor_floats(self._augmented(at[:n_tri], at[n_tri:-1]), self.REL_TOL)
        else:
            low = self._unpack(self.init(1)["factor"][:, 0].tolist())
        for v in fitted[last:]:
            _rotate_floats(low, v)
        flat = sums[k].tolist()
        state.update(xtx=flat[:n_tri], xty=flat[n_tri:-1], yty=flat[-1], rows=k, lag=lag, filled=filled,
                     factor=[low[i][j] for i, j in self._ftri])
        return state

    # --- estimates ------------------------------------------------------------------------------

    def estimate(self, state: State, with_stderr: bool = False, context: Any = None) -> Estimate:  # type: ignore[override]
        p, scale = self.n_coef, self.config.scale
        n = state["rows"].shape[0]
        ctx = self._check(context, n)
        mean = self._mean.estimate(state, with_stderr)
        xty: list[FloatArray] = list(state["xty"])
        low, ok = self._factor(state["factor"], state["xtx"], np.ones(n, dtype=bool))
        beta = _backward(low, low[p])
        if self.config.ridge == 0.0:
            ok &= state["rows"] > p
        xs = self.arm_x(state["lag"], ctx)
        value = np.stack([v * scale for v in _dots_shared(xs, beta, self._shared)], axis=1)
        stderr: FloatArray | None = None
        dof: IntArray | None = None
        effect: tuple[Any, Any, Any] = (None, None, None)
        arm_cov: FloatArray | None = None
        if with_stderr:
            resid_dof = state["rows"] - p
            rss = state["yty"] - _dot(xty, beta)
            sigma2 = np.maximum(rss, 0.0) / np.where(resid_dof > 0, resid_dof, 1)
            cols = [np.sqrt(sigma2 * q) * scale for q in _quads_shared(low, xs, self._shared, self._arm_zero)]
            stderr = np.where((resid_dof > 0)[:, None], np.stack(cols, axis=1), np.inf)
            dof = np.repeat(resid_dof[:, None], self.n_arms, axis=1)
            if self._effect:
                used = ok & (resid_dof > 0)
                if self._inter:
                    cols_c = [ctx[:, j] for j in range(self.n_context)]
                    gamma, q = self.slope(beta, low, cols_c, np.zeros(n), np.ones(n))
                    g, g_se = gamma * scale, np.sqrt(sigma2 * q) * scale
                else:  # O_a is the last feature: as the paper oracle's effect fields
                    g, g_se = beta[p - 1] * scale, np.sqrt(sigma2) / low[p - 1][p - 1] * scale
                effect = (np.where(used, g, 0.0), np.where(used, g_se, np.inf), np.where(used, resid_dof, 0))
            else:
                used = ok & (resid_dof > 0)
                cols_c = [ctx[:, j] for j in range(self.n_context)]
                arm_cov = _stack_cov(self.arm_cov(low, sigma2, cols_c, np.zeros(n)), used)
                effect = (None, None, np.where(used, resid_dof, 0))
        bad = ~ok
        if bad.any():
            if self.config.underdetermined == "min_norm":
                value = value.copy()
                value[bad] = self._min_norm(state, bad, ctx)
            else:
                value = np.where(bad[:, None], mean.value, value)
            if stderr is not None and dof is not None:
                assert mean.stderr is not None and mean.dof is not None
                stderr = np.where(bad[:, None], mean.stderr, stderr)
                dof = np.where(bad[:, None], mean.dof, dof)
        return Estimate(value, stderr, dof, mean.count, *effect, arm_cov=arm_cov)

    def estimate_one(self, state: PlayerState, with_stderr: bool = False,  # type: ignore[override]
                     context: Sequence[float] | None = None) -> PlayerEstimate:
        """``estimate`` for one player: its operations in its order on floats (min-norm: the
        batch code on the player's arrays)."""
        p, scale, ridge = self.n_coef, self.config.scale, self.config.ridge
        context = self.context_one(context)
        rows: int = state["rows"]
        xty: list[float] = state["xty"]
        low, ok = self._factor(state["factor"], state["xtx"], True)
        ok = ok and (ridge != 0.0 or rows > p)
        if not ok:
            mean = self._mean.estimate_one(state, with_stderr)
            value = mean.value
            if self.config.underdetermined == "min_norm":
                batch = {key: np.array(v, dtype=np.float64)[:, None] if key in self.BATCH_LAST else np.array([v])
                         for key, v in state.items()}
                ctx = np.array([list(context)], dtype=np.float64).reshape(1, self.n_context)
                value = self._min_norm(batch, np.ones(1, dtype=bool), ctx)[0].tolist()
            if not with_stderr:
                return PlayerEstimate(value, None, None, mean.count)
            if self._effect:
                return PlayerEstimate(value, mean.stderr, mean.dof, mean.count, 0.0, math.inf, 0)
            return PlayerEstimate(value, mean.stderr, mean.dof, mean.count, None, None, 0, arm_cov=self.zero_cov())
        beta = _backward(low, low[p])
        xs = self.arm_x_one(state["lag"], context)
        value = [v * scale for v in _dots_shared(xs, beta, self._shared)]
        count: list[int] = state["count"]
        if not with_stderr:
            return PlayerEstimate(value, None, None, count)
        resid_dof = rows - p
        rss = state["yty"] - _dot(xty, beta)
        sigma2 = _maximum(rss, 0.0) / (resid_dof if resid_dof > 0 else 1)
        quads = _quads_shared(low, xs, self._shared, self._arm_zero)
        stderr = [math.sqrt(sigma2 * q) * scale if resid_dof > 0 else math.inf for q in quads]
        if not self._effect:  # indicator arm effects: the arms' contrast scale matrix
            cov = self.arm_cov(low, sigma2, list(context), 0.0) if resid_dof > 0 else self.zero_cov()
            return PlayerEstimate(value, stderr, [resid_dof] * self.n_arms, count, None, None,
                                  resid_dof if resid_dof > 0 else 0, arm_cov=cov)
        effect: tuple[Any, Any, Any]
        if resid_dof <= 0:
            effect = (0.0, math.inf, 0)
        elif self._inter:
            gamma, q = self.slope(beta, low, list(context), 0.0, 1.0)
            effect = (gamma * scale, math.sqrt(sigma2 * q) * scale, resid_dof)
        else:
            effect = (beta[p - 1] * scale, math.sqrt(sigma2) / low[p - 1][p - 1] * scale, resid_dof)
        return PlayerEstimate(value, stderr, [resid_dof] * self.n_arms, count, *effect)

    def _factor(self, packed: Any, xtx: Any, ok: Any) -> tuple[list[list[Any]], Any]:
        """The state's factor as rows 0..p (row p: z) with ``linalg._usable``'s pivot check against
        the diagonal of X'X + ridge; batch (``ok``: (n,) of True) or one player (floats, True)."""
        ridge, diag = self.config.ridge, []
        for j in range(self.n_coef):
            a = xtx[j * (j + 1) // 2 + j]
            diag.append(a + ridge if ridge and j >= self._icpt else a)
        return _usable(self._unpack(packed), diag, self.REL_TOL, ok)

    def zero_cov(self) -> list[list[float]]:
        """``arm_cov`` where the fit is not used: zeros."""
        return [[0.0] * self.n_arms for _ in range(self.n_arms)]

    def _min_norm(self, state: State, rows: BoolArray, ctx: FloatArray) -> FloatArray:
        """Minimum-norm least-squares predictions for the selected players, shape (r, K)."""
        p = self.n_coef
        a = np.zeros((int(rows.sum()), p, p))
        for k, (i, j) in enumerate(self._tri):
            a[:, i, j] = a[:, j, i] = state["xtx"][k][rows]
        a += np.diag([0.0] * self._icpt + [self.config.ridge] * (p - self._icpt))
        pinv = np.asarray(np.linalg.pinv(a, hermitian=True), dtype=np.float64)
        b = [state["xty"][i][rows] for i in range(p)]
        beta = [_dot([pinv[:, i, j] for j in range(p)], b) for i in range(p)]
        lag, sub = state["lag"][rows], ctx[rows]
        return np.stack([_dot(x, beta) * self.config.scale for x in self.arm_x(lag, sub)], axis=1)
