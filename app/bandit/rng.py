"""Counter-based randomness: every draw is a pure function of (seed, player, day, purpose).

A decision's random numbers do not depend on any generator state, on the batch a player is
computed in, or on the worker that computes it. So the service deciding day t for player p draws
exactly what the simulation engine draws for the run named p on day t.

The mixing function is SplitMix64's finaliser (Steele, Lea & Flood 2014), applied to a key made
from a BLAKE2b digest of (seed, player id) and a counter made from (day, purpose).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from enum import IntEnum

import numpy as np
import numpy.typing as npt

__all__ = ["Purpose", "decision_uniforms", "player_keys"]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_TWO_POW_M32 = 1.0 / 4294967296.0
_LOW32 = np.uint64(0xFFFFFFFF)


class Purpose(IntEnum):
    """What a draw is for; distinct purposes give independent streams."""

    DECISION = 1


def _mix(z: npt.NDArray[np.uint64]) -> npt.NDArray[np.uint64]:
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def player_keys(seed: int, player_ids: Iterable[str]) -> npt.NDArray[np.uint64]:
    """Per-player 64-bit keys, shape (n_players,).

    ``seed`` is a non-negative integer below 2**63; a player id is any string (the simulation
    engine names run i ``str(i)``).
    """
    if not 0 <= seed < 2**63:
        raise ValueError("seed must be in [0, 2**63)")
    prefix = seed.to_bytes(8, "little")
    keys = [
        int.from_bytes(hashlib.blake2b(prefix + pid.encode(), digest_size=8).digest(), "little")
        for pid in player_ids
    ]
    return np.array(keys, dtype=np.uint64)


def decision_uniforms(
    keys: npt.NDArray[np.uint64], day: int, purpose: Purpose = Purpose.DECISION
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Two independent uniforms in [0, 1) per player for ``day``: (u_coin, u_pick), shape (n,).

    Each has 32 bits of resolution. ``u_coin`` decides explore-or-exploit, ``u_pick`` picks the
    arm (uniformly when exploring, among tied maxima when exploiting, by remaining quota during
    forced exploration).
    """
    if day < 0:
        raise ValueError("day must be >= 0")
    counter = _mix(np.array([(day << 8) | int(purpose)], dtype=np.uint64) * _GOLDEN)
    with np.errstate(over="ignore"):
        h = _mix(keys ^ counter)
    u_coin = (h >> np.uint64(32)).astype(np.float64) * _TWO_POW_M32
    u_pick = (h & _LOW32).astype(np.float64) * _TWO_POW_M32
    return u_coin, u_pick
