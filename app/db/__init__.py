"""Database access: engine and transactions, models, migrations."""

from app.db.engine import Database

__all__ = ["Database"]
