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

from app.bandit.estimates import Estimate, PlayerEstimate, PlayerState, State
from app.bandit.mean import MeanOracle
from app.bandit.regression import RegressionOracle

__all__ = ["Estimate", "MeanOracle", "Oracle", "PlayerEstimate", "PlayerState", "RegressionOracle", "State"]

Oracle = MeanOracle | RegressionOracle
