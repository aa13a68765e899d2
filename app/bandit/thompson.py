"""Thompson sampling: the exact probability that each arm has the largest posterior draw.

The strategy's distribution is P(arm a has the largest draw of its mean from the posterior);
the policy draws the arm from it with the decision's ``u_pick`` (so the logged probability is
the one the arm was drawn with, not a Monte Carlo estimate of it).

**Independent arms** (the mean oracle; the regression oracle while its fit is not used): arm a's
mean is ``m_a + s_a T_a``, T_a Student's t with ``nu_a`` degrees of freedom, m_a the estimate,
``s_a = scale * stderr_a``. Then, with ``F_nu`` / ``Q_nu`` the t CDF / quantile,

    P(a best) = integral_0^1 prod_{b != a} F_{nu_b}((m_a + s_a Q_{nu_a}(u) - m_b) / s_b) du,

computed with a fixed ``NODES``-point Gauss-Legendre rule in u (the nodes' t quantiles exact,
tabulated per degree of freedom) and each ``F_nu`` by linear interpolation in a table of its
exact values at ``TABLE + 1`` points of w in [-1, 1], ``z = w / (1 - |w|)`` (F is smooth in w even
for the Cauchy case nu = 1, but for a kink at w = 0, which is a piece boundary; and the lookup uses only exactly rounded operations, so a row's bits
do not depend on the batch it is in). Each row is normalised to sum to 1. Arms without a
proper posterior (no finite value or stderr, or nu < 1) are tried first: they share the
probability uniformly. Tables grow on demand, one row per degree of freedom met.

**Regression posterior** (flat prior): the coefficients are multivariate t. Every arm's
predicted reward is ``c + beta_O O_a`` with c (intercept and lag terms) the same for all arms,
whatever the lags, intercept or padding configured: the arms' draws are perfectly correlated
and differ only through beta_O. So the arms with the largest O_a share ``P(beta_O > 0)`` =
``F_nu(beta_hat_O / (scale se_O))``, those with the smallest O_a share ``P(beta_O < 0)``, and
every arm strictly between them is never chosen, whatever the data (equal O_a everywhere:
uniform). With a ridge penalty the same formula is read as the posterior under the penalty's
Gaussian prior.

**Correlated arms** (indicator arm effects of the contextual oracle, whose estimate carries
``arm_cov``): the arms' draws are jointly multivariate t with a general scale matrix; the
probabilities are a lattice cubature and the draw is by sequential conditionals, both in
``app.bandit.cubature`` (rows whose fit is not used, ``effect_dof`` 0, take the independent arms'
formula on the per-arm estimates, as over the regression posterior).

**The draw** (``Thompson.choose``) is Thompson sampling itself: each arm's mean is drawn from its
posterior with its own counter-based uniform (``rng.posterior_uniforms``) by the inverse CDF,
``m_a + s_a Q_{nu_a}(u_a)``, and the arm with the largest draw is chosen (ties, which only
point masses produce, shared uniformly with ``u_pick``; arms without a proper posterior first,
uniformly with ``u_pick``). Over the regression posterior one uniform draws the sign of beta_O:
positive iff ``Q_nu(u) > -beta_hat_O / (scale se_O)``, then an arm of the largest (or smallest)
O_a uniformly with ``u_pick``. So the chosen arm has exactly the distribution the module's
probabilities give (up to the accuracy of each: the quantile below is within 1e-9 of the t CDF's
inverse in probability, the probabilities within 1e-6 but for the correlated arms' limits in
``app.bandit.cubature``), and drawing needs no integral: the
simulation engine, which does not log probabilities, skips them.

``Q_nu`` (``app.bandit.tdist``, with the CDF tables) is a cubic Hermite interpolation of the exact t quantile (values and slopes from
``scipy.special.stdtrit`` and the t density) on a grid that is uniform within each binade of
``v = min(u, 1 - u)`` (``BINADES`` binades down to 2**-33, ``PER_BINADE`` cells each), located
with ``frexp``: only exactly rounded operations, so a row's bits do not depend on its batch.
"""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt
from scipy import special

from app.bandit.config import ThompsonConfig
from app.bandit.cubature import contrast_draw, contrast_probabilities
from app.bandit.estimates import BoolArray, Estimate, FloatArray, IntArray, PlayerEstimate, _pick, _row_sum
from app.bandit.tdist import _TABLES, BINADES, PER_BINADE, TABLE, _lookup, _w, _z, t_quantile, warm_quantiles

__all__ = ["BINADES", "NODES", "PER_BINADE", "TABLE", "Thompson", "coefficient_sign", "independent_t", "t_quantile",
           "warm_quantiles"]

NODES = 20  # Gauss-Legendre nodes per piece
_X, _WX = np.polynomial.legendre.leggauss(NODES)
_T = [float(t) for t in (_X + 1.0) / 2.0]
_WEIGHTS = [float(w) / 2.0 for w in _WX]


def independent_t(value: FloatArray, scale: FloatArray, dof: IntArray) -> FloatArray:
    """P(arm a has the largest draw), shape (n, K), for independent ``value + scale * T_dof``."""
    n, k = value.shape
    out = np.empty((n, k))
    unknown = ~(np.isfinite(value) & np.isfinite(scale) & (dof >= 1))
    some = unknown.any(axis=1)
    if some.any():
        u = unknown[some].astype(np.float64)
        out[some] = u / u.sum(axis=1, keepdims=True)
    rows = ~some
    if rows.any():
        out[rows] = _integral(value[rows], np.maximum(scale[rows], _TINY), dof[rows])
    return out


_TINY = 1e-300  # a zero scale (all rewards equal): a point mass, as the limit of tiny scales


def _integral(m: FloatArray, s: FloatArray, dof: IntArray) -> FloatArray:
    """P(a best) = integral over w in [-1, 1] of dF_a/dw * prod_b F_b(x(w)), x = m_a + s_a z(w):
    Gauss-Legendre on the K + 1 pieces between w = 0 (z's kink) and the points where x = m_b
    (where the other arms' CDFs rise, sharply when s_b << s_a)."""
    tables = _TABLES.upto(int(dof.max()))
    n, k = m.shape
    out = np.empty((n, k))
    nodes = np.array(_T)[None, :]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for a in range(k):
            out[:, a] = _arm_integral(tables, m, s, dof, a, nodes)
    norm = out[:, 0]
    for a in range(1, k):
        norm = norm + out[:, a]
    return out / norm[:, None]


def _arm_integral(tables: tuple[FloatArray, ...], m: FloatArray, s: FloatArray, dof: IntArray, a: int,
                  nodes: FloatArray) -> FloatArray:
    """One arm's integral (see ``_integral``), shape (n,)."""
    n, k = m.shape
    others = [b for b in range(k) if b != a]
    cuts = np.concatenate([_w((m[:, others] - m[:, a : a + 1]) / s[:, a : a + 1]), np.zeros((n, 1))], axis=1)
    cuts = np.sort(cuts, axis=1)
    edges = [np.full(n, -1.0), *(cuts[:, i] for i in range(k)), np.full(n, 1.0)]
    total = np.zeros(n)
    for lo, hi in itertools.pairwise(edges):
        width = hi - lo
        w = lo[:, None] + width[:, None] * nodes
        x = m[:, a : a + 1] + s[:, a : a + 1] * _z(w)
        f = _lookup(tables[2], tables[3], dof[:, a : a + 1], w)
        for b in others:
            f = f * _lookup(tables[0], tables[1], dof[:, b : b + 1], _w((x - m[:, b : b + 1]) / s[:, b : b + 1]))
        piece = _WEIGHTS[0] * f[:, 0]
        for i in range(1, NODES):
            piece = piece + _WEIGHTS[i] * f[:, i]
        total = total + width * piece
    return total


def coefficient_sign(
    effect: FloatArray, stderr: FloatArray, dof: IntArray, scale: float, arm_values: tuple[float, ...]
) -> FloatArray:
    """P(arm a best), shape (n, K), when every arm's draw is c + beta_O O_a (see the module)."""
    values = np.asarray(arm_values, dtype=np.float64)
    top = (values == values.max()).astype(np.float64)
    bottom = (values == values.min()).astype(np.float64)
    top, bottom = top / top.sum(), bottom / bottom.sum()
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.nan_to_num(effect / (scale * stderr), nan=0.0)
    up, down = special.stdtr(dof, t), special.stdtr(dof, -t)
    norm = up + down
    return (up / norm)[:, None] * top + (down / norm)[:, None] * bottom


class Thompson:
    """Thompson sampling over either oracle; see the module docstring for the distribution."""

    needs_stderr = True
    samples = True
    per_row_days = True  # the day is not used

    def __init__(self, config: ThompsonConfig) -> None:
        self.config = config
        self.min_pulls = config.min_pulls

    def explore_probability(self, day: int) -> float:
        return 0.0

    def distribution(self, est: Estimate, arm_values: tuple[float, ...], live: BoolArray | None = None) -> FloatArray:
        """Every arm's probability of the largest posterior draw, shape (n, K); only for the
        ``live`` rows (default all; the others get 1/K: the forced phase overrides them)."""
        assert est.stderr is not None and est.dof is not None
        n, k = est.value.shape
        out = np.full((n, k), 1.0 / k)
        live = np.ones(n, dtype=bool) if live is None else live
        used = live & (np.zeros(n, dtype=bool) if est.effect_dof is None else est.effect_dof > 0)
        if used.any() and est.arm_cov is not None:  # indicator arm effects: correlated arms
            assert est.effect_dof is not None
            out[used] = contrast_probabilities(est.value[used], est.arm_cov[used], est.effect_dof[used],
                                               self.config.scale)
        elif used.any():
            assert est.effect is not None and est.effect_stderr is not None and est.effect_dof is not None
            out[used] = coefficient_sign(est.effect[used], est.effect_stderr[used], est.effect_dof[used],
                                         self.config.scale, arm_values)
        rest = live & ~used
        if rest.any():
            out[rest] = independent_t(est.value[rest], self.config.scale * est.stderr[rest], est.dof[rest])
        return out

    def choose(self, est: Estimate, arm_values: tuple[float, ...], u_draw: FloatArray, u_pick: FloatArray) -> IntArray:
        """The arm of each row, shape (n,), drawn by sampling the posterior (see the module): the
        largest of the arms' posterior draws, ``u_draw`` (n, K) their uniforms."""
        assert est.stderr is not None and est.dof is not None
        n = est.value.shape[0]
        if est.effect_dof is None:  # the mean oracle: every row independent
            return _independent_draw(est.value, self.config.scale * est.stderr, est.dof, u_draw, u_pick)
        arms = np.empty(n, dtype=np.int64)
        used = est.effect_dof > 0
        if used.any() and est.arm_cov is not None:  # indicator arm effects: correlated arms
            arms[used] = contrast_draw(est.value[used], est.arm_cov[used], est.effect_dof[used], self.config.scale,
                                       u_draw[used], u_pick[used])
        elif used.any():
            assert est.effect is not None and est.effect_stderr is not None and est.effect_dof is not None
            arms[used] = _sign_draw(est.effect[used], est.effect_stderr[used], est.effect_dof[used],
                                    self.config.scale, arm_values, u_draw[used, 0], u_pick[used])
        rest = ~used
        if rest.any():
            arms[rest] = _independent_draw(est.value[rest], self.config.scale * est.stderr[rest], est.dof[rest],
                                           u_draw[rest], u_pick[rest])
        return arms

    def choose_one(self, est: PlayerEstimate, arm_values: tuple[float, ...], u_draw: list[float], u_pick: float) -> int:
        """``choose`` for one player: the batch code on a batch of one (its row's bits)."""
        return int(self.choose(_batch_of_one(est), arm_values, np.array([u_draw]), np.array([u_pick]))[0])

    def distribution_one(self, est: PlayerEstimate, arm_values: tuple[float, ...]) -> list[float]:
        """``distribution`` for one player: the batch code on a batch of one (its row's bits)."""
        result: list[float] = self.distribution(_batch_of_one(est), arm_values)[0].tolist()
        return result


def _batch_of_one(est: PlayerEstimate) -> Estimate:
    def arr(x: object, dtype: npt.DTypeLike) -> npt.NDArray[np.generic] | None:
        return None if x is None else np.array([x], dtype=dtype)

    return Estimate(
        np.array([est.value], dtype=np.float64), arr(est.stderr, np.float64),  # type: ignore[arg-type]
        arr(est.dof, np.int64), np.array([est.count], dtype=np.int64),  # type: ignore[arg-type]
        arr(est.effect, np.float64), arr(est.effect_stderr, np.float64),  # type: ignore[arg-type]
        arr(est.effect_dof, np.int64), arr(est.noise, np.float64),  # type: ignore[arg-type]
        arr(est.arm_cov, np.float64),  # type: ignore[arg-type]
    )


def _uniform_among(member: FloatArray, u_pick: FloatArray) -> IntArray:
    """An index where ``member`` (n, K) is 1, uniformly by inverse CDF of u_pick (as the policy's
    tie-break)."""
    return _pick(member, _row_sum(member), u_pick)


def _independent_draw(value: FloatArray, scale: FloatArray, dof: IntArray, u_draw: FloatArray,
                      u_pick: FloatArray) -> IntArray:
    """The argmax of ``value + scale * Q_dof(u_draw)`` per row; arms without a proper posterior
    first (as ``independent_t``), ties uniformly, both by ``u_pick``."""
    n = value.shape[0]
    unknown = ~(np.isfinite(value) & np.isfinite(scale) & (dof >= 1))
    some = unknown.any(axis=1)
    if not some.any():
        return _largest_draw(value, scale, dof, u_draw, u_pick)
    arms = np.empty(n, dtype=np.int64)
    arms[some] = _uniform_among(unknown[some].astype(np.float64), u_pick[some])
    rows = ~some
    if rows.any():
        arms[rows] = _largest_draw(value[rows], scale[rows], dof[rows], u_draw[rows], u_pick[rows])
    return arms


def _largest_draw(value: FloatArray, scale: FloatArray, dof: IntArray, u_draw: FloatArray,
                  u_pick: FloatArray) -> IntArray:
    """The argmax of ``value + scale * Q_dof(u_draw)`` (proper posteriors), ties uniformly by u_pick."""
    with np.errstate(over="ignore", invalid="ignore"):
        draw = value + np.maximum(scale, _TINY) * t_quantile(u_draw, dof)
    k = draw.shape[1]
    top = draw[:, 0]
    arm = np.zeros(draw.shape[0], dtype=np.int64)
    for a in range(1, k):
        col = draw[:, a]
        arm = np.where(col > top, a, arm)
        top = np.maximum(top, col)
    maximisers = (draw[:, 0] == top).astype(np.int64)
    for a in range(1, k):
        maximisers += draw[:, a] == top
    tied = maximisers > 1
    if tied.any():  # only point masses tie: shared uniformly, as the probabilities do
        arm[tied] = _uniform_among((draw[tied] == top[tied, None]).astype(np.float64), u_pick[tied])
    return arm


def _sign_draw(effect: FloatArray, stderr: FloatArray, dof: IntArray, scale: float, arm_values: tuple[float, ...],
               u: FloatArray, u_pick: FloatArray) -> IntArray:
    """A draw of beta_O's sign, then an arm of the largest (positive) or smallest (negative) O_a,
    uniformly by ``u_pick``: the event of ``coefficient_sign``'s probabilities."""
    values = np.asarray(arm_values, dtype=np.float64)
    top = (values == values.max()).astype(np.float64)
    bottom = (values == values.min()).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.nan_to_num(effect / (scale * stderr), nan=0.0)
    up = t_quantile(u, dof) > -t  # P = F_dof(t), coefficient_sign's "up"
    if top.sum() == 1.0 and bottom.sum() == 1.0:  # one arm of the largest and one of the smallest O_a
        return np.where(up, int(np.argmax(top)), int(np.argmax(bottom)))
    member = np.where(up[:, None], top, bottom)
    return _uniform_among(member, u_pick)

