"""Pydantic request and response models (the API contract), apart from the SQLAlchemy models."""
