"""Deployment files against the code: docker-compose.yml, the Dockerfile and api-schema/openapi.json.

No Docker engine runs here, so the compose file is parsed and its services, commands,
environment and volumes are checked against the `qshape` CLI and :mod:`service.settings`.
"""

from __future__ import annotations

import inspect
import json
import re
import shlex
from urllib.parse import urlsplit

import pytest
import yaml

from qcore.threads import ENV_VAR as FIT_THREADS
from service.cli import build_parser, openapi_document
from service.settings import ENV_VARS, Settings, read_limit_env_vars
from service_helpers import REPO

COMPOSE = REPO / "docker-compose.yml"
COMPOSE_S3_ENV = REPO / "compose-s3.env"
DOCKERFILE = REPO / "Dockerfile"
#: the thread pools a worker process may start besides qshape's own setting (qcore.threads)
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")
#: boto3's own variables, which the object store (QSHAPE_STORE_URL) takes its credentials from
AWS_VARS = ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION")


def known_env_vars() -> set:
    """Every variable a qshape container may be given: the service's settings and limits, qcore's
    process settings (fit threads, memory budget) and the thread pools' own variables."""
    from qcore import memory

    return set(ENV_VARS) | set(read_limit_env_vars()) | {FIT_THREADS, memory.ENV_VAR} | set(THREAD_VARS) | set(AWS_VARS)


def duration(text: str) -> float:
    """Compose's durations: 1m30s, 10s, 5m."""
    parts = re.fullmatch(r"(?:(\d+)h)?(?:(\d+)m)?(?:(\d+(?:\.\d+)?)s)?", str(text))
    assert parts and any(parts.groups()), text
    h, m, sec = (float(g or 0) for g in parts.groups())
    return 3600 * h + 60 * m + sec


def worker_services(compose) -> dict:
    return {name: svc for name, svc in compose["services"].items()
            if isinstance(svc.get("command"), list) and svc["command"][:2] == ["qshape", "worker"]}


def interpolate(value: str, variables: dict | None = None) -> str:
    """Compose's ${VAR:-default} with ``variables`` set (default: none)."""
    variables = variables or {}
    return re.sub(r"\$\{([A-Z0-9_]+)(?::?-([^}]*))?\}", lambda m: variables.get(m.group(1)) or m.group(2) or "", value)


@pytest.fixture(scope="module")
def compose():
    return yaml.safe_load(COMPOSE.read_text())


def env_of(service: dict, variables: dict | None = None) -> dict:
    env = service.get("environment", {})
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: interpolate(str(v), variables) for k, v in env.items()}


def volumes_of(service: dict, variables: dict | None = None) -> dict:
    """mount path -> volume name."""
    out = {}
    for v in service.get("volumes", []):
        source, target = (v["source"], v["target"]) if isinstance(v, dict) else interpolate(v, variables).split(":")[:2]
        out[target] = source
    return out


def env_file(path) -> dict:
    """A compose --env-file: VAR=value lines, # comments."""
    out = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            name, _, value = line.partition("=")
            out[name.strip()] = value.strip()
    return out


def test_compose_services_and_image(compose):
    services = compose["services"]
    assert {n for n, s in services.items() if not s.get("profiles")} == {"api", "worker", "redis", "postgres"}
    assert {n for n, s in services.items() if s.get("profiles")} == {"minio", "minio-bucket"}
    api, worker = services["api"], services["worker"]
    assert api["image"] == worker["image"] and api["build"] == worker["build"] == "."
    assert "container_name" not in worker and "ports" not in worker  # `--scale worker=N` works
    for name in ("api", "worker"):
        deps = services[name]["depends_on"]
        assert {d: deps[d]["condition"] for d in deps if deps[d].get("required", True)} == {
            "redis": "service_healthy", "postgres": "service_healthy"}
        # a service of a profile that is not enabled: Compose needs `required: false` to start without it
        assert all(services[d].get("profiles") for d in deps if deps[d].get("required") is False)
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
    known = known_env_vars()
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
    # the same service settings; the worker adds its thread limits
    threads_env = {FIT_THREADS, *THREAD_VARS}
    assert env_of(services["api"]) == {k: v for k, v in env_of(services["worker"]).items() if k not in threads_env}


def test_compose_worker_healthcheck_pings_its_own_worker(compose, tmp_path):
    """Each worker service is healthy only while its own Celery worker answers a remote-control
    ping over the broker: `celery -A worker.celery_app inspect ping` with the node name that
    `qshape worker` gives itself (qshape-<pid>@<host>; the command, exec form without an init
    process, is the container's pid 1)."""
    from celery.bin.celery import celery
    from celery.worker.control import Panel

    import service.cli
    import worker.celery_app

    workers = worker_services(compose)
    assert workers, "no service runs `qshape worker`"
    assert re.search(r"\"--hostname\", f\"qshape-\{os\.getpid\(\)\}@%h\"", inspect.getsource(service.cli._worker))
    for name, svc in workers.items():
        assert not svc.get("init") and isinstance(svc["command"], list), f"{name}: qshape worker must be pid 1"
        check = svc["healthcheck"]
        kind, command = check["test"]
        assert kind == "CMD-SHELL", "the shell expands $HOSTNAME"
        argv = shlex.split(command)
        assert argv[0] == "celery" and argv[argv.index("-A") + 1] == "worker.celery_app"
        sub = argv[argv.index("-A") + 2:]
        assert sub[:2] == ["inspect", "ping"] and sub[0] in celery.commands and Panel.meta["ping"].type == "inspect"
        options = {o for p in celery.commands["inspect"].params for o in p.opts}
        flags = [a for a in sub[2:] if a.startswith("-")]
        assert set(flags) <= options, set(flags) - options
        destination = sub[sub.index("--destination") + 1]
        # compose turns $$ into $, the shell expands $HOSTNAME: the container's host name, celery's %h
        assert destination == "qshape-1@$$HOSTNAME", destination
        ping_timeout = float(sub[sub.index("--timeout") + 1])
        seconds = {k: duration(check[k]) for k in ("interval", "timeout", "start_period")}
        assert ping_timeout < seconds["timeout"] <= seconds["interval"] and check["retries"] >= 1
        assert seconds["start_period"] >= 120  # a host the image's kernels do not fit compiles them first (~2 min)
        # the worker answers pings: remote control is on in distributed mode
        settings = Settings.from_env({**env_of(svc), "QSHAPE_DATA_DIR": str(tmp_path)})
        assert worker.celery_app.make_celery(settings).conf.worker_enable_remote_control is True


def test_compose_worker_thread_limits(compose, monkeypatch):
    """Every worker pins its thread pools (BLAS, OpenMP, numba, qshape's fits) to one value, sized
    by a comment as cores / workers, which qcore.threads reads back."""
    from qcore.threads import thread_count

    text = COMPOSE.read_text()
    assert re.search(r"cores\s*/\s*\(?workers", text), "say how to size the thread variables"
    for name, svc in worker_services(compose).items():
        env = env_of(svc)
        names = {FIT_THREADS, *THREAD_VARS}
        assert names <= set(env), f"{name}: missing {names - set(env)}"
        values = {env[v] for v in names}
        assert len(values) == 1, f"{name}: thread variables differ: {values}"
        count = values.pop()
        assert count.isdigit() and int(count) >= 1
        monkeypatch.setenv(FIT_THREADS, count)
        assert thread_count() == int(count)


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


def test_compose_s3_profile_needs_no_shared_volume(compose, tmp_path):
    """``docker compose --env-file compose-s3.env --profile s3 up``: the API and the workers keep
    datasets and artifacts in the profile's MinIO, in the bucket its setup service makes, with
    MinIO's root credentials; the workers mount a volume of their own, not the API's."""
    from service.store import open_store
    from service.store_s3 import S3Store, parse_store_url

    services = compose["services"]
    variables = env_file(COMPOSE_S3_ENV)
    assert "s3" in variables["COMPOSE_PROFILES"].split(",")
    assert "--env-file compose-s3.env --profile s3" in COMPOSE.read_text()
    minio, setup = services["minio"], services["minio-bucket"]
    assert minio["profiles"] == setup["profiles"] == ["s3"] and minio["healthcheck"]["test"]
    assert setup["depends_on"]["minio"]["condition"] == "service_healthy" and setup["restart"] == "no"
    root = env_of(minio, variables)
    assert root == env_of(setup, variables)
    for name in ("api", "worker"):
        env = env_of(services[name], variables)
        assert set(env) <= known_env_vars(), set(env) - known_env_vars()
        settings = Settings.from_env(env)
        assert settings.store_url and not settings.embedded
        endpoint = urlsplit(settings.s3_endpoint_url)
        assert endpoint.hostname == "minio" and str(endpoint.port) in " ".join(minio["command"]) + " 9000"
        bucket, _ = parse_store_url(settings.store_url)
        assert f"store/{bucket}" in " ".join(setup["entrypoint"])  # the setup makes this bucket
        assert (env["AWS_ACCESS_KEY_ID"], env["AWS_SECRET_ACCESS_KEY"]) == (root["MINIO_ROOT_USER"], root["MINIO_ROOT_PASSWORD"])
        deps = services[name]["depends_on"]
        assert deps["minio-bucket"]["condition"] == "service_completed_successfully"
        store = open_store(Settings.from_env({**env, "QSHAPE_DATA_DIR": str(tmp_path)}))
        assert isinstance(store, S3Store) and store.tmp == tmp_path / "scratch"
    api_data = volumes_of(services["api"], variables)[env_of(services["api"], variables)["QSHAPE_DATA_DIR"]]
    worker_data = volumes_of(services["worker"], variables)[env_of(services["worker"], variables)["QSHAPE_DATA_DIR"]]
    assert worker_data != api_data and worker_data in compose["volumes"]
    assert volumes_of(minio)["/data"] in compose["volumes"]
    # without the env file: the shared artifacts volume, and no object store
    assert volumes_of(services["worker"])["/data"] == volumes_of(services["api"])["/data"] == "artifacts"
    assert Settings.from_env(env_of(services["worker"])).store_url is None
