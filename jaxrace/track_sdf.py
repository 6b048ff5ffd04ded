"""Signed-distance grids of a track: of the corridor between two boundary polylines
(``corridor_sdf``) and of a map's drivable mask (``_mask_sdf``).

``sdf[ix, iy]`` is the signed distance [m] at ``sdf_origin + (ix, iy) * sdf_resolution``
(node convention of ``jaxrace.grid``), positive inside the drivable corridor.
"""
from __future__ import annotations

import numpy as np

from jaxrace.track_rules import SDF_PAD, SDF_RESOLUTION

EXACT_SDF_NODES = 2 ** 20   # grids up to this size get the exact polyline distance at every node
SDF_BAND = 2.0              # [m] larger grids: exact within this distance of a boundary vertex


def _even_odd_inside(polys, origin, resolution, shape) -> np.ndarray:
    """(NX, NY) bool: grid nodes inside an odd number of the closed polygons (scanline parity).

    Each edge toggles the nodes of every column it spans above its crossing height;
    a cumulative parity along y then gives the even-odd rule in O(edges * span + nodes).
    """
    nx, ny = shape
    toggles = np.zeros((nx, ny + 1), dtype=np.int32)
    for poly in polys:
        g = (poly - origin) / resolution
        a, b = g, np.roll(g, -1, axis=0)
        lo = np.minimum(a[:, 0], b[:, 0])
        hi = np.maximum(a[:, 0], b[:, 0])
        c0 = np.ceil(lo).astype(int)
        c1 = np.ceil(hi).astype(int)            # columns c0 <= ix < c1: half-open spans
        cnt = np.maximum(c1 - c0, 0)
        e = np.repeat(np.arange(len(g)), cnt)
        ix = c0[e] + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
        t = (ix - a[e, 0]) / (b[e, 0] - a[e, 0])
        y = a[e, 1] + t * (b[e, 1] - a[e, 1])
        iy = np.clip(np.floor(y).astype(int) + 1, 0, ny)   # nodes strictly above the crossing
        ok = (ix >= 0) & (ix < nx)
        np.add.at(toggles, (ix[ok], iy[ok]), 1)
    return (np.cumsum(toggles, axis=1)[:, :ny] % 2).astype(bool)


def polyline_distance(nodes: np.ndarray, poly: np.ndarray, k: int = 2) -> np.ndarray:
    """Distance [m] from points (M, 2) to a closed polyline (N, 2): exact distance to the
    segments around the k nearest vertices (a KD-tree), which contain the nearest point
    whenever the segments are short compared with the curvature radius and the distance."""
    from scipy.spatial import cKDTree

    n = len(poly)
    _, idx = cKDTree(poly).query(nodes, k=min(k, n))
    idx = idx.reshape(len(nodes), -1)
    dist = np.full(len(nodes), np.inf)
    for col in range(idx.shape[1]):
        for off in (-1, 0):
            a = poly[(idx[:, col] + off) % n]
            ab = poly[(idx[:, col] + off + 1) % n] - a
            t = np.clip(np.einsum("ij,ij->i", nodes - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30), 0, 1)
            dist = np.minimum(dist, np.linalg.norm(nodes - a - t[:, None] * ab, axis=1))
    return dist


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (M,) from points p to segments a -> b, all (M, 2)."""
    ab = b - a
    ap = p - a
    t = np.clip(np.einsum("ij,ij->i", ap, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30), 0, 1)
    return np.linalg.norm(ap - t[:, None] * ab, axis=1)


def _grid_nodes(origin, resolution: float, shape) -> np.ndarray:
    """(NX * NY, 2) positions [m] of the nodes of a grid, in ravel order."""
    nx, ny = shape
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    return origin + resolution * np.column_stack([ix.ravel(), iy.ravel()])


def _near_distances(polys, nodes: np.ndarray, band: float, dist: np.ndarray) -> np.ndarray:
    """Exact distance to the polylines of the nodes within ``band`` of a vertex, written into
    ``dist`` (M,); returns the (M,) bool mask of the other (far) nodes. A KD-tree query with
    an upper bound keeps the search local."""
    from scipy.spatial import cKDTree

    far = np.ones(len(nodes), dtype=bool)
    for poly in polys:
        n = len(poly)
        _, idx = cKDTree(poly).query(nodes, k=min(2, n), distance_upper_bound=band)
        idx = idx.reshape(len(nodes), -1)
        near = np.flatnonzero(idx[:, 0] < n)
        far[near] = False
        idx = idx[near]
        for col in range(idx.shape[1]):
            ok = idx[:, col] < n
            j = np.where(ok, idx[:, col], 0)
            for off in (-1, 0):
                d = _segment_distance(nodes[near], poly[(j + off) % n], poly[(j + off + 1) % n])
                dist[near] = np.minimum(dist[near], np.where(ok, d, np.inf))
    return far


def _boundary_codes(polys, origin, resolution: float, shape):
    """The polylines rasterised every half node spacing: (code, points, starts, sizes).

    ``code`` (NX, NY) int64 holds at the node nearest each raster point the index of its
    segment among all polylines' segments (-1 elsewhere); ``points`` stacks the polylines,
    ``starts`` / ``sizes`` say where each begins in it and how many points it has.
    """
    nx, ny = shape
    code = np.full(shape, -1, dtype=np.int64)
    offsets, pts = [], []
    base = 0
    for poly in polys:
        n = len(poly)
        a, b = poly, np.roll(poly, -1, axis=0)
        m = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / (0.5 * resolution)).astype(int), 1)
        seg = np.repeat(np.arange(n), m)
        t = (np.arange(m.sum()) - np.repeat(np.cumsum(m) - m, m)) / np.repeat(m, m)
        q = a[seg] + t[:, None] * (b[seg] - a[seg])
        g = np.clip(np.rint((q - origin) / resolution).astype(np.int64), 0, [nx - 1, ny - 1])
        code[g[:, 0], g[:, 1]] = base + seg
        offsets.append((base, n))
        pts.append(poly)
        base += n
    starts = np.array([o for o, _ in offsets])
    sizes = np.array([n for _, n in offsets])
    return code, np.vstack(pts), starts, sizes


def _far_distances(polys, nodes: np.ndarray, far: np.ndarray, origin, resolution: float, shape,
                   reach: int) -> np.ndarray:
    """Distance (F,) of the far nodes ``nodes[far]`` (indices in ravel order): the nearest
    marked node of the rasterised boundaries (Euclidean distance transform with feature
    indices) names a segment, and the distance is the exact one to the segments within
    ``reach`` of it."""
    from scipy.ndimage import distance_transform_edt

    code, allp, starts, sizes = _boundary_codes(polys, origin, resolution, shape)
    feat = distance_transform_edt(code < 0, return_distances=False, return_indices=True)
    c = code[feat[0].ravel()[far], feat[1].ravel()[far]]
    del feat
    which = np.searchsorted(starts, c, side="right") - 1
    st, sz = starts[which], sizes[which]
    local = c - st
    best = np.full(far.size, np.inf)
    p = nodes[far]
    for off in range(-reach, reach + 1):
        j = (local + off) % sz
        best = np.minimum(best, _segment_distance(p, allp[st + j], allp[st + (j + 1) % sz]))
    return best


def _grid_boundary_distance(polys, origin, resolution: float, shape, band: float = SDF_BAND,
                            reach: int = 3) -> np.ndarray:
    """Distance [m] from every node of a grid to the nearest of several closed polylines
    (each (N_k, 2)), in O(nodes) for large grids; (NX * NY,) in ravel order.

    Nodes within ``band`` of a vertex: exact (as ``polyline_distance``, KD-tree with an
    upper bound, which keeps the search local). Farther nodes: the nearest marked node of
    the boundaries, rasterised every half node spacing (Euclidean distance transform with
    feature indices), names a segment; the distance is the exact one to the segments within
    ``reach`` of it. That is exact unless two parts of the boundaries are within about one
    node spacing of being equally far (near a medial axis, >= band from the walls), where
    it can exceed the true distance by up to ~resolution.
    """
    nodes = _grid_nodes(origin, resolution, shape)
    dist = np.full(len(nodes), np.inf)
    far = np.flatnonzero(_near_distances(polys, nodes, band, dist))
    if far.size:
        dist[far] = _far_distances(polys, nodes, far, origin, resolution, shape, reach)
    return dist


def sdf_grid_shape(left: np.ndarray, right: np.ndarray, resolution: float = SDF_RESOLUTION,
                   pad: float = SDF_PAD) -> tuple[tuple[int, int], np.ndarray]:
    """Shape (NX, NY) and origin (2,) [m] of the corridor sdf grid of ``corridor_sdf``."""
    both = np.vstack([left, right])
    origin = np.floor((both.min(axis=0) - pad) / resolution) * resolution
    top = both.max(axis=0) + pad
    span = np.ceil((top - origin) / resolution) + 1
    return (int(span[0]), int(span[1])), origin


def corridor_sdf(left: np.ndarray, right: np.ndarray, resolution: float = SDF_RESOLUTION,
                 pad: float = SDF_PAD) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance to the corridor between two closed boundary polylines.

    Args:
      left, right: (N, 2) closed boundary polylines [m].
      resolution: node spacing [m]; pad: margin around the boundaries' bounding box [m].
    Returns:
      sdf (NX, NY) [m], positive inside the corridor (inside exactly one of the two
      boundary polygons), and its origin (2,) [m] (node ``[ix, iy]`` at origin + (ix, iy)*res).
      Exact polyline distances at every node for grids up to ``EXACT_SDF_NODES``; larger
      grids are exact within ``SDF_BAND`` of the boundaries (see ``_grid_boundary_distance``).
    """
    shape, origin = sdf_grid_shape(left, right, resolution, pad)
    inside = _even_odd_inside((left, right), origin, resolution, shape)
    if shape[0] * shape[1] > EXACT_SDF_NODES:
        dist = _grid_boundary_distance((left, right), origin, resolution, shape)
    else:
        nodes = _grid_nodes(origin, resolution, shape)
        dist = np.minimum(polyline_distance(nodes, left), polyline_distance(nodes, right))
    sdf = np.where(inside.ravel(), dist, -dist).reshape(shape)
    return sdf, origin


# --------------------------------------------------------------------------- map masks


def _edge_distance(mask: np.ndarray) -> np.ndarray:
    """Per True cell: distance [cells] from its centre to the nearest False cell's square
    (the nearest by centre distance, from ``distance_transform_edt``)."""
    from scipy.ndimage import distance_transform_edt

    _, (ir, ic) = distance_transform_edt(mask, return_indices=True)
    rr, cc = np.indices(mask.shape, dtype=np.int32)
    dr = np.maximum(np.abs(rr - ir) - 0.5, 0.0)
    dc = np.maximum(np.abs(cc - ic) - 0.5, 0.0)
    return np.where(mask, np.hypot(dr, dc), 0.0)


def _mask_sdf(drivable: np.ndarray, origin, res, pad: float = SDF_PAD):
    """Signed distance [m] of a drivable mask (image layout), cropped to its bounding box
    plus ``pad``, in the node convention of ``jaxrace.grid`` (nodes at cell centres)."""
    h, w = drivable.shape
    rows = np.flatnonzero(drivable.any(axis=1))
    cols = np.flatnonzero(drivable.any(axis=0))
    p = int(np.ceil(pad / res))
    r0, r1 = rows[0] - p, rows[-1] + p + 1
    c0, c1 = cols[0] - p, cols[-1] + p + 1
    # pad beyond the image with non-drivable cells
    m = np.zeros((r1 - r0, c1 - c0), dtype=bool)
    sr0, sc0 = max(r0, 0), max(c0, 0)
    sr1, sc1 = min(r1, h), min(c1, w)
    m[sr0 - r0:sr1 - r0, sc0 - c0:sc1 - c0] = drivable[sr0:sr1, sc0:sc1]
    # the wall is the edge of the nearest cell of the other kind, not its centre: from the
    # centre offset (dr, dc) of that cell the distance to its square is
    # |(max(|dr| - 1/2, 0), max(|dc| - 1/2, 0))| (centre distance - 1/2 is up to 0.21 cells
    # optimistic on diagonals, i.e. 1 cm at 0.05 m pixels)
    inside = _edge_distance(m)
    outside = _edge_distance(~m)
    sdf_img = np.where(m, inside, -outside) * res
    values = sdf_img[::-1, :].T                                 # [ix = col, iy = row from the bottom]
    sdf_origin = np.array([origin[0] + (c0 + 0.5) * res, origin[1] + (h - r1 + 0.5) * res])
    return np.ascontiguousarray(values), sdf_origin

