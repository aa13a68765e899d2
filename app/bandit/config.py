"""Typed, frozen, validated configurations for strategies, oracles and whole bandits.

Every config carries a ``kind`` tag; the unions below are discriminated on it, so an API body,
a CLI option, a stored experiment and a simulation spec all validate through the same models.
Bounds are declared on the fields; an invalid config raises ``pydantic.ValidationError`` naming
the field.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

__all__ = [
    "MAX_ABS_ARM_VALUE",
    "MAX_ARMS",
    "MAX_CORRELATED_ARMS",
    "MAX_FORCED_PULLS",
    "MIN_ARMS",
    "BanditConfig",
    "ContextFeature",
    "EDecrConfig",
    "EGreedyConfig",
    "KnowledgeGradientConfig",
    "MeanOracleConfig",
    "OracleConfig",
    "PoolingConfig",
    "RegressionOracleConfig",
    "StrategyConfig",
    "ThompsonConfig",
    "UCB1Config",
    "UCBTConfig",
]


# A bandit's limits, declared here only; the API's schemas (app.schemas.experiments) use them.
MIN_ARMS, MAX_ARMS = 2, 64
MAX_CORRELATED_ARMS = 6  # Thompson over indicator arm effects (app.bandit.cubature.MAX_ARMS)
MAX_ABS_ARM_VALUE = 1e9
MAX_FORCED_PULLS = 1000


class _Config(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


def _kind_required(schema: dict[str, Any]) -> None:
    """``kind`` is the unions' discriminator: a request must send it (OpenAPI: the discriminator's
    property is required), though a config built in code may leave it to its default."""
    if "kind" in schema.get("properties", {}):
        schema["required"] = ["kind", *(r for r in schema.get("required", []) if r != "kind")]


class _StrictConfig(_Config):
    """Strategy and oracle parameters: no coercion (``true`` is not 1, ``"0.1"`` is not 0.1)."""

    model_config = ConfigDict(strict=True, json_schema_extra=_kind_required)


# --- strategies -------------------------------------------------------------------------------


class EGreedyConfig(_StrictConfig):
    """epsilon-greedy: explore (uniform arm) with probability ``epsilon``, else the best estimate."""

    kind: Literal["egreedy"] = "egreedy"
    epsilon: float = Field(0.1, ge=0.0, le=1.0)


class EDecrConfig(_StrictConfig):
    """epsilon-decreasing: explore with probability ``1 / t**epsilon``, t the 1-based study day."""

    kind: Literal["edecr"] = "edecr"
    epsilon: float = Field(1.0, ge=0.0, le=10.0)


class UCB1Config(_StrictConfig):
    """UCB1: ``mean_a + c * sqrt(2 ln t / n_a)``, t the 1-based study day."""

    kind: Literal["ucb1"] = "ucb1"
    c: float = Field(1.0, ge=0.0, le=1e12)


class UCBTConfig(_StrictConfig):
    """UCBT: ``mean_a + t* * s_a / sqrt(n_a)``, t* the one-sided Student-t critical value.

    ``t*`` has ``n_a - 1`` degrees of freedom (for the mean oracle) and is replaced by the
    standard normal quantile beyond ``normal_beyond_df`` degrees of freedom (the paper: 2.326
    beyond 200 at 99%). Each arm is pulled ``min_pulls`` times before the policy engages.
    """

    kind: Literal["ucbt"] = "ucbt"
    confidence: float = Field(0.99, gt=0.5, lt=1.0)
    normal_beyond_df: int = Field(200, ge=1, le=100_000)
    min_pulls: int = Field(2, ge=2, le=1000)


class ThompsonConfig(_StrictConfig):
    """Thompson sampling: the arm is drawn with the posterior probability that it is the best.

    Over the mean oracle each arm's mean has an independent Student-t posterior (sample mean,
    ``scale * s_a / sqrt(n_a)``, n_a - 1 degrees of freedom); over the regression oracle the
    coefficients have the flat-prior multivariate-t posterior (``scale`` times its standard
    errors), and as the arms differ only in the O_a term the best arm is decided by the sign of
    its coefficient (see ``app.bandit.thompson``; with context, of today's gamma = beta_O +
    sum_j c_j beta_Oj, docs/context.md; with indicator arm effects, the arms' draws are jointly
    multivariate t, ``app.bandit.cubature``, at most 6 arms). ``scale`` widens (> 1) or narrows (< 1) the
    posterior. Each arm is pulled ``min_pulls`` times before the policy engages (2 makes every
    arm's t posterior proper).
    """

    kind: Literal["thompson"] = "thompson"
    scale: float = Field(1.0, gt=0.0, le=1e6)
    min_pulls: int = Field(2, ge=2, le=1000)


class KnowledgeGradientConfig(_StrictConfig):
    """The knowledge gradient for a known horizon (``app.bandit.strategies.KnowledgeGradient``).

    Score ``value_a + (horizon - t) * KG_a``: the arm's estimate plus what one more observation
    of it is expected to add to the best estimate, once for every study day left after today
    (t the 1-based day). KG_a = s~_a f(-|value_a - max_{b != a} value_b| / s~_a), with
    f(z) = z Phi(z) + phi(z) and s~_a = stderr_a^2 / sqrt(stderr_a^2 + noise_a^2), the standard
    deviation of the change one observation makes to the arm's estimate (noise_a: one
    observation's standard deviation). Exploration therefore fades as the study's end nears and
    stops on its last day (the arm with the best estimate). Deterministic: the decision's
    distribution is the argmax's (ties shared), exact.

    ``pulls`` > 1 (KG(*), Frazier and Powell 2010): the bonus is the best, over m = 1, 2, 4, ...
    up to ``pulls`` (and the days left), of (days left after the m observations) / m times the
    gain of m observations at once (s~ with noise_a^2 / m): one observation of a noisy arm may be
    worth nothing while a few are worth their cost, which the one-step gradient cannot see.
    ``pulls`` 1 is the one-step score above, bit for bit.

    ``pilot_day``: on the player's study day ``pilot_day`` the arm is uniformly random (the
    explore probability is 1, so the logged distribution is exact), a randomized pilot pull that
    lets the prior estimate how far players' arm effects spread (``PoolingConfig.coefficients``
    "residuals" reads the spread from such pulls' contrasts); None (the default): no pilot.
    """

    kind: Literal["kg"] = "kg"
    horizon: int = Field(70, ge=1, le=100_000)
    pulls: int = Field(1, ge=1, le=100_000)
    pilot_day: int | None = Field(None, ge=1, le=100_000)


StrategyConfig = Annotated[
    EGreedyConfig | EDecrConfig | UCB1Config | UCBTConfig | ThompsonConfig | KnowledgeGradientConfig,
    Field(discriminator="kind"),
]


# --- oracles ----------------------------------------------------------------------------------


class MeanOracleConfig(_StrictConfig):
    """Per-arm sample mean and sample variance of the observed rewards."""

    kind: Literal["mean"] = "mean"


class ContextFeature(_StrictConfig):
    """A feature of the day's context, declared by the experiment (docs/context.md).

    ``kind``: ``"numeric"`` (a number within ``[low, high]``, entering the model as itself),
    ``"binary"`` (true / false, as 1 / 0) or ``"categorical"`` (one of ``levels``, as one 0/1
    column per level but the first). ``missing``: what a value not given means: ``"indicator"``
    (the feature's columns are 0 and an extra 0/1 column says "missing"), or a default value of
    the feature's kind (a number in range, a bool, a level).
    """

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")
    kind: Literal["numeric", "binary", "categorical"]
    low: float | None = Field(None, ge=-1e9, le=1e9)
    high: float | None = Field(None, ge=-1e9, le=1e9)
    levels: tuple[Annotated[str, Field(min_length=1, max_length=64)], ...] | None = Field(
        None, max_length=32, strict=False)
    missing: float | bool | str = "indicator"

    @model_validator(mode="after")
    def _consistent(self) -> ContextFeature:
        numeric, categorical = self.kind == "numeric", self.kind == "categorical"
        if numeric != (self.low is not None and self.high is not None) or (
                not numeric and (self.low is not None or self.high is not None)):
            raise ValueError(f"feature {self.name!r}: low and high are required for a numeric feature, and only for it")
        if numeric and not self.low < self.high:  # type: ignore[operator]
            raise ValueError(f"feature {self.name!r}: low must be below high")
        if categorical != (self.levels is not None):
            raise ValueError(f"feature {self.name!r}: levels are required for a categorical feature, and only for it")
        if self.levels is not None and (len(self.levels) < 2 or len(set(self.levels)) != len(self.levels)):
            raise ValueError(f"feature {self.name!r}: at least two distinct levels")
        m = self.missing
        if m == "indicator" and isinstance(m, str):
            return self
        ok = (
            (numeric and isinstance(m, float | int) and not isinstance(m, bool) and self.low <= m <= self.high)  # type: ignore[operator]
            or (self.kind == "binary" and isinstance(m, bool))
            or (categorical and isinstance(m, str) and m in (self.levels or ()))
        )
        if not ok:
            raise ValueError(f"feature {self.name!r}: missing must be \"indicator\" or a valid value of the feature")
        return self


class RegressionOracleConfig(_StrictConfig):
    """The paper's regression oracle (Section IV-A).

    An OLS fit over all past observations of ``reward ~ [1] + lag_1..lag_m + O_a``, where lag_i
    is the i-th most recent *observed* reward of any arm and O_a the value of the arm pulled;
    the estimate for arm a is the fit evaluated at today's lags and O_a.

    Open choices the paper leaves (see docs/reproduction.md):

    - ``intercept``: include a constant column. The paper's Eq. (6) has none; without it the fit
      cannot tell the reward level from the arm effect (all O_a <= 0), so the default is True.
    - ``padding``: rows whose m lags are not all available yet (the first m observations):
      ``"zero"`` fills the missing lags with 0, ``"skip"`` leaves such rows out of the fit.
    - ``underdetermined``: what is estimated while the normal matrix is not positive definite
      or there are no more rows than coefficients: ``"mean"`` uses the per-arm means (as a
      least-squares routine refusing an underdetermined fit would), ``"min_norm"`` uses the
      minimum-norm least-squares solution.
    - ``ridge``: an L2 penalty on every coefficient but the intercept, in scaled units (0 = OLS).
      With a positive penalty the fit is used as soon as its matrix is positive definite.
    - ``scale``: rewards and lags are divided by this before the fit, for conditioning only
      (OLS predictions do not depend on it; ridge and min-norm solutions do).

    Context (docs/context.md): ``context`` declares the day's features, which enter the model
    as main effects after the lags; ``arm_effects`` is ``"value"`` (the single O_a column) or
    ``"indicator"`` (one 0/1 column per arm but ``reference_arm``, the first by default, so that
    any arm can be best; the intercept is then the reference arm's level, and a player's
    coefficients are identified from its own rows once it has pulled the reference arm: with
    pooling, the arm most players will play, docs/pooling.md);
    ``interactions`` names context features whose columns multiply the arm column(s) (effect
    moderation). With none of the three the oracle is the paper's, bit for bit.
    """

    kind: Literal["regression"] = "regression"
    lags: int = Field(7, ge=0, le=60)
    intercept: bool = True
    padding: Literal["zero", "skip"] = "zero"
    underdetermined: Literal["mean", "min_norm"] = "mean"
    ridge: float = Field(0.0, ge=0.0, le=1e9)
    scale: float = Field(10_000.0, gt=0.0, le=1e12)
    context: tuple[ContextFeature, ...] = Field((), max_length=16, strict=False)
    arm_effects: Literal["value", "indicator"] = "value"
    reference_arm: int = Field(0, ge=0, lt=MAX_ARMS)
    interactions: tuple[Annotated[str, Field(strict=True)], ...] = Field((), max_length=16, strict=False)

    @model_validator(mode="after")
    def _context_names(self) -> RegressionOracleConfig:
        names = [f.name for f in self.context]
        if len(set(names)) != len(names):
            raise ValueError("context feature names must be distinct")
        unknown = [n for n in self.interactions if n not in names]
        if unknown or len(set(self.interactions)) != len(self.interactions):
            raise ValueError(f"interactions must name distinct context features (unknown: {unknown})")
        return self

    @model_validator(mode="after")
    def _reference_with_indicators(self) -> RegressionOracleConfig:
        if self.reference_arm and self.arm_effects != "indicator":
            raise ValueError("reference_arm applies to arm_effects=indicator only")
        return self

    @property
    def contextual(self) -> bool:
        """Whether the model differs from the paper's (context, indicator arm effects or interactions)."""
        return bool(self.context) or self.arm_effects != "value" or bool(self.interactions)


OracleConfig = Annotated[MeanOracleConfig | RegressionOracleConfig, Field(discriminator="kind")]


# --- learning across players ------------------------------------------------------------------


class PoolingConfig(_StrictConfig):
    """Partial pooling across players by empirical Bayes (``app.bandit.pooling``).

    A prior (the population mean and between-player spread of each arm's mean reward, or of each
    regression coefficient) is estimated from the experiment's players and combined with the
    player's own observations; every strategy then uses the posterior's value, stderr and degrees
    of freedom in place of the oracle's.

    ``model`` (mean oracle; the regression oracle has one model): ``"levels"``, each player's
    level is its own observations' (docs/pooling.md, "The model"), or ``"effects"``, a level and
    an effect per arm are both random effects whose variances are estimated, and the player's
    posterior splits what its observations of an arm say between its level (shared by all its
    arms) and that arm's own effect ("Personalization" in docs/pooling.md). Under "levels" a
    player who pulls one arm reads everything it sees as its level, so its other arms follow that
    arm up and down and it never leaves the population's best arm; "effects" lets it.

    ``min_players``: an arm's (or a coefficient's) prior is estimated only from at least this many
    players with data for it; below it that arm keeps the player's unpooled estimate, and a prior
    with no usable arm is not made at all (decisions stay unpooled).

    ``coefficients`` (regression oracle): ``"every"``, a player's fit counts only where every
    coefficient is estimated (its matrix positive definite without help); ``"identified"``, each
    coefficient's spread is estimated from the players whose own data determine it (at least half
    of its variance from the data rather than the oracle's ``ridge``), so a player who has not
    pulled every arm still informs the rest, and before ``min_players`` players have fits the
    prior is the stacked fit of all the players' rows with no spread (docs/pooling.md,
    "Personalization through the regression oracle"); ``"residuals"`` (indicator arm effects, an
    intercept, ``padding: "skip"``, no context), the lag-adjusted random-effects model: the
    population's intercept, lags and arm effects from the stacked fit of every player's rows, the
    players' lag-adjusted residual means per arm (each player's rows less the population's lag
    prediction), and from their cross-section the random-effects mean and spread of the
    intercept and of the arm effects (one spread for all arm effects, estimated on each
    player's contrast of an arm with its reference arm), the lags shared by every player
    (``app.bandit.pooling.residuals``; docs/pooling.md, "Lag-adjusted arm effects").
    """

    kind: Literal["empirical_bayes"] = "empirical_bayes"
    min_players: int = Field(2, ge=2, le=1_000_000)
    model: Literal["levels", "effects", "arms"] = "levels"
    coefficients: Literal["every", "identified", "residuals"] = "every"


# --- a whole bandit ---------------------------------------------------------------------------


class BanditConfig(_Config):
    """Everything a decision depends on besides the history and the random draws.

    ``arm_values`` are the O_a of the arms (their count is the number of arms).
    ``forced_pulls``: every arm is pulled this many times (observed rewards), in random order,
    before the strategy engages; 1 is the paper's "no forced exploration", 4 its "forced".
    ``min_propensity`` f, 0 <= f <= 1/K: every decision gives every arm a probability of at least
    f, the policy's own distribution p being mixed as ``f + (1 - K f) p`` (the forced phase
    included); 0 leaves every decision as the strategy alone makes it.
    ``pooling``: learning across players (``PoolingConfig``); None decides each player from its
    own observations alone.
    """

    arm_values: tuple[Annotated[float, Field(strict=True)], ...] = Field(min_length=MIN_ARMS, max_length=MAX_ARMS)
    strategy: StrategyConfig
    oracle: OracleConfig = MeanOracleConfig()
    forced_pulls: int = Field(1, ge=0, le=MAX_FORCED_PULLS, strict=True)
    min_propensity: float = Field(0.0, ge=0.0, le=1.0 / MIN_ARMS, strict=True)
    pooling: PoolingConfig | None = None

    @field_validator("min_propensity")
    @classmethod
    def _floor_at_most_uniform(cls, value: float, info: ValidationInfo) -> float:
        arms = info.data.get("arm_values")
        if arms and value > 1.0 / len(arms):
            raise ValueError(f"min_propensity must be at most 1/K = 1/{len(arms)} (K arms)")
        return value

    @model_validator(mode="after")
    def _pooling_model_fits_the_oracle(self) -> BanditConfig:
        if self.pooling is not None and self.pooling.model != "levels" and self.oracle.kind != "mean":
            raise ValueError(f"pooling model {self.pooling.model!r} needs the mean oracle (the regression "
                             "oracle pools its coefficients with the \"levels\" model)")
        if self.pooling is not None and self.pooling.coefficients != "every" and self.oracle.kind != "regression":
            raise ValueError("pooling coefficients \"identified\" needs the regression oracle")
        if self.pooling is not None and self.pooling.coefficients != "every" and self.oracle.ridge == 0.0:  # type: ignore[union-attr]
            raise ValueError("pooling coefficients \"identified\" needs a ridge > 0 (a player who has not pulled "
                             "every arm has no fit without it)")
        oracle = self.oracle
        if self.pooling is not None and self.pooling.coefficients == "residuals" and isinstance(
                oracle, RegressionOracleConfig) and (oracle.arm_effects != "indicator" or not oracle.intercept
                                                     or oracle.padding != "skip" or bool(oracle.context)):
            raise ValueError("pooling coefficients \"residuals\" needs indicator arm effects, an intercept, "
                             "padding \"skip\" and no context")
        return self

    @model_validator(mode="after")
    def _contextual_support(self) -> BanditConfig:
        oracle = self.oracle
        if isinstance(oracle, RegressionOracleConfig) and self.strategy.kind == "thompson" and (
                oracle.arm_effects != "value") and len(self.arm_values) > MAX_CORRELATED_ARMS:
            raise ValueError(f"thompson with arm_effects=indicator supports at most {MAX_CORRELATED_ARMS} arms "
                             "(its probabilities' cubature, app.bandit.cubature)")
        return self

    @model_validator(mode="after")
    def _reference_arm_exists(self) -> BanditConfig:
        if isinstance(self.oracle, RegressionOracleConfig) and self.oracle.reference_arm >= self.n_arms:
            raise ValueError(f"reference_arm must be an arm's index, below {self.n_arms}")
        return self

    @model_validator(mode="after")
    def _finite_values(self) -> BanditConfig:
        if any(abs(v) > MAX_ABS_ARM_VALUE for v in self.arm_values):
            raise ValueError(f"arm_values must lie within [-{MAX_ABS_ARM_VALUE:g}, {MAX_ABS_ARM_VALUE:g}]")
        return self

    @property
    def n_arms(self) -> int:
        return len(self.arm_values)
