"""Thompson sampling over correlated arms: the arms' predictions jointly multivariate t.

With indicator arm effects (``app.bandit.contextual``) arm a's predicted reward in today's
context is ``shared + d_a' beta``, ``d_a`` the arm's columns (its indicator and the indicator's
interactions with context); arm 1's are zero. Under the coefficients' posterior (multivariate t,
location beta_hat, scale sigma^2 A^-1 with A = X'X (+ ridge, or + the pooled prior's precision),
nu degrees of freedom) the vector of the arms' contrasts Y_a - Y_1 is multivariate t with
location ``value_a - value_1`` and scale matrix ``C_ab = sigma^2 d_a' A^-1 d_b`` (row and column
of arm 1 zero): the estimate's ``arm_cov``, ``effect_dof`` being nu. Thompson's ``scale``
multiplies the posterior's scale (C by scale^2). Only contrasts matter for the argmax, and C is
computed from the contrasts' own columns, so no shared term cancels.

**The probabilities** ``contrast_probabilities``: P(arm a has the largest draw) is the orthant
probability P(X_b <= v_a - v_b for every b != a) of X ~ t_nu(0, S), m = K - 1 dimensions, with
``S_bc = C_bc - C_ba - C_ac + C_aa``. It is computed by Genz's separation of variables: the
constraints in Genz and Bretz's priority order (at each step the remaining one with the smallest
conditional limit, the chosen ones at their truncated normal means), S = L L' so permuted, then

    e_1 = F_nu(b_1 / L_11),  y_k = s_k Q_{nu+k-1}(w_k e_k),  s_k^2 = (nu + y_1^2 + ...) / (nu+k-1),
    e_{k+1} = F_{nu+k}((b_{k+1} - sum_j L_{k+1,j} y_j) / (L_{k+1,k+1} s_{k+1})),

P = integral over w in [0, 1]^(m-1) of e_1 ... e_m (each conditional of a multivariate t is a
univariate t with nu + k degrees of freedom). K = 2 is the t CDF itself. For K >= 3 the
(K - 2)-dimensional integral is a rank-1 lattice rule over the points i z / N mod 1 of an
extensible base-2 lattice, z = ``GENERATOR``, after the degree-5 polynomial periodizing transform
x^3 (10 - 15 x + 6 x^2) (Jacobian 30 x^2 (1 - x)^2), the points' weighted values summed by a
fixed binary tree. z is constructed component by component for this use
(``docs/scripts/cubature_lattice.py``: each prefix minimises the largest ratio, over N = 2^9 ..
2^16, of its order-2 worst-case error to the best fixed-N component-by-component one's).

The rule refines per row: from ``START[K]`` points it doubles (the 2N-point rule is the N-point
one and its odd points (i + 1/2) z / N) until the last two estimates (K = 3; for K >= 4 the last
three, as an embedded lattice's error can stay on a plateau over two sizes) agree within
``TOLERANCE`` for every arm, or ``CAP`` points; the last estimate is kept. The decision to refine
is the row's own and rows are integrated in groups of bounded size, so a row's bits do not depend
on its batch. F and Q are ``app.bandit.thompson``'s table lookups. Every operation is elementwise
over the batch (no reduction whose order depends on it); each row is normalised to sum to 1.

Accuracy (docs/benchmarks.md, "Context"; ``docs/scripts/cubature_accuracy.py``): against
independent references on random, regression-like and ill-conditioned scale matrices (condition
numbers to 10^5): K = 3, 4, 5 within 2.1e-7 on all three kinds and K = 6 within 1.4e-7 on
regression-like ones (reference: the same separation of variables with scipy's exact t CDF and
quantile, 8 random shifts of a 2^14-point lattice). K = 6 with ill-conditioned scale matrices
(condition numbers 1e3 - 6e4), against a reference with standard errors of 1e-9 to 9e-7 there
(the multivariate t as a normal scale mixture, the chi variable by Gauss-Legendre, each Gaussian
orthant by separation of variables): within 1e-6 for nu >= 5 as measured (up to 6.2e-7; one nu =
1000 row at 1.5e-6 and 8.1e-7 in two runs, reference standard errors 7e-7 and 9e-7, unresolved);
with nu <= 4 a row can be further off, up to 1.5e-5 measured (nu = 2, condition number 7e3; nu =
1: 1.3e-5). So the 1e-6 holds at K = 6 for nu >= 5, and not for nu <= 4 once the condition
number is about 1e3 or more. That error is the rule's own, not the tables' (the same rule with
exact t functions is within 3e-8 of it), and more points do not remove it: the t integrand is
rough there, and the rule at 2^17 - 2^19 points still leaves up to 3.2e-6 (an alternative, the
chi variable integrated explicitly, is no better at comparable cost), so ``CAP`` stays 2^16. The
tables' own error (the t CDF's linear interpolation, up to about 3e-7 here) is part of these
figures. Unit tests (tests/core/test_cubature.py): K = 2 and 3 against the t CDF and adaptive
quadrature, exchangeable arms up to K = 6 against a 2-D quadrature, within 1e-6; ill-conditioned
K = 6 rows against the scale mixture (nu = 3, 10, 60 within 1e-6; a nu = 1 row, measured at
2.1e-6, within 5e-6); Monte Carlo (10^6 draws) bounds gross errors. Arms are limited to
``MAX_ARMS``.

**The draw** ``contrast_draw`` (what the engine uses; it skips the probabilities): with the
decision's posterior uniforms u_1..u_{K-1}, T_1 = Q_nu(u_1), T_k = s_k Q_{nu+k-1}(u_k) (s_k as
above with the T's), a standard multivariate t; the contrasts X = v - v_1 + L T with S = L L' the
Cholesky factor of C's contrasts to the first arm; the arm with the largest of 0, X_2, ..., X_K.
So the chosen arm's distribution is the probabilities' (to their accuracy). A row whose C is
zero (sigma = 0: a point mass) chooses among the arms of the largest value uniformly by
``u_pick``, the probabilities sharing 1 among them.
"""

from __future__ import annotations

import numpy as np
from scipy import special

from app.bandit.config import MAX_CORRELATED_ARMS
from app.bandit.estimates import BoolArray, FloatArray, IntArray, _pick, _row_sum
from app.bandit.tdist import _TABLES, _lookup, _w, t_quantile

__all__ = ["CAP", "GENERATOR", "MAX_ARMS", "START", "TOLERANCE", "contrast_draw", "contrast_probabilities",
           "lattice"]

MAX_ARMS = MAX_CORRELATED_ARMS
GENERATOR = (1, 1245, 6463, 1651)  # docs/scripts/cubature_lattice.py
START = {3: 2**6, 4: 2**8, 5: 2**10, 6: 2**11}  # the first rule's points, by number of arms
CAP = 2**16  # their largest
TOLERANCE = 2.5e-7  # successive estimates agreeing within this (every arm) stop the refinement
_TINY = 1e-300
_U_LOW = 2.0**-33  # t_quantile's domain


def lattice(n: int, d: int, odd: bool = False) -> tuple[FloatArray, FloatArray]:
    """The ``n``-point rule in ``d`` dimensions: points (d, n) after the periodizing transform,
    and their weights (n,) (the Jacobian over n); ``odd``: instead the n points that the 2n-point
    rule adds, i + 1/2 for i. Constants: computed once per shape."""
    key = (n, d, odd)
    got = _LATTICES.get(key)
    if got is None:
        i = np.arange(n, dtype=np.float64)[None, :] + (0.5 if odd else 0.0)
        x = (i * np.array(GENERATOR[:d], dtype=np.float64)[:, None] / n) % 1.0
        w = x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
        weight = np.prod(30.0 * x * x * (1.0 - x) ** 2, axis=0) / n
        got = _LATTICES[key] = (w, weight)
    return got


_LATTICES: dict[tuple[int, int, bool], tuple[FloatArray, FloatArray]] = {}


def _tree_sum(x: FloatArray) -> FloatArray:
    """Sum over the last axis (a power of 2 long) by halving: the same additions whatever the batch."""
    while x.shape[-1] > 1:
        h = x.shape[-1] // 2
        x = x[..., :h] + x[..., h:]
    return x[..., 0]


def _cholesky(s: FloatArray) -> list[list[FloatArray]]:
    """Lower factor of the scale matrices ``s`` (..., m, m), entry by entry (pivots floored)."""
    m = s.shape[-1]
    low: list[list[FloatArray]] = [[np.zeros(0)] * m for _ in range(m)]
    for j in range(m):
        t = s[..., j, j]
        for k in range(j):
            t = t - low[j][k] * low[j][k]
        d = np.sqrt(np.maximum(t, _TINY))
        low[j][j] = d
        for i in range(j + 1, m):
            t = s[..., i, j]
            for k in range(j):
                t = t - low[i][k] * low[j][k]
            low[i][j] = t / d
    return low


def _prioritised(b: FloatArray, s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Genz and Bretz's variable prioritisation with the Cholesky factor: at step k the remaining
    constraint with the smallest conditional limit (given the chosen ones at their truncated normal
    means) comes k-th. b (..., m), s (..., m, m) -> b permuted, the lower factor (..., m, m) of s
    permuted. Elementwise over the leading axes (first minimum on ties)."""
    m = b.shape[-1]
    b, s = b.copy(), s.copy()
    low = np.zeros(s.shape)
    y = np.zeros(b.shape)
    pos = np.arange(m)
    for k in range(m):
        v = s[..., pos[k:], pos[k:]]
        c = b[..., k:]
        for j in range(k):
            v = v - low[..., k:, j] * low[..., k:, j]
            c = c - low[..., k:, j] * y[..., j, None]
        c = c / np.sqrt(np.maximum(v, _TINY))
        pick = k + np.argmin(c, axis=-1)[..., None]  # (..., 1)
        perm = np.where(pos == k, pick, np.where(pos == pick, k, pos))  # swap k and pick
        b = np.take_along_axis(b, perm, axis=-1)
        s = np.take_along_axis(np.take_along_axis(s, perm[..., :, None], axis=-2), perm[..., None, :], axis=-1)
        low = np.take_along_axis(low, perm[..., :, None], axis=-2)
        t = s[..., k, k]
        for j in range(k):
            t = t - low[..., k, j] * low[..., k, j]
        d = np.sqrt(np.maximum(t, _TINY))
        low[..., k, k] = d
        for i in range(k + 1, m):
            t = s[..., i, k]
            for j in range(k):
                t = t - low[..., i, j] * low[..., k, j]
            low[..., i, k] = t / d
        if k < m - 1:
            lim = b[..., k]
            for j in range(k):
                lim = lim - low[..., k, j] * y[..., j]
            lim = lim / d
            # the standard normal's mean below lim: -phi(lim) / Phi(lim) (scipy's elementwise functions)
            y[..., k] = -(special.expm1(-0.5 * lim * lim - special.log_ndtr(lim)) + 1.0) * _INV_SQRT_2PI
    return b, low


_INV_SQRT_2PI = 0.3989422804014327


def _contrasts(cov: FloatArray, ref: IntArray, others: IntArray) -> FloatArray:
    """S_bc = C_bc - C_b,ref - C_ref,c + C_ref,ref for b, c in ``others`` (per reference arm):
    cov (n, K, K), ref (R,), others (R, m) -> (n, R, m, m)."""
    c_bc = cov[:, others[:, :, None], others[:, None, :]]
    c_br = cov[:, others, ref[:, None]][:, :, :, None]
    c_rc = cov[:, ref[:, None], others][:, :, None, :]
    c_rr = cov[:, ref, ref][:, :, None, None]
    out: FloatArray = c_bc - c_br - c_rc + c_rr
    return out


def _cdf(z: FloatArray, dof: IntArray) -> FloatArray:
    tables = _TABLES.upto(int(dof.max()))
    return _lookup(tables[0], tables[1], dof, _w(z))


def _quantile(u: FloatArray, dof: IntArray) -> FloatArray:
    u = np.minimum(np.maximum(u, _U_LOW), 1.0 - _U_LOW)
    return t_quantile(u, np.broadcast_to(dof, u.shape).copy())


def contrast_probabilities(value: FloatArray, cov: FloatArray, dof: IntArray, scale: float) -> FloatArray:
    """P(arm a has the largest draw), (n, K), for the arms' draws multivariate t with location
    ``value`` (n, K), contrast scale matrix ``cov`` (n, K, K) times ``scale``^2, ``dof`` (n,)
    degrees of freedom (>= 1); see the module docstring."""
    n, k = value.shape
    if k > MAX_ARMS:
        raise ValueError(f"the contrast cubature supports at most {MAX_ARMS} arms")
    cov = cov * (scale * scale)
    out = np.empty((n, k))
    point = _point_mass(cov)
    if point.any():
        out[point] = _largest(value[point])
    rows = ~point
    if rows.any():
        out[rows] = _orthants(value[rows], cov[rows], dof[rows])
    return out


def _point_mass(cov: FloatArray) -> BoolArray:
    """Rows whose contrasts all have zero scale."""
    diag = np.diagonal(cov, axis1=1, axis2=2)
    zero: BoolArray = np.all(diag == 0.0, axis=1)
    return zero


def _largest(value: FloatArray) -> FloatArray:
    top = value[:, 0]
    for a in range(1, value.shape[1]):
        top = np.maximum(top, value[:, a])
    best = (value == top[:, None]).astype(np.float64)
    out: FloatArray = best / _row_sum(best)[:, None]
    return out


def _orthants(value: FloatArray, cov: FloatArray, dof: IntArray) -> FloatArray:
    n, k = value.shape
    m = k - 1
    ref = np.arange(k)
    others = np.array([[b for b in range(k) if b != a] for a in range(k)], dtype=np.int64)
    s = _contrasts(cov, ref, others)  # (n, K, m, m): arm a's orthant
    b = value[:, :, None] - value[:, others]  # (n, K, m): arm a's limits v_a - v_b
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        b, factor = _prioritised(b, s)
        nu = dof[:, None]
        first = _cdf(b[:, :, 0] / factor[:, :, 0, 0], np.broadcast_to(nu, (n, k)))
        p = first if m == 1 else _refined(first, b, factor, nu)
    total = _row_sum(p)
    out: FloatArray = p / total[:, None]
    return out


def _refined(first: FloatArray, b: FloatArray, factor: FloatArray, nu: IntArray) -> FloatArray:
    """The embedded rules from ``START[K]`` points, doubled until a row's last two estimates (K = 3;
    the last three for K >= 4) agree within ``TOLERANCE`` for every arm (or ``CAP`` points): the
    last estimate."""
    k = first.shape[1]
    d = k - 2
    s = _rule(first, b, factor, nu, *_first(START[k], d))  # the first rules at once, (n, K, 2 or 4)
    older = old = s[..., 0]
    est = 0.5 * (s[..., 0] + s[..., 1])
    size = 2 * START[k]
    if d > 1:
        older, old, est = old, est, 0.5 * (est + 0.5 * (s[..., 2] + s[..., 3]))
        size *= 2
    out = np.empty_like(est)
    active = np.arange(first.shape[0])
    while True:
        done = ((np.abs(est - old).max(axis=1) <= TOLERANCE) & (np.abs(old - older).max(axis=1) <= TOLERANCE)
                if size < CAP else np.ones(active.size, dtype=bool))
        if done.all() and active.size == out.shape[0]:
            return est
        out[active[done]] = est[done]
        active, older, old = active[~done], (old if d > 1 else est)[~done], est[~done]
        if not active.size:
            return out
        more = _rule(first[active], b[active], factor[active], nu[active], *lattice(size, d, odd=True))
        est = 0.5 * (old + more)  # the 2 size-point rule: the size-point one and its odd points
        size *= 2


def _first(n: int, d: int) -> tuple[FloatArray, FloatArray]:
    """The n-point rule and its odd points (and for d > 1 the 2n-point rule's odd points), in
    groups of n: points (d, 2 or 4, n), weights (2 or 4, n) (each the Jacobian over n)."""
    key = (n, d)
    got = _FIRST.get(key)
    if got is None:
        parts = [lattice(n, d), lattice(n, d, odd=True)] + ([lattice(2 * n, d, odd=True)] if d > 1 else [])
        groups = 2 * len(parts) - 2
        got = _FIRST[key] = (np.concatenate([w for w, _ in parts], axis=1).reshape(d, groups, n),
                             np.concatenate([wt * (j // 2 + 1) for j, (_, wt) in enumerate(parts)]).reshape(groups, n))
    return got


_FIRST: dict[tuple[int, int], tuple[FloatArray, FloatArray]] = {}
_CHUNK = 2**21  # values per intermediate array at most: rows are integrated in groups (each row on its own)


def _rule(first: FloatArray, b: FloatArray, factor: FloatArray, nu: IntArray, w: FloatArray,
          weight: FloatArray) -> FloatArray:
    """The lattice rule (points ``w`` (d, ..., N), ``weight`` (..., N)) for every row and arm:
    (n, K, ...), the sum over the last axis."""
    n, k = first.shape
    group = max(1, _CHUNK // (k * weight.size))
    if n > group:
        return np.concatenate([_rule(first[i : i + group], b[i : i + group], factor[i : i + group],
                                     nu[i : i + group], w, weight) for i in range(0, n, group)])
    m = k - 1
    tail = (1,) * (w.ndim - 1)
    low = [[factor[..., i, j].reshape((n, k, *tail)) for j in range(m)] for i in range(m)]
    nu3 = nu.reshape(nu.shape + tail)
    e = first.reshape((n, k, *tail)) * np.ones(w.shape[1:])
    prod = e
    ys: list[FloatArray] = []
    ss: FloatArray | float = 0.0
    for step in range(m - 1):
        y = _quantile(w[step] * e, np.broadcast_to(nu3 + step, e.shape))
        if step:
            y = np.sqrt((nu3 + ss) / (nu3 + step)) * y
        ys.append(y)
        ss = ss + y * y
        c = b[:, :, step + 1].reshape((n, k, *tail))
        for j in range(step + 1):
            c = c - low[step + 1][j] * ys[j]
        scale_k = low[step + 1][step + 1] * np.sqrt((nu3 + ss) / (nu3 + step + 1))
        e = _cdf(c / scale_k, np.broadcast_to(nu3 + step + 1, c.shape))
        prod = prod * e
    out: FloatArray = _tree_sum(prod * weight)
    return out


def contrast_draw(value: FloatArray, cov: FloatArray, dof: IntArray, scale: float, u_draw: FloatArray,
                  u_pick: FloatArray) -> IntArray:
    """The arm of each row, (n,): the largest of a multivariate t draw of the arms (see the
    module docstring), ``u_draw`` (n, K) the decision's posterior uniforms (the first K - 1 used)."""
    n = value.shape[0]
    cov = cov * (scale * scale)
    arms = np.empty(n, dtype=np.int64)
    point = _point_mass(cov)
    if point.any():
        best = _largest(value[point])
        arms[point] = _pick(best, _row_sum(best), u_pick[point])
    rows = ~point
    if rows.any():
        arms[rows] = _draw(value[rows], cov[rows], dof[rows], u_draw[rows], u_pick[rows])
    return arms


def _draw(value: FloatArray, cov: FloatArray, dof: IntArray, u_draw: FloatArray, u_pick: FloatArray) -> IntArray:
    n, k = value.shape
    m = k - 1
    others = np.arange(1, k, dtype=np.int64)[None, :]
    s = _contrasts(cov, np.zeros(1, dtype=np.int64), others)[:, 0]  # (n, m, m)
    low = _cholesky(s)  # entries (n,)
    with np.errstate(over="ignore", invalid="ignore"):
        ts: list[FloatArray] = []
        ss: FloatArray | float = 0.0
        for j in range(m):
            t = _quantile(u_draw[:, j], dof + j)
            if j:
                t = np.sqrt((dof + ss) / (dof + j)) * t
            ts.append(t)
            ss = ss + t * t
        top = np.zeros(n)
        arm = np.zeros(n, dtype=np.int64)
        draws = [top]
        for i in range(m):
            x = value[:, i + 1] - value[:, 0]
            for j in range(i + 1):
                x = x + low[i][j] * ts[j]
            draws.append(x)
            arm = np.where(x > top, i + 1, arm)
            top = np.maximum(top, x)
    d = np.stack(draws, axis=1)
    tied = (d == top[:, None]).sum(axis=1) > 1
    if tied.any():
        member = (d[tied] == top[tied, None]).astype(np.float64)
        arm[tied] = _pick(member, _row_sum(member), u_pick[tied])
    return arm
