"""The API tests' fixtures: one embedded service per test module, a small sequence and its dataset."""

from __future__ import annotations

import pytest
from service_helpers import (
    local_client,
    npz_bytes,
    small_sequence,
)

from service.app import create_app

from .api_support import _settings


@pytest.fixture(scope="module")
def app_and_client(tmp_path_factory):
    app = create_app(_settings(tmp_path_factory.mktemp("api")))
    with local_client(app) as client:
        yield app, client


@pytest.fixture
def client(app_and_client):
    return app_and_client[1]


@pytest.fixture
def svc(app_and_client):
    return app_and_client[0].state.services


@pytest.fixture(scope="module")
def seq():
    return small_sequence(0)


@pytest.fixture(scope="module")
def dataset(app_and_client, seq):
    _, client = app_and_client
    r = client.post("/v1/datasets", files={"file": ("seq.npz", npz_bytes(*seq))})
    assert r.status_code == 201, r.text
    return r.json()
