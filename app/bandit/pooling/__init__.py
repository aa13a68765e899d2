"""Learning across players: empirical-Bayes population priors (partial pooling).

A ``Prior`` is estimated from a batch of players' oracle states (``fit_prior``) and combined with
each player's own observations (``posterior``); the policy (``Policy.decide(..., prior=...)``)
then hands the posterior's value, stderr and degrees of freedom to the strategy in place of the
oracle's. The model (random effects, method of moments) is documented in docs/pooling.md; in
short:

**Mean oracle.** Random intercepts and random arm effects: player i's reward of arm a is
alpha_i + m_a + d_ia + noise, with the player's level alpha_i (common to its arms), the
population's arm mean m_a, the player's own arm effect d_ia ~ N(0, tau_a^2) and noise of variance
sigma_a^2. From each player's per-arm counts n_ia, means ybar_ia and sums of squares SS_ia:

- sigma_a^2 = sum_i SS_ia / sum_i (n_ia - 1), the pooled within-player variance;
- m_a and the levels by backfitting (``BACKFIT`` sweeps from the pooled arm means):
  alpha_i = sum_a n_ia (ybar_ia - m_a) / n_i, m_a = sum_i n_ia (ybar_ia - alpha_i) / sum_i n_ia,
  then shifted so that the levels average 0 over the observations;
- tau^2, one spread for all arms, by DerSimonian-Laird on every player's contrast of each arm
  with its other observations, c_ia = (ybar_ia - m_a) - sum_{b != a} n_ib (ybar_ib - m_b) /
  (n_i - n_ia), of sampling variance v_ia = sigma_a^2 / n_ia + sigma^2 / (n_i - n_ia) (sigma^2
  pooled over the arms): weights w = 1 / v, c_FE = sum w c / sum w, Q = sum w (c - c_FE)^2,
  tau^2 = max(0, (Q - (k - 1)) / (sum w - sum w^2 / sum w)), k the (player, arm) contrasts.
  A contrast's spread is that of d_ia less the player's other arms' effects, an upper reading
  of d's, so the prior errs on the side of the player's own data. One spread for all arms
  (rather than one per arm) keeps an arm that few players still pull from being read as
  having none, which would lock every player out of it;
- V_a = 1 / sum_i 1 / (sigma_a^2 / n_ia + tau_a^2), the variance of m_a.

Player i's posterior of arm a: the prior mean mu0_ia = alpha_i + m_a (alpha_i from the player's
own observations and the prior's m, 0 without any), B = sigma_a^2 / (sigma_a^2 + n_ia tau_a^2)
(1 without pulls of a), value = B mu0_ia + (1 - B) ybar_ia, stderr^2 = B tau_a^2 + B^2 V_a (the
uncertainty of the arm relative to the player's level, which is common to all arms and so does
not bear on which arm is best), dof = k_a - 1, k_a the players with pulls of a.

**Mean oracle, "effects" and "arms" models** (``PoolingConfig.model``; "levels" is the model
above). Both the level variance s^2 and the arm-effect variance tau^2 are estimated (the
"arms" model fixes s^2 = 0), the arm means are re-weighted as a random-effects mean, and a prior
exists from a cohort's second day; the posterior splits what a player's observations of an arm
say between its level and that arm's own effect, so a player whose best arm disappoints it can
leave that arm (``fit._fit_mean_effects``, ``posterior._effects_posterior``; docs/pooling.md,
"Personalization").

**Regression oracle.** Each coefficient j of the players' own fits (players whose fit is used
and has residual degrees of freedom; estimate beta_ij, sampling variance
v_ij = s_i^2 (X_i'X_i)^-1_jj) goes through the same DerSimonian-Laird estimator, giving b_j,
tau_j^2 and V_j; sigma^2 is the pooled residual variance sum RSS_i / sum (rows_i - p). The
player's posterior is the ridge fit toward b with the penalty lambda_j = sigma^2 / (tau_j^2 + V_j)
on coefficient j: beta = (X'X + diag lambda)^-1 (X'y + lambda b), stderr of an arm's prediction
sigma * sqrt(x' (X'X + diag lambda)^-1 x), dof = k - 1 (the players behind the prior).

**Order-free sums.** The mean oracle's fit first puts each group's players in a canonical order
(sorted on the contents of their state rows) and then adds over players row after row; the
regression oracle's fit adds each sum's terms sorted ascending, left to right. Either way a
prior's bits depend on the set of players only, never on their order, and groups of rows
(``fit_priors``) are fitted independently with the same operations, so a group's prior is the
prior of that group alone, bit for bit.

A prior needs every arm (every coefficient) estimated from at least ``PoolingConfig.min_players``
players, with a positive variance; else ``fit_prior`` gives None and decisions stay unpooled,
bit for bit. With a prior the forced phase needs only the config's ``forced_pulls`` (a
strategy's ``min_pulls`` exists to make its own posterior proper, which the prior already is).

**Regression oracle, "residuals"** (``PoolingConfig.coefficients``): the lag-adjusted
random-effects prior: the stacked fit's dynamics, the players' lag-adjusted residual means per
arm, the intercept's and the arm effects' random-effects means and spreads from their
cross-section (``residuals.fit_residuals``; docs/pooling.md, "Lag-adjusted arm effects"); the
posterior is the ridge posterior above.

The modules: ``prior`` (``Prior``, ``PriorBatch``, ``as_batch``), ``fit`` (``fit_prior``,
``fit_priors``, the sums over players), ``residuals`` (the "residuals" prior), ``posterior`` (``posterior``, ``posterior_one``,
``forced_threshold``).
"""

from app.bandit.pooling.fit import fit_prior, fit_priors
from app.bandit.pooling.posterior import forced_threshold, posterior, posterior_one
from app.bandit.pooling.prior import Prior, PriorBatch, as_batch

__all__ = ["Prior", "PriorBatch", "as_batch", "fit_prior", "fit_priors", "forced_threshold", "posterior", "posterior_one"]
