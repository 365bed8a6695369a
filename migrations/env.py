"""Alembic environment: the URL comes from the config that ``app.db.upgrade`` builds."""

from __future__ import annotations

from alembic import context
from sqlalchemy import engine_from_config, pool, text

from app.models import Base

config = context.config
target_metadata = Base.metadata


def run_offline() -> None:
    context.configure(url=config.get_main_option("sqlalchemy.url"),
                      target_metadata=target_metadata, literal_binds=True,
                      render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


def run_online() -> None:
    connectable = config.attributes.get("connection")
    if connectable is None:
        connectable = engine_from_config(config.get_section(config.config_ini_section, {}),
                                         prefix="sqlalchemy.", poolclass=pool.NullPool)
    with connectable.connect() as conn:
        pg = conn.dialect.name == "postgresql"
        if pg:  # processes starting together migrate one after the other
            conn.execute(text("SELECT pg_advisory_lock(7201505)"))
            conn.commit()
        try:
            context.configure(connection=conn, target_metadata=target_metadata,
                              render_as_batch=True)
            with context.begin_transaction():
                context.run_migrations()
        finally:
            if pg:
                conn.rollback()
                conn.execute(text("SELECT pg_advisory_unlock(7201505)"))
                conn.commit()

if context.is_offline_mode():
    run_offline()
else:
    run_online()
