"""Values printed in the paper, used only for comparison in the reports.

Nothing here feeds a simulation or a test expectation: the engine computes its numbers itself and
the report sets them beside these. Keys: (simulator, forced, strategy) -> (overall, last 7 days).
"""

from __future__ import annotations

__all__ = ["PAPER_RUNS", "TABLE1", "TABLE3_4"]

# Section V: "we report the average of 1 million runs".
PAPER_RUNS = 1_000_000

# Table 1, OLS coefficients (p < 0.001) of S_t on its lags; lag 5 eliminated in both columns.
TABLE1: dict[str, dict[str, float]] = {
    "mechanical_turk": {"lag1": 0.2599, "lag2": 0.0984, "lag3": 0.0851, "lag4": 0.1337,
                        "lag6": 0.1300, "lag7": 0.1833},
    "step_simulator": {"lag1": 0.2540, "lag2": 0.0952, "lag3": 0.0827, "lag4": 0.1274,
                       "lag6": 0.1281, "lag7": 0.1826},
}

# Tables 3 (stationary) and 4 (pattern): average rewards, h = 70.
TABLE3_4: dict[tuple[str, bool, str], tuple[float, float]] = {
    ("stationary", False, "ucb1"): (8989.7, 9114.5),
    ("stationary", False, "ucbt"): (8949.8, 9096.0),
    ("stationary", False, "egreedy"): (8919.6, 9001.9),
    ("stationary", False, "edecr"): (8930.1, 9022.0),
    ("stationary", False, "egreedy_reg"): (9087.4, 9216.4),
    ("stationary", False, "edecr_reg"): (9003.7, 9141.3),
    ("stationary", True, "ucb1"): (8982.8, 9129.6),
    ("stationary", True, "ucbt"): (8946.6, 9097.8),
    ("stationary", True, "egreedy"): (8947.0, 9064.1),
    ("stationary", True, "edecr"): (8956.7, 9083.2),
    ("stationary", True, "egreedy_reg"): (9034.7, 9207.8),
    ("stationary", True, "edecr_reg"): (9036.7, 9213.8),
    ("pattern", False, "ucb1"): (8538.3, 8586.0),
    ("pattern", False, "ucbt"): (8506.4, 8597.2),
    ("pattern", False, "egreedy"): (8525.6, 8560.4),
    ("pattern", False, "edecr"): (8531.4, 8577.4),
    ("pattern", False, "egreedy_reg"): (8648.7, 8713.6),
    ("pattern", False, "edecr_reg"): (8607.6, 8695.9),
    ("pattern", True, "ucb1"): (8542.2, 8616.6),
    ("pattern", True, "ucbt"): (8500.0, 8594.6),
    ("pattern", True, "egreedy"): (8532.8, 8602.7),
    ("pattern", True, "edecr"): (8531.6, 8612.0),
    ("pattern", True, "egreedy_reg"): (8606.8, 8712.0),
    ("pattern", True, "edecr_reg"): (8609.4, 8724.1),
}
