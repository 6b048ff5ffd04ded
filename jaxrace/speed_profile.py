"""Time-optimal speed on a fixed closed path (forward-backward), and closed-path geometry.

The speed profile is the baselines' common lap-time oracle: minimum curvature and the
homeomorphism raceline fix a path and ask how fast a point mass can drive it under

* ``v <= v_max``
* box model (the paper's limits, default): ``|a_long| <= a_par_max`` and
  ``v^2 |kappa| <= a_perp_max`` independently;
* friction ellipse (option): ``(a_long/a_par_max)^2 + (v^2 kappa / a_perp_max)^2 <= 1``.

Both limits may carry a per-point factor (a constraint-map value ``M(q)`` at the path
points), so the same code scores a path under a known or learned grip map.

Discretisation: the path is a closed polygon of N points; ``ds[i]`` is the arc length from
point i to point i+1 (i = N-1 closes the lap). The lateral limit holds at the points, the
longitudinal one on each segment (constant acceleration between points), so the segment
time is ``2 ds / (v_i + v_{i+1})``.

Closed-path geometry (a chord-length periodic cubic spline, and the uniform periodic spline
operators that minimum curvature and the homeomorphism raceline are built on) comes from
``jaxrace.path``; ``ClosedPath`` / ``closed_path`` / ``resample_closed`` package it for the
baselines, which need a path's ``ds`` and curvature before they can ask for a speed.

``speed_profile_jax`` (jittable, vmappable over candidate paths) lives in
``jaxrace.speed_profile_jax`` and is re-exported here.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from jaxrace import path as _path
from jaxrace.config import VehicleConfig as _V
from jaxrace.path import periodic_spline_operators, periodic_spline_sampler  # noqa: F401  (re-exported)
from jaxrace.speed_profile_jax import speed_profile_jax  # noqa: F401  (re-exported)

FRICTION_MODELS = ("box", "ellipse")


class Limits(NamedTuple):
    """Point-mass limits shared by every baseline.

    Attributes:
      v_max: speed limit [m/s].
      a_par_max: longitudinal (tangential) acceleration limit [m/s^2].
      a_perp_max: lateral acceleration limit [m/s^2].
      friction: "box" (separate bounds, the paper's model) or "ellipse".

    Defaults are ``[vehicle]``'s (a_par 5, a_perp 7, v_max 10, box: the reference setting
    the minimum-time reference lap times were computed with).
    """

    v_max: float = _V.v_max
    a_par_max: float = _V.a_par
    a_perp_max: float = _V.a_perp
    friction: str = _V.limits


def limits_from_vehicle(vehicle, friction: str = "box") -> Limits:
    """Limits from a ``jaxrace.config.VehicleConfig`` (or anything with v_max, a_par, a_perp)."""
    _check_friction(friction)
    return Limits(v_max=float(vehicle.v_max), a_par_max=float(vehicle.a_par),
                  a_perp_max=float(vehicle.a_perp), friction=friction)


class SpeedProfile(NamedTuple):
    """Result of the forward-backward pass on a closed path of N points.

    Attributes:
      v: (N,) speed at the points [m/s].
      ax: (N,) longitudinal acceleration on segment i -> i+1 [m/s^2].
      ay: (N,) lateral acceleration v^2 kappa at the points [m/s^2].
      t: (N,) time at the points, t[0] = 0 [s].
      lap_time: closed-lap time [s].
      wraps: number of wrap-around passes until the profile stopped changing.
    """

    v: np.ndarray
    ax: np.ndarray
    ay: np.ndarray
    t: np.ndarray
    lap_time: float
    wraps: int


class BaselineResult(NamedTuple):
    """A planned closed raceline, the common output of every baseline.

    Attributes:
      name: method name ("centerline", "mincurv", "mincurv_iterative", "homeomorphism", "mintime").
      xy: (N,2) raceline points [m], closed (no repeated end point), driving direction.
      v: (N,) planned speed at the points [m/s].
      s: (N,) arc length of the raceline from xy[0] [m].
      ax: (N,) planned longitudinal acceleration [m/s^2].
      lap_time: planned lap time [s].
      info: method-specific extras (solver status, iterations, offsets, ...).
    """

    name: str
    xy: np.ndarray
    v: np.ndarray
    s: np.ndarray
    ax: np.ndarray
    lap_time: float
    info: dict[str, Any]


class ClosedPath(NamedTuple):
    """Geometry of a closed path sampled at N points.

    Attributes:
      xy: (N,2) points [m]; s: (N,) arc length at the points [m]; ds: (N,) arc length of
      segment i -> i+1 [m]; tangent, normal: (N,2) unit tangent and LEFT normal;
      kappa: (N,) signed curvature [1/m] (positive turning left); length: lap length [m].
    """

    xy: np.ndarray
    s: np.ndarray
    ds: np.ndarray
    tangent: np.ndarray
    normal: np.ndarray
    kappa: np.ndarray
    length: float


# --------------------------------------------------------------------------------------
# closed-path geometry
# --------------------------------------------------------------------------------------

def _check_closed_xy(xy, name="xy") -> np.ndarray:
    xy = np.asarray(xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 4:
        raise ValueError(f"{name}: expected a closed path of shape (N>=4, 2), got {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise ValueError(f"{name}: contains non-finite values")
    if np.linalg.norm(xy[0] - xy[-1]) < 1e-9:
        raise ValueError(f"{name}: the closing point repeats xy[0]; pass the path without it")
    seg = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
    if np.any(seg < 1e-9):
        raise ValueError(f"{name}: consecutive points coincide (segment {int(np.argmin(seg))})")
    return xy


def closed_spline(xy) -> tuple[_path.PeriodicCubic, np.ndarray]:
    """Periodic cubic spline through a closed path, chord-length parameter
    (``jaxrace.path.periodic_spline``).

    Args:
      xy: (N,2) closed path without the repeated end point [m].

    Returns:
      (spline, u): ``spline(u)`` -> (.., 2) points; u: (N+1,) knot parameters [m], u[N] the
      closing knot (spline(u[N]) == xy[0]).
    """
    xy = _check_closed_xy(xy)
    spline, s, length = _path.periodic_spline(xy)
    return spline, np.append(s, length)


def _spline_arc_lengths(spline: _path.PeriodicCubic, u: np.ndarray) -> np.ndarray:
    """(N,) arc length of the spline between consecutive knots (``jaxrace.path.spline_arc_lengths``)."""
    return _path.spline_arc_lengths(spline, u)


def _curvature(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Signed curvature from first/second parametric derivatives (..., 2) (``jaxrace.path.curvature``)."""
    return _path.curvature(d1, d2)


def closed_path(xy) -> ClosedPath:
    """Arc length, tangent, left normal and curvature of a closed path at its points.

    The path is interpolated by a chord-length periodic cubic spline, so the curvature
    is the spline's (smooth, second order) and ``ds`` the spline's arc length.

    Args:
      xy: (N,2) closed path without the repeated end point [m].
    """
    spline, u = closed_spline(xy)
    xy = spline(u[:-1])
    d1 = spline(u[:-1], 1)
    d2 = spline(u[:-1], 2)
    ds = _path.spline_arc_lengths(spline, u)
    tangent = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    normal = _path.left_normal(tangent)
    s = np.concatenate([[0.0], np.cumsum(ds[:-1])])
    return ClosedPath(xy=xy, s=s, ds=ds, tangent=tangent, normal=normal,
                      kappa=_path.curvature(d1, d2), length=float(ds.sum()))


def resample_closed(xy, step: float, *fields) -> tuple[ClosedPath, tuple[np.ndarray, ...]]:
    """Resample a closed path at (nearly) uniform arc-length spacing
    (``jaxrace.path.resample_spline``).

    Args:
      xy: (N,2) closed path without the repeated end point [m].
      step: wanted spacing [m]; the lap is split into round(length/step) equal parts.
      *fields: (N,) per-point quantities (e.g. wall widths) carried along by periodic
        linear interpolation in arc length.

    Returns:
      (path, fields): the ClosedPath at the new points and the resampled fields (M,).
    """
    if not step > 0:
        raise ValueError(f"step: must be > 0, got {step}")
    xy = _check_closed_xy(xy)
    for f in fields:
        if np.shape(f) != (len(xy),):
            raise ValueError(f"resample_closed: field of shape {np.shape(f)} does not match xy ({len(xy)} points)")
    pts, out = _path.resample_spline(xy, step, *fields)
    return closed_path(pts), out


# --------------------------------------------------------------------------------------
# speed profile (NumPy reference)
# --------------------------------------------------------------------------------------

def _per_point(value, n: int, name: str) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)) if np.ndim(value) == 0 \
        else np.asarray(value, dtype=float)
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected a scalar or shape ({n},), got {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{name}: must be finite and > 0 everywhere")
    return arr


def _check_friction(friction: str) -> None:
    if friction not in FRICTION_MODELS:
        raise ValueError(f"friction: expected one of {FRICTION_MODELS}, got {friction!r}")


def _check_profile_inputs(ds, kappa, limits: Limits, scale):
    """Validated (ds, kappa, a_par, a_perp) of ``speed_profile``, the limits scaled per point."""
    ds = np.asarray(ds, dtype=float)
    kappa = np.asarray(kappa, dtype=float)
    n = ds.shape[0]
    if ds.ndim != 1 or kappa.shape != (n,) or n < 2:
        raise ValueError(f"speed_profile: ds and kappa must be (N,) with N >= 2, got {ds.shape} and {kappa.shape}")
    if not np.all(np.isfinite(kappa)):
        raise ValueError("kappa: contains non-finite values")
    _per_point(ds, n, "ds")
    _check_friction(limits.friction)
    if not limits.v_max > 0:
        raise ValueError(f"limits.v_max: must be > 0, got {limits.v_max}")
    sc = _per_point(scale, n, "scale")
    a_par = _per_point(limits.a_par_max, n, "limits.a_par_max") * sc
    a_perp = _per_point(limits.a_perp_max, n, "limits.a_perp_max") * sc
    return ds, kappa, a_par, a_perp


def _forward_backward(v, ds, a_avail, tol: float, max_wraps: int):
    """Backward (braking) and forward (accelerating) passes around the lap, in place on the
    speed limit v, until no speed changes by more than tol: (v, wraps)."""
    n = ds.shape[0]
    wraps = 0
    for wraps in range(1, max_wraps + 1):
        v_old = v.copy()
        for i in range(n - 1, -1, -1):        # backward: braking into the next point
            j = (i + 1) % n
            v[i] = min(v[i], np.sqrt(v[j] ** 2 + 2.0 * a_avail(j, v[j]) * ds[i]))
        for i in range(n):                    # forward: accelerating out of point i
            j = (i + 1) % n
            v[j] = min(v[j], np.sqrt(v[i] ** 2 + 2.0 * a_avail(i, v[i]) * ds[i]))
        if np.max(np.abs(v - v_old)) <= tol:
            break
    else:
        raise RuntimeError(f"speed_profile: not converged after {max_wraps} wraps")
    return v, wraps


def speed_profile(ds, kappa, limits: Limits = Limits(), scale=1.0, *,
                  tol: float = 1e-10, max_wraps: int = 50) -> SpeedProfile:
    """Time-optimal speed on a fixed closed path by forward-backward passes (NumPy).

    Passes start at point 0 and wrap around the lap; they repeat until no speed changes
    by more than ``tol`` (usually 2 wraps), so the start point is not special.

    Args:
      ds: (N,) arc length of segment i -> i+1 [m] (ds[N-1] closes the lap).
      kappa: (N,) signed path curvature at the points [1/m].
      limits: Limits (v_max, a_par_max, a_perp_max, friction model).
      scale: scalar or (N,) factor on both acceleration limits at the points (a
        constraint-map value, e.g. friction relative to nominal); > 0.
      tol: convergence tolerance on the speed [m/s].
      max_wraps: cap on wrap-around passes (raises if not converged).

    Returns:
      SpeedProfile with v, ax, ay, t (N,) and the lap time [s].
    """
    ds, kappa, a_par, a_perp = _check_profile_inputs(ds, kappa, limits, scale)
    absk = np.abs(kappa)
    with np.errstate(divide="ignore"):
        v_lim = np.minimum(limits.v_max, np.sqrt(a_perp / absk))
    ellipse = limits.friction == "ellipse"

    def a_avail(i: int, vi: float) -> float:
        # acceleration left for the longitudinal direction at point i and speed vi
        if not ellipse:
            return a_par[i]
        r = vi * vi * absk[i] / a_perp[i]
        return a_par[i] * np.sqrt(max(0.0, 1.0 - r * r))

    v, wraps = _forward_backward(v_lim.copy(), ds, a_avail, tol, max_wraps)
    v_next = np.roll(v, -1)
    dt = 2.0 * ds / (v + v_next)
    t = np.concatenate([[0.0], np.cumsum(dt[:-1])])
    return SpeedProfile(v=v, ax=(v_next ** 2 - v ** 2) / (2.0 * ds), ay=v ** 2 * kappa,
                        t=t, lap_time=float(dt.sum()), wraps=wraps)


def speed_profile_xy(xy, limits: Limits = Limits(), scale=1.0) -> tuple[ClosedPath, SpeedProfile]:
    """Speed profile on a closed path given by points (geometry by ``closed_path``).

    Args:
      xy: (N,2) closed path without the repeated end point [m].
      limits, scale: as in ``speed_profile`` (scale per point of xy).

    Returns:
      (ClosedPath, SpeedProfile).
    """
    path = closed_path(xy)
    return path, speed_profile(path.ds, path.kappa, limits, scale)


def profile_result(name: str, xy, limits: Limits = Limits(), scale=1.0, **info) -> BaselineResult:
    """Score a closed path with the speed profile and pack it as a BaselineResult."""
    path, prof = speed_profile_xy(xy, limits, scale)
    return BaselineResult(name=name, xy=path.xy, v=prof.v, s=path.s, ax=prof.ax,
                          lap_time=prof.lap_time, info=dict(info, kappa=path.kappa, t=prof.t))


def to_reference(result: BaselineResult, n_samples: int = 1000):
    """A baseline's raceline and speed as the MPC's ``jaxrace.reference.Reference``.

    The planned speed at the points gives the time at each point (constant acceleration
    between points); the path (chord-length periodic spline through ``result.xy``) is
    sampled at ``n_samples`` uniform times and differentiated by ``reference_from_samples``.

    Args:
      result: BaselineResult (xy, v used); n_samples: K samples of the reference.

    Returns:
      Reference with T = the lap time of (xy, v) on the spline [s].
    """
    from jaxrace.reference import reference_from_samples

    spline, u = closed_spline(result.xy)
    ds = _spline_arc_lengths(spline, u)
    v = np.asarray(result.v, dtype=float)
    if v.shape != ds.shape or np.any(v <= 0):
        raise ValueError(f"to_reference: result.v must be ({len(ds)},) and > 0")
    dt = 2.0 * ds / (v + np.roll(v, -1))
    t = np.concatenate([[0.0], np.cumsum(dt)])
    lap = float(t[-1])
    tk = np.arange(n_samples) * lap / n_samples
    # position along the segment under constant acceleration, then the spline parameter
    i = np.minimum(np.searchsorted(t, tk, side="right") - 1, len(ds) - 1)
    tau = tk - t[i]
    v0 = v[i]
    acc = (np.roll(v, -1)[i] ** 2 - v0 ** 2) / (2.0 * ds[i])
    frac = np.clip((v0 * tau + 0.5 * acc * tau ** 2) / ds[i], 0.0, 1.0)
    uk = u[i] + frac * (u[i + 1] - u[i])
    return reference_from_samples(spline(uk), lap, method="fd6")


def centerline_result(track, limits: Limits = Limits(), step: float = 0.1) -> BaselineResult:
    """The centerline driven at its best speed (resampled at ``step`` metres)."""
    path, _ = resample_closed(np.asarray(track.xy), step)
    return profile_result("centerline", path.xy, limits)
