"""Alembic's environment for the records (:mod:`service.db`), run by :mod:`service.migrations`.

The connection comes from ``config.attributes["connection"]`` (the caller holds the migration lock
and the transaction); only the metadata's own tables are compared, so that other tables in the
same database (a broker's, say) are never reported or dropped.
"""

from alembic import context
from sqlalchemy import create_engine

from service.db import Base
from service.migrations import include_name

config = context.config


def _configure(**kwargs) -> None:
    context.configure(target_metadata=Base.metadata, include_name=include_name, compare_type=True, **kwargs)


if context.is_offline_mode():  # `--sql`: print the DDL for a database URL
    _configure(url=config.get_main_option("sqlalchemy.url"), literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()
else:
    connection = config.attributes.get("connection")
    if connection is None:  # the alembic command line, on sqlalchemy.url
        with create_engine(config.get_main_option("sqlalchemy.url")).begin() as connection:
            _configure(connection=connection, render_as_batch=connection.dialect.name == "sqlite")
            context.run_migrations()
    else:
        _configure(connection=connection, render_as_batch=connection.dialect.name == "sqlite")
        with context.begin_transaction():
            context.run_migrations()
