"""The evaluation figures of a decomposition, drawn from ``result.json`` alone (thesis chapters 6, 7).

* :func:`plot_error_curves` -- ``error_curves.png``: training and (cross-validated) test E_RMS
  (6.1) against the number of components and against memory, like Figures 6.1 and 6.5.  Several
  results (e.g. pca and qpca of one dataset) may be overlaid.
* :func:`plot_variance` -- ``variance.png`` (pca/qpca): the explained variance of each component
  and its cumulative sum, the quantity of (4.6), like Figure 6.3.
* :func:`plot_convergence` -- ``convergence.png`` (sparse methods): the data, sparsity and
  Laplacian terms and the total objective per recorded iteration, like Figure 7.7.
* :func:`plot_rate_distortion` -- ``rate_distortion.png``: E_RMS against the bytes of each shippable
  form (native float32 basis, ``basis.glb``, ``basis.compact.glb``, ``basis.quaternion.glb``), one
  point per K of the result's ``rate_distortion`` table.
* :func:`write_plots` -- the ones that apply to a result, into a folder.

Drawing uses matplotlib's Agg canvas on a private Figure (no pyplot state, safe in a worker
thread); PNGs carry no timestamp or version metadata, so equal results give equal bytes on a
given matplotlib, and files are written atomically.
"""

from __future__ import annotations

import functools
import io
from pathlib import Path

import numpy as np

from .atomic import write_bytes_atomic

__all__ = ["plot_error_curves", "plot_variance", "plot_convergence", "plot_rate_distortion", "write_plots", "PLOT_FILES"]

PLOT_FILES = ("error_curves.png", "variance.png", "convergence.png", "rate_distortion.png")
#: (bytes key, E_RMS: the file's own or the model's, label) of each form in ``rate_distortion``
_FORMS = (("native", None, "native float32 basis"), ("glb", None, "basis.glb"),
          ("compact_glb", "compact_glb", "basis.compact.glb"), ("quaternion_glb", "quaternion_glb", "basis.quaternion.glb"))
_DPI = 100
_PNG_METADATA = {"Software": None}
_STYLE = {"font.size": 9, "axes.grid": True, "grid.alpha": 0.3, "savefig.dpi": _DPI, "svg.hashsalt": "qshape",
          "path.simplify": False}


def _figure(width: float, height: float):
    """A figure with fixed margins (a layout engine would cost more than the drawing itself)."""
    from matplotlib.figure import Figure, SubplotParams

    margins = SubplotParams(left=0.1, right=0.98, bottom=0.17, top=0.85, wspace=0.3)
    return Figure(figsize=(width, height), dpi=_DPI, subplotpars=margins)


def _styled(draw):
    """Run a drawing function under qshape's fixed rcParams (whatever the caller's are)."""

    @functools.wraps(draw)
    def wrapper(*args, **kwargs):
        import matplotlib

        with matplotlib.rc_context(_STYLE):
            return draw(*args, **kwargs)

    return wrapper


def _save(fig, path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata=_PNG_METADATA)
    return write_bytes_atomic(path, buf.getvalue())


def _numbers(values, name: str, where: str) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {name} must be a list of numbers") from None
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"{where}: {name} must be a non-empty list of numbers")
    return a


def _label(result: dict) -> str:
    return str(result.get("method", "?"))


def _check_result(result) -> dict:
    if not isinstance(result, dict):
        raise ValueError(f"a result must be the dict of result.json, got {type(result).__name__}")
    return result


def _curves(result: dict) -> dict:
    where = f"result of {_label(result)}"
    curves = result.get("error_curves")
    if not isinstance(curves, dict):
        raise ValueError(f"{where}: error_curves is missing")
    ks = _numbers(curves.get("components"), "error_curves.components", where)
    train = _numbers(curves.get("train_erms"), "error_curves.train_erms", where)
    memory = _numbers(curves.get("memory_floats"), "error_curves.memory_floats", where)
    test = curves.get("test_erms")
    test = None if test is None else _numbers(test, "error_curves.test_erms", where)
    for name, a in (("train_erms", train), ("memory_floats", memory), ("test_erms", test)):
        if a is not None and len(a) != len(ks):
            raise ValueError(f"{where}: error_curves.{name} has {len(a)} entries, components has {len(ks)}")
    return {"components": ks, "train": train, "test": test, "memory": memory, "folds": curves.get("folds")}


def _log_if_positive(ax, *arrays) -> None:
    values = np.concatenate([a for a in arrays if a is not None])
    if values.size and np.all(values > 0) and values.max() / values.min() > 20:
        ax.set_yscale("log")


@_styled
def plot_error_curves(results, path) -> Path:
    """``error_curves.png``: E_RMS (6.1) against K (left) and against memory (right), Figures 6.1/6.5.

    ``results`` is one result.json dict or a list of them (overlaid, one colour per result);
    memory is the floats of K dense components (3n per real, 4n per quaternion component).
    """
    results = [results] if isinstance(results, dict) else list(results)
    if not results:
        raise ValueError("plot_error_curves needs at least one result")
    results = [_check_result(r) for r in results]
    fig = _figure(9.0, 3.6)
    ax_k, ax_m = fig.subplots(1, 2)
    everything = []
    for i, result in enumerate(results):
        c = _curves(result)
        colour = f"C{i % 10}"
        label = _label(result)
        folds = f", {c['folds']}-fold" if c["folds"] else ""
        for ax, x in ((ax_k, c["components"]), (ax_m, c["memory"])):
            ax.plot(x, c["train"], color=colour, marker="o", markersize=2.5, linewidth=1.2, label=f"{label} training")
            if c["test"] is not None:
                ax.plot(x, c["test"], color=colour, linestyle="--", marker="s", markersize=2.5, linewidth=1.2,
                        label=f"{label} test{folds}")
        everything += [c["train"], c["test"]]
    for ax in (ax_k, ax_m):
        _log_if_positive(ax, *everything)
        ax.set_ylabel("E_RMS (6.1)")
        ax.legend(fontsize=7)
    ax_k.set_xlabel("number of components K")
    ax_m.set_xlabel("memory of the components (floats)")
    ax_k.set_title("error against the number of components")
    ax_m.set_title("error against memory")
    return _save(fig, path)


@_styled
def plot_variance(result, path) -> Path:
    """``variance.png`` (pca/qpca): explained variance per component (bars) and cumulative (line), Figure 6.3.

    Uses every eigenvalue of result.json (``explained_variance_ratio``); the kept components are marked.
    """
    result = _check_result(result)
    where = f"result of {_label(result)}"
    if "explained_variance_ratio" not in result:
        raise ValueError(f"{where}: no explained_variance_ratio (only pca and qpca have a variance plot)")
    ratio = _numbers(result["explained_variance_ratio"], "explained_variance_ratio", where)
    k = result.get("n_components")
    k = k if isinstance(k, int) and not isinstance(k, bool) else len(ratio)
    idx = np.arange(1, len(ratio) + 1)
    fig = _figure(9.0, 3.6)
    ax_p, ax_c = fig.subplots(1, 2)
    kept = idx <= k
    positive = ratio > 0
    ax_p.bar(idx[kept & positive], ratio[kept & positive], color="C0", width=0.8, label=f"kept (K = {k})")
    if (~kept & positive).any():
        ax_p.bar(idx[~kept & positive], ratio[~kept & positive], color="C7", width=0.8, label="not kept")
    if positive.any() and ratio[positive].max() / ratio[positive].min() > 20:
        ax_p.set_yscale("log")  # the first component carries the mean shape and dwarfs the rest
    ax_p.set_xlabel("component")
    ax_p.set_ylabel("fraction of the variance")
    ax_p.set_title("per component")
    ax_p.legend(fontsize=7)
    ax_c.plot(idx, np.cumsum(ratio), color="C3", marker="o", markersize=2.5, linewidth=1.2, label="cumulative (4.6)")
    ax_c.axvline(k, color="C0", linewidth=0.8, linestyle=":", label=f"K = {k}")
    ax_c.set_ylim(min(0.9 * float(np.cumsum(ratio)[0]), 1.0), 1.005)
    ax_c.set_xlabel("number of components")
    ax_c.set_ylabel("cumulative fraction of the variance")
    ax_c.set_title("cumulative")
    ax_c.legend(fontsize=7, loc="lower right")
    fig.suptitle(f"{_label(result)}: explained variance")
    return _save(fig, path)


@_styled
def plot_convergence(result, path) -> Path:
    """``convergence.png`` (sparse methods): the objective's terms per recorded iteration, Figure 7.7.

    ``history`` entries give ``data``, ``sparsity``, ``laplacian`` and ``total``; the Laplacian
    term is drawn when it is ever nonzero, and outer iterations are marked when ``outer`` is given.
    """
    result = _check_result(result)
    where = f"result of {_label(result)}"
    history = result.get("history")
    if not isinstance(history, list) or not history:
        raise ValueError(f"{where}: no history (only the sparse methods have a convergence plot)")
    terms = {}
    for name in ("data", "sparsity", "laplacian", "total"):
        try:
            terms[name] = np.array([float(h[name]) for h in history])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{where}: every history entry needs a number {name!r}") from None
    it = np.array([h.get("iteration", i) for i, h in enumerate(history)], dtype=float)
    fig = _figure(6.0, 3.6)
    ax = fig.subplots()
    styles = {"data": ("C0", "-"), "sparsity": ("C1", "-"), "laplacian": ("C2", "-"), "total": ("k", "--")}
    shown = []
    for name, values in terms.items():
        if name == "laplacian" and not np.any(values):
            continue
        colour, style = styles[name]
        ax.plot(it, values, color=colour, linestyle=style, linewidth=1.2, label=name)
        shown.append(values)
    outer = [h.get("outer") for h in history]
    if all(isinstance(o, int) for o in outer):
        starts = [it[i] for i in range(1, len(outer)) if outer[i] != outer[i - 1]]
        for x in starts:
            ax.axvline(x, color="0.8", linewidth=0.6, zorder=0)
    _log_if_positive(ax, *shown)
    ax.set_xlabel("iteration (weight updates and ADMM steps; grey: a new outer iteration)")
    ax.set_ylabel("objective term (normalized units)")
    ax.set_title(f"{_label(result)}: convergence")
    ax.legend(fontsize=7)
    return _save(fig, path)


@_styled
def plot_rate_distortion(result, path) -> Path:
    """``rate_distortion.png``: training E_RMS (6.1) of each form's frames against its bytes.

    The float forms reproduce the model's own training E_RMS; the quantized files their measured
    ``file_erms``.  Held-out E_RMS, when the result has folds, is drawn for the compact file.
    """
    result = _check_result(result)
    table = result.get("rate_distortion") or []
    if not table:
        raise ValueError("result.json has no rate_distortion table")
    fig = _figure(6.0, 3.8)
    ax = fig.subplots(1, 1)
    for i, (key, erms_key, label) in enumerate(_FORMS):
        rows = [e for e in table if e["bytes"].get(key) is not None]
        if not rows:
            continue
        x = _numbers([e["bytes"][key] for e in rows], f"rate_distortion bytes.{key}", "rate_distortion")
        y = _numbers([e["train_erms"] if erms_key is None else e["file_erms"][erms_key] for e in rows],
                     f"rate_distortion E_RMS of {key}", "rate_distortion")
        ax.plot(x, y, color=f"C{i}", marker="o", markersize=2.5, linewidth=1.2, label=f"{label} (training)")
        if key == "compact_glb" and rows[0].get("test_erms") is not None:
            ax.plot(x, [e["test_erms"] for e in rows], color=f"C{i}", linestyle="--", marker="s", markersize=2.5,
                    linewidth=1.0, label=f"{label} (held-out, model)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("bytes")
    ax.set_ylabel("E_RMS (6.1)")
    ax.set_title(f"{_label(result)}: error against size, K = {table[0]['components']}..{table[-1]['components']}")
    ax.legend(fontsize=7)
    return _save(fig, path)


def write_plots(result: dict, out_dir) -> list[Path]:
    """Write the figures that apply to ``result`` into ``out_dir``: error curves always, variance
    for pca/qpca, convergence for the sparse methods, rate-distortion when the result has its
    table.  Returns the paths written."""
    result = _check_result(result)
    out = Path(out_dir)
    paths = [plot_error_curves(result, out / "error_curves.png")]
    if "explained_variance_ratio" in result:
        paths.append(plot_variance(result, out / "variance.png"))
    if result.get("history"):
        paths.append(plot_convergence(result, out / "convergence.png"))
    if result.get("rate_distortion"):
        paths.append(plot_rate_distortion(result, out / "rate_distortion.png"))
    return paths
