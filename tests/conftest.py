"""Shared fixtures: where the real datasets live, and the rule for skipping without them."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def pytest_sessionstart(session):
    """Warm the compiled kernels once, as a server does before it reports ready (qcore.warmup): on a
    clean checkout this compiles them into the disk cache (about two minutes), which the servers
    the tests start then load in a second, so no job waits on a compiler."""
    from qcore.warmup import warm_kernels

    warm_kernels()


def datasets_dir() -> Path:
    """``$QSHAPE_DATASETS``, else ``../shared/datasets`` beside the checkout."""
    return Path(os.environ.get("QSHAPE_DATASETS", REPO.parent / "shared" / "datasets"))


def require(condition: bool, reason: str) -> None:
    """Skip with ``reason`` when ``condition`` fails, except under CI=true where it must hold."""
    if condition:
        return
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"required under CI=true: {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def horse():
    """The horse-gallop sequence (48 frames, 8431 vertices) from shared/datasets."""
    path = datasets_dir() / "horse-gallop.npz"
    require(path.exists(), f"dataset {path} is absent (set QSHAPE_DATASETS)")
    with np.load(path) as d:
        return d["vertices"], d["faces"].astype(np.int64)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


# ---------------------------------------------------------------------------------------------
# external services for the service tests (Redis, PostgreSQL): skip without them, except CI=true
# ---------------------------------------------------------------------------------------------


def _redis_error(url: str):
    try:
        import redis

        redis.Redis.from_url(url, socket_connect_timeout=2).ping()
        return None
    except Exception as exc:  # noqa: BLE001 - any failure means "not usable"
        return f"{type(exc).__name__}: {exc}"


@pytest.fixture(scope="session")
def redis_url():
    """A Redis database for broker tests: ``$QSHAPE_TEST_REDIS_URL`` or redis://127.0.0.1:6379/13."""
    url = os.environ.get("QSHAPE_TEST_REDIS_URL", "redis://127.0.0.1:6379/13")
    error = _redis_error(url)
    require(error is None, f"Redis is not reachable at {url} ({error}); set QSHAPE_TEST_REDIS_URL")
    return url


@pytest.fixture(scope="session")
def postgres_server_url():
    """A PostgreSQL server where databases can be created: ``$QSHAPE_TEST_POSTGRES_URL``."""
    url = os.environ.get("QSHAPE_TEST_POSTGRES_URL", "postgresql+psycopg2://postgres@127.0.0.1:5432/test")
    try:
        import sqlalchemy

        engine = sqlalchemy.create_engine(url, connect_args={"connect_timeout": 3})
        with engine.connect() as conn:
            conn.execute(sqlalchemy.text("SELECT 1"))
        engine.dispose()
        error = None
    except Exception as exc:  # noqa: BLE001
        error = f"{type(exc).__name__}: {exc}".splitlines()[0]
    require(error is None, f"PostgreSQL is not reachable at {url} ({error}); set QSHAPE_TEST_POSTGRES_URL")
    return url


@pytest.fixture(scope="session")
def throwaway_postgres(postgres_server_url):
    """A factory: each call creates an empty database and returns its URL; all are dropped at the end."""
    import secrets

    import sqlalchemy
    from sqlalchemy.engine import make_url

    admin = sqlalchemy.create_engine(postgres_server_url, isolation_level="AUTOCOMMIT")
    names = []

    def make() -> str:
        name = f"qshape_test_{secrets.token_hex(6)}"
        with admin.connect() as conn:
            conn.execute(sqlalchemy.text(f'CREATE DATABASE "{name}"'))
        names.append(name)
        return make_url(postgres_server_url).set(database=name).render_as_string(hide_password=False)

    yield make
    with admin.connect() as conn:
        for name in names:
            conn.execute(sqlalchemy.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()
