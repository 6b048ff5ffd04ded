"""The adaptive constraint map (paper Sec. III-C): acceleration scale factors on a grid.

``a_par_max(q) = M(q) * a_par_nominal`` and ``a_perp_max(q) = M(q) * a_perp_nominal``
with ``M`` bilinearly interpolated between grid nodes (``jaxrace.grid`` convention:
``M[ix, iy]`` at ``origin + (ix, iy) * resolution``). ``V`` holds the variance of each
node's estimate for the Kalman-like update (``jaxrace.feedback``).

The *split* map (``M_perp`` given) scales the lateral limit by its own factor,
``a_perp_max(q) = M_perp(q) * a_perp_nominal``, with its own variance ``V_perp``; ``M``
then scales the longitudinal limit alone. One factor scales an ellipse of fixed aspect
(5 x 7 m/s^2 by default), while a tyre gives a circle of radius ``mu g`` and the ST car's
braking is not bounded by the tyres at all; two factors can represent either.

Every field is an array, so a ``ConstraintMap`` is a pytree of leaves: pass it to a
jitted function as an argument and a changed ``M`` (same shape) recompiles nothing.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxrace.config import AdaptConfig, VehicleConfig
from jaxrace.grid import Grid, grid_lookup

#: Default nominal limits [m/s^2]: the planning limits of ``jaxrace.config.VehicleConfig``.
A_PAR_NOMINAL = VehicleConfig.a_par
A_PERP_NOMINAL = VehicleConfig.a_perp
#: Default initial variance of every node (``jaxrace.config.AdaptConfig.V0``).
V0 = AdaptConfig.V0


class ConstraintMap(NamedTuple):
    """Grid of acceleration scale factors and their variances.

    Attributes:
      M: (NX, NY) scale factors [-] at the nodes.
      V: (NX, NY) variances of M [-].
      origin: (2,) world position [m] of node (0, 0).
      resolution: () node spacing [m].
      a_par_nominal: () nominal longitudinal acceleration limit [m/s^2].
      a_perp_nominal: () nominal lateral acceleration limit [m/s^2].
      M_perp, V_perp: (NX, NY) lateral scale factors and their variances of a split map,
        or None (the paper's single M scales both limits).
    """

    M: jnp.ndarray
    V: jnp.ndarray
    origin: jnp.ndarray
    resolution: jnp.ndarray
    a_par_nominal: jnp.ndarray
    a_perp_nominal: jnp.ndarray
    M_perp: jnp.ndarray | None = None
    V_perp: jnp.ndarray | None = None

    @property
    def split(self) -> bool:
        """The lateral limit has its own scale factors (``M_perp``)."""
        return self.M_perp is not None

    @classmethod
    def create(cls, bounds, resolution: float = AdaptConfig.map_resolution, M0: float = 1.0, V0: float = V0,
               a_par_nominal: float = A_PAR_NOMINAL, a_perp_nominal: float = A_PERP_NOMINAL,
               pad: float = 1.0) -> "ConstraintMap":
        """A uniform map over a bounding box plus ``pad`` on every side.

        Args:
          bounds: ``(xmin, ymin, xmax, ymax)`` [m], an (N, 2) array of points, or a Track
            (its left and right boundaries, else its centerline ``xy``).
          resolution: node spacing [m] (default 0.25 m: finer than the car's 0.58 m length,
            coarse enough that one lap touches each node with several samples).
          M0: initial scale factor of every node.
          V0: initial variance of every node.
          a_par_nominal, a_perp_nominal: nominal limits [m/s^2] scaled by M.
          pad: margin [m] added around the box.

        Returns:
          ConstraintMap with NX = ceil(width / resolution) + 1 nodes in x (likewise y).
        """
        xmin, ymin, xmax, ymax = _bounding_box(bounds)
        for name, val in (("resolution", resolution), ("pad", pad)):
            if not (isinstance(val, (int, float, np.floating)) and math.isfinite(val)) or val < 0 \
                    or (name == "resolution" and val <= 0):
                raise ValueError(f"ConstraintMap.create: {name} must be a finite number "
                                 f"{'> 0' if name == 'resolution' else '>= 0'}, got {val!r}")
        for name, val in (("a_par_nominal", a_par_nominal), ("a_perp_nominal", a_perp_nominal)):
            if not float(val) > 0:
                raise ValueError(f"ConstraintMap.create: {name} must be > 0, got {val!r}")
        origin = np.array([xmin - pad, ymin - pad])
        nx = int(math.ceil((xmax + pad - origin[0]) / resolution - 1e-9)) + 1
        ny = int(math.ceil((ymax + pad - origin[1]) / resolution - 1e-9)) + 1
        return cls(M=jnp.full((nx, ny), float(M0)), V=jnp.full((nx, ny), float(V0)),
                   origin=jnp.asarray(origin), resolution=jnp.asarray(float(resolution)),
                   a_par_nominal=jnp.asarray(float(a_par_nominal)),
                   a_perp_nominal=jnp.asarray(float(a_perp_nominal)))

    @property
    def grid(self) -> Grid:
        """The scale factors as a ``Grid`` (values M, origin, resolution)."""
        return Grid(self.M, self.origin, self.resolution)

    def node_xy(self) -> tuple[np.ndarray, np.ndarray]:
        """World coordinates of the nodes: x (NX,), y (NY,) [m] (numpy)."""
        o = np.asarray(self.origin, dtype=np.float64)
        r = float(self.resolution)
        return o[0] + r * np.arange(self.M.shape[0]), o[1] + r * np.arange(self.M.shape[1])


def _bounding_box(bounds) -> tuple[float, float, float, float]:
    pts = None
    if hasattr(bounds, "xy"):
        parts = [np.asarray(getattr(bounds, a)) for a in ("left_boundary", "right_boundary")
                 if hasattr(bounds, a)]
        pts = np.concatenate(parts or [np.asarray(bounds.xy)], axis=0)
    else:
        arr = np.asarray(bounds, dtype=np.float64)
        if arr.shape == (4,):
            xmin, ymin, xmax, ymax = (float(v) for v in arr)
            if not (xmin <= xmax and ymin <= ymax) or not np.all(np.isfinite(arr)):
                raise ValueError(f"ConstraintMap.create: bounds must be finite (xmin, ymin, xmax, ymax) "
                                 f"with xmin <= xmax, ymin <= ymax, got {tuple(arr)}")
            return xmin, ymin, xmax, ymax
        if arr.ndim == 2 and arr.shape[1] == 2 and arr.shape[0] > 0:
            pts = arr
        else:
            raise ValueError("ConstraintMap.create: bounds must be (xmin, ymin, xmax, ymax), an (N, 2) "
                             f"point array or a Track, got shape {arr.shape}")
    pts = np.asarray(pts, dtype=np.float64)
    if not np.all(np.isfinite(pts)):
        raise ValueError("ConstraintMap.create: bounds points contain non-finite values")
    return float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max())


def split_map(cmap: ConstraintMap) -> ConstraintMap:
    """The map with a lateral channel: ``M_perp``, ``V_perp`` start as copies of M, V
    (a split map is returned as it is)."""
    if cmap.split:
        return cmap
    return cmap._replace(M_perp=jnp.asarray(cmap.M), V_perp=jnp.asarray(cmap.V))


def scale_at(cmap: ConstraintMap, xy):
    """Scale factor M(q) at world points xy (..., 2) [m] -> (...,) (bilinear, clamped
    outside the grid); jittable. The longitudinal (and, unless split, lateral) factor."""
    return grid_lookup(cmap.grid, xy)


def lateral_scale_at(cmap: ConstraintMap, xy):
    """Lateral scale factor at world points xy (..., 2) [m] -> (...,): M_perp(q) on a
    split map, else M(q)."""
    if not cmap.split:
        return scale_at(cmap, xy)
    return grid_lookup(Grid(cmap.M_perp, cmap.origin, cmap.resolution), xy)


def limits_at(cmap: ConstraintMap, xy):
    """Acceleration limits at world points xy (..., 2) [m].

    Returns:
      (a_par_max, a_perp_max), each (...,) [m/s^2] = M(q) * a_par_nominal and
      M_perp(q) (split map) or M(q) times a_perp_nominal.
    """
    m = scale_at(cmap, xy)
    m_perp = lateral_scale_at(cmap, xy) if cmap.split else m
    return m * cmap.a_par_nominal, m_perp * cmap.a_perp_nominal


def with_scale(cmap: ConstraintMap, M, V=None) -> ConstraintMap:
    """The same map with new scale factors M (NX, NY) (and variances V); shapes must match."""
    M = jnp.asarray(M)
    if M.shape != cmap.M.shape:
        raise ValueError(f"with_scale: M must have shape {cmap.M.shape}, got {M.shape}")
    if V is None:
        return cmap._replace(M=M)
    V = jnp.asarray(V)
    if V.shape != cmap.V.shape:
        raise ValueError(f"with_scale: V must have shape {cmap.V.shape}, got {V.shape}")
    return cmap._replace(M=M, V=V)


def observed_range(cmap: ConstraintMap, V0: float):
    """(min, max) of M over the cells an update has touched (their V left V0), else of all M;
    over both channels of a split map."""
    M, V = cmap.M, cmap.V
    if cmap.split:
        M, V = jnp.stack([M, cmap.M_perp]), jnp.stack([V, cmap.V_perp])
    seen = ~jnp.isclose(V, V0, rtol=1e-6, atol=0.0)
    any_seen = jnp.any(seen)
    lo = jnp.where(any_seen, jnp.min(jnp.where(seen, M, jnp.inf)), jnp.min(M))
    hi = jnp.where(any_seen, jnp.max(jnp.where(seen, M, -jnp.inf)), jnp.max(M))
    return lo, hi
