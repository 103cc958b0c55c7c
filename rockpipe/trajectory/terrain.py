"""Terrain as a triangulated 2.5D surface with a bucket grid for fast walks.

Both terrain kinds use the same representation, :class:`TriSurface`:

* a regular-grid DEM (:func:`surface_from_dem`): the elevations are the
  vertices (cell centres of the DEM); each quad between four centres is
  split along its south-west/north-east diagonal into two triangles. The
  bucket grid is the DEM grid itself (``cells="dem"``, default: each cell
  lists the up to 6 triangles overlapping it, so per-cell statistics are
  on the input grid), or the quad grid (``cells="quads"``: ``nrows - 1``
  by ``ncols - 1``, corners at DEM cell centres, i.e. offset by half a
  cell, two triangles per bucket). A quad with a NODATA
  corner keeps the triangle(s) whose three vertices are valid; the rest is
  a hole that boulders fall through (reason ``hole``).
* a triangulated mesh (:func:`surface_from_mesh`, :func:`read_mesh` through meshio): each
  triangle is listed in every bucket its xy bounding box overlaps.

The surface is a height field: near-vertical triangles (abs(n_z) < 1e-9) are
dropped. The bucket grid is also the raster of the per-cell statistics.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rockpipe.errors import InputError

from .grid import GridSpec, Raster

#: Tolerance of the in-triangle test, in barycentric units [-].
BARY_TOL = 1e-9


@dataclass
class TriSurface:
    """Triangulated terrain with per-triangle plane coefficients and a bucket grid.

    Parameters
    ----------
    vertices : ndarray, shape (nv, 3)
        Vertex coordinates [m].
    triangles : ndarray of int, shape (nt, 3)
        Vertex indices of each triangle.
    buckets : GridSpec
        Bucket (walk and statistics) grid [m].
    table : ndarray of int, shape (nbuckets, K)
        Triangle ids per bucket (``bucket = j * ncols + i``), -1 padding.
    crs : object, optional
        Coordinate reference system of the source (kept for the outputs).
    dem_spec : GridSpec, optional
        Grid of the source DEM (None for a mesh).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    buckets: GridSpec
    table: np.ndarray
    crs: object = None
    dem_spec: GridSpec | None = None

    def __post_init__(self):
        v = self.vertices[self.triangles]                       # (nt, 3, 3)
        e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
        n = np.cross(e1, e2)
        n *= np.where(n[:, 2] < 0, -1.0, 1.0)[:, None]
        n /= np.linalg.norm(n, axis=1)[:, None]
        #: Upward unit normals (nt, 3) [-].
        self.normals = n
        # plane z = a x + b y + c
        self.plane = np.column_stack([-n[:, 0] / n[:, 2], -n[:, 1] / n[:, 2],
                                      (n * v[:, 0]).sum(1) / n[:, 2]])
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        self.p0 = v[:, 0, :2].copy()
        # inverse of [[e1x, e2x], [e1y, e2y]] -> barycentric (l1, l2)
        self.minv = np.stack([np.column_stack([e2[:, 1], -e2[:, 0]]),
                              np.column_stack([-e1[:, 1], e1[:, 0]])], axis=1) / det[:, None, None]
        self.z_min = float(self.vertices[:, 2].min()) if len(self.vertices) else 0.0
        self.z_max = float(self.vertices[:, 2].max()) if len(self.vertices) else 0.0
        # sentinel row for "no triangle" so that table lookups stay vectorised
        self._plane_s = np.vstack([self.plane, [0.0, 0.0, np.nan]])
        self._p0_s = np.vstack([self.p0, [np.nan, np.nan]])
        self._minv_s = np.concatenate([self.minv, np.full((1, 2, 2), np.nan)])

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    @property
    def neighbours(self) -> np.ndarray:
        """Triangle across each edge (nt, 3), -1 on the border or next to a hole.

        Column 0: across the edge where the barycentric ``l1 = 0`` (vertices 0-2), 1: ``l2 = 0``
        (vertices 0-1), 2: ``l1 + l2 = 1`` (vertices 1-2); used by the rolling phase.
        """
        nb = getattr(self, "_neighbours", None)
        if nb is None:
            T = np.asarray(self.triangles, np.int64)
            e = np.sort(np.stack([T[:, [0, 2]], T[:, [0, 1]], T[:, [1, 2]]], axis=1), axis=2).reshape(-1, 2)
            key = e[:, 0] * (len(self.vertices) + 1) + e[:, 1]
            order = np.argsort(key, kind="stable")
            same = key[order[1:]] == key[order[:-1]]
            a, b = order[:-1][same], order[1:][same]
            nb = np.full(len(key), -1, np.int64)
            nb[a] = b // 3
            nb[b] = a // 3
            nb = nb.reshape(-1, 3)
            self._neighbours = nb
        return nb

    @property
    def outer_boundaries(self) -> list:
        """Outer boundary loops of the surface in xy, a list of (m, 2) arrays [m] (one per connected part).

        Boundary edges (one triangle only) are directed with their triangle on the left (triangles taken
        counter-clockwise in xy) and chained into loops: a loop with the surface on its left and a
        positive signed area is an outer boundary; a negative one is an inner hole (a gap in a mesh,
        a nodata patch inside a DEM).
        """
        ob = getattr(self, "_outer", None)
        if ob is None:
            ob = [loop for loop in boundary_loops(self.vertices, self.triangles) if _signed_area(loop) > 0]
            self._outer = ob
        return ob

    def within_outer_boundary(self, x, y) -> np.ndarray:
        """Whether points ``(x, y)`` [m] lie inside an outer boundary loop (on the surface or over an inner hole)."""
        from matplotlib.path import Path as MplPath

        pts = np.column_stack([np.ravel(x), np.ravel(y)]).astype(float)
        out = np.zeros(len(pts), bool)
        ok = np.isfinite(pts).all(1)
        for loop in self.outer_boundaries:
            out[ok] |= MplPath(loop, closed=False).contains_points(pts[ok])
        return out.reshape(np.shape(x))

    def inside(self, tri, x, y) -> np.ndarray:
        """Whether points ``(x, y)`` [m] lie in triangles ``tri`` (-1 = none -> False), in xy."""
        q0 = x - self._p0_s[tri, 0]
        q1 = y - self._p0_s[tri, 1]
        m = self._minv_s[tri]
        l1 = m[..., 0, 0] * q0 + m[..., 0, 1] * q1
        l2 = m[..., 1, 0] * q0 + m[..., 1, 1] * q1
        return (l1 >= -BARY_TOL) & (l2 >= -BARY_TOL) & (l1 + l2 <= 1 + BARY_TOL)

    def locate(self, x, y) -> np.ndarray:
        """Triangle containing each point ``(x, y)`` [m]; -1 outside or in a hole."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        i, j, ok = self.buckets.index(x, y)
        b = np.where(ok, j * self.buckets.ncols + i, 0)
        tris = np.where(ok[..., None], self.table[b], -1)              # (..., K)
        hit = self.inside(tris, x[..., None], y[..., None]) & (tris >= 0)
        first = np.argmax(hit, axis=-1)
        found = np.take_along_axis(tris, first[..., None], -1)[..., 0]
        return np.where(hit.any(-1), found, -1)

    def height_at(self, x, y) -> np.ndarray:
        """Terrain elevation [m] below points ``(x, y)`` [m]; NaN off the surface."""
        tri = self.locate(x, y)
        p = self._plane_s[tri]
        return p[..., 0] * x + p[..., 1] * y + p[..., 2]

    def normal_at(self, x, y) -> np.ndarray:
        """Upward unit normal [-] at points ``(x, y)`` [m]; NaN off the surface."""
        tri = self.locate(x, y)
        out = np.full(np.shape(tri) + (3,), np.nan)
        ok = tri >= 0
        out[ok] = self.normals[tri[ok]]
        return out


def _signed_area(loop) -> float:
    """Signed xy area [m^2] of a closed polygon (m, 2): positive counter-clockwise (shoelace formula)."""
    x, y = loop[:, 0], loop[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def boundary_loops(vertices, triangles) -> list:
    """Closed boundary loops (xy, (m, 2) arrays [m]) of a triangle mesh, each with the surface on its left.

    Boundary edges belong to one triangle only. Each triangle is taken counter-clockwise in xy, so its
    boundary edges run with the surface on their left: outer boundaries come out counter-clockwise
    (positive area), inner holes clockwise (negative area). Where two loops touch at a vertex they are
    chained in the order met (the signed areas stay the sum of the parts).
    """
    v = np.asarray(vertices, float)
    t = np.asarray(triangles, np.int64)
    if len(t) == 0:
        return []
    p = v[t]
    cw = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
          - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0])) < 0
    t = np.where(cw[:, None], t[:, [0, 2, 1]], t)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])          # directed edges
    key = np.sort(e, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    b = e[counts[inv.reshape(-1)] == 1]                                      # boundary edges, surface on the left
    nxt = {}
    for a, c in b:
        nxt.setdefault(int(a), []).append(int(c))
    loops = []
    for start in list(nxt):
        while nxt.get(start):
            ring = [start]
            cur = nxt[start].pop()
            while cur != start and nxt.get(cur):
                ring.append(cur)
                cur = nxt[cur].pop()
            if len(ring) >= 3:
                loops.append(v[ring, :2])
    return loops


def surface_from_dem(dem: Raster, cells: str = "dem") -> TriSurface:
    """Triangulate a DEM (values at cell centres) into a :class:`TriSurface`.

    Parameters
    ----------
    dem : Raster
        Elevations [m], south to north, NaN = NODATA.
    cells : {"dem", "quads"}
        Bucket (walk and statistics) grid. ``"dem"`` (default): the DEM's own
        grid (same origin, cell size and shape), each cell listing the (up to
        6) triangles that overlap it, so per-cell outputs are on the input
        grid. ``"quads"``: the quad grid of four cell centres (``nrows - 1``
        by ``ncols - 1``, origin at the centre of the south-west DEM cell,
        i.e. offset by half a cell), two triangles per bucket (a little faster).

    Returns
    -------
    TriSurface
        Two triangles per quad of four cell centres.
    """
    s = dem.spec
    if s.nrows < 2 or s.ncols < 2:
        raise InputError("DEM size", s.shape, "at least 2 x 2 cells")
    if cells not in ("dem", "quads"):
        raise InputError("cells", cells, "'dem' or 'quads'")
    xc, yc = s.centres()
    X, Y = np.meshgrid(xc, yc)
    verts = np.column_stack([X.ravel(), Y.ravel(), dem.data.ravel()])
    nc = s.ncols
    jj, ii = np.meshgrid(np.arange(s.nrows - 1), np.arange(s.ncols - 1), indexing="ij")
    v00 = (jj * nc + ii).ravel()
    v10, v01, v11 = v00 + 1, v00 + nc, v00 + nc + 1
    t_lo = np.column_stack([v00, v10, v11])              # south-east triangle (local y <= x)
    t_hi = np.column_stack([v00, v11, v01])              # north-west triangle (local y >= x)
    nb = len(v00)
    valid = np.isfinite(verts[:, 2])
    ok_lo = valid[t_lo].all(1)
    ok_hi = valid[t_hi].all(1)
    tris = np.concatenate([t_lo[ok_lo], t_hi[ok_hi]])
    ids = np.full((nb, 2), -1, dtype=np.int64)
    ids[ok_lo, 0] = np.arange(ok_lo.sum())
    ids[ok_hi, 1] = ok_lo.sum() + np.arange(ok_hi.sum())
    verts = np.where(np.isfinite(verts), verts, 0.0)
    if cells == "quads":
        buckets = GridSpec(float(xc[0]), float(yc[0]), s.dx, s.dy, s.ncols - 1, s.nrows - 1)
        table = ids
    else:
        # DEM cell (j, i) is centred on vertex (j, i): it overlaps both triangles of the quads to its
        # south-west and north-east, the north-west triangle of the quad to its south-east and the
        # south-east triangle of the quad to its north-west.
        nr = s.nrows
        Q = np.full((nr + 1, nc + 1, 2), -1, dtype=np.int64)
        Q[1:nr, 1:nc] = ids.reshape(nr - 1, nc - 1, 2)
        table = np.stack([Q[:-1, :-1, 0], Q[:-1, :-1, 1], Q[:-1, 1:, 1], Q[1:, :-1, 0], Q[1:, 1:, 0],
                          Q[1:, 1:, 1]], axis=-1).reshape(nr * nc, 6)
        buckets = s
    return TriSurface(verts, tris.astype(np.int64), buckets, table, crs=dem.crs, dem_spec=s)


def surface_from_mesh(vertices, triangles, bucket_size: float | None = None) -> TriSurface:
    """Build a :class:`TriSurface` from a triangle mesh.

    Parameters
    ----------
    vertices : array_like, shape (nv, 3)
        Vertex coordinates [m].
    triangles : array_like of int, shape (nt, 3)
        Vertex indices.
    bucket_size : float, optional
        Bucket cell size [m]; default 1.5 x the square root of the mean
        xy area of the triangles.

    Returns
    -------
    TriSurface
    """
    v = np.asarray(vertices, float)
    t = np.asarray(triangles, np.int64)
    p = v[t]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    n = np.cross(e1, e2)
    nn = np.linalg.norm(n, axis=1)
    keep = (nn > 0) & (np.abs(n[:, 2]) > 1e-9 * nn)
    t, p = t[keep], p[keep]
    if len(t) == 0:
        raise InputError("mesh", "no triangle", "at least one non-vertical triangle")
    area = 0.5 * np.abs(n[keep, 2])
    h = bucket_size or 1.5 * float(np.sqrt(area.mean()))
    lo, hi = p[:, :, :2].min(1), p[:, :, :2].max(1)
    x0, y0 = lo.min(0)
    x1, y1 = hi.max(0)
    ncols = max(1, int(np.ceil((x1 - x0) / h)))
    nrows = max(1, int(np.ceil((y1 - y0) / h)))
    spec = GridSpec(float(x0), float(y0), h, h, ncols, nrows)
    i0 = np.clip(np.floor((lo[:, 0] - x0) / h).astype(int), 0, ncols - 1)
    i1 = np.clip(np.floor((hi[:, 0] - x0) / h).astype(int), 0, ncols - 1)
    j0 = np.clip(np.floor((lo[:, 1] - y0) / h).astype(int), 0, nrows - 1)
    j1 = np.clip(np.floor((hi[:, 1] - y0) / h).astype(int), 0, nrows - 1)
    ni, nj = i1 - i0 + 1, j1 - j0 + 1
    cnt = ni * nj
    tid = np.repeat(np.arange(len(t)), cnt)
    local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    bi = i0[tid] + local % ni[tid]
    bj = j0[tid] + local // ni[tid]
    b = bj * ncols + bi
    order = np.argsort(b, kind="stable")
    b, tid = b[order], tid[order]
    counts = np.bincount(b, minlength=ncols * nrows)
    K = int(counts.max())
    slot = np.arange(len(b)) - np.repeat(np.cumsum(counts) - counts, counts)
    table = np.full((ncols * nrows, K), -1, dtype=np.int64)
    table[b, slot] = tid
    return TriSurface(v, t, spec, table)


#: Mesh formats read through meshio (by suffix).
MESH_SUFFIXES = (".stl", ".obj", ".vtu", ".vtk", ".ply", ".off")


def read_mesh(path: str | Path, bucket_size: float | None = None, crs=None) -> TriSurface:
    """Read a triangulated terrain through meshio (STL ASCII/binary, OBJ, VTU, VTK, PLY, OFF).

    Triangle cells are used as they are; quad and polygon cells are
    fan-triangulated; other cells (lines, vertices) are ignored. Duplicate
    vertices (STL) are merged. Coordinates are taken as x, y, z [m].

    Parameters
    ----------
    path : str or Path
        Mesh file.
    bucket_size : float, optional
        See :func:`surface_from_mesh` [m].
    crs : object, optional
        Coordinate reference system to attach (a mesh carries none).
    """
    import meshio

    path = Path(path)
    if not path.is_file():
        raise InputError("terrain.path", str(path), "an existing mesh file")
    try:
        m = meshio.read(path)
    except Exception as exc:  # meshio raises several types (ReadError, ValueError, KeyError...)
        raise InputError("terrain.path", str(path), f"a mesh meshio can read ({type(exc).__name__}: {exc})") \
            from None
    faces = []
    for block in m.cells:
        data = np.asarray(block.data, np.int64)
        if block.type == "triangle":
            faces.append(data)
        elif block.type in ("quad", "polygon") or block.type.startswith("polygon"):
            k = data.shape[1]
            for c in range(1, k - 1):
                faces.append(data[:, [0, c, c + 1]])
    if not faces:
        raise InputError("mesh cells", [c.type for c in m.cells], "triangle, quad or polygon cells")
    pts = np.asarray(m.points, float)
    if pts.shape[1] < 3:
        raise InputError("mesh points", pts.shape, "3D points (x, y, z)")
    tri = np.concatenate(faces)
    uniq, inv = np.unique(np.round(pts[:, :3], 9), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    surf = surface_from_mesh(uniq, inv[tri], bucket_size)
    surf.crs = crs
    return surf
