"""Student's t tables shared by the Thompson strategies: the CDF F_nu by linear interpolation in
``w = z / (1 + |z|)`` (``TABLE + 1`` exact values per degree of freedom) and the quantile Q_nu by
cubic Hermite interpolation per binade (``t_quantile``); ``app.bandit.thompson``'s docstring
describes both and their accuracy. Only exactly rounded operations at lookup time, so a value's
bits do not depend on the batch it is in."""

from __future__ import annotations

import threading

import numpy as np
from scipy import special

from app.bandit.estimates import FloatArray, IntArray

__all__ = ["BINADES", "PER_BINADE", "TABLE", "t_quantile", "warm_quantiles"]

TABLE = 4096


class _Tables:
    """Per degree of freedom nu (row nu), at the TABLE + 1 points of the w grid: F_nu and dF_nu/dw
    (each with its differences to the next point, for linear interpolation), flattened."""

    def __init__(self) -> None:
        empty = np.zeros(0)
        self._data: tuple[FloatArray, FloatArray, FloatArray, FloatArray] = (empty, empty, empty, empty)
        self._rows = 0

    def upto(self, top: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        have = self._rows
        if have > top:
            return self._data
        rows = max(top + 1, 2 * have, 64)
        nu = np.maximum(np.arange(have, rows), 1).astype(np.float64)[:, None]  # the new rows only
        w = np.linspace(-1.0, 1.0, TABLE + 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = _z(w)
            cdf = special.stdtr(nu, z)
            log_pdf = (special.gammaln((nu + 1) / 2) - special.gammaln(nu / 2) - np.log(nu * np.pi) / 2
                       - (nu + 1) / 2 * np.log1p(z * z / nu))
            dens = np.exp(log_pdf) * (1.0 + np.abs(z)) ** 2  # f(z) dz/dw
        cdf[:, 0], cdf[:, -1], cdf[:, TABLE // 2] = 0.0, 1.0, 0.5
        ends = np.where(nu[:, 0] == 1.0, 1.0 / np.pi, 0.0)  # dF/dw at w = -1, 1: Cauchy 1/pi, else 0
        dens[:, 0], dens[:, -1] = ends, ends
        new = (cdf[:, :-1].ravel(), np.diff(cdf, axis=1).ravel(), dens[:, :-1].ravel(), np.diff(dens, axis=1).ravel())
        data = tuple(np.concatenate([old, part]) for old, part in zip(self._data, new, strict=True))
        assert len(data) == 4
        self._data, self._rows = data, rows  # type: ignore[assignment]  # a reader may see new data with the old count: fine
        return data


_TABLES = _Tables()


BINADES = 32  # v = min(u, 1 - u) in [2**-33, 1/2]: the posterior uniforms' range
PER_BINADE = 64
_ROW = BINADES * (PER_BINADE + 1)


class _Quantiles:
    """Per degree of freedom met (rows built on demand, in any order): the t quantile and its slope
    in the grid's cell coordinate at the ``PER_BINADE + 1`` points of each binade, flattened."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        empty = np.zeros(0)
        # (row of each dof or -1, quantiles, slopes): replaced whole, so readers need no lock
        self._data: tuple[IntArray, FloatArray, FloatArray] = (np.full(1, -1, dtype=np.int64), empty, empty)

    def rows(self, dof: IntArray) -> tuple[IntArray, FloatArray, FloatArray]:
        """(row index of each ``dof`` entry, quantile table, slope table); dof >= 1."""
        row_of, q, d = self._data
        if not dof.size:
            return dof, q, d
        if int(dof.max()) < row_of.size:
            rows = row_of.take(dof)
            if int(rows.min()) >= 0:
                return rows, q, d
        with self._lock:
            self._data = self._grow(np.unique(dof))
        row_of, q, d = self._data
        return row_of.take(dof), q, d

    def warm(self, top: int) -> None:
        """Build the rows of every dof in 1..top now (e.g. before forking workers)."""
        with self._lock:
            self._data = self._grow(np.arange(1, top + 1))

    def _grow(self, wanted: IntArray) -> tuple[IntArray, FloatArray, FloatArray]:
        row_of, q, d = self._data
        if int(wanted.max()) >= row_of.size:
            row_of = np.concatenate([row_of, np.full(int(wanted.max()) + 1 - row_of.size, -1, dtype=np.int64)])
        new = [int(nu) for nu in wanted if row_of[nu] < 0]
        if not new:
            return row_of, q, d
        row_of = row_of.copy()
        first = q.size // _ROW
        row_of[new] = np.arange(first, first + len(new))
        nu = np.array(new, dtype=np.float64)[:, None, None]
        e = -(np.arange(BINADES, dtype=np.float64)[None, :, None] + 1.0)
        v = (0.5 + np.arange(PER_BINADE + 1)[None, None, :] / (2 * PER_BINADE)) * np.exp2(e)
        quant = special.stdtrit(nu, v)
        log_pdf = (special.gammaln((nu + 1) / 2) - special.gammaln(nu / 2) - np.log(nu * np.pi) / 2
                   - (nu + 1) / 2 * np.log1p(quant * quant / nu))
        slope = np.exp(-log_pdf) * np.exp2(e) / (2 * PER_BINADE)  # dQ/dv * dv/d(cell coordinate)
        quant[:, 0, -1] = 0.0  # v = 1/2
        return row_of, np.concatenate([q, quant.ravel()]), np.concatenate([d, slope.ravel()])


_QUANTILES = _Quantiles()


def warm_quantiles(top: int) -> None:
    """Build the quantile rows of every dof in 1..top now (a process about to fork workers)."""
    _QUANTILES.warm(top)


_BELOW_HALF = 0.5 - 2.0**-54  # the largest float below 1/2; Q there is -1.4e-16 (|Q| < 1e-15 for any dof)


def t_quantile(u: FloatArray, dof: IntArray) -> FloatArray:
    """Student's t quantile Q_dof(u) for u in [2**-33, 1 - 2**-33] (elementwise; dof >= 1 of u's
    shape): the interpolation of the module docstring."""
    shape = u.shape
    flat = u.ravel()
    rows, q, d = _QUANTILES.rows(dof.ravel())
    # v = min(u, 1 - u) just below 1/2 at most, so that it lies in a binade of the grid
    m, e = np.frexp(np.minimum(np.minimum(flat, 1.0 - flat), _BELOW_HALF))
    pos = (m - 0.5) * (2 * PER_BINADE)
    j = pos.astype(np.int64)
    t = pos - j
    idx = rows * _ROW - (PER_BINADE + 1) * (e + 1) + j  # binade -1 - e
    t2 = t * t
    t3 = t2 * t
    h01 = 3.0 * t2 - 2.0 * t3
    z = ((1.0 - h01) * q.take(idx) + (t3 - 2.0 * t2 + t) * d.take(idx)
         + h01 * q.take(idx + 1) + (t3 - t2) * d.take(idx + 1))
    return np.where(flat > 0.5, -z, z).reshape(shape)


def _z(w: FloatArray) -> FloatArray:
    """The map from w in [-1, 1] to the real line: z = w / (1 - |w|) (odd; a kink at 0)."""
    return w / (1.0 - np.abs(w))


def _w(z: FloatArray) -> FloatArray:
    """Its inverse, w = z / (1 + |z|), for any z but NaN (+-inf gives +-1)."""
    z = np.clip(z, -1e300, 1e300)
    return z / (1.0 + np.abs(z))


def _lookup(value: FloatArray, step: FloatArray, dof: IntArray, w: FloatArray) -> FloatArray:
    """A table's linear interpolation at w in [-1, 1] (dof broadcasts against w)."""
    pos = (w + 1.0) * (TABLE / 2)
    j = np.minimum(pos.astype(np.int64), TABLE - 1)
    idx = dof * TABLE + j
    return value.take(idx) + (pos - j) * step.take(idx)
