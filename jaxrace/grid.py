"""Regular 2-D grids over world coordinates and their bilinear lookup.

One convention for every grid in jaxrace (signed distance, constraint map,
friction field): ``values[ix, iy]`` is the value at the world point
``origin + (ix, iy) * resolution`` (grid *nodes*, x index first, as the
paper's ``M[x, y]``). Lookups outside the grid clamp to the border nodes.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


class Grid(NamedTuple):
    """A scalar field on a regular grid.

    Attributes:
      values: (NX, NY) field values at the nodes.
      origin: (2,) world position [m] of node (0, 0).
      resolution: () node spacing [m].
    """

    values: jnp.ndarray
    origin: jnp.ndarray
    resolution: jnp.ndarray


def node_coordinates(shape: tuple[int, int], origin, resolution) -> tuple[np.ndarray, np.ndarray]:
    """World x (NX,) and y (NY,) coordinates [m] of the grid nodes."""
    origin = np.asarray(origin, dtype=float)
    return (origin[0] + resolution * np.arange(shape[0]),
            origin[1] + resolution * np.arange(shape[1]))


def bilinear(values, origin, resolution, xy):
    """Bilinear interpolation of a node grid at world points; jittable, differentiable.

    Args:
      values: (NX, NY) grid values.
      origin: (2,) world position of node (0, 0) [m].
      resolution: scalar node spacing [m].
      xy: (..., 2) query points [m].

    Returns:
      (...,) interpolated values; points outside the grid take the value of the
      nearest border (clamped), so the result is always finite for finite input.
    """
    values = jnp.asarray(values)
    nx, ny = values.shape
    g = (jnp.asarray(xy) - jnp.asarray(origin)) / resolution
    gx = jnp.clip(g[..., 0], 0.0, nx - 1.0)
    gy = jnp.clip(g[..., 1], 0.0, ny - 1.0)
    # the integer clip also maps a NaN coordinate to node 0, so every index below is in
    # bounds and the gathers may skip their bounds handling (promise_in_bounds)
    ix = jnp.clip(jnp.floor(gx).astype(jnp.int32), 0, max(nx - 2, 0))
    iy = jnp.clip(jnp.floor(gy).astype(jnp.int32), 0, max(ny - 2, 0))
    fx = gx - ix
    fy = gy - iy
    dx = 1 if nx > 1 else 0
    dy = 1 if ny > 1 else 0
    # 1-D gathers from the flattened grid: the whole objective ran 1.2-1.3x faster on
    # XLA:CPU than with 2-D gathers and their bounds handling (issue 3)
    flat = values.reshape(-1)
    k = ix * ny + iy

    def at(offset):
        return flat.at[k + offset].get(mode="promise_in_bounds")

    v00, v01, v10, v11 = at(0), at(dy), at(dx * ny), at(dx * ny + dy)
    return ((1 - fx) * ((1 - fy) * v00 + fy * v01)
            + fx * ((1 - fy) * v10 + fy * v11))


def bilinear_np(values, origin, resolution, xy, gradient: bool = False):
    """``bilinear`` in NumPy (float64), for host code: (...,) values at xy (..., 2) [m], and
    with ``gradient`` also their gradient (..., 2) [per m] (of the bilinear patch the point
    lies in; clamped the same way at the border)."""
    values = np.asarray(values, np.float64)
    nx, ny = values.shape
    g = (np.asarray(xy, np.float64) - np.asarray(origin, np.float64)) / float(resolution)
    gx, gy = np.clip(g[..., 0], 0.0, nx - 1.0), np.clip(g[..., 1], 0.0, ny - 1.0)
    ix = np.clip(np.floor(np.nan_to_num(gx)).astype(int), 0, max(nx - 2, 0))
    iy = np.clip(np.floor(np.nan_to_num(gy)).astype(int), 0, max(ny - 2, 0))
    fx, fy = gx - ix, gy - iy
    dx, dy = (1 if nx > 1 else 0), (1 if ny > 1 else 0)
    v00, v01 = values[ix, iy], values[ix, iy + dy]
    v10, v11 = values[ix + dx, iy], values[ix + dx, iy + dy]
    value = (1 - fx) * ((1 - fy) * v00 + fy * v01) + fx * ((1 - fy) * v10 + fy * v11)
    if not gradient:
        return value
    grad = np.stack([((v10 - v00) * (1 - fy) + (v11 - v01) * fy) / resolution,
                     ((v01 - v00) * (1 - fx) + (v11 - v10) * fx) / resolution], axis=-1)
    return value, grad


def nearest_node(points, origin, resolution, shape):
    """(ix, iy) (J,) int32 indices of the node nearest each point (J, 2) [m], clipped into
    the grid of ``shape`` (NX, NY)."""
    centre = jnp.round((points - origin) / resolution).astype(jnp.int32)
    return jnp.clip(centre[:, 0], 0, shape[0] - 1), jnp.clip(centre[:, 1], 0, shape[1] - 1)


def window_nodes(points, origin, resolution, shape, radius, halfwidth: int):
    """The nodes near each point: the (2 halfwidth + 1)^2 window around its nearest node.

    Args:
      points: (J, 2) [m]; origin: (2,) [m]; resolution: node spacing [m];
      shape: (NX, NY) of the grid; radius: reach [m]; halfwidth: static, at least
        ``ceil(radius / resolution)``.
    Returns:
      (ix, iy, near): node indices (J * W,) clipped into the grid, and (J, W) bool, the
      window nodes inside the grid within ``radius`` of their point.
    """
    nx, ny = shape
    centre = jnp.round((points - origin) / resolution).astype(jnp.int32)       # (J, 2), unclipped
    r = jnp.arange(-halfwidth, halfwidth + 1)
    dx, dy = jnp.meshgrid(r, r, indexing="ij")
    cells = centre[:, None, :] + jnp.stack([dx.ravel(), dy.ravel()], axis=-1)[None]  # (J, W, 2)
    near = jnp.linalg.norm(origin + cells * resolution - points[:, None, :], axis=-1) <= radius
    inside = (cells[..., 0] >= 0) & (cells[..., 0] < nx) & (cells[..., 1] >= 0) & (cells[..., 1] < ny)
    ix = jnp.clip(cells[..., 0], 0, nx - 1).ravel()
    iy = jnp.clip(cells[..., 1], 0, ny - 1).ravel()
    return ix, iy, near & inside


def min_near(values, origin, resolution, points, caps, active, radius, halfwidth: int):
    """The node grid with every node within ``radius`` of an active point lowered to that
    point's cap: ``min(value, cap)`` (the lowest cap where several reach a node).

    Args:
      values: (NX, NY) node values; origin: (2,) [m]; resolution: node spacing [m].
      points: (J, 2) [m]; caps: (J,); active: (J,) bool.
      radius: reach [m]; halfwidth: static window half-width in nodes (``window_nodes``).
    Returns:
      (NX, NY) values, unchanged where no active point reaches.
    """
    ix, iy, near = window_nodes(points, origin, resolution, values.shape, radius, halfwidth)
    use = (near & active[:, None]).ravel()
    cap = jnp.broadcast_to(caps[:, None], near.shape).ravel()
    return values.at[ix, iy].min(jnp.where(use, cap, jnp.inf).astype(values.dtype))


def grid_lookup(grid: Grid, xy):
    """``bilinear`` on a ``Grid``: (..., 2) points [m] -> (...,) values."""
    return bilinear(grid.values, grid.origin, grid.resolution, xy)
