"""Repositories: every SQL statement of the service lives here. Functions take the request's
session, never commit (the session dependency does), and return plain rows or dataclasses."""
