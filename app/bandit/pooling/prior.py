"""The population prior (``Prior``, what a snapshot stores) and priors per row of a batch
(``PriorBatch``, the form ``posterior`` and the policy take)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from app.bandit.config import BanditConfig
from app.bandit.contextual import regression_oracle
from app.bandit.estimates import BoolArray

__all__ = ["Prior", "PriorBatch", "as_batch"]


@dataclass(frozen=True)
class Prior:
    """A population prior: what a snapshot stores.

    ``params``: the estimated parameters, JSON types only (``"oracle"`` names the oracle kind;
    mean oracle: per-arm lists ``mean`` (m_a), ``tau2``, ``mean_var`` (V_a), ``sigma2``,
    ``players`` (k_a), and for the "effects" model ``"model": "effects"`` and the players' level
    variance ``level_var`` (a float); regression oracle: per-coefficient lists ``coef`` (b_j), ``tau2``,
    ``coef_var`` (V_j) in the oracle's scaled units, and ``sigma2``, ``players`` (k)).
    ``players``: players that contributed; ``observations``: their observed rewards.
    """

    params: dict[str, Any]
    players: int
    observations: int

    def to_json(self) -> str:
        """Canonical JSON (sorted keys); floats as their shortest round-tripping repr, so
        ``Prior.from_json(p.to_json()) == p`` with the same bits."""
        body = {"params": self.params, "players": self.players, "observations": self.observations}
        return json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)

    @classmethod
    def from_json(cls, text: str | bytes) -> Prior:
        body = json.loads(text)
        return cls(body["params"], int(body["players"]), int(body["observations"]))


# --- priors per row -----------------------------------------------------------------------------


@dataclass(frozen=True)
class PriorBatch:
    """Priors per row of a batch: ``arrays`` with a leading axis of 1 (one prior for every row)
    or the batch's n; ``usable`` (1 or n,) False for a row without a prior (it decides unpooled).
    """

    oracle: str
    arrays: dict[str, Any]
    usable: BoolArray
    model: str = "levels"

    @cached_property
    def row(self) -> dict[str, Any]:
        """Row 0's arrays as Python floats and ints (lists per arm / coefficient), for
        ``posterior_one``; computed once per batch (the service caches a snapshot's batch)."""
        return {key: v[0].tolist() for key, v in self.arrays.items()}

    def rows(self, idx: Any) -> PriorBatch:
        """The priors of the rows ``idx`` (a batch-wide prior, leading axis 1, stays as it is)."""
        if self.usable.shape[0] == 1:
            return self
        return PriorBatch(self.oracle, {k: v[idx] for k, v in self.arrays.items()}, self.usable[idx], self.model)

    @classmethod
    def of(cls, config: BanditConfig, priors: Sequence[Prior | None], repeat: int = 1) -> PriorBatch:
        """Row r gets ``priors[r // repeat]`` (None: no prior, the row decides unpooled)."""
        kind = config.oracle.kind
        model = _model(config)
        vectors: tuple[str, ...]
        scalars: tuple[str, ...]
        if kind == "mean":
            width, vectors, scalars = config.n_arms, ("mean", "tau2", "mean_var", "sigma2", "players"), ()
            if model != "levels":
                scalars = ("level_var",)
        else:
            width = regression_oracle(config.oracle, config.arm_values).n_coef  # type: ignore[arg-type]
            vectors, scalars = ("coef", "tau2", "coef_var"), ("sigma2", "players")
        rows: dict[str, list[Any]] = {key: [] for key in (*vectors, *scalars)}
        for prior in priors:
            params = {} if prior is None else prior.params
            if prior is not None and params.get("oracle") != kind:
                raise ValueError(f"a prior of the {params.get('oracle')!r} oracle for a {kind!r} oracle")
            if prior is not None and kind == "mean" and params.get("model", "levels") != model:
                raise ValueError(f"a prior of the {params.get('model', 'levels')!r} model for the {model!r} model")
            for key in vectors:
                value = params.get(key, [0] * width)
                if len(value) != width:
                    raise ValueError(f"prior {key!r} has {len(value)} entries, the config {width}")
                rows[key].append(value)
            for key in scalars:
                rows[key].append(params.get(key, 0))
        arrays = {key: np.repeat(np.array(v, dtype=np.int64 if key == "players" else np.float64), repeat, axis=0)
                  for key, v in rows.items()}
        usable = np.repeat(np.array([p is not None for p in priors], dtype=bool), repeat)
        if kind == "regression":
            with np.errstate(divide="ignore", invalid="ignore"):
                spread = arrays["tau2"] + arrays["coef_var"]
                arrays["lam"] = np.where(usable[:, None], arrays["sigma2"][:, None] / np.where(
                    usable[:, None], spread, 1.0), 0.0)
        return cls(kind, arrays, usable, model)


def _model(config: BanditConfig) -> str:
    """The pooling model of the config: its ``PoolingConfig.model`` for the mean oracle, "levels"
    without pooling (a prior passed to an unpooled config) or for the regression oracle."""
    if config.oracle.kind != "mean" or config.pooling is None:
        return "levels"
    return config.pooling.model


def as_batch(config: BanditConfig, prior: Prior | PriorBatch) -> PriorBatch:
    return prior if isinstance(prior, PriorBatch) else PriorBatch.of(config, [prior])
