"""Services: orchestration of one request's work. No HTTP, no SQL (that is in repositories);
they flush through repositories and never commit."""
