"""The figures of a decomposition (thesis chapters 6, 7): from ``result.json``, and for the
components also from the shape space and the training weights.

* :func:`plot_error_curves` -- ``error_curves.png``: training and (cross-validated) held-out E_RMS
  (6.1) against the number of components and against memory, like Figures 6.1 and 6.5.  Several
  results (e.g. pca and qpca of one dataset) may be overlaid.
* :func:`plot_variance` -- ``variance.png`` (pca/qpca): the explained variance of each component
  and its cumulative sum, the quantity of (4.6), like Figure 6.3.
* :func:`plot_convergence` -- ``convergence.png`` (sparse methods): the data, sparsity and
  Laplacian terms and the total objective per recorded iteration, like Figure 7.7.
* :func:`plot_rate_distortion` -- ``rate_distortion.png``: E_RMS against the bytes of each shippable
  form (native float32 basis, ``basis.glb``, ``basis.compact.glb``, ``basis.quaternion.glb``), one
  point per K of the result's ``rate_distortion`` table.
* :func:`plot_components` -- ``components.png``: what the first components do to the mesh.
  pca/qpca (like Figures 6.7-6.11): each component moves the mean shape by -2σ and +2σ, σ the
  standard deviation of the training weights along it (:func:`component_shapes`); a quaternion
  component has one row per part (w, x, y, z) of its weight.  Sparse methods (like Figure 7.8):
  each component's per-vertex magnitude |u_k,i| as a heat map on the rest shape, its centre
  marked.  Drawn by :mod:`qcore.mesh_render`.
* :func:`write_plots` -- the ones that apply to a result, into a folder; :func:`figure_names` --
  the figures of a method's result, :func:`write_figure` -- one of them (a job's figures are drawn
  when first asked for, :mod:`service.figures`).

Every title names the dataset (``result.json``'s ``dataset_name``) and the method.  Training and
held-out curves differ in colour, marker and line style (Okabe-Ito colours, safe for colour
blindness).  Drawing uses matplotlib's Agg canvas on a private Figure (no pyplot state, safe in a
worker thread); PNGs carry no timestamp or version metadata, so equal inputs give equal bytes on a
given matplotlib, and files are written atomically.

The curves are drawn here, the components in :mod:`qcore.plot_components`, with the look of
:mod:`qcore.plot_style`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .plot_components import MODE_SIGMAS, component_shapes, plot_components
from .plot_style import (
    _BLACK,
    _BLUE,
    _CURVE_STYLES,
    _FORMS,
    _GREEN,
    _VERMILLION,
    _bytes,
    _check_result,
    _curves,
    _figure,
    _integer_axis,
    _label,
    _log_axis,
    _log_if_positive,
    _numbers,
    _save,
    _styled,
    _subject,
)

__all__ = ["plot_error_curves", "plot_variance", "plot_convergence", "plot_rate_distortion", "plot_components",
           "component_shapes", "figure_names", "write_figure", "write_plots", "PLOT_FILES", "MODE_SIGMAS"]

PLOT_FILES = ("error_curves.png", "variance.png", "convergence.png", "rate_distortion.png", "components.png")


# ---------------------------------------------------------------------------------- curves
@_styled
def plot_error_curves(results, path) -> Path:
    """``error_curves.png``: E_RMS (6.1) against K (left) and against memory (right), Figures 6.1/6.5.

    ``results`` is one result.json dict or a list of them (overlaid, one colour pair per result);
    memory is the floats of K dense components (3n per real, 4n per quaternion component).
    """
    from matplotlib import ticker

    results = [results] if isinstance(results, dict) else list(results)
    if not results:
        raise ValueError("plot_error_curves needs at least one result")
    results = [_check_result(r) for r in results]
    curves = [_curves(r) for r in results]
    fig = _figure(9.5, 4.0)
    ax_k, ax_m = fig.subplots(1, 2)
    everything = []
    several = len(results) > 1
    for i, (result, c) in enumerate(zip(results, curves)):
        (train_colour, train_marker), (test_colour, test_marker) = _CURVE_STYLES[i % len(_CURVE_STYLES)]
        who = f"{_label(result)} " if several else ""
        folds = f" ({c['folds']}-fold cross-validation)" if c["folds"] else ""
        for ax, x in ((ax_k, c["components"]), (ax_m, c["memory"])):
            ax.plot(x, c["train"], color=train_colour, marker=train_marker, markersize=4, linewidth=1.4,
                    label=f"{who}training frames")
            if c["test"] is not None:
                ax.plot(x, c["test"], color=test_colour, linestyle="--", marker=test_marker, markersize=4,
                        linewidth=1.4, label=f"{who}held-out frames{folds}")
        everything += [c["train"], c["test"]]
    for ax in (ax_k, ax_m):
        _log_if_positive(ax, "y", *everything)
        ax.set_ylabel("E_RMS (6.1): RMS vertex error, input units")
        ax.legend(loc="upper right")
    _integer_axis(ax_k)
    ax_m.xaxis.set_major_formatter(ticker.EngFormatter(sep=""))
    ax_k.set_xlabel("number of components K")
    ax_m.set_xlabel("memory of the components (floats)")
    ax_k.set_title("against the number of components")
    ax_m.set_title("against memory")
    fig.suptitle(f"{_subject(results)}: reconstruction error")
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
    fig = _figure(9.5, 4.0)
    ax_p, ax_c = fig.subplots(1, 2)
    kept = idx <= k
    positive = ratio > 0
    ax_p.bar(idx[kept & positive], ratio[kept & positive], color=_BLUE, width=0.8, label=f"kept (K = {k})")
    if (~kept & positive).any():
        ax_p.bar(idx[~kept & positive], ratio[~kept & positive], color="#aaaaaa", width=0.8, label="not kept")
    if positive.any() and ratio[positive].max() / ratio[positive].min() > 20:
        ax_p.set_yscale("log")  # the first component carries the mean shape and dwarfs the rest
        _log_axis(ax_p, "y")
    _integer_axis(ax_p)
    ax_p.set_xlabel("component")
    ax_p.set_ylabel("fraction of the variance (λ_k / Σ λ)")
    ax_p.set_title("per component")
    ax_p.legend(loc="upper right")
    cumulative = np.cumsum(ratio)
    ax_c.plot(idx, cumulative, color=_VERMILLION, marker="o", markersize=3, linewidth=1.4, label="cumulative (4.6)")
    ax_c.axvline(k, color=_BLUE, linewidth=1.0, linestyle=":", label=f"K = {k}")
    ax_c.set_ylim(min(0.9 * float(cumulative[0]), 1.0), 1.005)
    _integer_axis(ax_c)
    ax_c.set_xlabel("number of components")
    ax_c.set_ylabel("cumulative fraction of the variance")
    ax_c.set_title("cumulative")
    ax_c.legend(loc="lower right")
    fig.suptitle(f"{_subject(result)}: explained variance")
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
    fig = _figure(7.0, 4.0)
    ax = fig.subplots()
    styles = {"data": (_BLUE, "-", "data term"), "sparsity": (_VERMILLION, "-.", "sparsity term"),
              "laplacian": (_GREEN, ":", "Laplacian term"), "total": (_BLACK, "--", "total objective")}
    shown = []
    for name, values in terms.items():
        if name == "laplacian" and not np.any(values):
            continue
        colour, style, label = styles[name]
        ax.plot(it, values, color=colour, linestyle=style, linewidth=1.4, label=label)
        shown.append(values)
    outer = [h.get("outer") for h in history]
    if all(isinstance(o, int) for o in outer):
        starts = [it[i] for i in range(1, len(outer)) if outer[i] != outer[i - 1]]
        for x in starts:
            ax.axvline(x, color="0.75", linewidth=0.8, zorder=0)
    _log_if_positive(ax, "y", *shown)
    _integer_axis(ax)
    ax.set_xlabel("iteration (weight updates and ADMM steps; grey lines: a new outer iteration)")
    ax.set_ylabel("objective term (normalized units)")
    ax.set_title(f"{_subject(result)}: convergence of the objective")
    ax.legend(loc="upper right")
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
    fig = _figure(7.0, 4.8)
    ax = fig.subplots(1, 1)
    xs, ys = [], []
    for key, erms_key, label, colour, marker in _FORMS:
        rows = [e for e in table if e["bytes"].get(key) is not None]
        if not rows:
            continue
        x = _numbers([e["bytes"][key] for e in rows], f"rate_distortion bytes.{key}", "rate_distortion")
        y = _numbers([e["train_erms"] if erms_key is None else e["file_erms"][erms_key] for e in rows],
                     f"rate_distortion E_RMS of {key}", "rate_distortion")
        ax.plot(x, y, color=colour, marker=marker, markersize=4, linewidth=1.4, label=f"{label}, training frames")
        xs.append(x)
        ys.append(y)
        if key == "compact_glb" and rows[0].get("test_erms") is not None:
            test = _numbers([e["test_erms"] for e in rows], "rate_distortion test_erms", "rate_distortion")
            ax.plot(x, test, color=_VERMILLION, linestyle="--", marker="s", markersize=4, linewidth=1.4,
                    label=f"{label}, held-out frames (model)")
            ys.append(test)
    ax.set_xscale("log")
    _log_axis(ax, "x", _bytes)
    if not _log_if_positive(ax, "y", *ys):
        ax.set_yscale("log")
        _log_axis(ax, "y")
    ax.set_xlabel("file size (bytes of the basis, weights and centroids)")
    ax.set_ylabel("E_RMS (6.1): RMS vertex error, input units")
    ks = f"K = {table[0]['components']}..{table[-1]['components']}"
    ax.set_title(f"{_subject(result)}: error against size, {ks}")
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncols=2)
    return _save(fig, path)


def figure_names(method: str) -> list[str]:
    """The figures of a result of ``method``: error curves, rate-distortion and components always,
    variance for pca/qpca, convergence for the sparse methods (their recorded iterations)."""
    from .methods import SPARSE_METHODS

    middle = "convergence.png" if method in SPARSE_METHODS else "variance.png"
    return ["error_curves.png", middle, "rate_distortion.png", "components.png"]


def write_figure(name: str, result: dict, out_dir, space=None, weights=None) -> Path:
    """Write one of :func:`figure_names` into ``out_dir``: from ``result`` (``result.json``), and
    for ``components.png`` from the shape space and the training weights too (``space`` a
    :class:`~qcore.shape_space.ShapeSpace`, ``weights`` as in ``weights.npy``)."""
    result = _check_result(result)
    path = Path(out_dir) / name
    if name == "error_curves.png":
        return plot_error_curves(result, path)
    if name == "variance.png":
        return plot_variance(result, path)
    if name == "convergence.png":
        return plot_convergence(result, path)
    if name == "rate_distortion.png":
        return plot_rate_distortion(result, path)
    if name == "components.png":
        if space is None or weights is None:
            raise ValueError("components.png is drawn from the shape space and the training weights: give both")
        return plot_components(result, space, weights, path)
    raise ValueError(f"no figure {name!r}; the figures are {', '.join(PLOT_FILES)}")


def write_plots(result: dict, out_dir, space=None, weights=None) -> list[Path]:
    """Write the figures that apply to ``result`` into ``out_dir``: error curves always, variance
    for pca/qpca, convergence for the sparse methods, rate-distortion when the result has its
    table, and components when the shape space and training weights are given (``space`` a
    :class:`~qcore.shape_space.ShapeSpace`, ``weights`` as in ``weights.npy``).  Returns the paths written."""
    result = _check_result(result)
    names = ["error_curves.png"]
    if "explained_variance_ratio" in result:
        names.append("variance.png")
    if result.get("history"):
        names.append("convergence.png")
    if result.get("rate_distortion"):
        names.append("rate_distortion.png")
    if space is not None and weights is not None:
        names.append("components.png")
    return [write_figure(name, result, out_dir, space, weights) for name in names]
