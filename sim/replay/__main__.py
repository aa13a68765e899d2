"""``python -m sim.replay replay|load ...``: the same subcommands as ``python -m sim``."""

from sim.replay.cli import main

raise SystemExit(main())
