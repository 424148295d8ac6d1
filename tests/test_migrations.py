"""Migrations of the records (service.migrations): an empty SQLite or PostgreSQL database upgraded
to head has exactly the tables of ``service.db`` (Alembic's compare_metadata finds no difference),
a database made by ``create_all`` before migrations is checked and stamped, an upgrade is
idempotent, and start-ups racing on one empty database all succeed.

PostgreSQL at ``$QSHAPE_TEST_POSTGRES_URL`` (a throwaway database per test); skipped without it,
except under CI=true.
"""

from __future__ import annotations

import importlib
import subprocess
import sys
import textwrap
import time

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text

from service.db import Base, Database, Tenant
from service.migrations import BASELINE, head, include_name


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'qshape.db'}"
    return request.getfixturevalue("throwaway_postgres")()


@pytest.fixture
def db(url):
    database = Database(url)
    yield database
    database.dispose()


def differences(db: Database) -> list:
    with db.engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"include_name": include_name, "compare_type": True})
        return compare_metadata(ctx, Base.metadata)


def versions(db: Database) -> list[str]:
    with db.engine.connect() as conn:
        return [r[0] for r in conn.execute(text("SELECT version_num FROM alembic_version"))]


def test_an_empty_database_upgrades_to_head_with_the_tables_of_service_db(db):
    assert db.upgrade() == head()
    assert versions(db) == [head()]
    assert differences(db) == []
    assert set(inspect(db.engine).get_table_names()) == set(Base.metadata.tables) | {"alembic_version"}


def test_upgrade_is_idempotent_and_keeps_the_rows(db):
    db.upgrade()
    with db.session() as s:
        s.add(Tenant(id="t1", name="acme"))
        s.commit()
    assert db.upgrade() == head() and db.upgrade() == head()
    assert versions(db) == [head()]
    with db.session() as s:
        assert s.get(Tenant, "t1").name == "acme"


initial = importlib.import_module("service.migrations.versions.0001_initial")
#: the tables ``create_all`` made at 0.1.0, the last release before migrations (revision 0001's)
BASELINE_TABLES = [Base.metadata.tables[name] for name in initial.TABLES]


def test_a_database_made_by_create_all_is_stamped_not_recreated(db):
    Base.metadata.create_all(db.engine, tables=BASELINE_TABLES)  # how every start made the tables before migrations
    with db.session() as s:
        s.add(Tenant(id="t1", name="acme"))
        s.commit()
    assert db.upgrade() == head()
    assert versions(db) == [head()]
    assert differences(db) == []
    with db.session() as s:
        assert s.get(Tenant, "t1").name == "acme"


def test_a_create_all_database_of_an_older_release_gets_its_missing_tables(db):
    older = [t for t in BASELINE_TABLES if t.name not in ("expiries", "callbacks", "callback_attempts")]
    Base.metadata.create_all(db.engine, tables=older)
    assert db.upgrade() == head()
    assert differences(db) == []


def test_a_database_that_differs_from_the_baseline_is_refused_and_left_alone(db):
    with db.engine.begin() as conn:
        conn.execute(text("CREATE TABLE tenants (id VARCHAR(40) PRIMARY KEY, title VARCHAR(200))"))
    with pytest.raises(RuntimeError, match=r"no alembic_version.*tenants: columns \['id', 'title'\]"):
        db.upgrade()
    assert set(inspect(db.engine).get_table_names()) == {"tenants"}


def test_tables_of_other_tools_are_left_alone(db):
    with db.engine.begin() as conn:
        conn.execute(text("CREATE TABLE kombu_message (id INTEGER PRIMARY KEY)"))
    assert db.upgrade() == head()
    assert "kombu_message" in inspect(db.engine).get_table_names()
    assert differences(db) == []


def test_the_baseline_is_the_first_revision():
    from alembic.script import ScriptDirectory

    from service.migrations import alembic_config

    script = ScriptDirectory.from_config(alembic_config())
    assert script.get_base() == BASELINE
    assert [r.revision for r in script.walk_revisions()][-1] == BASELINE


RACER = textwrap.dedent("""
    import sys, time
    from service.db import Database
    start = float(sys.argv[2])
    time.sleep(max(0.0, start - time.time()))
    print(Database(sys.argv[1]).upgrade())
""")


def test_concurrent_start_ups_on_one_empty_database_all_succeed(db, url):
    """An API and two workers starting together: each upgrades under the lock; one migrates, the
    others find it done."""
    start = time.time() + 4.0  # after every process has imported alembic and sqlalchemy
    racers = [subprocess.Popen([sys.executable, "-c", RACER, url, str(start)], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True) for _ in range(3)]
    results = [p.communicate(timeout=120) for p in racers]
    for p, (out, err) in zip(racers, results):
        assert p.returncode == 0, err
        assert out.strip() == head()
    assert versions(db) == [head()]
    assert differences(db) == []


def test_keys_create_on_a_new_data_dir_makes_a_migrated_database(tmp_path, monkeypatch, capsys):
    import os

    from service.cli import main

    for name in [k for k in os.environ if k.startswith("QSHAPE_")]:
        monkeypatch.delenv(name)
    assert main(["keys", "create", "--tenant", "me", "--data-dir", str(tmp_path)]) == 0
    db = Database(f"sqlite:///{tmp_path / 'qshape.db'}")
    try:
        assert versions(db) == [head()]
    finally:
        db.dispose()


def test_qshape_db_upgrade_prints_the_revision_and_refuses_a_foreign_schema(tmp_path, monkeypatch, capsys):
    import os

    from service.cli import main

    for name in [k for k in os.environ if k.startswith("QSHAPE_")]:
        monkeypatch.delenv(name)
    assert main(["db", "upgrade", "--data-dir", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert out == f"{head()}\n" and f"is at revision {head()}" in err
    assert main(["db", "upgrade", "--data-dir", str(tmp_path)]) == 0  # again: nothing to do
    assert capsys.readouterr().out == f"{head()}\n"

    other = tmp_path / "other"
    other.mkdir()
    db = Database(f"sqlite:///{other / 'qshape.db'}")
    with db.engine.begin() as conn:
        conn.execute(text("CREATE TABLE jobs (id VARCHAR(40) PRIMARY KEY)"))
    db.dispose()
    assert main(["db", "upgrade", "--data-dir", str(other)]) == 1
    assert "cannot use the database" in capsys.readouterr().err
