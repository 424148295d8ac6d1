"""The look shared by qshape's figures (:mod:`qcore.plots`, :mod:`qcore.plot_components`): the
Okabe-Ito palette, fixed rcParams, private Agg figures saved as metadata-free PNGs, the checks of
``result.json`` fields, and log, byte and integer axis ticks.
"""

from __future__ import annotations

import functools
import io
import math
from pathlib import Path

import numpy as np

from .atomic import write_bytes_atomic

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
    """0.02, 0.5, 3, 40, 500, 20k, 1.5M, 2e-4, 1.5e-5: short and exact enough for a tick."""
    x = float(x)
    if x == 0:
        return "0"
    if 1e-3 <= abs(x) < 1e3:
        return f"{x:.3g}"
    for suffix, size in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if 1 <= abs(x) / size < 1e3:
            return f"{x / size:.3g}{suffix}"
    mantissa, exponent = f"{x:.1e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"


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
