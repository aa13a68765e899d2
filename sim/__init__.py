"""The paper's simulators and the vectorised simulation engine (a client of ``app.bandit``).

``python -m sim`` reproduces Tables 1, 3 and 4 and Figs. 1-5; see docs/reproduction.md.
"""
