"""The HTTP layer: thin routes, dependencies, problem details."""
