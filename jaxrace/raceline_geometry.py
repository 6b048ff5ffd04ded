"""Racelines as numbers: frames, the NURBS in float64, samples every ``ds`` metres, and
distances to polylines and walls; the shared ground of ``jaxrace.evaluate`` (scores) and
``jaxrace.export_run`` (exports).

Frames: tracks may carry a local frame (``track.to_local`` / ``track.to_world``, a shift
by ``track.origin_world``); raceline files and every export are in world coordinates,
the sdf, the boundaries and the centerline of a Track in its own frame. Both helpers
fall back to the identity for tracks without the methods.
"""
from __future__ import annotations

import math

import numpy as np

from jaxrace import formats
from jaxrace import speed_profile as sp
from jaxrace.config import Config


def to_local(track, xy) -> np.ndarray:
    """World points (..., 2) -> the track's frame (identity for tracks without ``to_local``)."""
    return np.asarray(getattr(track, "to_local", lambda a: a)(np.asarray(xy, np.float64)), np.float64)


def to_world(track, xy) -> np.ndarray:
    """Track-frame points (..., 2) -> world (identity for tracks without ``to_world``)."""
    return np.asarray(getattr(track, "to_world", lambda a: a)(np.asarray(xy, np.float64)), np.float64)


# ----------------------------------------------------------------------------- geometry

def _nurbs_numpy(theta, spec, u):
    """``c, c', c''`` (S, 2) of the closed NURBS at u (S,), in float64 numpy whatever JAX's
    precision (the Cox-de Boor triangle of ``nurbs.local_basis`` with ``xp=np``, then the
    quotient rule, as ``nurbs.evaluate_net_direct``)."""
    from jaxrace import nurbs

    theta = np.asarray(theta, np.float64)
    n, p = spec.n_control, spec.degree
    P = theta[:2 * n].reshape(n, 2)
    zw = theta[2 * n:3 * n]
    zd = theta[3 * n:4 * n]
    W = np.exp(zw - zw.max())
    e = np.exp(zd - zd.max())
    d = (spec.min_spacing + (1.0 - spec.min_spacing) * n * e / e.sum()) / n
    t = np.concatenate([[0.0], np.cumsum(d[:-1]), [1.0]])
    U = np.concatenate([t[n - p:n] - 1.0, t[:n], t[:p + 1] + 1.0])
    u = np.asarray(u, np.float64)
    span = nurbs.find_span(t, u, xp=np)
    N, dN, ddN = nurbs.local_basis(U, span, u, p, xp=np)
    H = np.concatenate([P * W[:, None], W[:, None]], axis=1)
    H = np.concatenate([H, H[:p]], axis=0)[span[:, None] + np.arange(p + 1)[None, :]]
    A0, A1, A2 = (np.sum(B[:, :, None] * H, axis=1) for B in (N, dN, ddN))
    w0, w1, w2 = A0[:, 2:3], A1[:, 2:3], A2[:, 2:3]
    c = A0[:, :2] / w0
    d1 = (A1[:, :2] - w1 * c) / w0
    d2 = (A2[:, :2] - 2.0 * w1 * d1 - w2 * c) / w0
    return c, d1, d2


def sample_nurbs(theta, spec, T: float, ds: float = 0.05, n_dense: int = 20000):
    """A NURBS raceline every ~``ds`` metres with its speed and acceleration at lap time T.

    The sampling of ``jaxrace.optimize.resample_raceline`` (arc length inverted on
    ``n_dense`` samples of u, trapezoid on ``|c'|``; the lap split into ``round(length / ds)``
    equal steps; ``vx = |c'| / T``, ``ax = (c' . c'') / (T^2 |c'|)`` exactly at the samples),
    evaluated in float64 numpy so that exports keep full precision without JAX's x64.

    Returns ``formats.RacelineSamples`` (psi = heading from +x), in the curve's frame.
    """
    if not (math.isfinite(ds) and ds > 0):
        raise ValueError(f"ds must be > 0, got {ds}")
    u_d = np.arange(n_dense) / n_dense
    _, d1_d, _ = _nurbs_numpy(theta, spec, u_d)
    speed = np.linalg.norm(d1_d, axis=1)
    seg = 0.5 * (speed + np.roll(speed, -1)) / n_dense
    s_dense = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(s_dense[-1])
    m = max(int(round(length / ds)), formats.MIN_RACELINE_POINTS)
    s = np.arange(m) * length / m
    u = np.interp(s, s_dense, np.append(u_d, 1.0))
    c, d1, d2 = _nurbs_numpy(theta, spec, u)
    n1 = np.linalg.norm(d1, axis=1)
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    return formats.RacelineSamples(s=s, x=c[:, 0].copy(), y=c[:, 1].copy(),
                                   psi=np.arctan2(d1[:, 1], d1[:, 0]), kappa=cross / n1 ** 3,
                                   vx=n1 / T, ax=np.sum(d1 * d2, axis=1) / (n1 * T ** 2))


def _nearest_segments(points: np.ndarray, poly: np.ndarray, chunk: int = 256):
    """For each point (K, 2): distance to the closed polyline (M, 2), the foot, the segment."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a
    l2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    dist = np.empty(len(points))
    foot = np.empty_like(points)
    seg = np.empty(len(points), dtype=int)
    for k in range(0, len(points), chunk):
        p = points[k:k + chunk, None, :]                        # (c, 1, 2)
        t = np.clip(np.einsum("cmj,mj->cm", p - a[None], ab) / l2[None], 0.0, 1.0)
        f = a[None] + t[..., None] * ab[None]                   # (c, M, 2)
        d = np.linalg.norm(p - f, axis=-1)
        j = np.argmin(d, axis=1)
        rows = np.arange(len(j))
        dist[k:k + chunk] = d[rows, j]
        foot[k:k + chunk] = f[rows, j]
        seg[k:k + chunk] = j
    return dist, foot, seg


def polyline_distance(points, poly) -> np.ndarray:
    """Exact distance [m] from points (K, 2) to the closed polyline poly (M, 2)."""
    return _nearest_segments(np.asarray(points, np.float64), np.asarray(poly, np.float64))[0]


def lateral_offset(points, centerline) -> np.ndarray:
    """Signed distance [m] of points (K, 2) from a closed centerline (M, 2) in driving
    direction: positive on its left (the foot on the nearest segment)."""
    pts = np.asarray(points, np.float64)
    cl = np.asarray(centerline, np.float64)
    d, foot, seg = _nearest_segments(pts, cl)
    tang = np.roll(cl, -1, axis=0)[seg] - cl[seg]
    rel = pts - foot
    cross = tang[:, 0] * rel[:, 1] - tang[:, 1] * rel[:, 0]
    return np.where(cross >= 0, d, -d)


def wall_distances(points_local, track) -> tuple[np.ndarray, np.ndarray]:
    """(d_right, d_left) [m]: distance of each point (track frame) to the right / left
    boundary polylines of the track (ForzaETH's definition: the shortest distance to
    each bound)."""
    return (polyline_distance(points_local, track.right_boundary),
            polyline_distance(points_local, track.left_boundary))


def _limits(config: Config) -> "sp.Limits":
    v = config.vehicle
    friction = getattr(v, "limits", "box")
    return sp.Limits(v_max=float(v.v_max), a_par_max=float(v.a_par), a_perp_max=float(v.a_perp),
                     friction=friction if friction in sp.FRICTION_MODELS else "box")


def _sdf_at(track, pts_local) -> np.ndarray:
    from jaxrace.grid import bilinear

    return np.asarray(bilinear(np.asarray(track.sdf), np.asarray(track.sdf_origin),
                               float(track.sdf_resolution), np.asarray(pts_local)), np.float64)
