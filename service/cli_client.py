"""The client commands of `qshape`: upload, submit, status, download, encode, decode, datasets, jobs,
cancel, delete.

They talk to ``--server URL`` (default ``$QSHAPE_SERVER``, else http://127.0.0.1:8000) with
``--api-key`` (default ``$QSHAPE_API_KEY``) through :class:`service.client.QShapeClient`;
``encode`` and ``decode`` also run locally on a job's ``model.npz`` (``--model``), with the same
code as the server (:mod:`service.codec`).

Output: what a script wants on stdout (an id, a path, a JSON summary, a listing's one line per
dataset or job, or with ``--json`` the JSON), messages and the progress bar on stderr.  Errors
print ``qshape: error: <message>`` -- for a refused request, the server's own message -- and exit
2 for a 4xx or a bad local input, 1 when the server stays unreachable after the retries (or
answers 5xx), or when a job waited for is cancelled.  A failed job exits 2, like `qshape
decompose` on the same input.
"""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .client import QShapeClient

#: the client's HTTP stack is the service extra (``qshape[service]``); ``encode``/``decode`` with
#: ``--model`` run locally without it, so :mod:`service.client` is imported when a server is used

__all__ = ["COMMANDS", "run"]


def _say(args, message: str) -> None:
    if not getattr(args, "quiet", False):
        print(f"qshape: {message}", file=sys.stderr)


def _client(args) -> "QShapeClient":
    from .client import QShapeClient

    def on_retry(message, delay):
        print(f"qshape: {message}", file=sys.stderr)

    return QShapeClient(args.server, args.api_key, timeout=args.timeout, retries=args.retries, on_retry=on_retry)


def _print_json(value) -> None:
    print(json.dumps(value, indent=2, default=_jsonable))


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(type(value).__name__)


# ------------------------------------------------------------------------------------------------
# datasets and jobs
# ------------------------------------------------------------------------------------------------


def _describe_dataset(d: dict) -> str:
    return f"dataset {d['id']} ({d['n_frames']} frames, {d['n_vertices']} vertices, {d['n_faces']} triangles)"


def upload(args) -> int:
    with _client(args) as qs:
        d = qs.upload(args.file)
    _say(args, f"uploaded {args.file}: {_describe_dataset(d)}")
    return _answer(args, d)


def _size(job: dict) -> str:
    spec = job.get("spec") or {}
    if job.get("n_components"):
        return f"K={job['n_components']}"
    for key in ("n_components", "energy", "target_error", "max_bytes"):
        if spec.get(key) is not None:
            return f"K={spec[key]}" if key == "n_components" else f"{key}={spec[key]}"
    return "K=?"


def _follow(qs: "QShapeClient", job: dict, args) -> int:
    from .client import ProgressBar

    """--wait: poll with a progress bar; the exit code of the job's final state."""
    bar = None if args.quiet else ProgressBar(sys.stderr)
    try:
        job = qs.wait(job["id"], interval=args.interval, timeout=args.max_wait, on_progress=bar)
    except KeyboardInterrupt:
        print(f"\nqshape: stopped waiting; job {job['id']} goes on (follow it with `qshape status {job['id']} --wait`)",
              file=sys.stderr)
        return 130
    return _finish(job, args)


def _answer(args, record: dict) -> int:
    """What a command prints on stdout: the record's id, or with --json the record."""
    _print_json(record) if args.json else print(record["id"])
    return 0


def _finish(job: dict, args) -> int:
    _answer(args, job)
    t = job.get("timings") or {}
    if job["state"] == "succeeded":
        run = t.get("run_seconds")
        took = f" in {run:.1f} s" if run is not None else ""
        _say(args, f"job {job['id']} succeeded{took} ({job['method']}, {_size(job)}); artifacts: {', '.join(job['artifacts'])}; "
                   f"fetch them with `qshape download {job['id']}`")
        return 0
    if job["state"] == "failed":
        print(f"qshape: error: job {job['id']} failed: {job.get('error') or 'no error message'}", file=sys.stderr)
        return 2
    if job["state"] == "cancelled":
        print(f"qshape: error: job {job['id']} was cancelled", file=sys.stderr)
        return 1
    return 0


def submit(args) -> int:
    from .cli import _method_params

    own, top = _method_params(args)  # ValueError (exit 2) before anything is sent
    with _client(args) as qs:
        dataset = args.dataset
        if Path(dataset).is_file():
            d = qs.upload(dataset)
            _say(args, f"uploaded {dataset}: {_describe_dataset(d)}")
            dataset = d["id"]
        job = qs.submit(dataset, args.method, n_components=args.n_components, energy=args.energy, folds=args.folds,
                        seed=args.seed, mass=top.get("mass"), center=top.get("center", "centroid"), params=own,
                        target_error=args.target_error, max_bytes=args.max_bytes)
        _say(args, f"job {job['id']} {job['state']} ({args.method}, {_size(job)}, dataset {dataset})")
        if not args.wait:
            return _answer(args, job)
        return _follow(qs, job, args)


def _show_job(job: dict) -> None:
    p = job.get("progress") or {}
    t = job.get("timings") or {}
    line = f"{job['id']}  {job['method']}  {_size(job)}  {job['state']}  {100 * (p.get('fraction') or 0):.0f}%"
    if job["state"] in ("queued", "running") and p.get("stage"):
        line += f"  {p['stage']}" + (f" ({p['iteration']})" if p.get("iteration") is not None else "")
    print(line)
    print(f"  dataset {job['dataset_id']}, attempts {job['attempts']}, created {t.get('created_at')}"
          + (f", ran {t['run_seconds']:.2f} s" if t.get("run_seconds") is not None else ""))
    if job.get("error"):
        print(f"  error: {job['error']}")
    if job.get("artifacts"):
        print(f"  artifacts: {', '.join(job['artifacts'])}")


def status(args) -> int:
    with _client(args) as qs:
        if args.job is None:
            if args.wait:
                raise ValueError("--wait needs a JOB")
            _print_rows(qs.jobs(limit=20), _job_row, args.json)
            return 0
        job = qs.status(args.job)
        if args.wait:  # like `submit --wait`: the job id (or JSON), and the exit code of its final state
            return _follow(qs, job, args)
        if args.json:
            _print_json(job)
        else:
            _show_job(job)
        return 0


def _job_row(job: dict) -> str:
    p = job.get("progress") or {}
    return (f"{job['id']}  {job['method']:<16} {_size(job):<10} {job['state']:<10} "
            f"{100 * (p.get('fraction') or 0):3.0f}%  {job['dataset_id']}")


def _dataset_row(d: dict) -> str:
    return (f"{d['id']}  {d['n_frames']:>6} frames {d['n_vertices']:>8} vertices {d['n_faces']:>8} triangles  "
            f"{d['created_at']}  {d['filename']}")


def _print_rows(items: list, row, as_json: bool) -> None:
    """A listing on stdout: one ``row(item)`` line per item, or with --json the list as JSON."""
    if as_json:
        _print_json(items)
    else:
        for item in items:
            print(row(item))


def datasets(args) -> int:
    with _client(args) as qs:
        _print_rows(qs.datasets(page_size=args.page_size), _dataset_row, args.json)
    return 0


def jobs(args) -> int:
    with _client(args) as qs:
        found = qs.jobs(args.limit, args.state, dataset_id=args.dataset_id, method=args.method, offset=args.offset,
                        page_size=args.page_size)
    _print_rows(found, _job_row, args.json)
    return 0


def cancel(args) -> int:
    with _client(args) as qs:
        job = qs.cancel(args.job)
    _say(args, f"job {job['id']} cancelled")
    return _answer(args, job)


_KINDS = {"job_": "job", "ds_": "dataset"}


def delete(args) -> int:
    """Delete jobs and datasets in the order given, each id on stdout once deleted; stop at the first refusal."""
    kinds = [next((kind for prefix, kind in _KINDS.items() if i.startswith(prefix)), None) for i in args.ids]
    for i, kind in zip(args.ids, kinds):
        if kind is None:  # before anything is sent
            raise ValueError(f"{i}: not a job id (job_...) or a dataset id (ds_...)")
    with _client(args) as qs:
        for i, kind in zip(args.ids, kinds):
            qs.delete_job(i) if kind == "job" else qs.delete_dataset(i)
            print(i, flush=True)
            _say(args, f"deleted {kind} {i}")
    return 0


def download(args) -> int:
    folder = Path(args.out) if args.out else Path(args.job)
    with _client(args) as qs:
        paths = qs.download_all(args.job, folder, args.names or None)
    for p in paths:
        print(p)
    _say(args, f"downloaded {len(paths)} artifact{'s' if len(paths) != 1 else ''} of job {args.job} into {folder}")
    return 0


# ------------------------------------------------------------------------------------------------
# encode and decode, on the server or locally
# ------------------------------------------------------------------------------------------------


def _split(args, what: str) -> tuple[str | None, str]:
    """(job, path) of ``[JOB] PATH``: one positional with --model, two without."""
    if args.model is not None:
        if len(args.inputs) != 1:
            raise ValueError(f"with --model give only {what} (a JOB is for the server)")
        return None, args.inputs[0]
    if len(args.inputs) != 2:
        raise ValueError(f"give JOB {what} (on the server) or --model MODEL.npz {what} (locally)")
    return args.inputs[0], args.inputs[1]


def _write_weights(out: Path, weights: np.ndarray, centroids) -> list[str]:
    from qcore.atomic import write_bytes_atomic

    def npy(a) -> bytes:
        buf = io.BytesIO()
        np.save(buf, np.asarray(a, dtype=np.float32), allow_pickle=False)
        return buf.getvalue()

    suffix = out.suffix.lower()
    if suffix == ".npz":
        arrays = {"weights": np.asarray(weights, dtype=np.float32)}
        if centroids is not None:
            arrays["centroids"] = np.asarray(centroids, dtype=np.float32)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        write_bytes_atomic(out, buf.getvalue())
        return [str(out)]
    if suffix != ".npy":
        raise ValueError(f"{out}: --out must end in .npy or .npz")
    written = [str(write_bytes_atomic(out, npy(weights)))]
    if centroids is not None:
        written.append(str(write_bytes_atomic(_centroids_beside(out), npy(centroids))))
    return written


def _centroids_beside(weights_path: Path) -> Path:
    return weights_path.with_name(weights_path.stem + ".centroids.npy")


def encode(args) -> int:
    job, frames = _split(args, "FRAMES")
    if job is None:
        from qcore.io import load_sequence

        from . import codec

        space = codec.load_space(args.model)
        seq = load_sequence(frames)
        try:
            out = codec.encode(space, seq.vertices, seq.faces)
        except codec.CodecError as exc:
            raise ValueError(f"{frames}: {exc.message}") from None
        where = {"model": str(args.model)}
    else:
        with _client(args) as qs:
            out = qs.encode(job, frames)
        where = {"job": job}
    written = _write_weights(Path(args.out), out["weights"], out.get("centroids")) if args.out else []
    comp = out["compression"]
    summary = {**where, "method": out["method"], "n_frames": out["n_frames"], "n_components": out["n_components"],
               "quaternion": out["quaternion"], "weights_shape": list(np.shape(out["weights"])),
               "e_rms": out["e_rms_all"], "e_rms_max_frame": max(out["e_rms"]),
               "compression_ratio": comp["ratio"], "raw_bytes": comp["raw_bytes"], "compressed_bytes": comp["bytes"],
               "out": written}
    print(json.dumps(summary))
    return 0


def _read_weights(path: str, centroids_path: str | None) -> tuple[np.ndarray, np.ndarray | None, str | None]:
    """Weights (and centroids, and where they came from) of `qshape decode`'s input."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such file")
    centroids, source = None, None
    try:
        if p.suffix.lower() == ".npz":
            with np.load(p, allow_pickle=False) as z:
                if "weights" not in z.files:
                    raise ValueError(f"{p}: an .npz of weights needs an array 'weights' (it has {', '.join(z.files) or 'none'})")
                weights = z["weights"]
                if "centroids" in z.files:
                    centroids, source = z["centroids"], f"{p}:centroids"
        else:
            weights = np.load(p, allow_pickle=False)
            if not isinstance(weights, np.ndarray):
                raise ValueError(f"{p}: expected a .npy array")
            # NAME.centroids.npy as `qshape encode` writes it, or a job's own centroids.npy beside its weights.npy
            beside = [_centroids_beside(p)] + ([p.with_name("centroids.npy")] if p.name == "weights.npy" else [])
            found = [c for c in beside if c.is_file()]
            if centroids_path is None and found:
                centroids_path = str(found[0])
        if centroids_path is not None:
            if not Path(centroids_path).is_file():
                raise ValueError(f"{centroids_path}: no such file")
            centroids, source = np.load(centroids_path, allow_pickle=False), centroids_path
    except (OSError, EOFError) as exc:
        raise ValueError(f"{p}: not a .npy or .npz of weights ({exc})") from None
    return weights, centroids, source


def _decode_quaternion_file(args) -> int:
    """`qshape decode --model basis.quaternion.glb [WEIGHTS] --out frames.npz`: the file's own decoder."""
    from qcore.atomic import write_bytes_atomic
    from qcore.gltf_quaternion import decode_quaternion_frames, read_quaternion_basis

    out = Path(args.out)
    if out.suffix.lower() != ".npz":
        raise ValueError(f"{out}: decoding basis.quaternion.glb writes frames as .npz (vertices, faces)")
    if len(args.inputs) > 1:
        raise ValueError("with --model basis.quaternion.glb give at most WEIGHTS (default: the file's own frames)")
    qf = read_quaternion_basis(args.model)
    weights = centroids = None
    if args.inputs:
        weights, centroids, source = _read_weights(args.inputs[0], args.centroids)
        if source is not None and args.centroids is None:
            print(f"qshape: using the centroids in {source}", file=sys.stderr)
        if centroids is None and qf.translations is not None:
            print("qshape: no centroids given: the frames are centred at the origin", file=sys.stderr)
    frames = decode_quaternion_frames(qf, weights, centroids)
    buf = io.BytesIO()
    arrays = {"vertices": frames.astype(np.float32)}
    if qf.faces is not None:
        arrays["faces"] = qf.faces.astype(np.int32)
    np.savez(buf, **arrays)
    write_bytes_atomic(out, buf.getvalue())
    print(json.dumps({"model": str(args.model), "n_frames": int(frames.shape[0]), "n_vertices": int(frames.shape[1]),
                      "n_components": int(qf.components.shape[0]), "weights": "the file's" if weights is None else
                      str(args.inputs[0]), "format": "npz", "out": str(out)}))
    return 0


def decode(args) -> int:
    if args.model is not None and Path(args.model).suffix.lower() in (".glb", ".gltf"):
        return _decode_quaternion_file(args)
    job, weights_path = _split(args, "WEIGHTS")
    out = Path(args.out)
    fmt = out.suffix.lower().lstrip(".")
    if fmt not in ("npz", "glb"):
        raise ValueError(f"{out}: --out must end in .npz (frames) or .glb (glTF morph targets and animation)")
    weights, centroids, source = _read_weights(weights_path, args.centroids)
    if source is not None and args.centroids is None:
        print(f"qshape: using the centroids in {source}", file=sys.stderr)
    if job is None:
        from . import codec

        space = codec.load_space(args.model)
        if centroids is None and not space.sparse:
            print(f"qshape: no centroids given: the {space.method} frames are centred at the origin", file=sys.stderr)
        try:
            comp = codec.write_frames(out, space, weights, centroids, fps=args.fps)
        except codec.CodecError as exc:
            raise ValueError(f"{weights_path if exc.field == 'weights' else source}: {exc.message}") from None
        summary = {"model": str(args.model), "method": space.method, "n_frames": comp["n_frames"],
                   "n_vertices": comp["n_vertices"], "format": fmt, "compression_ratio": comp["ratio"],
                   "raw_bytes": comp["raw_bytes"], "compressed_bytes": comp["bytes"], "out": str(out)}
    else:
        with _client(args) as qs:
            info = qs.decode(job, weights, centroids, format=fmt, out=out, fps=args.fps)
        summary = {"job": job, "n_frames": info["n_frames"], "format": fmt, "compression_ratio": info["compression_ratio"],
                   "raw_bytes": info["raw_bytes"], "compressed_bytes": info["compressed_bytes"], "out": str(info["path"])}
    print(json.dumps(summary))
    return 0


COMMANDS = {"upload": upload, "submit": submit, "status": status, "download": download, "encode": encode, "decode": decode,
            "datasets": datasets, "jobs": jobs, "cancel": cancel, "delete": delete}


def run(args) -> int:
    """Run a client command; ClientError becomes ``qshape: error: ...`` and its exit code."""
    try:
        return COMMANDS[args.command](args)
    except Exception as exc:
        client = sys.modules.get("service.client")  # a ClientError comes only from an imported client
        if client is None or not isinstance(exc, client.ClientError):
            raise
        message = exc.message
        if exc.status == 401:
            message += " (give an API key with --api-key or QSHAPE_API_KEY)"
        print(f"qshape: error: {message}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("\nqshape: interrupted", file=sys.stderr)
        return 130
    finally:
        sys.stdout.flush()

