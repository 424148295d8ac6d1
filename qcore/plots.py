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
* :func:`write_plots` -- the ones that apply to a result, into a folder.

Every title names the dataset (``result.json``'s ``dataset_name``) and the method.  Training and
held-out curves differ in colour, marker and line style (Okabe-Ito colours, safe for colour
blindness).  Drawing uses matplotlib's Agg canvas on a private Figure (no pyplot state, safe in a
worker thread); PNGs carry no timestamp or version metadata, so equal inputs give equal bytes on a
given matplotlib, and files are written atomically.
"""

from __future__ import annotations

import functools
import io
import math
import textwrap
from pathlib import Path

import numpy as np

from .atomic import write_bytes_atomic

__all__ = ["plot_error_curves", "plot_variance", "plot_convergence", "plot_rate_distortion", "plot_components",
           "component_shapes", "write_plots", "PLOT_FILES", "MODE_SIGMAS"]

PLOT_FILES = ("error_curves.png", "variance.png", "convergence.png", "rate_distortion.png", "components.png")
#: pca/qpca panels move the mean shape by this many standard deviations of the weights either way
MODE_SIGMAS = 2.0
#: how many components components.png shows: pca rows, qpca blocks of four rows, sparse panels
_MODES_REAL, _MODES_QUATERNION, _SPARSE_PANELS = 5, 4, 8
#: components.png decodes all its shapes at once up to this many bytes, else row by row
_DECODE_BYTES = 64 << 20
_PARTS = ("w", "x", "y", "z")
_PART_NAMES = {"w": "w (real part)", "x": "x (i part)", "y": "y (j part)", "z": "z (k part)"}

# Okabe & Ito's palette: distinguishable with every common colour-vision deficiency
_BLUE, _VERMILLION, _GREEN, _PURPLE = "#0072B2", "#D55E00", "#009E73", "#CC79A7"
_ORANGE, _SKY, _BLACK = "#E69F00", "#56B4E9", "#000000"
#: per overlaid result: (training colour, marker), (held-out colour, marker)
_CURVE_STYLES = (((_BLUE, "o"), (_VERMILLION, "s")), ((_GREEN, "^"), (_PURPLE, "v")),
                 ((_SKY, "D"), (_ORANGE, "X")), ((_BLACK, "P"), ("#999999", "*")))
#: (bytes key, E_RMS: the file's own or the model's, label, colour, marker) of each form in ``rate_distortion``
_FORMS = (("native", None, "native float32 basis", _BLUE, "o"), ("glb", None, "basis.glb", _ORANGE, "D"),
          ("compact_glb", "compact_glb", "basis.compact.glb", _GREEN, "^"),
          ("quaternion_glb", "quaternion_glb", "basis.quaternion.glb", _PURPLE, "v"))
_DPI = 100
_PNG_METADATA = {"Software": None}
_STYLE = {"font.size": 9, "axes.titlesize": 10, "figure.titlesize": 11, "xtick.labelsize": 8.5,
          "ytick.labelsize": 8.5, "legend.fontsize": 8, "axes.grid": True, "grid.alpha": 0.3, "savefig.dpi": _DPI,
          "svg.hashsalt": "qshape", "path.simplify": False}


def _figure(width: float, height: float, layout: str | None = "constrained"):
    """A figure whose layout engine keeps every label inside it."""
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=_DPI, layout=layout)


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


def _dataset(result: dict) -> str | None:
    name = result.get("dataset_name")
    if not isinstance(name, str) or not name.strip():
        return None
    name = "".join(ch if ch.isprintable() else "_" for ch in name.strip())
    return name if len(name) <= 60 else name[:57] + "..."


def _subject(results) -> str:
    """'horse-gallop, pca' (or 'horse-gallop: pca and qpca' for several results, 'pca' without a name)."""
    results = [results] if isinstance(results, dict) else list(results)
    names = list(dict.fromkeys(_dataset(r) for r in results))
    methods = list(dict.fromkeys(_label(r) for r in results))
    if len(names) == 1:
        prefix = "" if names[0] is None else f"{names[0]}, "
        return prefix + " and ".join(methods)
    return "; ".join(f"{_dataset(r) or 'unnamed'} {_label(r)}" for r in results)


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


# ---------------------------------------------------------------------------------- axis ticks
def _number(x: float) -> str:
    """0.02, 0.5, 3, 40, 500, 20k, 1.5M, 1e-05: short and exact enough for a tick."""
    x = float(x)
    if x == 0:
        return "0"
    if 1e-3 <= abs(x) < 1e3:
        return f"{x:.3g}"
    for suffix, size in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if 1 <= abs(x) / size < 1e3:
            return f"{x / size:.3g}{suffix}"
    mantissa, exponent = f"{x:.2g}".split("e") if "e" in f"{x:.2g}" else (f"{x:.2g}", "0")
    return f"{mantissa}e{int(exponent)}"


def _bytes(x: float, pos=None) -> str:
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if abs(x) >= size:
            return f"{x / size:.3g} {unit}"
    return f"{x:.3g} B"


def _log_axis(ax, which: str, formatter=None) -> None:
    """A log axis labelled at 1, 2, 5 x 10^n (only at powers of ten when it spans many decades),
    with plain numbers instead of 10^n."""
    from matplotlib import ticker

    axis = ax.xaxis if which == "x" else ax.yaxis
    lo, hi = (ax.get_xlim() if which == "x" else ax.get_ylim())
    decades = math.log10(max(hi, 1e-300) / max(lo, 1e-300)) if lo > 0 else 99
    if decades <= 3.5:
        axis.set_major_locator(ticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(ticker.FuncFormatter(formatter or (lambda v, pos=None: _number(v))))
    elif decades <= 8:
        axis.set_major_locator(ticker.LogLocator(base=10, subs=(1.0,)))
        axis.set_major_formatter(ticker.FuncFormatter(formatter or (lambda v, pos=None: _number(v))))
    else:  # many decades: every other power of ten, as 10^n
        axis.set_major_locator(ticker.LogLocator(base=10, numticks=9))
        axis.set_major_formatter(ticker.LogFormatterSciNotation())
    axis.set_minor_formatter(ticker.NullFormatter())


def _integer_axis(ax, which: str = "x") -> None:
    from matplotlib import ticker

    (ax.xaxis if which == "x" else ax.yaxis).set_major_locator(ticker.MaxNLocator(integer=True, steps=[1, 2, 5, 10], min_n_ticks=1))


def _log_if_positive(ax, which: str, *arrays, formatter=None) -> bool:
    values = np.concatenate([a for a in arrays if a is not None])
    if values.size and np.all(values > 0) and values.max() / values.min() > 20:
        (ax.set_xscale if which == "x" else ax.set_yscale)("log")
        _log_axis(ax, which, formatter)
        return True
    return False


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


# ---------------------------------------------------------------------------------- components
def _mode_weights(space, w: np.ndarray, k: int, part: int | None, sigmas: float):
    """The weights of (mean - sigmas σ, mean, mean + sigmas σ) along component ``k`` (part ``part``), and σ."""
    if space.sparse:
        raise ValueError(f"{space.method}: component_shapes is for pca and qpca (sparse components are heat maps)")
    if not 0 <= k < space.n_components:
        raise ValueError(f"component {k} is not among the {space.n_components} components")
    if space.quaternion and (part is None or not 0 <= part < 4):
        raise ValueError("a quaternion component needs the weight part (0..3: w, x, y, z)")
    index = (k, part) if space.quaternion else (k,)
    sigma = float(np.std(w[(slice(None),) + index]))
    mean = w.mean(axis=0)
    stack = np.stack([mean, mean, mean])
    stack[(0,) + index] -= sigmas * sigma
    stack[(2,) + index] += sigmas * sigma
    return stack, sigma


def component_shapes(space, weights, k: int, part: int | None = None, sigmas: float = MODE_SIGMAS):
    """pca/qpca: the mean shape moved along component ``k`` (0-based) by ``-sigmas σ``, ``0`` and ``+sigmas σ``.

    The mean is the decoding of the training weights' mean (the mean frame of the model's
    reconstructions, centred on the origin); σ is the standard deviation of the training weights
    along ``k`` -- of their quaternion part ``part`` (0..3: w, x, y, z) for qpca -- not the square
    root of an eigenvalue (eigenvalues are those of Y*Y, not divided by the number of frames).  The
    three weight vectors differ only in that one entry and are decoded through ``space``, so
    ``shapes[2] - shapes[1] == sigmas σ U_k`` for pca (``Im(U_k e)`` with e the unit of ``part`` for qpca).

    Returns ``(shapes (3, n, 3), σ)``.
    """
    stack, sigma = _mode_weights(space, space.check_weights(weights), k, part, sigmas)
    return space.decode(stack), sigma


def _wrap(text: str, width_in: float, size: float) -> str:
    return textwrap.fill(text, width=max(30, int(width_in * 72 / (0.56 * size))))


def _panel_size(bounds, width: float) -> tuple[np.ndarray, float]:
    """Padded bounds and the panel height for ``width`` (inches) at equal aspect."""
    x0, x1, y0, y1 = bounds
    dx, dy = max(x1 - x0, 1e-12), max(y1 - y0, 1e-12)
    pad = 0.03 * max(dx, dy)
    padded = np.array([x0 - pad, x1 + pad, y0 - pad, y1 + pad])
    ratio = (dy + 2 * pad) / (dx + 2 * pad)
    return padded, width * float(np.clip(ratio, 0.45, 1.25))


class _Page:
    """A figure laid out by hand in inches from its top left, drawn into one axes that covers it
    (no layout engine and no axes per panel: dozens of panels stay cheap)."""

    def __init__(self, width: float, height: float):
        from matplotlib.figure import Figure

        self.width, self.height = width, height
        self.fig = Figure(figsize=(width, height), dpi=_DPI)
        self.ax = self.fig.add_axes([0, 0, 1, 1])
        self.ax.set_axis_off()
        self.ax.set_xlim(0, width)
        self.ax.set_ylim(0, height)

    def box(self, left: float, top: float, width: float, height: float) -> tuple:
        """(left, bottom, width, height) in the axes' coordinates (inches from the bottom left)."""
        return left, self.height - top - height, width, height

    def text(self, left: float, top: float, s: str, **kw):
        kw.setdefault("va", "top")
        return self.ax.text(left, self.height - top, s, **kw)

    def colourbar(self, left: float, top: float, width: float, height: float, cmap, vmax: float, label: str,
                  ticks=None):
        """A vertical colour bar for 0..vmax, ticks on its right, the label beside them."""
        from matplotlib import ticker

        x, y, w, h = self.box(left, top, width, height)
        gradient = np.linspace(0.0, 1.0, 256)[:, None]
        self.ax.imshow(gradient, extent=(x, x + w, y, y + h), origin="lower", cmap=cmap, vmin=0, vmax=1,
                       aspect="auto", interpolation="bilinear")
        self.ax.add_patch(_rectangle(x, y, w, h))
        if ticks is None:
            ticks = [t for t in ticker.MaxNLocator(4).tick_values(0.0, vmax) if 0 <= t <= vmax * (1 + 1e-9)]
        for t in ticks:
            ty = y + h * (t / vmax if vmax > 0 else 0.0)
            self.ax.plot([x + w, x + w + 0.05], [ty, ty], color="black", linewidth=0.6)
            self.ax.text(x + w + 0.08, ty, _number(t), va="center", ha="left", fontsize=7.5)
        if len(label) * 0.075 > h and " " in label:  # a short bar: the label on two lines
            middle = label.rfind(" ", 0, len(label) // 2 + 4)
            label = label[:middle] + "\n" + label[middle + 1:]
        self.ax.text(x + w + 0.5, y + h / 2, label, va="center", ha="center", rotation=90, fontsize=7.5,
                     linespacing=1.1)


def _rectangle(x, y, w, h):
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), w, h, fill=False, edgecolor="black", linewidth=0.6)


_TITLE_LINE, _TEXT_LINE = 0.24, 0.165  # inches per line of the title (12 pt) and of the explanation (8.5 pt)


def _header_height(title: str, explanation: str, width: float) -> float:
    """Inches the title and the wrapped explanation take from the top of a page ``width`` wide."""
    titles = _wrap(title, width - 0.4, 12 * 1.15).count("\n") + 1
    lines = _wrap(explanation, width - 0.5, 8.5).count("\n") + 1
    return 0.12 + titles * _TITLE_LINE + 0.1 + lines * _TEXT_LINE + 0.12


def _header(page, title: str, explanation: str) -> float:
    """Title and explanation, both wrapped to the page; returns the inches used from the top."""
    wrapped_title = _wrap(title, page.width - 0.4, 12 * 1.15)
    page.text(page.width / 2, 0.12, wrapped_title, ha="center", fontsize=12, fontweight="bold", linespacing=1.25)
    top = 0.12 + (wrapped_title.count("\n") + 1) * _TITLE_LINE + 0.1
    page.text(0.25, top, _wrap(explanation, page.width - 0.5, 8.5), ha="left", fontsize=8.5, linespacing=1.35)
    return _header_height(title, explanation, page.width)


def _plot_modes(result: dict, space, weights, path) -> Path:
    from matplotlib.colors import Normalize

    from .mesh_render import MeshView, heat_cmap

    quaternion = space.quaternion
    K = space.n_components
    shown = min(K, _MODES_QUATERNION if quaternion else _MODES_REAL)
    parts = list(range(4)) if quaternion else [None]
    w = space.check_weights(weights)
    stacks, rows = [], []  # rows: (k, part, σ)
    for k in range(shown):
        for part in parts:
            stack, sigma = _mode_weights(space, w, k, part, MODE_SIGMAS)
            stacks.append(stack)
            rows.append((k, part, sigma))
    stack = np.concatenate(stacks)
    n = space.n_vertices
    if len(rows) * 3 * n * 3 * 8 <= _DECODE_BYTES:  # one decode, kept
        decoded = space.decode(stack).reshape(len(rows), 3, n, 3)

        def shapes_of(i):
            return decoded[i]
    else:  # a large mesh: each row decoded when needed (twice), memory bounded

        def shapes_of(i):
            return space.decode(stack[3 * i:3 * i + 3])
    mean = shapes_of(0)[1].copy()
    view = MeshView(mean, space.faces)
    extents, largest = [view.bounds([mean])], np.zeros(len(rows))  # the frame of every panel; each row's largest move
    for i in range(len(rows)):
        shapes = shapes_of(i)
        extents.append(view.bounds([shapes[0], shapes[2]]))
        largest[i] = np.linalg.norm(shapes[2] - shapes[1], axis=-1).max()  # the same either way
    extents = np.array(extents)
    bounds = np.array([extents[:, 0].min(), extents[:, 1].max(), extents[:, 2].min(), extents[:, 3].max()])
    panel_w = 2.0 if quaternion else 2.3
    bounds, panel_h = _panel_size(bounds, panel_w)
    label_w, gap, bar_w, block_gap, heading = 1.5, 0.06, 0.14, 0.16, 0.24
    bar_left = label_w + 3 * panel_w + 2 * gap + 0.2
    width = bar_left + bar_w + 0.75
    ratio = result.get("explained_variance_ratio")
    sig = f"{MODE_SIGMAS:g}σ"
    what = "quaternion component" if quaternion else "component"
    explanation = (
        f"Each row moves the mean shape (middle column) along one principal {what}, by −{sig} (left) and "
        f"+{sig} (right), where σ is the standard deviation of the training frames' weights on it: about 95% "
        f"of the frames lie between the two. Colour: how far each vertex moved from the mean shape, in the "
        f"input's units (one colour bar per component).")
    if quaternion:
        explanation += (" A quaternion component moves the mesh in four ways, one for each part (w, x, y, z) "
                        "of its quaternion weight: each of its four rows varies one part, the others stay at "
                        "their mean.")
    if space.mean is None:
        explanation += (" The frames are not mean-centred, so component 1 carries the mean shape itself and "
                        "moving along it mostly scales" + (" or turns" if quaternion else "") + " the shape.")
    title = f"{_subject(result)}: the first {shown} of {K} components"
    height = _header_height(title, explanation, width) + heading + len(rows) * panel_h + (shown - 1) * block_gap + 0.15
    page = _Page(width, height)
    top = _header(page, title, explanation)
    cmap = heat_cmap()
    for c, name in enumerate((f"−{sig}", "mean shape", f"+{sig}")):
        page.text(label_w + c * (panel_w + gap) + panel_w / 2, top, name, ha="center", fontsize=9.5,
                  fontweight="bold")
    top += heading
    per = len(parts)
    # the mean shape is the same in every row: drawn once, placed as an image
    mean_image = view.raster(mean, size=(panel_w, panel_h), bounds=bounds, dpi=_DPI)
    for block in range(shown):
        block_top = top
        block_rows = range(block * per, (block + 1) * per)
        vmax = float(largest[block_rows.start:block_rows.stop].max()) or 1.0
        norm = Normalize(0.0, vmax)
        for i in block_rows:
            k, part, sigma = rows[i]
            lines = [f"component {k + 1}" + (f", part {_PARTS[part]}" if quaternion else "")]
            lines.append(f"σ = {_number(sigma)}")
            if part in (None, 0) and isinstance(ratio, list) and k < len(ratio):
                lines.append(f"{100 * float(ratio[k]):.3g}% of the variance")
            lines.append(f"moves up to {_number(float(largest[i]))}")
            page.text(0.2, top + panel_h / 2, "\n".join(lines), va="center", ha="left", fontsize=8.5,
                      linespacing=1.3)
            shapes = shapes_of(i)
            moved = np.linalg.norm(shapes[2] - shapes[1], axis=-1)
            for c in (0, 1, 2):
                box = page.box(label_w + c * (panel_w + gap), top, panel_w, panel_h)
                if c == 1:
                    x, y, bw, bh = box
                    page.ax.imshow(mean_image, extent=(x, x + bw, y, y + bh), interpolation="nearest", aspect="auto")
                else:
                    view.draw(page.ax, shapes[c], moved, cmap, norm, box=box, bounds=bounds)
            top += panel_h
        bar_h = max(top - block_top - 0.2, 0.3)
        page.colourbar(bar_left, block_top + 0.1, bar_w, bar_h, cmap, vmax, "distance moved (input units)")
        top += block_gap
    return _save(page.fig, path)


def _plot_sparse(result: dict, space, path) -> Path:
    from matplotlib.colors import Normalize

    from .mesh_render import MeshView, heat_cmap

    K = space.n_components
    shown = min(K, _SPARSE_PANELS)
    magnitude = np.linalg.norm(space.components[:shown], axis=-1)  # (shown, n): |u_k,i|
    rest = space.rest_shape
    view = MeshView(rest, space.faces)
    near, far = view.bounds([rest]), view.bounds([rest], other_side=True)  # panels look from either side
    bounds = np.array([min(near[0], far[0]), max(near[1], far[1]), min(near[2], far[2]), max(near[3], far[3])])
    cols = min(shown, 4)
    nrows = math.ceil(shown / cols)
    panel_w, gap, title_h, bar_w = 2.3, 0.08, 0.36, 0.14
    bounds, panel_h = _panel_size(bounds, panel_w)
    bar_left = 0.2 + cols * panel_w + (cols - 1) * gap + 0.3
    width = max(bar_left + bar_w + 0.8, 7.0)  # one or two panels: room for the title and the text
    length = "the length of the quaternion u_k,i" if space.quaternion else "the length of u_k,i"
    explanation = (
        "A sparse component moves only one region of the mesh. Each panel shows where one component acts, on "
        "the rest shape: colour is how far each vertex i moves in component k (" + length + "), relative to "
        "the component's largest motion; grey vertices do not move. The black dot marks the component's "
        "centre, the vertex that moves most. Panels marked 'other side' show the mesh from its "
        "other side, where that centre is.")
    title = f"{_subject(result)}: where the first {shown} of {K} sparse components act"
    height = _header_height(title, explanation, width) + nrows * (title_h + panel_h) + 0.15
    page = _Page(width, height)
    top = _header(page, title, explanation)
    cmap = heat_cmap()
    norm = Normalize(0.0, 1.0)
    for k in range(shown):
        r, c = divmod(k, cols)
        left = 0.2 + c * (panel_w + gap)
        y = top + r * (title_h + panel_h)
        m = magnitude[k]
        peak = float(m.max())
        centre = int(np.argmax(m))
        other = view.facing_side(centre)
        label = f"component {k + 1}" + (" (other side)" if other else "") + f"\nlargest |u_k,i| = {_number(peak)}"
        page.text(left + panel_w / 2, y + 0.03, label, ha="center", fontsize=8.5, linespacing=1.2)
        box = page.box(left, y + title_h, panel_w, panel_h)
        drawn = view.draw(page.ax, rest, m / peak if peak > 0 else m, cmap, norm, other_side=other, box=box,
                          bounds=bounds)
        page.ax.plot(drawn[centre, 0], drawn[centre, 1], marker="o", markersize=6, color="black",
                     markeredgecolor="white", markeredgewidth=1.2, zorder=5)
    bar_h = nrows * (title_h + panel_h) - title_h - 0.1
    page.colourbar(bar_left, top + title_h + 0.05, bar_w, max(bar_h, 0.4), cmap, 1.0, "|u_k,i| / max_i |u_k,i|",
                   ticks=[0, 0.25, 0.5, 0.75, 1])
    return _save(page.fig, path)


@_styled
def plot_components(result, space, weights, path) -> Path:
    """``components.png``: what the first components of ``space`` (a :class:`~qcore.shape_space.ShapeSpace`)
    do to the mesh, with ``weights`` the training frames' weights (as in ``weights.npy``).

    pca/qpca: the first five (qpca: four) components, each moving the mean shape by -2σ, 0 and
    +2σ, σ the standard deviation of the training weights along it (:func:`component_shapes`);
    a quaternion component gets one row per part of its weight.  Colour: the distance each vertex
    moved.  Sparse methods: the first eight components as heat maps of |u_k,i| / max_i |u_k,i| on
    the rest shape, the centre (the vertex of largest |u_k,i|, 5.5) marked.
    """
    result = _check_result(result)
    if result.get("method") not in (None, space.method):
        raise ValueError(f"the result is of {result.get('method')}, the shape space of {space.method}")
    if space.sparse:
        return _plot_sparse(result, space, path)
    return _plot_modes(result, space, weights, path)


def write_plots(result: dict, out_dir, space=None, weights=None) -> list[Path]:
    """Write the figures that apply to ``result`` into ``out_dir``: error curves always, variance
    for pca/qpca, convergence for the sparse methods, rate-distortion when the result has its
    table, and components when the shape space and training weights are given (``space`` a
    :class:`~qcore.shape_space.ShapeSpace`, ``weights`` as in ``weights.npy``).  Returns the paths written."""
    result = _check_result(result)
    out = Path(out_dir)
    paths = [plot_error_curves(result, out / "error_curves.png")]
    if "explained_variance_ratio" in result:
        paths.append(plot_variance(result, out / "variance.png"))
    if result.get("history"):
        paths.append(plot_convergence(result, out / "convergence.png"))
    if result.get("rate_distortion"):
        paths.append(plot_rate_distortion(result, out / "rate_distortion.png"))
    if space is not None and weights is not None:
        paths.append(plot_components(result, space, weights, out / "components.png"))
    return paths
