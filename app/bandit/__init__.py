"""The bandit core: strategies, oracles and the policy, shared by the service and the simulator.

Imports only numpy, scipy and pydantic. Arrays have a leading batch axis (players or runs) and,
where per arm, an arm axis.
"""

from app.bandit.config import (
    BanditConfig,
    EDecrConfig,
    EGreedyConfig,
    KnowledgeGradientConfig,
    MeanOracleConfig,
    OracleConfig,
    PoolingConfig,
    RegressionOracleConfig,
    StrategyConfig,
    ThompsonConfig,
    UCB1Config,
    UCBTConfig,
)
from app.bandit.oracles import Estimate, MeanOracle, PlayerEstimate, PlayerState, RegressionOracle, State
from app.bandit.policy import ORACLES, REASONS, STRATEGIES, Decision, PlayerDecision, Policy
from app.bandit.pooling import Prior, PriorBatch, fit_prior, fit_priors
from app.bandit.rng import (
    Purpose,
    decision_uniform_pair,
    decision_uniforms,
    player_key,
    player_keys,
    posterior_uniform_list,
    posterior_uniforms,
)
from app.bandit.strategies import UCB1, UCBT, EDecr, EGreedy, KnowledgeGradient, student_t_critical
from app.bandit.thompson import Thompson

__all__ = [
    "ORACLES",
    "REASONS",
    "STRATEGIES",
    "UCB1",
    "UCBT",
    "BanditConfig",
    "Decision",
    "EDecr",
    "EDecrConfig",
    "EGreedy",
    "EGreedyConfig",
    "Estimate",
    "KnowledgeGradient",
    "KnowledgeGradientConfig",
    "MeanOracle",
    "MeanOracleConfig",
    "OracleConfig",
    "PlayerDecision",
    "PlayerEstimate",
    "PlayerState",
    "Policy",
    "PoolingConfig",
    "Prior",
    "PriorBatch",
    "Purpose",
    "RegressionOracle",
    "RegressionOracleConfig",
    "State",
    "StrategyConfig",
    "Thompson",
    "ThompsonConfig",
    "UCB1Config",
    "UCBTConfig",
    "decision_uniform_pair",
    "decision_uniforms",
    "fit_prior",
    "fit_priors",
    "player_key",
    "player_keys",
    "posterior_uniform_list",
    "posterior_uniforms",
    "student_t_critical",
]
