"""``python -m sim.bench``: the service benchmark (see ``sim.bench.cli``)."""

from sim.bench.cli import main

raise SystemExit(main())
