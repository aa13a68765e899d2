from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from app.bandit import decision_uniforms, player_keys


def test_keys_depend_on_seed_and_player_only() -> None:
    a = player_keys(7, ["0", "1", "alice"])
    b = player_keys(7, ["alice"])
    assert a[2] == b[0]
    assert len(set(a.tolist())) == 3
    assert player_keys(8, ["alice"])[0] != b[0]


def test_uniforms_are_a_function_of_key_and_day() -> None:
    keys = player_keys(1, [str(i) for i in range(1000)])
    c1, p1 = decision_uniforms(keys, 5)
    c2, p2 = decision_uniforms(keys[::-1].copy(), 5)
    np.testing.assert_array_equal(c1, c2[::-1])
    np.testing.assert_array_equal(p1, p2[::-1])
    c3, _ = decision_uniforms(keys, 6)
    assert not np.array_equal(c1, c3)


def test_uniforms_look_uniform_and_independent() -> None:
    keys = player_keys(2, [str(i) for i in range(50_000)])
    coin, pick = decision_uniforms(keys, 3)
    nxt, _ = decision_uniforms(keys, 4)
    for u in (coin, pick):
        assert ((u >= 0) & (u < 1)).all()
        assert stats.kstest(u, "uniform").pvalue > 1e-4
    for other in (pick, nxt):
        assert abs(np.corrcoef(coin, other)[0, 1]) < 5 / np.sqrt(coin.size)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        player_keys(-1, ["a"])
    with pytest.raises(ValueError):
        decision_uniforms(player_keys(0, ["a"]), -1)
