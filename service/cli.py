"""The `qshape` command line.

``qshape decompose INPUT --method METHOD (-k K | --energy F) --out DIR`` runs exactly what a job
runs, without a server (DESIGN.md, "The local CLI").

The client of a server (``--server URL --api-key KEY``, or ``QSHAPE_SERVER`` and
``QSHAPE_API_KEY``; :mod:`service.cli_client`)::

    qshape upload FILE                                   -> dataset id
    qshape submit DATASET|FILE --method M (-k K | --energy F) [decompose's flags] [--wait]  -> job id
    qshape status [JOB] [--wait] [--json]
    qshape download JOB [NAME ...] [--out DIR]
    qshape encode JOB FRAMES [--out weights.npy|.npz]    (or --model model.npz FRAMES: locally)
    qshape decode JOB WEIGHTS --out frames.npz|.glb      (or --model model.npz WEIGHTS: locally)
    qshape datasets [--json]                             -> one line per dataset, every page
    qshape jobs [--state S ...] [--dataset DS] [--method M] [--limit N] [--offset N] [--json]
    qshape cancel JOB                                    -> job id
    qshape delete ID [ID ...]                            (job_... or ds_...) -> each id deleted

``qshape serve [--host H] [--port P] [--data-dir DIR]`` runs the HTTP API; with no configuration
it also runs the worker in-process (embedded mode), with ``QSHAPE_BROKER_URL`` set it only
enqueues and ``qshape worker`` processes compute.  ``qshape keys create|list|revoke`` manages the
API keys, ``qshape db upgrade`` migrates the database (every start does it too), ``qshape schema``
writes the OpenAPI document.  Configuration: :mod:`service.settings`.
"""

from __future__ import annotations

import argparse
import json
import sys

from qcore.io import MeshSequenceError, load_sequence
from qcore.methods import METHODS

__all__ = ["main", "build_parser"]

#: the top-level modules of the ``service`` extra (pyproject.toml): without them the library and
#: ``decompose``, ``encode --model``, ``decode --model`` and ``warmup`` run, the rest says what is missing
SERVICE_MODULES = frozenset({"fastapi", "uvicorn", "httptools", "uvloop", "pydantic", "pydantic_settings", "multipart", "python_multipart",
                             "celery", "kombu", "redis", "sqlalchemy", "psycopg2", "prometheus_client", "httpx",
                             "boto3", "botocore", "alembic", "starlette"})


def _checked(kind, accept, message: str):
    """An argparse type: ``kind(text)`` that ``accept`` admits, else ``message`` naming the text."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            value = None
        if value is None or not accept(value):
            raise argparse.ArgumentTypeError(f"{message}, got {text!r}")
        return value

    return parse


_fraction = _checked(float, lambda v: 0.0 < v <= 1.0, "--energy takes a fraction in (0, 1]")
_positive_int = _checked(int, lambda v: v >= 1, "expected a positive integer")
_positive_error = _checked(float, lambda v: 0.0 < v < float("inf"), "--target-error takes a positive E_RMS")


def _word_or(kind, words: tuple[str, ...], message: str):
    """An argparse type: one of ``words`` as it is, else ``kind(text)``, else ``message`` naming the text."""

    def parse(text: str):
        if text in words:
            return text
        try:
            return kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{message}, got {text!r}") from None

    return parse


_mass_value = _word_or(int, ("first", "median"), "--mass takes 'first', 'median' or a frame index")
_laplacian_value = _word_or(float, ("auto",), "--laplacian takes 'auto' or a positive number")
_UNSET = object()  # a limit flag not given (None is 'default')
_limit_value = _word_or(_checked(int, lambda v: v >= 0, "a limit is a non-negative integer (0: no limit)"), ("default",),
                        "a limit is a non-negative integer (0: no limit) or 'default' (the setting's)")
_rest_shape_value = _word_or(int, ("first", "mean"), "--rest-shape takes 'first', 'mean' or a frame index")


def _flag_params() -> list:
    """Every method parameter with a flag, once, in table order (pca's, then the sparse methods'):
    the entries of :func:`qcore.methods.method_table`, and the methods that take each."""
    from qcore.methods import method_table

    params, takers = {}, {}
    for method in METHODS:
        for p in method_table(method):
            params.setdefault(p.name, p)
            takers.setdefault(p.name, set()).add(method)
    return [(p, takers[p.name]) for p in params.values() if p.name not in _OWN_FLAGS]


#: parameters whose flags are written out: --mass (a flag with an optional value), and random_state,
#: which --seed sets (it also shuffles the folds)
_OWN_FLAGS = ("mass", "random_state")


def _flag_type(p):
    """The argparse type of a number flag (with its words: --laplacian auto, --rest-shape mean)."""
    kind = float if p.kind == "real" else int
    if not p.choices:
        return kind
    words = ", ".join(repr(w) for w in p.choices)
    return _word_or(kind, p.choices, f"{p.cli_flag} takes {words} or {'a number' if p.kind == 'real' else 'an integer'}")


def _add_flag(group, p) -> None:
    """The flag of a table entry, unset (None) unless given: the estimator's default applies."""
    if p.kind == "bool":
        group.add_argument(p.cli_flag, dest=p.name, action="store_false" if p.default else "store_true", default=None,
                           help=f"turn off (on by default): {p.doc}" if p.default else p.doc)
    elif p.kind == "choice":
        group.add_argument(p.cli_flag, dest=p.name, choices=p.choices, help=f"{p.doc} (default {p.default})")
    else:
        group.add_argument(p.cli_flag, dest=p.name, type=_flag_type(p), help=f"{p.doc} (default {p.default})")


def _method_options(p) -> None:
    """The method flags of `qshape decompose`, shared with `qshape submit`: the size flags, then one
    flag per parameter of the estimators' tables (:mod:`qcore.params`)."""
    from qcore.methods import SPARSE_METHODS

    p.add_argument("--method", required=True, choices=sorted(METHODS), help="decomposition method")
    size = p.add_mutually_exclusive_group(required=True)
    size.add_argument("-k", "--components", type=_positive_int, dest="n_components", help="number of components K")
    size.add_argument("--energy", type=_fraction, help="keep the fewest components explaining this variance fraction (4.6)")
    size.add_argument("--target-error", type=_positive_error, dest="target_error", metavar="E",
                      help="pca/qpca: the smallest K whose held-out E_RMS (training E_RMS without --folds) is <= E, "
                           "in input units")
    size.add_argument("--max-bytes", type=_positive_int, dest="max_bytes", metavar="B",
                      help="pca/qpca: the largest K whose basis.compact.glb fits in B bytes")
    p.add_argument("--folds", type=_positive_int, help="k-fold cross-validation for the test error curve")
    p.add_argument("--seed", type=int, default=0, help="seed for the fold shuffling and random initializations")
    dense = p.add_argument_group("pca and qpca")
    dense.add_argument("--mass", nargs="?", const="median", type=_mass_value, default=None, metavar="SAMPLE",
                       help="mass-weighted (4.10): mass matrix of the frame 'median' (default), 'first' or an index")
    sparse = p.add_argument_group("sparse methods (splocs, qsplocs and their _lap/_combined variants); unset: qcore's "
                                  "defaults")
    for param, takers in _flag_params():
        if takers == set(METHODS):
            _add_flag(p, param)
        else:
            _add_flag(sparse if takers <= SPARSE_METHODS else dense, param)


def _method_params(args) -> tuple[dict, dict]:
    """(the method's own parameters, the top-level ``mass``/``center``) of the method flags given.

    ValueError when a flag is not a parameter of the method (one set to its default is ignored).
    `qshape decompose` passes both to the estimator; `qshape submit` sends the first as the job's
    ``params`` and the second as fields.
    """
    from qcore.methods import SPARSE_METHODS, method_table

    table = {p.name: p for p in method_table(args.method)}
    given, foreign = {}, []
    for p, takers in _flag_params() + [(METHODS["pca"][0].parameter("mass"), set(METHODS) - SPARSE_METHODS)]:
        value = getattr(args, p.name)
        if value is None:
            continue
        if p.name in table:
            given[p.name] = value
        elif value != p.default:
            foreign.append((p.cli_flag, takers))
    if foreign:
        flags = ", ".join(flag for flag, _ in foreign)
        if args.method not in SPARSE_METHODS and all(takers <= SPARSE_METHODS for _, takers in foreign):
            raise ValueError(f"{flags}: parameters of the sparse methods, not of {args.method}")
        raise ValueError(f"{flags}: not parameters of {args.method}")
    top = {name: given.pop(name, p.default) for name, p in table.items() if p.role == "top"}
    return given, top


_nonnegative_int = _checked(int, lambda v: v >= 0, "expected an integer >= 0")
_positive_float = _checked(float, lambda v: 0 < v < float("inf"), "expected a positive number")


def _client_options() -> argparse.ArgumentParser:
    """--server, --api-key, --retries, --timeout: the options of every command that talks to a server."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("server")
    g.add_argument("--server", metavar="URL", help="the qshape server (default $QSHAPE_SERVER, else http://127.0.0.1:8000)")
    g.add_argument("--api-key", metavar="KEY", help="API key from `qshape keys create` (default $QSHAPE_API_KEY)")
    g.add_argument("--retries", type=_nonnegative_int, default=4,
                   help="retries, with exponential backoff (0.5 s, 1 s, 2 s ...), when the server cannot be reached (default 4)")
    g.add_argument("--timeout", type=_positive_float, default=60.0, metavar="SECONDS",
                   help="seconds to wait for each answer (default 60)")
    return p


def _wait_options(p) -> None:
    p.add_argument("--wait", action="store_true", help="wait for the job to finish, with a progress bar on stderr")
    p.add_argument("--interval", type=_positive_float, default=0.5, metavar="SECONDS", help="--wait: first poll interval")
    p.add_argument("--max-wait", type=_positive_float, metavar="SECONDS", help="--wait: give up (exit 1) after this long")
    p.add_argument("--quiet", action="store_true", help="no progress bar or messages on stderr (errors still)")
    p.add_argument("--json", action="store_true", help="print the job as JSON on stdout (else its id)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="qshape", description="Quaternion shape spaces for mesh sequences.")
    sub = parser.add_subparsers(dest="command", required=True)

    dec = sub.add_parser("decompose", help="decompose a mesh sequence locally and write result.json, weights.npy")
    dec.add_argument("input", help="mesh sequence: .npz with 'vertices' (frames, n, 3) and 'faces' (m, 3), a .zip or folder of OBJ/PLY/OFF frames, or a glTF/GLB with morph targets")
    _method_options(dec)
    dec.add_argument("--out", required=True, help="output folder")
    dec.add_argument("--quiet", action="store_true", help="print nothing but errors")

    client = _client_options()
    up = sub.add_parser("upload", parents=[client], help="upload a mesh sequence to a server; prints the dataset id")
    up.add_argument("file", help="mesh sequence in any supported format (.npz, .zip of frames, .glb/.gltf, one OBJ/PLY/OFF)")
    up.add_argument("--json", action="store_true", help="print the dataset as JSON (else its id)")
    up.add_argument("--quiet", action="store_true", help="no message on stderr")

    sbm = sub.add_parser("submit", parents=[client], help="start a decomposition on a server; prints the job id",
                         description="Start a job on a server: the same method flags as `qshape decompose`. DATASET is a "
                                     "dataset id, or a mesh-sequence file to upload first.")
    sbm.add_argument("dataset", metavar="DATASET", help="a dataset id (ds_...) or a file to upload")
    _method_options(sbm)
    _wait_options(sbm)

    st = sub.add_parser("status", parents=[client], help="show a job (or the latest jobs)")
    st.add_argument("job", nargs="?", metavar="JOB", help="job id (default: list the latest jobs)")
    _wait_options(st)

    dl = sub.add_parser("download", parents=[client], help="download a job's artifacts")
    dl.add_argument("job", metavar="JOB", help="job id")
    dl.add_argument("names", nargs="*", metavar="NAME", help="artifacts to fetch (default: all)")
    dl.add_argument("--out", help="folder to write into (default: ./JOB)")
    dl.add_argument("--quiet", action="store_true", help="no message on stderr")

    enc = sub.add_parser("encode", parents=[client], usage="%(prog)s (JOB FRAMES | --model MODEL.npz FRAMES) [--out WEIGHTS] ...",
                         help="weights, E_RMS and compression ratio of frames in a job's shape space",
                         description="Project frames of a job's mesh onto its shape space: on the server (JOB FRAMES) or "
                                     "locally with a downloaded model.npz (--model MODEL.npz FRAMES). Prints a JSON summary "
                                     "with the E_RMS and the compression ratio.")
    enc.add_argument("inputs", nargs="+", metavar="[JOB] FRAMES", help="job id (without --model) and a mesh-sequence file")
    enc.add_argument("--model", metavar="MODEL.npz", help="encode locally with this shape space (a job's model.npz)")
    enc.add_argument("--out", metavar="WEIGHTS", help="write the weights: .npy (weights; pca/qpca centroids beside it as "
                                                      "NAME.centroids.npy) or .npz (arrays 'weights' and 'centroids'), float32")

    dco = sub.add_parser("decode", parents=[client],
                         usage="%(prog)s (JOB WEIGHTS | --model MODEL.npz WEIGHTS | --model basis.quaternion.glb [WEIGHTS]) "
                               "--out FRAMES ...",
                         help="frames from weights with a job's shape space (.npz or animated .glb)",
                         description="Turn weights back into frames of a job's mesh: on the server (JOB WEIGHTS) or locally "
                                     "(--model MODEL.npz WEIGHTS). The output's suffix picks the format: .npz (vertices, faces) "
                                     "or .glb (morph targets animated by the weights). With --model basis.quaternion.glb "
                                     "the quaternion file is decoded itself (its own frames, or WEIGHTS) into an .npz. "
                                     "Prints a JSON summary with the compression ratio.")
    dco.add_argument("inputs", nargs="*", metavar="[JOB] WEIGHTS",
                     help="job id (without --model) and weights: .npy (frames, K) or (frames, K, 4), or an .npz from encode")
    dco.add_argument("--model", metavar="MODEL", help="decode locally with this shape space: a job's model.npz, or its "
                                                      "basis.quaternion.glb (QSHAPE_quaternion_basis)")
    dco.add_argument("--centroids", metavar="C.npy", help="pca/qpca: per-frame centroids (frames, 3) (default: WEIGHTS' "
                                                          "NAME.centroids.npy, or a job's centroids.npy beside its weights.npy, "
                                                          "if present; without: frames centred at the origin)")
    dco.add_argument("--out", required=True, metavar="FRAMES", help="output: .npz or .glb")
    dco.add_argument("--fps", type=_positive_float, default=24.0, help=".glb: frames per second of the animation (default 24)")

    _listing_parsers(sub, client)

    srv = sub.add_parser("serve", help="run the HTTP API (and, without QSHAPE_BROKER_URL, its worker in-process)")
    srv.add_argument("--host", help="address to bind (default 127.0.0.1; beyond loopback only with API keys)")
    srv.add_argument("--port", type=int, help="port (default 8000)")
    _data_dir_option(srv)

    wrk = sub.add_parser("worker", help="run a Celery worker for the jobs (needs QSHAPE_BROKER_URL)")
    wrk.add_argument("-c", "--concurrency", type=_positive_int, help="jobs run at once (default QSHAPE_WORKER_CONCURRENCY or 1)")
    wrk.add_argument("-P", "--pool", choices=["prefork", "solo", "threads"], default="prefork", help="Celery pool (default prefork)")
    _data_dir_option(wrk)

    keys = sub.add_parser("keys", help="create, list and revoke API keys")
    ksub = keys.add_subparsers(dest="keys_command", required=True)
    kc = ksub.add_parser("create", help="create a key for a tenant and print it (shown only once)")
    kc.add_argument("--tenant", required=True, help="tenant the key belongs to (created if new)")
    kc.add_argument("--name", default="", help="a label for the key")
    _data_dir_option(kc)
    kl = ksub.add_parser("list", help="list keys (ids, tenants, revocation)")
    kl.add_argument("--json", action="store_true", help="print JSON")
    _data_dir_option(kl)
    kr = ksub.add_parser("revoke", help="revoke a key by its id")
    kr.add_argument("key_id", help="the key id (the part after 'qsk_', as in `qshape keys list`)")
    _data_dir_option(kr)

    ten = sub.add_parser("tenants", help="list tenants with their usage and limits; set one tenant's own limits")
    tsub = ten.add_subparsers(dest="tenants_command", required=True)
    tl = tsub.add_parser("list", help="each tenant: datasets, stored bytes, active and running jobs, and the limits")
    tl.add_argument("--json", action="store_true", help="print JSON")
    _data_dir_option(tl)
    tq = tsub.add_parser("quota", help="set a tenant's own limits (the others keep the settings' values)",
                         description="Replace, for one tenant, the limits every tenant has from the settings "
                                     "(QSHAPE_MAX_ACTIVE_JOBS, QSHAPE_TENANT_*): N (0: no limit), or 'default' to "
                                     "go back to the setting. Limits not given keep what they were.")
    tq.add_argument("--tenant", required=True, help="the tenant's name (as in `qshape keys create --tenant`)")
    tq.add_argument("--json", action="store_true", help="print the tenant's usage and limits as JSON")
    from service.limits import TENANT_LIMITS

    for name, (_, what) in TENANT_LIMITS.items():
        tq.add_argument(f"--{name.replace('_', '-')}", dest=name, type=_limit_value, default=_UNSET, help=what)
    _data_dir_option(tq)

    dbp = sub.add_parser("db", help="migrate the records' database to this release (every start does it too)")
    dbsub = dbp.add_subparsers(dest="db_command", required=True)
    du = dbsub.add_parser("upgrade", help="upgrade the database to the newest revision and print it",
                          description="Upgrade the database (QSHAPE_DATABASE_URL, else DATA_DIR/qshape.db) to this "
                                      "release's newest revision, under a lock; a database made before migrations "
                                      "is checked and stamped. serve, worker and keys do the same at start.")
    _data_dir_option(du)

    sub.add_parser("warmup", help="compile the sparse methods' kernels into the disk cache (NUMBA_CACHE_DIR) now, "
                                  "as an image build does; serve and worker do it before taking jobs")
    sch = sub.add_parser("schema", help="write the OpenAPI document of the HTTP API")
    sch.add_argument("--out", help="file to write (default: stdout)")
    sch.add_argument("--check", action="store_true", help="exit 1 if --out differs from the generated document")
    return parser


_page_size = _checked(int, lambda v: 1 <= v <= 1000, "--page-size takes 1 to 1000")


def _listing_parsers(sub, client) -> None:
    """`qshape datasets`, `jobs`, `cancel` and `delete`: the caller's datasets and jobs on a server."""
    from .states import JOB_STATES as STATES

    pages = argparse.ArgumentParser(add_help=False)
    pages.add_argument("--page-size", type=_page_size, default=100, metavar="N",
                       help="items per request; every page is fetched (default 100)")
    pages.add_argument("--json", action="store_true", help="print the list as JSON (else one line per item)")

    sub.add_parser("datasets", parents=[client, pages], help="list your datasets, newest first",
                   description="List the caller's datasets, newest first, one line each: id, frames, vertices, "
                               "triangles, upload time, file name.")
    jl = sub.add_parser("jobs", parents=[client, pages], help="list your jobs, newest first, optionally filtered",
                        description="List the caller's jobs, newest first, one line each: id, method, K, state, "
                                    "progress, dataset.")
    jl.add_argument("--state", action="append", choices=STATES, help="only jobs in this state (repeatable)")
    jl.add_argument("--dataset", dest="dataset_id", metavar="DATASET", help="only jobs of this dataset (ds_...)")
    jl.add_argument("--method", choices=sorted(METHODS), help="only jobs of this method")
    jl.add_argument("--limit", type=_positive_int, metavar="N", help="at most N jobs (default: all)")
    jl.add_argument("--offset", type=_nonnegative_int, default=0, metavar="N", help="skip the newest N jobs")

    cn = sub.add_parser("cancel", parents=[client], help="cancel a queued or running job; prints its id",
                        description="Cancel a job: a queued job never starts, a running one stops at its next "
                                    "progress report and keeps no artifacts. A finished job is refused (exit 2).")
    cn.add_argument("job", metavar="JOB", help="job id (job_...)")
    cn.add_argument("--json", action="store_true", help="print the cancelled job as JSON (else its id)")
    cn.add_argument("--quiet", action="store_true", help="no message on stderr")

    de = sub.add_parser("delete", parents=[client], help="delete finished jobs and datasets; prints each id deleted",
                        description="Delete jobs (job_...: with their artifacts; a queued or running job must be "
                                    "cancelled first) and datasets (ds_...: refused while a job on it is queued or "
                                    "running; finished jobs keep their artifacts), in the order given. Stops at the "
                                    "first refusal; the ids printed are those deleted.")
    de.add_argument("ids", nargs="+", metavar="ID", help="a job id (job_...) or a dataset id (ds_...)")
    de.add_argument("--quiet", action="store_true", help="no message on stderr")


def _data_dir_option(p) -> None:
    p.add_argument("--data-dir", help="where the embedded database, broker and artifacts live (default QSHAPE_DATA_DIR)")


def _settings(args, **extra):
    from service.settings import Settings

    return Settings.from_env(data_dir=getattr(args, "data_dir", None), **extra)


def _serve(args) -> int:
    from service import logs
    from service.app import create_app
    from service.auth import any_active_keys
    from service.db import Database
    from service.server import serve

    settings = _settings(args, host=args.host, port=args.port)
    logs.configure(settings.log_level, settings.log_format)
    db = Database(settings.resolved_database_url)
    db.upgrade()
    has_keys = any_active_keys(db)
    db.dispose()
    where = f"http://{settings.host}:{settings.port}"
    if not has_keys and not settings.loopback_only:
        print(f"qshape: error: refusing to listen on {settings.host}: no API keys are configured. Create one with "
              f"`qshape keys create --tenant NAME`, or bind to 127.0.0.1.", file=sys.stderr)
        return 2
    mode = "embedded (in-process worker)" if settings.embedded else "distributed (jobs go to QSHAPE_BROKER_URL)"
    print(f"qshape: serving {where} in {mode} mode; data in {settings.data_dir.absolute()}", file=sys.stderr)
    if not has_keys:
        print("qshape: no API keys configured: serving without authentication, on loopback only. "
              "Create keys with `qshape keys create --tenant NAME`.", file=sys.stderr)
    serve(create_app(settings), settings)
    return 0


def _worker(args) -> int:
    import os

    from service import logs
    from service.db import Database
    from worker import make_celery

    settings = _settings(args, worker_concurrency=args.concurrency)
    if settings.embedded:
        print("qshape: error: `qshape worker` needs QSHAPE_BROKER_URL (e.g. redis://localhost:6379/0); "
              "without it `qshape serve` runs its own worker", file=sys.stderr)
        return 2
    logs.configure(settings.log_level, settings.log_format)
    Database(settings.resolved_database_url).upgrade()
    app = make_celery(settings)
    _warm_worker_kernels(args.pool)
    app.worker_main([
        "worker", "--queues", settings.queue, "--concurrency", str(settings.worker_concurrency), "--pool", args.pool,
        "--hostname", f"qshape-{os.getpid()}@%h", "--loglevel", settings.log_level, "--without-gossip", "--without-mingle",
    ])
    return 0


def _warm_worker_kernels(pool: str) -> None:
    """Compile the kernels (or load them) before the worker takes a task (:mod:`qcore.warmup`): in a
    process of its own, which fills the disk cache without starting kernel threads in a process
    that will fork, then in each process that runs tasks (this one, or each prefork child)."""
    import subprocess

    from celery.signals import worker_process_init

    from qcore.warmup import warm_kernels

    subprocess.run([sys.executable, "-m", "qcore.warmup"], check=True)
    if pool == "prefork":
        worker_process_init.connect(lambda **_: warm_kernels(), weak=False)
    else:
        warm_kernels()


def _keys(args) -> int:
    """`qshape keys create|list|revoke`."""
    return _on_database(args, _keys_on)


def _tenants(args) -> int:
    """`qshape tenants list|quota`."""
    return _on_database(args, _tenants_on)


def _tenants_on(db, args) -> int:
    from sqlalchemy import select

    from service import quotas
    from service.db import Tenant
    from service.limits import TENANT_LIMITS

    db.upgrade()
    settings = _settings(args)
    if args.tenants_command == "quota":
        with db.session() as s:
            tenant_id = s.execute(select(Tenant.id).where(Tenant.name == args.tenant.strip())).scalar_one_or_none()
        if tenant_id is None:
            raise ValueError(f"no tenant {args.tenant!r} (tenants come with their first key: qshape keys create --tenant)")
        given = {name: None if getattr(args, name) == "default" else getattr(args, name)
                 for name in TENANT_LIMITS if getattr(args, name) is not _UNSET}
        if not given:
            raise ValueError("give at least one limit, e.g. --datasets 100 (0: no limit, 'default': the setting's)")
        quotas.set_limits(db, tenant_id, **given)
    with db.session() as s:
        tenants = s.execute(select(Tenant.id, Tenant.name).order_by(Tenant.name)).all()
    if args.tenants_command == "quota":
        tenants = [t for t in tenants if t.name == args.tenant.strip()]
    rows = []
    for tenant_id, name in tenants:
        limits = quotas.limits_of(db, settings, tenant_id)
        rows.append({"tenant": name, "usage": quotas.usage_of(db, tenant_id),
                     "limits": {k: getattr(limits, k) for k in TENANT_LIMITS}, "own": sorted(limits.own)})
    if getattr(args, "json", False):
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'tenant':<24}" + "".join(f"{k:>22}" for k in TENANT_LIMITS))
    for r in rows:
        cells = []
        for k in TENANT_LIMITS:
            cap = r["limits"][k]
            used = "" if k not in r["usage"] else f"{r['usage'][k]} / "
            cells.append(f"{used}{cap or 'no limit'}{'*' if k in r['own'] else ''}")
        print(f"{r['tenant']:<24}" + "".join(f"{c:>22}" for c in cells))
    print("(used / limit; * this tenant's own, else the setting's)", file=sys.stderr)
    return 0


def _db(args) -> int:
    """`qshape db upgrade`: prints the revision the database is at."""
    def upgrade(db, _args) -> int:
        from service.db import redact_url

        revision = db.upgrade()
        print(f"qshape: {redact_url(db.url)} is at revision {revision}, this release's newest", file=sys.stderr)
        print(revision)
        return 0

    return _on_database(args, upgrade)


def _on_database(args, run) -> int:
    """``run(db, args)`` on the database of the settings; exit 1, naming it, when it cannot be used."""
    from sqlalchemy.exc import SQLAlchemyError

    from service.db import Database, redact_url
    from service.migrations import SchemaMismatch

    url = _settings(args).resolved_database_url
    db = Database(url)
    try:
        return run(db, args)
    except (SQLAlchemyError, OSError, ImportError, SchemaMismatch) as exc:  # unreachable, refused, unwritable, no driver, not ours
        reason = redact_url(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        print(f"qshape: error: cannot use the database {redact_url(url)}: {reason}", file=sys.stderr)
        return 1
    finally:
        db.dispose()


def _keys_on(db, args) -> int:
    from pathlib import Path

    from sqlalchemy.engine import make_url

    from service.auth import LOCAL_TENANT, any_active_keys, create_key, list_keys, revoke_key
    from service.db import redact_url

    new = db.is_sqlite and not Path(make_url(db.url).database or "").exists()
    db.upgrade()
    if args.keys_command == "create":
        first = not any_active_keys(db)
        key_id, key = create_key(db, args.tenant, args.name)
        where = redact_url(db.url)
        if new:
            print(f"qshape: note: {where} is a new database; serve with the same --data-dir or QSHAPE_DATABASE_URL "
                  f"for the server to know this key", file=sys.stderr)
        print(f"qshape: key created in {where}: id {key_id}, tenant {args.tenant!r}; it is shown only now:", file=sys.stderr)
        print(key)
        if first and args.tenant.strip() != LOCAL_TENANT:
            _warn_local_data(db, args)
    elif args.keys_command == "list":
        rows = list_keys(db)
        if args.json:
            print(json.dumps(rows, indent=2))
        else:
            print(f"{'id':<14}{'tenant':<24}{'name':<20}{'created':<30}revoked")
            for r in rows:
                print(f"{r['id']:<14}{r['tenant']:<24}{r['name']:<20}{r['created_at']:<30}{r['revoked_at'] or '-'}")
    else:
        revoke_key(db, args.key_id)
        print(f"qshape: revoked key {args.key_id}", file=sys.stderr)
    return 0


def _warn_local_data(db, args) -> None:
    """After the first active key: the datasets and jobs made without a key (tenant ``local``), now out of sight."""
    from sqlalchemy import select

    from service import repository
    from service.auth import LOCAL_TENANT
    from service.db import Tenant

    with db.session() as s:
        tid = s.execute(select(Tenant.id).where(Tenant.name == LOCAL_TENANT)).scalar_one_or_none()
    n_ds, n_jobs = repository.holdings(db, tid)
    if not (n_ds or n_jobs):
        return
    again = "qshape keys create --tenant local" + (f" --data-dir {args.data_dir}" if args.data_dir else "")
    print(f"qshape: warning: this is the first API key, so from now on every request needs one. The {n_ds} "
          f"dataset{'s' if n_ds != 1 else ''} and {n_jobs} job{'s' if n_jobs != 1 else ''} made without a key belong "
          f"to the tenant {LOCAL_TENANT!r}, which a key of tenant {args.tenant!r} does not see; to reach them, create a "
          f"key for that tenant: `{again}`", file=sys.stderr)


def openapi_document() -> str:
    """The OpenAPI document of the app, as committed in api-schema/openapi.json."""
    from service.app import create_app
    from service.settings import Settings

    app = create_app(Settings(data_dir="/nonexistent-qshape-schema", log_format="text"))
    return json.dumps(app.openapi(), indent=2, sort_keys=True) + "\n"


def _schema(args) -> int:
    from pathlib import Path

    text = openapi_document()
    if args.out is None:
        sys.stdout.write(text)
        return 0
    out = Path(args.out)
    if args.check:
        if not out.exists() or out.read_text() != text:
            print(f"qshape: {out} is out of date; run `qshape schema --out {out}`", file=sys.stderr)
            return 1
        return 0
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    return 0


def _decompose(args) -> int:
    from service.jobspec import DecompositionSpec
    from worker import dataset_name, decompose

    own, top = _method_params(args)
    params = {**own, **top}
    spec = DecompositionSpec(args.method, n_components=args.n_components, energy=args.energy, folds=args.folds,
                             seed=args.seed, params=params, target_error=args.target_error, max_bytes=args.max_bytes)
    spec.check()
    if not spec.chooses_k:
        spec.estimator()  # validate parameters before reading the input
    sequence = load_sequence(args.input)
    result = decompose(sequence, spec, args.out, name=dataset_name(args.input))
    if not args.quiet:
        curves = result["error_curves"]
        summary = {
            "method": result["method"],
            "n_frames": result["n_frames"],
            "n_vertices": result["n_vertices"],
            "n_components": result["n_components"],
            "train_erms": curves["train_erms"][-1],
            "test_erms": None if curves["test_erms"] is None else curves["test_erms"][-1],
            "fit_seconds": round(result["timings"]["fit_seconds"], 4),
            "bytes": {name: a["bytes"] for name, a in result["artifacts"].items()},
            "selection": None if result["selection"] is None else result["selection"]["rule"],
            "out": str(args.out),
        }
        print(json.dumps(summary))
    return 0


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "decompose":
            return _decompose(args)
        if args.command == "serve":
            return _serve(args)
        if args.command == "worker":
            return _worker(args)
        if args.command == "keys":
            return _keys(args)
        if args.command == "tenants":
            return _tenants(args)
        if args.command == "db":
            return _db(args)
        if args.command == "schema":
            return _schema(args)
        if args.command == "warmup":
            from qcore.warmup import main as warmup

            warmup()
            return 0
        from .cli_client import COMMANDS, run

        if args.command in COMMANDS:
            return run(args)
    except (MeshSequenceError, ValueError) as exc:
        print(f"qshape: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        if exc.name is None or exc.name.split(".")[0] not in SERVICE_MODULES:
            raise
        print(f"qshape: error: `qshape {args.command}` needs the service extra, which is not installed "
              f"(no module {exc.name!r}): pip install 'qshape[service]'", file=sys.stderr)
        return 2
    except Exception as exc:
        sa = sys.modules.get("sqlalchemy.exc")  # imported by the commands that use a database
        if sa is None or not isinstance(exc, sa.SQLAlchemyError):
            raise
        print(f"qshape: error: cannot use the database: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
