"""Persistence: SQLAlchemy models, engine, repositories and Alembic migrations (SQL is the system of record)."""
