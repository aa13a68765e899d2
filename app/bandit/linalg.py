"""Small dense linear algebra, elementwise over a batch: Cholesky factor and triangular solves of
p x p systems given entry by entry (each entry an (n,) array, or a Python float where noted),
plus the single-player solver on Python floats that mirrors them operation for operation."""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import lru_cache
from typing import Any

import numpy as np

from app.bandit.estimates import BoolArray, FloatArray

__all__: list[str] = []

# The batch helpers below work on (n,) arrays; ``_forward``, ``_backward`` and ``_dot`` also serve
# the single-player path on Python floats. ``Vec`` is either.
Vec = Any


def _pivot(good: BoolArray, s: FloatArray) -> FloatArray:
    """sqrt(s) where ``good``, else 1."""
    return np.sqrt(np.where(good, s, 1.0))


def _cholesky(a: list[list[Vec]], rel_tol: float) -> tuple[list[list[Vec]], Vec]:
    """Lower Cholesky factor of a batch of SPD matrices given as a[i][j] (i >= j), each (n,).

    ``ok`` is False where a pivot falls below ``rel_tol`` times its diagonal entry (the matrix
    is singular or not positive definite); such entries are computed with a unit pivot and must
    not be used.
    """
    p = len(a)
    low: list[list[Vec]] = [[0.0] * p for _ in range(p)]
    ok: BoolArray = np.ones(a[0][0].shape[0], dtype=bool)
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


def _cholesky_floats(a: list[list[float]], rel_tol: float) -> tuple[list[list[float]], bool]:
    """``_cholesky`` of one matrix on Python floats: the same IEEE operations in the same order
    (``math.sqrt`` and numpy's sqrt are both correctly rounded), so the batch row's bits."""
    p = len(a)
    low = [[0.0] * p for _ in range(p)]
    ok = True
    for j in range(p):  # column by column
        lj = low[j]
        s = a[j][j]
        for k in range(j):
            s = s - lj[k] * lj[k]
        good = s > rel_tol * a[j][j]
        ok = ok and good
        d = math.sqrt(s) if good else 1.0  # _pivot
        lj[j] = d
        for i in range(j + 1, p):
            li = low[i]
            s = a[i][j]
            for k in range(j):
                s = s - li[k] * lj[k]
            li[j] = s / d
    return low, ok


@lru_cache(maxsize=256)
def _float_solver(p: int, icpt: int, ridge_on: bool, features: bool) -> Callable[..., Any]:
    """The single-player form of ``_matrix`` + ``_cholesky`` + ``_forward`` + ``_backward``.

    Returns ``solve(xtx, b, f, ridge, rel_tol) -> (ok, x, w, last)``: the factor L of X'X
    (packed ``xtx``, plus ``ridge`` on the diagonal from ``icpt`` on when ``ridge_on``), ``x``
    solving L L' x = b, and when ``features``, ``w`` solving the leading p - 1 rows of L w = f
    and ``last`` the last row of L. The same IEEE operations in the same order as the batch
    functions, on Python floats (tests/core/test_single_player.py pins it to the batch path).
    """
    tri = [(i, j) for i in range(p) for j in range(i + 1)]

    def solve(xtx: list[float], b: list[float], f: list[float], ridge: float, rel_tol: float) -> Any:
        a = [[0.0] * p for _ in range(p)]
        for k, (i, j) in enumerate(tri):
            a[i][j] = xtx[k]
        if ridge_on:
            for i in range(icpt, p):
                a[i][i] = a[i][i] + ridge
        low, ok = _cholesky_floats(a, rel_tol)
        x = _backward(low, _forward(low, b))
        if not features:
            return ok, x, None, None
        return ok, x, _forward(low[: p - 1], f[: p - 1]), low[p - 1]

    return solve


def _dot(a: list[Vec], b: list[Vec]) -> Vec:
    total = a[0] * b[0]
    for i in range(1, len(a)):
        total = total + a[i] * b[i]
    return total


# --- the running factor of the contextual oracle ---------------------------------------------------
# The factor of the augmented normal matrix [[A, X'y], [y'X, .]] (A = X'X + the ridge): rows 0..p,
# columns 0..p-1 (row p is z = L^-1 X'y; the corner is never formed). ``_rotate`` adds one row
# [x, y] by Givens rotations (L L' + v v' = L' L'' exactly in exact arithmetic), ``_refactor``
# computes it afresh; each has its Python-float mirror (the same IEEE operations in the same order).


def _rotate(low: list[list[Vec]], v: list[Vec], gate: BoolArray | None, out: list[list[Vec]]) -> None:
    """Rotate the row ``v`` (p + 1 entries, each (n,)) into the augmented factor ``low``, writing
    the new factor into the arrays ``out`` (the same layout; may not alias ``low``). Column j:
    r = sqrt(L_jj^2 + v_j^2), c = L_jj / r, s = v_j / r; L_ij <- c L_ij + s v_i, v_i <- c v_i -
    s L_ij. Where r = 0 (an empty column) or ``gate`` is False the rotation is the identity
    (c = 1, s = 0). The arithmetic is in place (``out=``), the same operations as the expressions."""
    p = len(low) - 1
    work = np.array(v)  # (p + 1, n): the row being rotated, owned here
    tmp = np.empty_like(work[0])
    mul, add, sub = np.multiply, np.add, np.subtract
    for j in range(p):
        d, vj = low[j][j], work[j]
        r2 = d * d + vj * vj
        rot = r2 > 0.0 if gate is None else (r2 > 0.0) & gate
        r = np.sqrt(np.where(rot, r2, 1.0))
        c = np.where(rot, d / r, 1.0)
        s = np.where(rot, vj / r, 0.0)
        np.copyto(out[j][j], np.where(rot, r, d))
        for i in range(j + 1, p + 1):
            lij, vi, o = low[i][j], work[i], out[i][j]
            add(mul(c, lij, out=o), mul(s, vi, out=tmp), out=o)
            if j + 1 < p:
                sub(mul(c, vi, out=vi), mul(s, lij, out=tmp), out=vi)


def _rotate_floats(low: list[list[float]], v: list[float]) -> None:
    """``_rotate`` of one row on Python floats (every row used: no gate)."""
    p = len(low) - 1
    v = list(v)
    for j in range(p):
        lj = low[j]
        d, vj = lj[j], v[j]
        r2 = d * d + vj * vj
        if r2 > 0.0:
            r = math.sqrt(r2)
            c, s = d / r, vj / r
            lj[j] = r
        else:
            c, s = 1.0, 0.0
        last = j + 1 >= p
        for i in range(j + 1, p + 1):
            li = low[i]
            lij, vi = li[j], v[i]
            li[j] = c * lij + s * vi
            if not last:
                v[i] = c * vi - s * lij


def _refactor(a: list[list[Vec]], rel_tol: float) -> list[list[Vec]]:
    """The augmented factor of ``a`` (rows 0..p, a[i][j] for j <= min(i, p - 1), each (n,)) afresh:
    ``_cholesky``'s operations, except that a column whose pivot falls below ``rel_tol`` times its
    diagonal entry is dropped (zero), so that later rotations build it from the rows to come."""
    p = len(a) - 1
    low: list[list[Vec]] = [[0.0] * p for _ in range(p + 1)]
    for j in range(p):
        s = a[j][j]
        for k in range(j):
            s = s - low[j][k] * low[j][k]
        good = s > rel_tol * a[j][j]
        d = _pivot(good, s)
        low[j][j] = np.where(good, d, 0.0)
        for i in range(j + 1, p + 1):
            s = a[i][j]
            for k in range(j):
                s = s - low[i][k] * low[j][k]
            low[i][j] = np.where(good, s / d, 0.0)
    return low


def _refactor_floats(a: list[list[float]], rel_tol: float) -> list[list[float]]:
    """``_refactor`` of one matrix on Python floats."""
    p = len(a) - 1
    low = [[0.0] * p for _ in range(p + 1)]
    for j in range(p):
        lj = low[j]
        s = a[j][j]
        for k in range(j):
            s = s - lj[k] * lj[k]
        good = s > rel_tol * a[j][j]
        d = math.sqrt(s) if good else 1.0
        lj[j] = d if good else 0.0
        for i in range(j + 1, p + 1):
            li = low[i]
            s = a[i][j]
            for k in range(j):
                s = s - li[k] * lj[k]
            li[j] = s / d if good else 0.0
    return low


def _usable(low: list[list[Vec]], diag: list[Vec], rel_tol: float, ok: Vec) -> tuple[list[list[Vec]], Vec]:
    """A running factor checked as ``_cholesky`` checks its pivots: usable where every L_jj^2 is
    above ``rel_tol`` times ``diag[j]`` (the matrix's diagonal entry); a pivot that is not is
    replaced by 1 (such rows must not be used). Batch (``ok`` an (n,) array of True, modified
    lists returned) or one matrix (floats, ``ok`` True)."""
    for j in range(len(diag)):
        d = low[j][j]
        good = d * d > rel_tol * diag[j]
        if isinstance(good, np.ndarray):
            low[j][j] = np.where(good, d, 1.0)
            ok = ok & good
        elif not good:
            low[j][j] = 1.0
            ok = False
    return low, ok


# --- several right-hand sides that share their first entries (every arm's features) ---------------


def _dots_shared(xs: list[list[Vec]], beta: list[Vec], s0: int) -> list[Vec]:
    """``_dot(x, beta)`` for every x of ``xs`` (the same sums), whose first ``s0`` entries are the
    same for all: their part of the sum once."""
    if not s0:
        return [_dot(x, beta) for x in xs]
    head = _dot(xs[0][:s0], beta[:s0])
    out = []
    for x in xs:
        total = head
        for i in range(s0, len(beta)):
            total = total + x[i] * beta[i]
        out.append(total)
    return out


def _quads_shared(low: list[list[Vec]], xs: list[list[Vec]], s0: int, zero: list[list[bool]]) -> list[Vec]:
    """|L^-1 x|^2 for every x of ``xs`` (``_forward`` then ``_dot``: the same operations), whose
    first ``s0`` entries are the same for all: those rows solved once, and a later row's sum over
    them once for all the x whose entry there is zero (``zero[a][i - s0]``: x_a's is 0)."""
    if not s0:
        return [_dot(z, z) for z in (_forward(low, x) for x in xs)]
    p = len(xs[0])
    head = _forward(low, xs[0][:s0])
    hh = _dot(head, head)
    at_zero: dict[int, Vec] = {}
    out = []
    for a, x in enumerate(xs):
        z, q = list(head), hh
        for i in range(s0, p):
            flat = zero[a][i - s0]
            if flat and i in at_zero:
                t = at_zero[i]
            else:
                t = x[i]
                for k in range(s0):
                    t = t - low[i][k] * head[k]
                if flat:
                    at_zero[i] = t
            for k in range(s0, i):
                t = t - low[i][k] * z[k]
            z.append(t / low[i][i])
            q = q + z[i] * z[i]
        out.append(q)
    return out
