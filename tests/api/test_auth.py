"""API keys and tenants over HTTP: keys required once they exist, tenants see only their own,
no anonymous access beyond loopback, the key CLI, settings that name their variable.

Through the real ASGI app in embedded mode (in-process worker, SQLite, local store);
the fixtures are in tests/api/conftest.py.
"""

from __future__ import annotations

import json

import pytest
from service_helpers import (
    local_client,
    npz_bytes,
    wait_for_job,
)

from service.app import create_app
from service.auth import create_key, revoke_key
from service.settings import Settings

from .api_support import _settings, error_fields, upload


@pytest.fixture(scope="module")
def keyed(tmp_path_factory):
    app = create_app(_settings(tmp_path_factory.mktemp("keys")))
    with local_client(app) as client:
        db = app.state.services.db
        keys = {name: create_key(db, name)[1] for name in ("alice", "bob")}
        yield app, client, keys


def bearer(key):
    return {"Authorization": f"Bearer {key}"}


def test_keys_are_required_once_they_exist(keyed, seq):
    app, client, keys = keyed
    assert client.get("/v1/datasets").status_code == 401
    r = client.get("/v1/jobs", headers={"Authorization": "Basic YWxpY2U6eA=="})
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    for bad in ("nope", "qsk_abc_def", keys["alice"] + "x", keys["alice"].replace("qsk_", "qsx_")):
        assert client.get("/v1/datasets", headers=bearer(bad)).status_code == 401
    assert client.get("/v1/datasets", headers=bearer(keys["alice"])).status_code == 200
    assert upload(client, "x.npz", npz_bytes(*seq)).status_code == 401  # refused before the body is read
    assert client.get("/healthz").status_code == 200 and client.get("/metrics").status_code == 200
    db = app.state.services.db
    key_id, key = create_key(db, "carol")
    assert client.get("/v1/datasets", headers=bearer(key)).status_code == 200
    revoke_key(db, key_id)
    assert client.get("/v1/datasets", headers=bearer(key)).status_code == 401
    with db.session() as s:
        from service.db import ApiKey

        stored = s.get(ApiKey, key_id).secret_sha256
    assert key.split("_", 2)[2] not in stored and len(stored) == 64  # only the hash is kept


def test_tenants_see_only_their_own(keyed, seq):
    _, client, keys = keyed
    a, b = bearer(keys["alice"]), bearer(keys["bob"])
    d = upload(client, "a.npz", npz_bytes(*seq), headers=a).json()
    job = client.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 2}, headers=a).json()
    wait_for_job(lambda url: client.get(url, headers=a), job["id"])
    for method, url in [("get", f"/v1/datasets/{d['id']}"), ("delete", f"/v1/datasets/{d['id']}"), ("get", f"/v1/jobs/{job['id']}"),
                        ("post", f"/v1/jobs/{job['id']}/cancel"), ("get", f"/v1/jobs/{job['id']}/artifacts"),
                        ("get", f"/v1/jobs/{job['id']}/artifacts/result.json"), ("delete", f"/v1/jobs/{job['id']}")]:
        assert getattr(client, method)(url, headers=b).status_code == 404, url
    r = client.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 2}, headers=b)
    assert r.status_code == 422 and error_fields(r) == ["dataset_id"]
    assert client.get("/v1/datasets", headers=b).json()["items"] == []
    assert client.get("/v1/jobs", headers=b).json()["items"] == []
    assert client.get(f"/v1/jobs/{job['id']}/artifacts/result.json", headers=a).status_code == 200


def test_no_anonymous_access_beyond_loopback(tmp_path):
    app = create_app(_settings(tmp_path, host="0.0.0.0"))
    with local_client(app) as client:
        r = client.get("/v1/datasets")
        assert r.status_code == 401 and "API key is required" in r.json()["detail"]


def test_api_key_cli_prints_the_key_once(tmp_path, capsys):
    from service.cli import main

    assert main(["keys", "create", "--tenant", "acme", "--name", "ci", "--data-dir", str(tmp_path)]) == 0
    out = capsys.readouterr()
    key = out.out.strip()
    assert key.startswith("qsk_") and "shown only now" in out.err
    key_id = key.split("_")[1]
    assert main(["keys", "list", "--json", "--data-dir", str(tmp_path)]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert listed == [{"id": key_id, "tenant": "acme", "name": "ci", "created_at": listed[0]["created_at"], "revoked_at": None}]
    assert key not in json.dumps(listed)
    assert main(["keys", "revoke", key_id, "--data-dir", str(tmp_path)]) == 0
    assert main(["keys", "revoke", "nosuchkey", "--data-dir", str(tmp_path)]) == 2
    assert "no API key" in capsys.readouterr().err
    assert main(["keys", "list", "--data-dir", str(tmp_path)]) == 0
    assert key_id in capsys.readouterr().out


def test_decompose_refuses_parameters_of_the_other_family(tmp_path, seq, capsys):
    from service.cli import main

    src = tmp_path / "seq.npz"
    src.write_bytes(npz_bytes(*seq))
    assert main(["decompose", str(src), "--method", "qpca", "-k", "2", "--iterations", "3", "--out", str(tmp_path / "a")]) == 2
    assert "--iterations: parameters of the sparse methods, not of qpca" in capsys.readouterr().err
    assert main(["decompose", str(src), "--method", "splocs", "-k", "2", "--mass", "--out", str(tmp_path / "b")]) == 2
    assert "--mass: not parameters of splocs" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_settings_from_environment_name_the_variable(tmp_path):
    from service.settings import SettingsError

    s = Settings.from_env({"QSHAPE_DATA_DIR": str(tmp_path), "QSHAPE_MAX_FRAMES": "12", "QSHAPE_LEASE_SECONDS": "2.5"})
    assert s.limits().max_frames == 12 and s.lease_seconds == 2.5 and s.embedded
    assert s.resolved_database_url == f"sqlite:///{tmp_path}/qshape.db"
    assert Settings.from_env({"QSHAPE_BROKER_URL": "redis://h:6379/0"}, broker_url=None).broker_url == "redis://h:6379/0"
    with pytest.raises(SettingsError, match="QSHAPE_LEASE_SECONDS"):
        Settings.from_env({"QSHAPE_LEASE_SECONDS": "-1"})
    with pytest.raises(SettingsError, match="QSHAPE_MAX_FRAMES"):
        Settings.from_env({"QSHAPE_MAX_FRAMES": "many"})
    with pytest.raises(SettingsError, match="QSHAPE_PORT"):
        Settings.from_env({"QSHAPE_PORT": "http"})
