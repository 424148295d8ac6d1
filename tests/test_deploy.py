"""Deployment files against the code: docker-compose.yml, the Dockerfile and api-schema/openapi.json.

No Docker engine runs here, so the compose file is parsed and its services, commands,
environment and volumes are checked against the `qshape` CLI and :mod:`service.settings`.
"""

from __future__ import annotations

import json
import re
from urllib.parse import urlsplit

import pytest
import yaml

from service.cli import build_parser, openapi_document
from service.settings import ENV_VARS, Settings, read_limit_env_vars
from service_helpers import REPO

COMPOSE = REPO / "docker-compose.yml"
DOCKERFILE = REPO / "Dockerfile"


def interpolate(value: str) -> str:
    """Compose's ${VAR:-default} with no variable set."""
    return re.sub(r"\$\{([A-Z0-9_]+)(?::?-([^}]*))?\}", lambda m: m.group(2) or "", value)


@pytest.fixture(scope="module")
def compose():
    return yaml.safe_load(COMPOSE.read_text())


def env_of(service: dict) -> dict:
    env = service.get("environment", {})
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: interpolate(str(v)) for k, v in env.items()}


def volumes_of(service: dict) -> dict:
    """mount path -> volume name."""
    out = {}
    for v in service.get("volumes", []):
        source, target = (v["source"], v["target"]) if isinstance(v, dict) else v.split(":")[:2]
        out[target] = source
    return out


def test_compose_services_and_image(compose):
    services = compose["services"]
    assert set(services) == {"api", "worker", "redis", "postgres"}
    api, worker = services["api"], services["worker"]
    assert api["image"] == worker["image"] and api["build"] == worker["build"] == "."
    assert "container_name" not in worker and "ports" not in worker  # `--scale worker=N` works
    for name in ("api", "worker"):
        deps = services[name]["depends_on"]
        assert {d: deps[d]["condition"] for d in deps} == {"redis": "service_healthy", "postgres": "service_healthy"}
    for name in ("redis", "postgres"):
        assert services[name]["healthcheck"]["test"]


def test_compose_commands_are_valid_cli_invocations(compose):
    parser = build_parser()
    api = compose["services"]["api"]["command"]
    worker = compose["services"]["worker"]["command"]
    assert api[0] == worker[0] == "qshape"
    args = parser.parse_args(api[1:])
    assert args.command == "serve" and args.host == "0.0.0.0"
    published = {p.split(":")[-1] for p in compose["services"]["api"]["ports"]}
    assert str(args.port) in published
    assert parser.parse_args(worker[1:]).command == "worker"
    # beyond loopback the API needs a key first: the file says how to make one
    assert "qshape keys create" in COMPOSE.read_text()
    health = " ".join(compose["services"]["api"]["healthcheck"]["test"])
    assert "/readyz" in health or "/healthz" in health


def test_compose_environment_matches_settings(compose):
    services = compose["services"]
    known = set(ENV_VARS) | set(read_limit_env_vars())
    for name in ("api", "worker"):
        env = env_of(services[name])
        assert set(env) <= known, set(env) - known
        settings = Settings.from_env(env)
        assert not settings.embedded  # API enqueues, workers compute
        broker = urlsplit(settings.broker_url)
        assert broker.scheme == "redis" and broker.hostname in services and services[broker.hostname]["image"].startswith("redis")
        db = urlsplit(settings.resolved_database_url)
        assert db.scheme.startswith("postgresql") and db.hostname == "postgres"
        pg = env_of(services["postgres"])
        assert (db.username, db.password, db.path.lstrip("/")) == (pg["POSTGRES_USER"], pg["POSTGRES_PASSWORD"], pg["POSTGRES_DB"])
    assert env_of(services["api"]) == env_of(services["worker"])


def test_compose_shares_one_artifact_volume(compose):
    services = compose["services"]
    mounts = {}
    for name in ("api", "worker"):
        data_dir = env_of(services[name])["QSHAPE_DATA_DIR"]
        vols = volumes_of(services[name])
        assert data_dir in vols, f"{name}: QSHAPE_DATA_DIR {data_dir} is not a mounted volume"
        mounts[name] = vols[data_dir]
        assert str(Settings.from_env(env_of(services[name])).resolved_store_dir).startswith(data_dir)
    assert mounts["api"] == mounts["worker"] and mounts["api"] in compose["volumes"]
    pg_volumes = volumes_of(services["postgres"])
    assert "/var/lib/postgresql/data" in pg_volumes and pg_volumes["/var/lib/postgresql/data"] in compose["volumes"]


def test_dockerfile_is_slim_non_root_and_runs_the_cli(compose):
    text = DOCKERFILE.read_text()
    stages = re.findall(r"^FROM\s+(\S+)", text, re.M)
    assert stages and all("slim" in s for s in stages)
    users = re.findall(r"^USER\s+(\S+)", text, re.M)
    assert users and users[-1] not in ("root", "0")
    cmd = json.loads(re.findall(r"^CMD\s+(\[.*\])", text, re.M)[-1])
    assert cmd[0] == "qshape" and build_parser().parse_args(cmd[1:]).command == "serve"
    env = dict(re.findall(r"(QSHAPE_[A-Z_]+)=(\S+)", text))
    assert env["QSHAPE_DATA_DIR"] == env_of(compose["services"]["api"])["QSHAPE_DATA_DIR"]
    assert re.search(r'^VOLUME\s+\["?' + re.escape(env["QSHAPE_DATA_DIR"]), text, re.M)
    for path in re.findall(r"^COPY\s+(?!--from)(\S+)", text, re.M):
        assert (REPO / path).exists(), path
    ignored = (REPO / ".dockerignore").read_text().split()
    assert ".venv" in ignored and ".git" in ignored
    runtime = text[text.rindex("\nFROM"):]  # numba's OpenMP layer needs libgomp, which slim images lack
    assert re.search(r"apt-get install[^\n]*\blibgomp1\b", runtime)


def test_openapi_schema_is_committed_and_current():
    committed = (REPO / "api-schema" / "openapi.json").read_text()
    assert committed == openapi_document(), "api-schema/openapi.json is stale: run `qshape schema --out api-schema/openapi.json`"
    doc = json.loads(committed)
    for path in ("/v1/datasets", "/v1/datasets/{dataset_id}", "/v1/jobs", "/v1/jobs/{job_id}", "/v1/jobs/{job_id}/cancel",
                 "/v1/jobs/{job_id}/artifacts/{name}", "/v1/jobs/{job_id}/encode", "/healthz", "/readyz", "/metrics"):
        assert path in doc["paths"], path
