"""The lap of a ROS ``map_server`` map as a centerline, widths and signed-distance grid
(what ``Track.from_map`` builds its track from).

See ``jaxrace.occupancy`` for the map semantics and how the lap region is found. Here: the
map is read cropped to its free cells (and coarsened if still too large); the centerline,
equidistant from the inner and outer walls, is smoothed and resampled; widths are measured
along the normals to the real walls and made usable as boundary polylines; the sdf is the
map's own signed distance to the lap region's walls.
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxrace.path import (closed_arclength, left_normal, resample_polyline, signed_area,
                          tangents_curvature)
from jaxrace.track_crossings import boundary_crossings, boundary_folds
from jaxrace.track_rules import INNER_WIDTH_FRACTION, MIN_POINTS, TrackError, _warn, local_origin
from jaxrace.track_sdf import _mask_sdf


class MapLap(NamedTuple):
    """The lap found in a map, in the local frame whose (0, 0) is ``origin_world``.

    Attributes: xy (N, 2) [m] centerline; w_right, w_left (N,) [m]; sdf (NX, NY) [m] and
    sdf_origin (2,) [m] of the map's signed distance; resolution [m] its node spacing (the
    map cell, coarsened or not); origin_world (2,) [m].
    """

    xy: np.ndarray
    w_right: np.ndarray
    w_left: np.ndarray
    sdf: np.ndarray
    sdf_origin: np.ndarray
    resolution: float
    origin_world: np.ndarray


def map_lap(yaml_path, reverse: bool, start, *, spacing: float, smoothing: float,
            speck_area: float, min_hole_area: float, max_pixels: int) -> MapLap:
    """The single closed lap of the map ``yaml_path`` (arguments as ``Track.from_map``).

    Raises TrackError naming the YAML file and the problem; TrackWarnings for a coarsened
    map and for laps other than the one kept.
    """
    yaml_path = Path(yaml_path)
    src = str(yaml_path)
    om, region, rc, dist = _extract_lap(yaml_path, src, speck_area, min_hole_area, max_pixels)
    res = om.resolution
    shape = om.raw.shape
    xy, origin, pix_origin = _map_centerline(om, region, rc, src, reverse, start, spacing, smoothing)
    w_left, w_right = _map_widths(xy, dist, shape, pix_origin, res, spacing)
    sdf, sdf_origin = _mask_sdf(region.drivable, pix_origin, res)
    return MapLap(xy=xy, w_right=w_right, w_left=w_left, sdf=sdf, sdf_origin=sdf_origin,
                  resolution=res, origin_world=origin)


def _extract_lap(yaml_path: Path, src: str, speck_area: float, min_hole_area: float,
                 max_pixels: int):
    """Read the map (cropped, coarsened if needed) and find its lap: (map, lap region,
    centerline pixels (M, 2), wall distance field (H, W)); map errors -> TrackError."""
    from jaxrace import occupancy as occ

    om = None
    try:
        om = occ.read_map(yaml_path, crop=True)
        om = _coarsened(om, src, max_pixels)
        region = occ.lap_region(om, speck_area=speck_area, min_hole_area=min_hole_area)
        rc, dist = occ.centerline_pixels(region)
    except occ.MapError as exc:
        msg = str(exc)
        raise TrackError(msg if msg.startswith(src) else f"{src}: {msg}") from None
    except MemoryError:
        raise TrackError(f"{src}: not enough memory to read the map image "
                         f"({om.raw.size / 1e6:.0f} M cells)" if om is not None else
                         f"{src}: not enough memory to read the map image") from None
    return om, region, rc, dist


def _coarsened(om, src: str, max_pixels: int):
    """The map on blocks of k x k cells (TrackWarning) if its cropped free area spans more
    than ``max_pixels`` cells, else the map as it is: bounded work for huge maps."""
    from jaxrace import occupancy as occ

    h, w = om.raw.shape
    factor = int(np.ceil(np.sqrt(h * w / max_pixels))) if h * w > max_pixels else 1
    if factor > 1:
        # depth 3: attributed to the caller of Track.from_map's caller, as before the split
        _warn(f"{src}: the map's free area spans {w} x {h} cells ({h * w / 1e6:.1f} M, "
              f"more than {max_pixels / 1e6:.1f} M): the lap is extracted on {factor} x "
              f"{factor} blocks, i.e. at {om.resolution * factor:.3g} m instead of "
              f"{om.resolution:.3g} m per cell", depth=3)
        om = occ.coarsen(om, factor)
    return om


def _map_centerline(om, region, rc, src: str, reverse: bool, start, spacing: float,
                    smoothing: float):
    """The lap's centerline in the local frame, in driving direction from its start point:
    (xy (N, 2), origin_world (2,), the map's lower-left corner in the local frame (2,))."""
    from jaxrace import occupancy as occ

    res = om.resolution
    shape = om.raw.shape
    origin = local_origin(occ.pixel_to_world(rc, shape, om.origin, res))
    pix_origin = om.origin - origin                  # the map's corner in the local frame
    xy = occ.pixel_to_world(rc, shape, pix_origin, res)
    xy = _smooth_resample(xy, spacing, smoothing)
    if len(xy) < MIN_POINTS:
        raise TrackError(f"{src}: the closed lap found is only {len(xy)} points long")
    if region.others:
        _warn_other_laps(src, region, closed_arclength(xy)[1], shape, om.origin, res, depth=2)
    if (signed_area(xy) > 0) == bool(reverse):
        xy = xy[::-1]
    xy = np.roll(xy, -_start_index(xy, start, src, origin), axis=0)
    return xy, origin, pix_origin


def _map_widths(xy, dist, shape, pix_origin, res: float, spacing: float):
    """Widths (w_left, w_right) (N,) [m] of the centerline xy to the map's walls, measured
    along the normals and made usable as boundary polylines."""
    tangent, kappa = tangents_curvature(xy)
    normal = left_normal(tangent)
    w_left, w_right = _ray_widths(xy, normal, dist, shape, pix_origin, res)
    w_left = _regular_widths(w_left, kappa, spacing)
    w_right = _regular_widths(w_right, -kappa, spacing)
    return _untangle(xy, normal, w_left, w_right)


def _smooth_resample(xy: np.ndarray, spacing: float, smoothing: float) -> np.ndarray:
    """Closed polyline -> Gaussian-smoothed (std ``smoothing`` [m] of arc length) and
    resampled every ~``spacing`` [m] (an integer number of equal steps)."""
    from scipy.ndimage import gaussian_filter1d

    median = float(np.median(np.linalg.norm(np.diff(xy, axis=0), axis=1)))
    fine, ds = resample_polyline(xy, min(spacing, 0.5 * median) or spacing)
    if smoothing > 0:
        fine = gaussian_filter1d(fine, smoothing / ds, axis=0, mode="wrap")
    return resample_polyline(fine, spacing)[0]


def _start_index(xy: np.ndarray, start, src, origin_world=(0.0, 0.0)) -> int:
    """Index of the start point: None -> nearest the world origin (0, 0); int k -> the point
    k steps after that default start (xy[k] of the track with start=None); (x, y) world
    point -> nearest point. ``xy`` is local, ``origin_world`` its frame's world position."""
    origin_world = np.asarray(origin_world, dtype=np.float64)
    w = xy + origin_world
    default = int(np.argmin(np.einsum("ij,ij->i", w, w)))
    if start is None:
        return default
    if isinstance(start, (int, np.integer)) and not isinstance(start, bool):
        if not -len(xy) <= start < len(xy):
            raise TrackError(f"{src}: start index {start} outside 0..{len(xy) - 1}")
        return (default + int(start)) % len(xy)
    p = np.asarray(start, dtype=np.float64).reshape(-1)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise TrackError(f"{src}: start must be None, an index or an (x, y) point, got {start!r}")
    return int(np.argmin(np.linalg.norm(xy - (p - origin_world), axis=1)))


def _warn_other_laps(src, region, kept_length, shape, map_origin, res, depth: int = 0) -> None:
    """TrackWarning: which of several separate closed laps of a map was kept, and the others.
    ``depth``: helper frames between ``Track.from_map`` and this call (see ``_warn``)."""
    from jaxrace.occupancy import pixel_to_world

    kept_area = float(region.drivable.sum()) * res * res
    parts = []
    for o in region.others:
        x, y = pixel_to_world(np.asarray(o.centre_rc, dtype=np.float64), shape, map_origin, res)
        length = f"{o.length_px * res:.1f} m of centerline" if o.length_px > 0 else "length unknown"
        parts.append(f"{o.area_px * res * res:.1f} m^2 free, {length}, around ({x:.1f}, {y:.1f})")
    _warn(f"{src}: the map holds {1 + len(region.others)} separate closed laps; kept the one with "
          f"the largest free area ({kept_area:.1f} m^2, {kept_length:.1f} m of centerline) and "
          f"ignored {len(parts)}: " + "; ".join(parts) + ". Crop or edit the map to drive another.",
          depth)


def _ray_widths(xy, normal, dist, shape, origin, res, cap_factor: float = 1.5, step_px: float = 0.25):
    """Widths [m] to the left / right walls along the normals, from a wall distance field.

    ``dist`` (H, W) is the distance [pixels] from cell centres to the nearest wall cell
    centre; the wall surface is where the bilinear field equals 0.5 px. Each ray stops at
    the first crossing (linearly interpolated) or at ``cap_factor`` x the point's clearance.
    """
    from scipy.ndimage import map_coordinates

    from jaxrace.occupancy import world_to_pixel

    def field(p):
        rc = world_to_pixel(p, shape, origin, res)
        return map_coordinates(dist, [rc[..., 0].ravel(), rc[..., 1].ravel()], order=1,
                               mode="constant", cval=0.0).reshape(rc.shape[:-1]) - 0.5

    clearance = np.maximum(field(xy), 0.0)                     # [px]
    cap = np.maximum(cap_factor * clearance, 1.0)              # [px]
    t = np.arange(0.0, cap.max() + step_px, step_px)           # [px]
    out = []
    for sign in (1.0, -1.0):
        pts = xy[:, None, :] + sign * (t[None, :, None] * res) * normal[:, None, :]
        g = field(pts)                                          # (N, T)
        g = np.where(t[None, :] <= cap[:, None], g, -1.0)       # past the cap counts as a wall
        hit = np.argmax(g <= 0.0, axis=1)
        hit = np.maximum(hit, 1)
        rows = np.arange(len(xy))
        g0, g1 = g[rows, hit - 1], g[rows, hit]
        frac = np.where(g0 - g1 > 0, g0 / np.maximum(g0 - g1, 1e-12), 0.0)
        w = (t[hit - 1] + np.clip(frac, 0, 1) * step_px)
        w = np.minimum(w, cap)
        out.append(w * res)
    return out[0], out[1]


def _regular_widths(w: np.ndarray, kappa_side: np.ndarray, spacing: float,
                    window: float = 0.3, sigma: float = 0.1) -> np.ndarray:
    """Make measured widths usable as a boundary polyline xy +/- w n.

    Rays fanning round a sharp wall corner or ragged pixels give jumps in w, and a boundary
    folds over where the width on the inside of a turn reaches the turn radius. So: keep w
    below ``INNER_WIDTH_FRACTION`` / kappa on the inside of turns, take the running minimum
    over +/- ``window`` [m] (never wider than measured nearby), smooth it (Gaussian,
    ``sigma`` [m]) and clip again. ``kappa_side`` (N,) is the curvature towards this side.
    """
    from scipy.ndimage import gaussian_filter1d, minimum_filter1d

    limit = np.where(kappa_side > 0, INNER_WIDTH_FRACTION / np.maximum(kappa_side, 1e-12), np.inf)
    w = np.minimum(w, limit)
    k = max(int(round(window / spacing)), 0)
    w = minimum_filter1d(w, 2 * k + 1, mode="wrap")
    w = gaussian_filter1d(w, sigma / spacing, mode="wrap")
    return np.minimum(w, limit)


def _untangle(xy, normal, w_left, w_right, shrink: float = 0.9, max_iter: int = 200):
    """Narrow the widths where the boundary polylines still cross (e.g. rays fanning round
    a convex wall corner at a junction) until they do not: the boundaries only move
    towards the centerline, i.e. further into free space. Returns (w_left, w_right)."""
    n = len(xy)
    w_left, w_right = w_left.copy(), w_right.copy()
    for _ in range(max_iter):
        left, right = xy + w_left[:, None] * normal, xy - w_right[:, None] * normal
        cross = boundary_crossings(left, right)
        folds = [(w_left, boundary_folds(xy, left)), (w_right, boundary_folds(xy, right))]
        if not len(cross) and not any(len(f) for _, f in folds):
            break
        for w, f in folds:
            for i in f:
                w[np.arange(i - 2, i + 4) % n] *= shrink
        for a, b in cross:
            ia, ib = a % n, b % n
            if (a < n) == (b < n):          # a loop in one boundary: narrow the whole loop
                lo, hi = min(ia, ib), max(ia, ib)
                idx = np.arange(lo, hi + 2) if hi - lo <= n // 2 else np.arange(hi, lo + n + 2)
                idx = idx % n
                w = w_left if a < n else w_right
                w[idx] *= shrink
            else:                            # the two boundaries touch: narrow both there
                for i, w in ((ia, w_left if a < n else w_right), (ib, w_left if b < n else w_right)):
                    w[np.arange(i - 2, i + 4) % n] *= shrink
    return w_left, w_right

