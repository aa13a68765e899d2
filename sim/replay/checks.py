"""The core's recomputation of a replay's decisions (``core_check``) and the replay's reward
summary (``summarize``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from app.bandit import REASONS, Policy, player_keys
from sim.replay.runner import CellReplay

__all__ = ["core_check", "summarize"]

FloatArray = npt.NDArray[np.float64]


def core_check(result: CellReplay) -> tuple[int, list[str]]:
    """Recompute every decision with the core from what the service knew when it was asked.

    The state for study day t is the core's ``fold`` of the player's earlier decisions with the
    rewards the client had posted before asking (``known_before``); the draws are
    ``Policy.draws(player_keys(seed, [player]), t)``; a pooled decision uses the prior of the
    snapshot the service says it used (the snapshot's own content is checked against the engine
    by ``compare_with_engine``). A decision matches when the arm, the
    propensity, every arm's probability (bit for bit) and the reason agree. A contextual cell's
    decisions are recomputed with each decision's context as sent (and stored), encoded as the
    service encodes it (``Policy.encode_context``). Returns (decisions, mismatches).
    """
    policy = Policy(result.cell.config)
    mismatches: list[str] = []
    total = 0
    for j, log in enumerate(result.logs):
        pid = str(result.run_ids[j])
        keys = player_keys(result.seed, [pid])
        states = _prefix_states(policy, log)
        for t, dec in enumerate(log):
            state = policy.rows(states, np.array([t]))
            prior = result.prior_of(dec.prior_snapshot_id) if result.pooled else None
            today = (np.array([policy.encode_context(dec.context)], dtype=np.float64)
                     if policy.contextual else None)
            want = policy.decide(state, t + 1, *policy.draws(keys, t + 1), prior=prior, context=today)
            assert want.probabilities is not None and want.propensity is not None
            total += 1
            probabilities = tuple(want.probabilities[0].tolist())
            reason = REASONS[int(want.reason[0])]
            if (
                int(want.arms[0]) != dec.arm
                or not np.isclose(float(want.propensity[0]), dec.propensity, rtol=1e-12, atol=0)
                or dec.probabilities != probabilities  # every entry bit for bit
                or dec.reason != reason
            ):
                mismatches.append(
                    f"player {pid} day {t + 1}: service arm {dec.arm} p={dec.propensity} "
                    f"probabilities={dec.probabilities} reason={dec.reason}, core arm {int(want.arms[0])} "
                    f"p={float(want.propensity[0])} probabilities={probabilities} reason={reason}"
                )
    return total, mismatches


def _prefix_states(policy: Policy, log: list[Any]) -> Any:
    """The core's state before each of a player's decisions, as one batch (row t: the state for
    study day t + 1): every prefix folded at once, row t holding the first t days with the rewards
    known before decision t and its later days as not observed (a day without a reward leaves the
    state as it is, so the row is the fold of the prefix alone; core_check's bit-for-bit
    comparison with the service would show it otherwise)."""
    n = len(log)
    width = max(n - 1, 0)
    arms = np.tile(np.array([d.arm for d in log[:width]], dtype=np.int64), (n, 1))
    steps = np.array([0.0 if d.steps is None else float(d.steps) for d in log[:width]])
    observed = np.zeros((n, width), dtype=bool)
    for t, dec in enumerate(log):
        observed[t, :t] = np.array(dec.known_before, dtype=bool)
    rewards = np.where(observed, steps[None, :], 0.0)
    cols = None
    if policy.contextual:
        days = np.array([policy.encode_context(d.context) for d in log[:width]], dtype=np.float64)
        cols = np.broadcast_to(days.reshape(1, width, policy.context_columns),
                               (n, width, policy.context_columns)).copy()
    return policy.fold(arms, rewards, observed, cols)


def summarize(rewards: FloatArray, last: int = 7) -> dict[str, float]:
    """Overall and last-``last``-days average reward with standard errors over players.

    ``rewards``: (horizon, n_players), NaN where no reward. A player's average is over their
    rewarded days; the figure is the mean over players and its SE is the players' standard
    deviation over sqrt(n) (players are independent, days within a player are not).
    """
    def mean_se(x: FloatArray) -> tuple[float, float]:
        per_player = np.nanmean(x, axis=0) if x.size else np.array([])
        per_player = per_player[~np.isnan(per_player)]
        if per_player.size == 0:
            return float("nan"), float("nan")
        se = float(per_player.std(ddof=1) / np.sqrt(per_player.size)) if per_player.size > 1 else float("nan")
        return float(per_player.mean()), se

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # players without any reward in a window
        overall, overall_se = mean_se(rewards)
        last7, last7_se = mean_se(rewards[-last:])
    return {"overall": overall, "overall_se": overall_se, "last7": last7, "last7_se": last7_se}
