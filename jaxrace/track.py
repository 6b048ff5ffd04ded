"""Race tracks: a closed centerline with widths, its derived geometry and a signed-distance grid.

A ``Track`` is immutable and holds plain float64 numpy arrays, ready to hand to jitted code
as arguments (``jnp.asarray(track.sdf)`` etc.). Sources: centerline CSV files, ROS
``map_server`` occupancy maps and the demo circuits stored in the repository's ``tracks/``.

Conventions: ``xy[0]`` is the start, points are in driving direction, no repeated closing
point; ``normal`` is the LEFT normal (tangent rotated +90 deg); curvature is positive when
turning left; ``sdf[ix, iy]`` is the signed distance [m] at ``sdf_origin + (ix, iy) *
sdf_resolution`` (node convention of ``jaxrace.grid``), positive inside the drivable corridor.
Closed-path geometry (spline, arc length, curvature, area) comes from ``jaxrace.path``.

Local frame: all arrays are in a frame near (0, 0); ``origin_world`` is where that frame
sits in the world (zero unless the source lies beyond ``LOCAL_FRAME_LIMIT``), ``to_world``
/ ``to_local`` convert and ``to_csv`` writes world coordinates.

Usable-but-flawed input is changed and said so with a ``TrackWarning`` (recorded in
``Track.repairs`` where it concerns the corridor): widths that fold over are narrowed,
never widened (``strict=True`` refuses instead); an oversized corridor grid or map is
handled at a coarser spacing; of several laps in a map the largest is kept and the others
named. Input that is not a lap raises ``TrackError`` naming the source and the problem.

Modules: this one holds ``Track`` and re-exports the others' names, so that everything is
importable from ``jaxrace.track``: ``track_rules`` (limits, errors, local frame),
``track_checks`` (input arrays), ``track_crossings`` (polyline crossings and folds),
``track_repair`` (narrowing folded widths), ``track_sdf`` (signed-distance grids) and
``track_map`` (the lap of an occupancy map).
"""
from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import numpy as np

from jaxrace import io as _io
from jaxrace.path import (closed_arclength, left_normal, segment_lengths, signed_area, smooth_closed,
                          tangents_curvature)
from jaxrace.program_cache import cached_arrays
from jaxrace.track_checks import _as_arrays, _validated
from jaxrace.track_map import map_lap
from jaxrace.track_repair import _checked_widths
from jaxrace.track_rules import MAX_MAP_PIXELS, MAX_SDF_NODES, MAX_SDF_RESOLUTION, SDF_RESOLUTION, TrackError
from jaxrace.track_rules import _warn, local_origin
from jaxrace.track_sdf import corridor_sdf, sdf_grid_shape

# Re-exported: every name that was importable from jaxrace.track before the split still is.
from jaxrace.path import curvature, periodic_spline, resample_polyline  # noqa: F401
from jaxrace.track_crossings import (_candidate_pairs, _segment_crossings, boundary_crossings,  # noqa: F401
                                     boundary_folds, closed_polyline_crossings)  # noqa: F401
from jaxrace.track_map import (_ray_widths, _regular_widths, _smooth_resample, _start_index,  # noqa: F401
                               _untangle, _warn_other_laps)  # noqa: F401
from jaxrace.track_repair import (_boundary_problems, _fold_message, _inscribed_radius,  # noqa: F401
                                  _narrow_folds, _overlap_message, _point_runs)  # noqa: F401
from jaxrace.track_rules import (CLOSING_POINT_FRACTION, INNER_WIDTH_FRACTION, LOCAL_FRAME_LIMIT,  # noqa: F401
                                 MAX_WIDTH, MIN_POINTS, REPAIR_MAX_FRACTION, REPAIR_STRETCH,  # noqa: F401
                                 SDF_PAD, TrackWarning)  # noqa: F401
from jaxrace.track_sdf import (EXACT_SDF_NODES, SDF_BAND, _edge_distance, _even_odd_inside,  # noqa: F401
                               _grid_boundary_distance, _mask_sdf, _segment_distance,  # noqa: F401
                               polyline_distance)  # noqa: F401

TRACKS_DIR = Path(__file__).resolve().parents[1] / "tracks"
DEFAULT_TRACK = "kidney"


# --------------------------------------------------------------------------- Track


@dataclasses.dataclass(frozen=True, eq=False)
class Track:
    """An immutable closed race track (all arrays float64 numpy, read-only).

    Local frame: every array (xy, boundaries, sdf_origin) is in a local frame whose
    (0, 0) is the world point ``origin_world``. A track whose coordinates all lie within
    ``LOCAL_FRAME_LIMIT`` (1 km) of the world origin keeps them (``origin_world`` = 0);
    one farther out (UTM-like map origins, surveyed CSVs) is shifted by the centre of its
    centerline's bounding box rounded to whole metres, so that float32 code sees metres
    near zero. ``to_world`` / ``to_local`` convert; ``to_csv`` writes world coordinates.

    Attributes:
      name, source: short name and where it came from (file path or "builtin:<name>").
      xy: (N, 2) centerline [m] in driving direction, xy[0] = start, no repeated closing point.
      w_right, w_left: (N,) widths [m] from the centerline to the right / left wall.
      s: (N,) arc length from the start [m]; length: closed lap length [m].
      tangent: (N, 2) unit tangents; normal: (N, 2) unit LEFT normals.
      curvature: (N,) signed curvature [1/m], positive turning left; where the source's
        coordinates are rounded (a CSV with d decimals), the curvature of the centerline
        smoothed within that rounding (``jaxrace.path.smooth_closed``).
      left_boundary = xy + w_left * normal, right_boundary = xy - w_right * normal: (N, 2).
      sdf: (NX, NY) signed distance to the walls [m], positive inside the drivable corridor.
      sdf_origin: (2,) [m]; sdf_resolution: node spacing [m].
      origin_world: (2,) world position [m] of the local (0, 0).
      repairs: what was changed to make the source a valid lap ({} if nothing): "count"
        (points whose width was narrowed), "max_change_m", "s_m" (where the largest change
        is), "side" (of the largest change), "area_fraction" (of the corridor area
        removed), "points" (the narrowed point indices), "left" / "right" (points per
        side); other keys name other changes (e.g. "closing_point_dropped").
    """

    name: str
    source: str
    xy: np.ndarray
    w_right: np.ndarray
    w_left: np.ndarray
    s: np.ndarray
    length: float
    tangent: np.ndarray
    normal: np.ndarray
    curvature: np.ndarray
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    sdf: np.ndarray
    sdf_origin: np.ndarray
    sdf_resolution: float
    origin_world: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(2))
    repairs: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                v.setflags(write=False)

    @property
    def n_points(self) -> int:
        """Number of centerline points N."""
        return len(self.xy)

    @property
    def width(self) -> np.ndarray:
        """(N,) total corridor width w_right + w_left [m]."""
        return self.w_right + self.w_left

    @property
    def counter_clockwise(self) -> bool:
        """True if the lap runs counter-clockwise (positive signed area, local frame)."""
        return signed_area(self.xy) > 0

    def to_world(self, xy) -> np.ndarray:
        """Local (..., 2) [m] -> world (..., 2) [m] (float64): xy + origin_world."""
        return np.asarray(xy, dtype=np.float64) + self.origin_world

    def to_local(self, xy) -> np.ndarray:
        """World (..., 2) [m] -> local (..., 2) [m] (float64): xy - origin_world."""
        return np.asarray(xy, dtype=np.float64) - self.origin_world

    # ---------------------------------------------------------------- constructors

    @classmethod
    def from_arrays(cls, xy, w_right, w_left, name: str = "track", source: str | None = None,
                    *, sdf=None, sdf_origin=None, sdf_resolution: float = SDF_RESOLUTION,
                    check_boundaries: bool = True, strict: bool = False, origin_world=None,
                    coordinate_resolution: float = 0.0) -> "Track":
        """Build a track from a closed centerline and widths; derives all geometry.

        Args:
          xy: (N, 2) centerline [m] in driving direction (a repeated closing point is
            dropped), in world coordinates (moved to the local frame, see the class doc) or,
            if ``origin_world`` is given, already in the local frame of that origin.
          w_right, w_left: (N,) positive widths [m].
          name: short name; source: where it came from (used in error messages).
          sdf, sdf_origin: optional precomputed signed-distance grid (e.g. from a map), in
            the same frame as xy; by default computed from the corridor polygon at
            ``sdf_resolution`` (coarser, with a TrackWarning, if the grid would exceed
            ``MAX_SDF_NODES``; a TrackError if even ``MAX_SDF_RESOLUTION`` would).
          check_boundaries: check that the boundary polylines do not cross (a width larger
            than the local radius of curvature, widths that change too fast along a turn,
            or two parts of the corridor overlapping).
          strict: refuse (TrackError) where a boundary folds over. By default such widths
            are narrowed, never widened, to the nearest valid corridor, with a TrackWarning
            that names the points and the largest change (``repairs`` records it); refused
            anyway if more than ``REPAIR_MAX_FRACTION`` of the points would change, or if
            parts of the corridor overlap. Also by default a last point within
            ``CLOSING_POINT_FRACTION`` x the median spacing of the first is dropped as an
            approximately repeated closing point (with a TrackWarning).
          origin_world: (2,) world position of the local frame's (0, 0) when xy is local.
          coordinate_resolution: rounding quantum q [m] of the coordinates (e.g. 1e-4 for a
            CSV with 4 decimals; 0: exact): if 1e-9 m < q <= 0.1 x the median point spacing,
            the curvature is taken of the centerline smoothed within the rounding error
            (``jaxrace.path.smooth_closed``, noise q / sqrt(12)): rounding to 0.1 mm puts
            +-0.03 1/m of noise on the curvature of a 0.1 m sampled line (a 24 m ring read
            as 16 m). Coarser quanta (integer coordinates of a hand-made polygon) are taken
            as exact.
        Raises:
          TrackError naming the source and the problem.
        """
        src = source if source is not None else name
        xy, w_right, w_left = _as_arrays(xy, w_right, w_left, src)
        xy, origin = _to_local_frame(xy, origin_world, src)
        xy, w_right, w_left, dropped = _validated(xy, w_right, w_left, src, strict)
        repairs = {} if dropped is None else {"closing_point_dropped": dropped}
        s, length, tangent, normal, kappa = _centerline_geometry(xy, coordinate_resolution)
        if check_boundaries:
            w_right, w_left, fixed = _checked_widths(xy, normal, s, length, kappa, w_right, w_left,
                                                     src, strict)
            repairs.update(fixed)
        left = xy + w_left[:, None] * normal
        right = xy - w_right[:, None] * normal
        if sdf is None:
            sdf_resolution = _sdf_resolution(left, right, float(sdf_resolution), src)
            sdf, sdf_origin = cached_arrays(corridor_sdf, left, right, resolution=sdf_resolution)
        return cls(name=name, source=str(src), xy=xy, w_right=w_right, w_left=w_left, s=s,
                   length=length, tangent=tangent, normal=normal, curvature=kappa,
                   left_boundary=left, right_boundary=right, sdf=np.asarray(sdf, dtype=np.float64),
                   sdf_origin=np.asarray(sdf_origin, dtype=np.float64),
                   sdf_resolution=float(sdf_resolution), origin_world=origin, repairs=repairs)

    @classmethod
    def from_csv(cls, path, name: str | None = None, *, strict: bool = False) -> "Track":
        """Read a centerline CSV ``# x_m,y_m,w_tr_right_m,w_tr_left_m`` (commas or semicolons).

        ``strict``: see ``from_arrays`` (refuse folded widths instead of narrowing them).
        The number of decimals the coordinates are written with is the
        ``coordinate_resolution`` of ``from_arrays``.
        """
        path = Path(path)
        try:
            c = _io.read_centerline(path)
        except TrackError:
            raise
        except _io.FileFormatError as exc:
            raise TrackError(str(exc)) from None
        return cls.from_arrays(c.xy, c.w_right, c.w_left, name=name or path.stem, source=str(path),
                               strict=strict, coordinate_resolution=c.resolution)

    @classmethod
    def from_map(cls, yaml_path, reverse: bool = False, start=None, *, name: str | None = None,
                 spacing: float = 0.1, smoothing: float = 0.4, speck_area: float = 0.25,
                 min_hole_area: float = 1.0, strict: bool = False,
                 max_pixels: int = MAX_MAP_PIXELS) -> "Track":
        """Find the single closed lap in a ROS ``map_server`` map (YAML + PNG/PGM).

        See ``jaxrace.occupancy`` for the map semantics and how the lap is found (background,
        specks / markings, dead ends). The centerline is the curve equidistant from the inner
        and outer walls, smoothed (Gaussian, ``smoothing`` [m] standard deviation) and
        resampled every ~``spacing`` [m]; widths are measured along the normals to the real
        walls (sub-pixel, from the distance field), but never counted more than 1.5x the
        clearance of the centerline point, so that side openings (the mouth of a dead end)
        do not turn into spikes. The sdf is the map's own signed distance to the lap region's
        walls (not the corridor polygon).

        Bounded work: the map is cropped to its free cells; if they still span more than
        ``max_pixels`` cells, the lap is extracted on blocks of k x k cells (walls kept, a
        TrackWarning names the cell size used). If the map holds several separate closed
        laps, the one of the largest free region is kept, with a TrackWarning naming it and
        the others (length, where).

        Args:
          yaml_path: the map YAML.
          reverse: drive clockwise; the default direction is counter-clockwise.
          start: None (the centerline point nearest the world origin (0, 0), where ROS maps
            usually start), an index k (the point xy[k] of the track with ``start=None``), or
            an (x, y) world point [m] whose nearest centerline point becomes xy[0].
          name: track name (default: the YAML's stem).
          spacing, smoothing [m]; speck_area, min_hole_area [m^2]: see ``jaxrace.occupancy``.
          strict: see ``from_arrays``.
          max_pixels: cells above which the map is coarsened.
        Raises:
          TrackError naming the YAML file and the problem.
        """
        yaml_path = Path(yaml_path)
        lap = map_lap(yaml_path, reverse, start, spacing=spacing, smoothing=smoothing,
                      speck_area=speck_area, min_hole_area=min_hole_area, max_pixels=max_pixels)
        return cls.from_arrays(lap.xy, lap.w_right, lap.w_left, name=name or yaml_path.stem,
                               source=str(yaml_path), sdf=lap.sdf, sdf_origin=lap.sdf_origin,
                               sdf_resolution=lap.resolution, strict=strict,
                               origin_world=lap.origin_world)

    @classmethod
    def builtin(cls, name: str = DEFAULT_TRACK) -> "Track":
        """One of the demo circuits stored in the repository's ``tracks/`` folder."""
        path = TRACKS_DIR / f"{name}.csv"
        if not path.is_file():
            raise TrackError(f"unknown built-in track {name!r}; available: {', '.join(builtin_names()) or 'none'}")
        return _builtin_cached(cls, str(name), path.stat().st_mtime_ns)

    @classmethod
    def load(cls, path_or_name, *, strict: bool = False, **kwargs) -> "Track":
        """Dispatch on the argument: ``*.csv`` -> from_csv, ``*.yaml``/``*.yml`` -> from_map,
        otherwise a built-in name. ``kwargs`` go to ``from_map`` (reverse, start);
        ``strict`` to from_csv / from_map (see ``from_arrays``)."""
        p = Path(str(path_or_name))
        suffix = p.suffix.lower()
        if kwargs and suffix not in (".yaml", ".yml"):
            raise TrackError(f"{path_or_name}: options {sorted(kwargs)} apply to map YAML files only")
        if suffix == ".csv":
            return cls.from_csv(p, strict=strict)
        if suffix in (".yaml", ".yml"):
            return cls.from_map(p, strict=strict, **kwargs)
        if str(path_or_name) in builtin_names():
            return cls.builtin(str(path_or_name))
        if p.exists():
            raise TrackError(f"{p}: unsupported track file type {suffix!r} (use .csv or a map .yaml)")
        raise TrackError(f"{path_or_name}: no such file and not a built-in track "
                         f"(built-ins: {', '.join(builtin_names())})")

    # ---------------------------------------------------------------- output

    def to_csv(self, path) -> None:
        """Write the centerline and widths as ``# x_m,y_m,w_tr_right_m,w_tr_left_m`` (full
        precision), in world coordinates."""
        _io.write_centerline_csv(path, self.to_world(self.xy), self.w_right, self.w_left)

    def summary(self) -> dict:
        """Length, widths, tightest turn, frame and repairs: plain floats / lists for printing
        (JSON-serialisable)."""
        w = self.width
        k = np.abs(self.curvature)
        i = int(np.argmax(k))
        out = {
            "name": self.name, "source": self.source, "points": self.n_points,
            "length_m": self.length,
            "width_min_m": float(w.min()), "width_median_m": float(np.median(w)),
            "width_max_m": float(w.max()),
            "min_turn_radius_m": float(1.0 / k[i]) if k[i] > 0 else float("inf"),
            "min_turn_radius_s_m": float(self.s[i]),
            "direction": "counter-clockwise" if self.counter_clockwise else "clockwise",
            "origin_world_m": [float(v) for v in self.origin_world],
            "sdf_resolution_m": self.sdf_resolution,
            "repairs": {key: val for key, val in self.repairs.items() if key != "points"},
        }
        return out


# --------------------------------------------------------------------------- helpers


def _to_local_frame(xy: np.ndarray, origin_world, src) -> tuple[np.ndarray, np.ndarray]:
    """(xy in the local frame, the frame's world origin (2,)): world coordinates are moved
    by ``local_origin``; with ``origin_world`` given, xy is in that frame already."""
    if origin_world is None:
        origin = local_origin(xy)
        if np.any(origin != 0.0):
            xy = xy - origin
        return xy, origin
    origin = np.asarray(origin_world, dtype=np.float64).reshape(-1)
    if origin.shape != (2,) or not np.all(np.isfinite(origin)):
        raise TrackError(f"{src}: origin_world must be a finite (x, y), got {origin_world!r}")
    return xy, origin


def _centerline_geometry(xy: np.ndarray, coordinate_resolution: float):
    """(s, length, tangent, normal, curvature) of a closed centerline; the curvature is that
    of the centerline smoothed within its rounding (see ``Track.from_arrays``)."""
    s, length = closed_arclength(xy)
    tangent, kappa = tangents_curvature(xy)
    q = float(coordinate_resolution or 0.0)
    if 1e-9 < q <= 0.1 * float(np.median(segment_lengths(xy))):
        _, kappa = tangents_curvature(smooth_closed(xy, q / np.sqrt(12.0)))
    return s, length, tangent, left_normal(tangent), kappa


@functools.lru_cache(maxsize=16)
def _builtin_cached(cls, name: str, mtime_ns: int) -> "Track":
    """Built-in tracks are immutable, so each is read once per process (per file version)."""
    track = cls.from_csv(TRACKS_DIR / f"{name}.csv", name=name)
    return dataclasses.replace(track, source=f"builtin:{name}")


def builtin_names() -> list[str]:
    """Names of the demo circuits in ``tracks/`` (without .csv)."""
    return sorted(p.stem for p in TRACKS_DIR.glob("*.csv"))


# Kept in this module: it reads MAX_SDF_NODES from here, where callers (and tests) may lower it.
def _sdf_resolution(left, right, resolution: float, src) -> float:
    """The corridor sdf's node spacing: ``resolution``, or the finest whole-centimetre spacing
    whose grid fits ``MAX_SDF_NODES`` (TrackWarning); TrackError if that is coarser than
    ``MAX_SDF_RESOLUTION`` (a corridor this large is not an F1TENTH track in metres)."""
    shape, _ = sdf_grid_shape(left, right, resolution)
    nodes = shape[0] * shape[1]
    if nodes <= MAX_SDF_NODES:
        return resolution
    both = np.vstack([left, right])
    span = np.ptp(both, axis=0)
    need = resolution * np.sqrt(nodes / MAX_SDF_NODES)
    coarse = float(np.ceil(need / 0.01) * 0.01)
    if coarse <= MAX_SDF_RESOLUTION:
        while True:
            cshape, _ = sdf_grid_shape(left, right, coarse)
            if cshape[0] * cshape[1] <= MAX_SDF_NODES:
                break
            coarse = round(coarse + 0.01, 10)
    if coarse > MAX_SDF_RESOLUTION:
        raise TrackError(f"{src}: the corridor spans {span[0]:.4g} m x {span[1]:.4g} m: its "
                         f"signed-distance grid at {resolution:g} m would need {shape[0]} x {shape[1]} "
                         f"= {float(nodes):.3g} nodes (limit {MAX_SDF_NODES}), and a grid coarser than "
                         f"{MAX_SDF_RESOLUTION:g} m does not resolve the walls; are the coordinates in "
                         f"the wrong unit or scaled?")
    _warn(f"{src}: the corridor spans {span[0]:.4g} m x {span[1]:.4g} m: its signed-distance grid "
          f"uses {coarse:g} m instead of {resolution:g} m ({cshape[0]} x {cshape[1]} nodes; at "
          f"{resolution:g} m it would need {float(nodes):.3g}, more than {MAX_SDF_NODES})")
    return coarse
