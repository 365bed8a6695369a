"""Alembic migrations of the service's database (``dempc db upgrade``)."""
