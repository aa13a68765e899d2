"""The service benchmark (``python -m sim.bench``): the service against a bare FastAPI baseline
in the same run (``cli``, ``loop``, ``baseline``), and the bandit computation's CPU alone
(``bandit_cpu``)."""
