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
from functools import lru_cache

import numpy as np
import numpy.typing as npt

__all__ = [
    "Purpose",
    "decision_uniform_pair",
    "decision_uniforms",
    "player_key",
    "player_keys",
    "posterior_uniform_list",
    "posterior_uniforms",
]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_TWO_POW_M32 = 1.0 / 4294967296.0
_LOW32 = np.uint64(0xFFFFFFFF)
_MASK64 = (1 << 64) - 1


class Purpose(IntEnum):
    """What a draw is for; distinct purposes give independent streams."""

    DECISION = 1
    # Thompson sampling's posterior draws: purpose POSTERIOR + j gives the draws of arms 2j and
    # 2j + 1 (two 32-bit uniforms per hash), for j < MAX_ARMS / 2.
    POSTERIOR = 2
    # An offline plan's draws (app.bandit.plans): PLAN the pair, PLAN_POSTERIOR + j the posterior
    # draws as POSTERIOR + j, so a plan is reproducible and independent of the live decisions'.
    PLAN = 2 + 32
    PLAN_POSTERIOR = 2 + 32 + 1
    # The simulators' field realities (sim.field): FIELD the pair (delivery, offline spell start),
    # FIELD_ARMS + j the per-arm availability uniforms of arms 2j and 2j + 1.
    FIELD = 2 + 32 + 1 + 32
    FIELD_ARMS = 2 + 32 + 1 + 32 + 1


_POSTERIOR_HASHES = 32  # purposes 2..33: uniforms for up to 64 arms


def _mix(z: npt.NDArray[np.uint64]) -> npt.NDArray[np.uint64]:
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def _key(prefix: bytes, player_id: str) -> int:
    return int.from_bytes(hashlib.blake2b(prefix + player_id.encode(), digest_size=8).digest(), "little")


def _seed_prefix(seed: int) -> bytes:
    if not 0 <= seed < 2**63:
        raise ValueError("seed must be in [0, 2**63)")
    return seed.to_bytes(8, "little")


def player_keys(seed: int, player_ids: Iterable[str]) -> npt.NDArray[np.uint64]:
    """Per-player 64-bit keys, shape (n_players,).

    ``seed`` is a non-negative integer below 2**63; a player id is any string (the simulation
    engine names run i ``str(i)``).
    """
    prefix = _seed_prefix(seed)
    return np.array([_key(prefix, pid) for pid in player_ids], dtype=np.uint64)


def player_key(seed: int, player_id: str) -> int:
    """One player's key as a Python int: ``int(player_keys(seed, [player_id])[0])``."""
    return _key(_seed_prefix(seed), player_id)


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


def posterior_uniforms(
    keys: npt.NDArray[np.uint64], day: int, k: int, purpose: Purpose = Purpose.POSTERIOR
) -> npt.NDArray[np.float64]:
    """K independent uniforms in (0, 1) per player for ``day``, shape (n, k): the uniforms of
    Thompson sampling's posterior draws (one per arm), independent of ``decision_uniforms``.

    Arm 2j takes the high and arm 2j + 1 the low 32 bits of the hash for purpose POSTERIOR + j;
    a 32-bit integer x gives ``(x + 0.5) / 2**32``, so neither 0 nor 1 (nor 1/2) occurs.
    """
    if day < 0:
        raise ValueError("day must be >= 0")
    if not 1 <= k <= 2 * _POSTERIOR_HASHES:
        raise ValueError(f"k must be in 1..{2 * _POSTERIOR_HASHES}")
    out = np.empty((keys.shape[0], k))
    for j in range((k + 1) // 2):
        counter = _mix(np.array([(day << 8) | (int(purpose) + j)], dtype=np.uint64) * _GOLDEN)
        with np.errstate(over="ignore"):
            h = _mix(keys ^ counter)
        out[:, 2 * j] = ((h >> np.uint64(32)).astype(np.float64) + 0.5) * _TWO_POW_M32
        if 2 * j + 1 < k:
            out[:, 2 * j + 1] = ((h & _LOW32).astype(np.float64) + 0.5) * _TWO_POW_M32
    return out


# --- one player on Python ints -----------------------------------------------------------------
# SplitMix64 on Python ints reduced mod 2**64 is exactly numpy's wrapping uint64 arithmetic, and
# a 32-bit integer times 2**-32 is exact in both; tests/core/test_single_player.py pins
# decision_uniform_pair to decision_uniforms.


def _mix_int(z: int) -> int:
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return z ^ (z >> 31)


@lru_cache(maxsize=4096)
def _counter(day: int, purpose: int) -> int:
    """The (day, purpose) counter both paths mix the key with; the same for every player."""
    base = (day << 8) | purpose
    if base > _MASK64:
        raise OverflowError("day too large for a uint64 counter")  # as numpy refuses it
    return _mix_int((base * 0x9E3779B97F4A7C15) & _MASK64)


def decision_uniform_pair(key: int, day: int, purpose: Purpose = Purpose.DECISION) -> tuple[float, float]:
    """``decision_uniforms`` for one player whose key is the int ``key``: (u_coin, u_pick) floats.

    Mirrors ``decision_uniforms`` bit for bit (see above) at a fraction of its cost.
    """
    if day < 0:
        raise ValueError("day must be >= 0")
    h = _mix_int(key ^ _counter(day, int(purpose)))
    return (h >> 32) * _TWO_POW_M32, (h & 0xFFFFFFFF) * _TWO_POW_M32


def posterior_uniform_list(key: int, day: int, k: int, purpose: Purpose = Purpose.POSTERIOR) -> list[float]:
    """``posterior_uniforms`` for one player whose key is the int ``key``: a list of k floats."""
    if day < 0:
        raise ValueError("day must be >= 0")
    if not 1 <= k <= 2 * _POSTERIOR_HASHES:
        raise ValueError(f"k must be in 1..{2 * _POSTERIOR_HASHES}")
    out: list[float] = []
    for j in range((k + 1) // 2):
        h = _mix_int(key ^ _counter(day, int(purpose) + j))
        out.append(((h >> 32) + 0.5) * _TWO_POW_M32)
        out.append(((h & 0xFFFFFFFF) + 0.5) * _TWO_POW_M32)
    return out[:k]
