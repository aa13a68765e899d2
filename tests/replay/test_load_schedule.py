"""The load generator's player schedule, and why the earlier rotation produced 409s.

The earlier generator sent cycle i to slot ``i % players`` on day ``i // players``, on schedule,
whether or not that slot's previous cycle had been answered. When a cycle's latency exceeded
``players / rate`` (a saturated ramp step, an overload step, a stall of the shared machine) or
two requests were reordered on their way, the player's later date was decided first and the
earlier one got 409 ``date_before_latest``, which the service documents: decisions are made in
calendar order. ``Schedule`` gives each cycle a player with no cycle in flight.
"""

from __future__ import annotations

import datetime as dt
import heapq
import random

import pytest

from sim.load import HORIZON, START, LoadOptions, Schedule


def _service_409s(arrivals: list[tuple[float, str, str]]) -> int:
    """The service's rule on next-arm, in processing order: a date before the player's latest is
    refused (409 date_before_latest); the same date again is the same decision."""
    latest: dict[str, str] = {}
    refused = 0
    for _, player, date in sorted(arrivals):
        if player in latest and date < latest[player]:
            refused += 1
        else:
            latest[player] = max(date, latest.get(player, date))
    return refused


def _latencies(n: int, seed: int) -> list[float]:
    """Mostly 5 ms, with 2% of requests held 0.5-3 s (a stall, a queue at a saturated step)."""
    rng = random.Random(seed)
    return [rng.uniform(0.5, 3.0) if rng.random() < 0.02 else 0.005 for _ in range(n)]


def test_the_old_rotation_sends_a_later_date_while_the_earlier_is_in_flight_and_gets_409() -> None:
    players, rate, n = 200, 400.0, 4000  # a slot comes round every 0.5 s
    lat = _latencies(n, seed=1)
    arrivals = []
    for i in range(n):  # the old _target(i): slot i % players, day i // players
        slot, visit = i % players, i // players
        generation, day = divmod(visit, HORIZON)
        date = (START + dt.timedelta(days=day)).isoformat()
        arrivals.append((i / rate + lat[i], f"g{generation}s{slot}", date))
    assert _service_409s(arrivals) > 0


def test_the_schedule_never_has_two_cycles_of_a_player_in_flight_so_no_409() -> None:
    players, rate, n = 200, 400.0, 4000
    lat = _latencies(n, seed=1)
    sched = Schedule(players, "p")
    done_at: list[tuple[float, int, object]] = []  # (time the cycle ends, i, visit)
    arrivals = []
    for i in range(n):
        now = i / rate
        while done_at and done_at[0][0] <= now:
            _, _, v = heapq.heappop(done_at)
            sched.done(v)  # type: ignore[arg-type]
        v = sched.take()
        arrivals.append((now + lat[i], v.player, v.date))
        heapq.heappush(done_at, (now + lat[i] + 0.002, i, v))  # + the reward
    assert _service_409s(arrivals) == 0
    assert sched.slots >= players  # grown only if every player was busy


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_schedule_dates_advance_per_player_and_ids_are_never_reused(seed: int) -> None:
    rng = random.Random(seed)
    sched = Schedule(7, "x", horizon=5)
    in_flight: list = []
    latest: dict[str, str] = {}
    ids_by_slot: dict[int, list[str]] = {}
    for _ in range(3000):
        if in_flight and (rng.random() < 0.5 or len(in_flight) > 12):
            v = in_flight.pop(rng.randrange(len(in_flight)))
            sched.done(v, reusable=rng.random() > 0.1)
            continue
        v = sched.take()
        assert v.player not in {w.player for w in in_flight}, "two cycles of one player in flight"
        assert v.date > latest.get(v.player, ""), "a date not after the player's latest"
        latest[v.player] = v.date
        assert 0 <= v.day < 5 and v.date == (START + dt.timedelta(days=v.day)).isoformat()
        ids = ids_by_slot.setdefault(v.slot, [])
        if not ids or ids[-1] != v.player:
            assert v.player not in ids, "a retired player id came back"
            ids.append(v.player)
        in_flight.append(v)
    assert sched.in_flight == len(in_flight)
    assert sched.retired > 0 and sched.slots >= 7


def test_schedule_rolls_over_to_a_fresh_player_after_the_horizon_and_after_a_lost_cycle() -> None:
    sched = Schedule(1, "p", horizon=3)
    seen = []
    for _ in range(4):
        v = sched.take()
        seen.append((v.player, v.day))
        sched.done(v)
    assert seen == [("pg0s0", 0), ("pg0s0", 1), ("pg0s0", 2), ("pg1s0", 0)]
    v = sched.take()
    sched.done(v, reusable=False)  # no answer: the server may still act on it
    assert sched.take().player == "pg2s0"
    with pytest.raises(ValueError):
        sched.done(v)


def test_busy_players_grow_the_pool_instead_of_reusing_one_in_flight() -> None:
    sched = Schedule(2, "p")
    a, b, c = sched.take(), sched.take(), sched.take()
    assert len({a.player, b.player, c.player}) == 3 and sched.slots == 3


def test_load_options_accept_one_or_several_overload_multiples() -> None:
    assert LoadOptions(overload=1.5).overload == (1.5,)
    assert LoadOptions(overload=0).overload == ()
    assert LoadOptions(overload=(2, 0, 4)).overload == (2.0, 4.0)
    with pytest.raises(ValueError):
        LoadOptions(generators=3, connections=2)
