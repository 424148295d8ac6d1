"""``components.png``: what the first components do to the mesh (thesis Figures 6.7-6.11 and 7.8).

pca/qpca: each component moves the mean shape by -2σ and +2σ, σ the standard deviation of the
training weights along it (:func:`component_shapes`); a quaternion component has one row per part
(w, x, y, z) of its weight.  Sparse methods: each component's per-vertex magnitude |u_k,i| as a
heat map on the rest shape, its centre (the vertex of largest |u_k,i|, 5.5) marked.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np

from .plot_style import _DPI, _check_result, _number, _save, _styled, _subject

#: pca/qpca panels move the mean shape by this many standard deviations of the weights either way
MODE_SIGMAS = 2.0
#: how many components components.png shows: pca rows, qpca blocks of four rows, sparse panels
_MODES_REAL, _MODES_QUATERNION, _SPARSE_PANELS = 5, 4, 8
#: components.png decodes all its shapes at once up to this many bytes, else row by row
_DECODE_BYTES = 64 << 20
_PARTS = ("w", "x", "y", "z")
_PART_NAMES = {"w": "w (real part)", "x": "x (i part)", "y": "y (j part)", "z": "z (k part)"}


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
