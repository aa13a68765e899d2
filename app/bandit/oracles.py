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

The service decides one player per request, where size-1 numpy calls would cost nearly all the
time: ``fold_one`` and ``estimate_one``, next to each batch method, are the single-player path,
on one player's ``PlayerState`` (the keys of ``State``, values as Python ints, floats and lists)
giving a ``PlayerEstimate`` (lists of length K). Each performs its batch
method's operations in the batch method's order, so its numbers are the batch path's bits;
tests/core/test_single_player.py pins every single-player method to its batch counterpart (the
player's row in a batch of several) over random histories and configs.
"""

from __future__ import annotations

import numpy as np

from app.bandit.estimates import BoolArray, Estimate, PlayerEstimate, PlayerState, State
from app.bandit.mean import MeanOracle
from app.bandit.regression import RegressionOracle

__all__ = ["Estimate", "MeanOracle", "Oracle", "PlayerEstimate", "PlayerState", "RegressionOracle", "State",
           "where_rows"]

Oracle = MeanOracle | RegressionOracle


# The state keys stored feature-major, with the batch axis last (the regression oracle's X'X and X'y,
# the contextual one's factor too).
_BATCH_LAST = frozenset({"xtx", "xty", "factor"})


def where_rows(rows: BoolArray, a: State, b: State) -> State:
    """A state whose row i is ``a``'s where ``rows[i]``, else ``b``'s (same oracle, same batch)."""
    out: State = {}
    for key, x in a.items():
        if key in _BATCH_LAST:
            out[key] = np.where(rows, x, b[key])
        else:
            out[key] = np.where(rows.reshape((-1,) + (1,) * (x.ndim - 1)), x, b[key])
    return out
