"""Offscreen pictures of triangle meshes on matplotlib's Agg canvas, for ``components.png``.

No 3D toolkit: the vertices are rotated into a camera frame chosen from the rest shape's principal
axes (largest extent horizontal, second vertical, looking along the smallest, then turned a little
for a three-quarter view), projected orthographically and drawn as Gouraud-shaded triangles in one
``draw_gouraud_triangles`` call (Agg's C++ rasterizer), far to near.  A closed, consistently wound
mesh (closed but for small holes) drops its back faces (half the triangles, and no painter's-order
artefacts); any other mesh draws every face, lit from both sides.  Lighting is Lambert with one light from the upper left
front plus an ambient term; colours per vertex come from a colour map (a heat map) or are a plain
grey.  Meshes of more than :data:`MAX_FACES` faces are simplified first (vertex clustering), so a
picture's cost is bounded whatever the input's size.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MeshView", "HEAT_CMAP", "MAX_FACES", "heat_cmap"]

#: light direction in camera coordinates (x right, y up, z toward the viewer): upper left, in front
_LIGHT = np.array([-0.35, 0.55, 1.0]) / np.linalg.norm([-0.35, 0.55, 1.0])
_AMBIENT = 0.38
_GREY = (0.80, 0.80, 0.80)
HEAT_CMAP = "qshape_heat"
#: larger meshes are drawn simplified (vertex clustering) down to about this many faces
MAX_FACES = 40_000


def heat_cmap():
    """Light grey (nothing moves) through orange and red to dark red (the most): luminance falls
    monotonically, so it reads without colour vision and in greyscale, and an unmoved surface
    looks like the plain grey model."""
    from matplotlib.colors import LinearSegmentedColormap

    return LinearSegmentedColormap.from_list(
        HEAT_CMAP, ["#d0d0d0", "#fdd49e", "#fc8d59", "#d7301f", "#7f0000"], N=256)


def _closed_and_oriented(faces: np.ndarray, n: int, holes: float = 0.01) -> int:
    """1 when the faces are consistently wound (no edge run twice in the same direction) and the
    surface is closed but for small holes (at most ``holes`` of the edges on a boundary), so that
    its back faces may be dropped; else 0.  (Outward or inward: the enclosed volume's sign.)"""
    if len(faces) == 0:
        return 0
    f = faces.astype(np.int64)
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    forward = np.sort(a * n + b)
    if np.any(forward[1:] == forward[:-1]):
        return 0
    boundary = np.count_nonzero(~np.isin(b * n + a, forward, assume_unique=True))
    return int(boundary <= holes * len(forward))


def _simplify(rest: np.ndarray, faces: np.ndarray, max_faces: int):
    """Vertex clustering (Rossignac and Borrel): merge the vertices of each cell of a grid over the
    rest shape, drop the faces that collapse, finer grids first until at most ``max_faces`` remain.
    A picture a few hundred pixels wide shows no difference once a cell is about a pixel; the cost
    of drawing stays bounded whatever the input's size.  Returns the (clusters x n) averaging
    matrix and the faces over the clusters (their winding kept)."""
    from scipy.sparse import csr_matrix

    lo = rest.min(axis=0)
    extent = float(np.max(rest.max(axis=0) - lo)) or 1.0
    cells = 512
    while True:
        key = np.floor((rest - lo) / extent * (cells - 1e-9)).astype(np.int64)
        key = (key[:, 0] * (cells + 1) + key[:, 1]) * (cells + 1) + key[:, 2]
        _, cluster = np.unique(key, return_inverse=True)
        f = cluster.ravel()[faces]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
        first = np.argmin(f, axis=1)  # rotate each triangle to start at its smallest index (same winding)
        f = np.take_along_axis(f, (first[:, None] + np.arange(3)) % 3, axis=1)
        f = np.unique(f, axis=0)
        if len(f) <= max_faces or cells <= 16:
            break
        cells = int(cells * 0.75)
    n_clusters = int(cluster.max()) + 1
    counts = np.bincount(cluster.ravel(), minlength=n_clusters).astype(np.float64)
    average = csr_matrix((1.0 / counts[cluster.ravel()], (cluster.ravel(), np.arange(len(rest)))),
                         shape=(n_clusters, len(rest)))
    return average, f


def _principal_rotation(rest: np.ndarray) -> np.ndarray:
    """Rows: screen x (largest extent), screen y (second), toward the viewer (smallest), right-handed.

    Signs: screen y points along the input axis it is closest to (meshes are mostly modelled with
    +y or +z up), screen x along the positive side of its own closest input axis."""
    c = rest - rest.mean(axis=0)
    if len(c) < 3 or not np.any(c):
        return np.eye(3)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    e = np.zeros((3, 3))
    e[: len(vt)] = vt
    if len(vt) < 3 or not np.any(e[2]):
        e[2] = np.cross(e[0], e[1])
    for i in (0, 1):
        j = int(np.argmax(np.abs(e[i])))
        if e[i, j] < 0:
            e[i] = -e[i]
    e[2] = np.cross(e[0], e[1])
    return e


def _turn(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Turn the camera ``azimuth`` about screen y, then look ``elevation`` down from above."""
    a, b = np.radians(azimuth_deg), np.radians(elevation_deg)
    yaw = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    pitch = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    return pitch @ yaw


class MeshView:
    """A camera fixed by a rest shape ``(n, 3)`` and the faces ``(m, 3)``; draws any shape of that mesh.

    ``azimuth``/``elevation`` (degrees) turn the camera from the principal side view;
    ``other_side=True`` looks from the opposite side of the plane of the two largest axes (for a
    left-right symmetric mesh, the mirror image of the first view).  All shapes drawn through one
    view share its rotation and centre, so panels of the same :meth:`bounds` line up.  Meshes of
    more than ``max_faces`` faces are drawn simplified by vertex clustering (a cell of the grid is
    about a pixel of a panel), which bounds the cost of a picture whatever the input's size.
    """

    def __init__(self, rest_shape, faces, azimuth: float = 18.0, elevation: float = 12.0,
                 max_faces: int = MAX_FACES):
        rest = np.asarray(rest_shape, dtype=np.float64)
        if rest.ndim != 2 or rest.shape[1] != 3:
            raise ValueError(f"a rest shape is (n, 3) vertex positions, got shape {rest.shape}")
        faces = np.asarray(faces if faces is not None else np.zeros((0, 3)), dtype=np.int64).reshape(-1, 3)
        self.n_input = rest.shape[0]
        self.centre = rest.mean(axis=0) if len(rest) else np.zeros(3)
        self._base = _principal_rotation(rest)
        self._turns = (_turn(azimuth, elevation), _turn(-azimuth, elevation))
        self._side = (rest - self.centre) @ self._base[2]  # which side of the mesh each vertex is on
        # +1 / -1: closed and wound outward / inward (back faces are dropped); 0: draw both sides
        self.closed = _closed_and_oriented(faces, self.n_input)
        if self.closed:
            t = rest[faces]
            volume = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum()
            self.closed = 1 if volume >= 0 else -1
        self._average = None  # (clusters x input vertices) when a large mesh is drawn simplified
        if len(faces) > max_faces:
            self._average, faces = _simplify(rest, faces, max_faces)
        self.faces = faces
        self.n = self.n_input if self._average is None else self._average.shape[0]
        self._incidence = None

    def rotation(self, other_side: bool = False) -> np.ndarray:
        """World to camera.  The other side is the mirror image of the view through the plane of the
        two largest axes: the camera moves to the opposite side, still turned toward the same end."""
        if other_side:
            return self._turns[1] @ np.diag([-1.0, 1.0, -1.0]) @ self._base
        return self._turns[0] @ self._base

    def camera(self, vertices, other_side: bool = False) -> np.ndarray:
        """Vertices ``(n, 3)`` in camera coordinates: x right, y up, z toward the viewer."""
        return (np.asarray(vertices, dtype=np.float64) - self.centre) @ self.rotation(other_side).T

    def facing_side(self, vertex: int) -> bool:
        """The ``other_side`` that shows ``vertex`` of the rest shape: the side of the mesh it lies on."""
        return bool(self._side[int(vertex)] < 0)

    def bounds(self, shapes, other_side: bool = False) -> np.ndarray:
        """(xmin, xmax, ymin, ymax) of the projected shapes ``(s, n, 3)``."""
        pts = np.concatenate([self.camera(s, other_side)[:, :2] for s in shapes])
        return np.array([pts[:, 0].min(), pts[:, 0].max(), pts[:, 1].min(), pts[:, 1].max()])

    def _vertex_normals(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = p[self.faces]
        fn = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])  # area-weighted
        if self._incidence is None:  # vertex x face, one sparse product per shape
            from scipy.sparse import csr_matrix

            m = len(self.faces)
            self._incidence = csr_matrix((np.ones(3 * m), (self.faces.ravel(), np.repeat(np.arange(m), 3))),
                                         shape=(self.n, m))
        vn = np.asarray(self._incidence @ fn)
        vn /= np.linalg.norm(vn, axis=1, keepdims=True) + 1e-300
        return fn, vn

    def raster(self, vertices, values=None, cmap=None, norm=None, other_side: bool = False, *, size, bounds,
               dpi: float) -> np.ndarray:
        """The picture of :meth:`draw` as an RGBA image ``(h, w, 4)`` (uint8, transparent background)
        of ``size`` = (width, height) inches at ``dpi``: draw a shape once, place it many times."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=size, dpi=dpi)
        fig.patch.set_alpha(0.0)
        FigureCanvasAgg(fig)
        ax = fig.add_axes([0, 0, 1, 1])
        ax.set_axis_off()
        ax.set_xlim(0, size[0])
        ax.set_ylim(0, size[1])
        self.draw(ax, vertices, values, cmap, norm, other_side, box=(0, 0, size[0], size[1]), bounds=bounds)
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba()).copy()

    def draw(self, ax, vertices, values=None, cmap=None, norm=None, other_side: bool = False, box=None, bounds=None):
        """Draw ``vertices`` ``(n, 3)`` into ``ax``: Gouraud-shaded, coloured by per-vertex ``values``
        through ``cmap``/``norm`` (plain grey without values).

        Without ``box`` the picture is in camera coordinates (x right, y up); with ``box`` =
        (left, bottom, width, height) in ``ax``'s data coordinates, ``bounds`` (xmin, xmax, ymin,
        ymax, camera coordinates, as from :meth:`bounds`) is fitted into it at equal aspect,
        centred -- so many panels can share one axes.  Returns the drawn points ``(n, 2)``."""
        p = self.camera(vertices, other_side)
        if box is not None:
            left, bottom, width, height = box
            x0, x1, y0, y1 = bounds
            scale = min(width / max(x1 - x0, 1e-300), height / max(y1 - y0, 1e-300))
            p[:, 0] = left + width / 2 + (p[:, 0] - (x0 + x1) / 2) * scale
            p[:, 1] = bottom + height / 2 + (p[:, 1] - (y0 + y1) / 2) * scale
            p[:, 2] *= scale
        drawn = p[:, :2].copy()
        if values is not None:
            values = np.asarray(values, dtype=np.float64)
        if self._average is not None:  # the simplified mesh: each cluster at its vertices' mean
            p = self._average @ p
            values = None if values is None else self._average @ values
        if values is None:
            base = np.broadcast_to(np.array(_GREY), (self.n, 3))
        else:
            base = np.asarray(cmap(norm(values)))[:, :3]
        if len(self.faces) == 0:  # a point cloud: dots, near ones last
            order = np.argsort(p[:, 2])
            ax.scatter(p[order, 0], p[order, 1], s=5, c=base[order], linewidths=0)
            return drawn
        fn, vn = self._vertex_normals(p)
        faces = self.faces
        if self.closed:
            sign = float(self.closed)
            facing = fn[:, 2] * sign > 0
            faces = faces[facing]
            light = np.clip(vn @ _LIGHT * sign, 0.0, None)
        else:
            light = np.abs(vn @ _LIGHT)
        shade = _AMBIENT + (1.0 - _AMBIENT) * light
        colours = np.empty((self.n, 4))
        colours[:, :3] = np.clip(base * shade[:, None], 0.0, 1.0)
        colours[:, 3] = 1.0
        faces = faces[np.argsort(p[faces, 2].sum(axis=1), kind="stable")]  # far to near
        ax.add_artist(_GouraudTriangles(p[faces, :2], colours[faces]))
        return drawn


def _gouraud_artist_class():
    from matplotlib.artist import Artist

    class GouraudTriangles(Artist):
        """Triangles ``(m, 3, 2)`` in data coordinates with per-corner RGBA ``(m, 3, 4)``, drawn in order."""

        def __init__(self, triangles, colours):
            super().__init__()
            self._triangles = np.ascontiguousarray(triangles, dtype=np.float64)
            self._colours = np.ascontiguousarray(colours, dtype=np.float64)

        def draw(self, renderer):
            if not self.get_visible() or not len(self._triangles):
                return
            gc = renderer.new_gc()
            self._set_gc_clip(gc)
            renderer.draw_gouraud_triangles(gc, self._triangles, self._colours, self.axes.transData.frozen())
            gc.restore()
            self.stale = False

    return GouraudTriangles


def _GouraudTriangles(triangles, colours):
    global _GOURAUD
    if _GOURAUD is None:
        _GOURAUD = _gouraud_artist_class()
    return _GOURAUD(triangles, colours)


_GOURAUD = None
