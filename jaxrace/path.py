"""Closed paths: the one place where a closed polyline becomes a smooth periodic curve.

Every module that needs the arc length, tangents, curvature or a resampling of a closed
path (``track``, ``baselines``, ``reference``) calls these small pure numpy functions.

Conventions (all lengths in metres, curvature in 1/m):

* a closed path is an ``(N, 2)`` array of points in driving direction, **without** a
  repeated closing point; segment ``i`` runs from ``xy[i]`` to ``xy[(i + 1) % N]``;
* the periodic spline is the C2 cubic spline through the points with the chord-length
  parameter (knots at the cumulative chord lengths, period = polygon perimeter);
* curvature is signed, positive when the path turns left (counter-clockwise);
* the left normal is the unit tangent rotated by +90 deg.

``curvature`` and ``left_normal`` use array operators only, so they also accept JAX
arrays (``jaxrace.reference`` calls them inside jitted code).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

# 6-point Gauss-Legendre nodes / weights on [-1, 1] for spline arc length
_GL_X, _GL_W = np.polynomial.legendre.leggauss(6)


# --------------------------------------------------------------------------- polygon


def segment_lengths(xy: np.ndarray) -> np.ndarray:
    """Chord lengths of a closed polyline.

    Args:
      xy: (N, 2) points [m], no repeated closing point.
    Returns:
      (N,) length [m] of segment i -> i+1; entry N-1 is the closing segment xy[N-1] -> xy[0].
    """
    xy = np.asarray(xy, dtype=np.float64)
    return np.linalg.norm(np.diff(xy, axis=0, append=xy[:1]), axis=1)


def closed_arclength(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Arc length of a closed polyline (chord lengths).

    Args:
      xy: (N, 2) points [m], no repeated closing point.
    Returns:
      s (N,) arc length at each point from xy[0] [m], and the lap length [m] including
      the closing segment xy[N-1] -> xy[0].
    """
    seg = segment_lengths(xy)
    s = np.concatenate([[0.0], np.cumsum(seg[:-1])])
    return s, float(seg.sum())


def signed_area(xy: np.ndarray) -> float:
    """Shoelace area [m^2] of the closed polygon xy (N, 2); positive when counter-clockwise.

    Computed about the polygon's first point, so that coordinates far from the origin
    (UTM-like, 1e6..1e9 m) do not cancel the area away in floating point.
    """
    xy = np.asarray(xy, dtype=np.float64)
    p = xy - xy[0]
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def is_counter_clockwise(xy: np.ndarray) -> bool:
    """True if the closed polygon xy (N, 2) runs counter-clockwise (positive signed area)."""
    return signed_area(xy) > 0.0


# --------------------------------------------------------------------------- spline


class PeriodicCubic(NamedTuple):
    """A periodic C2 cubic spline in piecewise-polynomial form (numpy).

    Attributes:
      knots: (N + 1,) increasing parameters, the last one period after the first.
      coef: (4, N, D) the coefficients of each piece in powers of (u - knots[i]), highest
        first (scipy's ``PPoly`` layout).
    """

    knots: np.ndarray
    coef: np.ndarray

    def __call__(self, u, nu: int = 0) -> np.ndarray:
        """Points (or the ``nu``-th derivative, 0 <= nu <= 3) (..., D) at u (...,) (wrapped
        into the period)."""
        t = self.knots
        u = np.asarray(u, dtype=np.float64)
        x = t[0] + np.mod(u - t[0], t[-1] - t[0])
        i = np.clip(np.searchsorted(t, x, side="right") - 1, 0, len(t) - 2)
        dx = (x - t[i])[..., None]
        c = self.coef[:, i]                        # (4, ..., D)
        if nu == 0:
            return ((c[0] * dx + c[1]) * dx + c[2]) * dx + c[3]
        if nu == 1:
            return (3.0 * c[0] * dx + 2.0 * c[1]) * dx + c[2]
        if nu == 2:
            return 6.0 * c[0] * dx + 2.0 * c[1]
        if nu == 3:
            return np.broadcast_to(6.0 * c[0], dx.shape[:-1] + c.shape[-1:]).copy()
        raise ValueError(f"PeriodicCubic: derivative order must be 0..3, got {nu}")


def periodic_cubic(t: np.ndarray, y: np.ndarray) -> PeriodicCubic:
    """The periodic C2 cubic spline through (t[i], y[i]) (t (N + 1,) increasing, y (N + 1, D)
    with y[N] == y[0]): what scipy's ``CubicSpline(t, y, bc_type="periodic")`` gives.

    The second derivatives m solve the cyclic tridiagonal system
    ``h[i-1] m[i-1] + 2 (h[i-1] + h[i]) m[i] + h[i] m[i+1] = 6 (slope[i] - slope[i-1])``
    (indices mod N): a banded solve with the two corners by Sherman-Morrison.
    """
    from scipy.linalg import solve_banded

    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    h = np.diff(t)
    slope = np.diff(y, axis=0) / h[:, None]
    n = len(h)
    lower, diag, upper = np.roll(h, 1), 2.0 * (np.roll(h, 1) + h), h.copy()
    rhs = 6.0 * (slope - np.roll(slope, 1, axis=0))
    # A = B + w v^T with w = (gamma, 0, .., upper[n-1]), v = (1, 0, .., lower[0] / gamma)
    gamma = -diag[0]
    band = np.zeros((3, n))
    band[0, 1:], band[1], band[2, :-1] = upper[:-1], diag, lower[1:]
    band[1, 0] -= gamma
    band[1, -1] -= upper[-1] * lower[0] / gamma
    w = np.zeros(n)
    w[0], w[-1] = gamma, upper[-1]
    sol = solve_banded((1, 1), band, np.column_stack([rhs, w]))
    m_b, z = sol[:, :-1], sol[:, -1]
    v_dot = lambda a: a[0] + lower[0] / gamma * a[-1]  # noqa: E731
    m = m_b - np.outer(z, v_dot(m_b)) / (1.0 + v_dot(z))
    m_next = np.roll(m, -1, axis=0)
    hh = h[:, None]
    coef = np.stack([(m_next - m) / (6.0 * hh), 0.5 * m, slope - hh * (2.0 * m + m_next) / 6.0,
                     y[:-1]])
    return PeriodicCubic(t, coef)


def periodic_spline(xy: np.ndarray) -> tuple[PeriodicCubic, np.ndarray, float]:
    """Periodic C2 cubic spline through a closed polyline, parametrised by chord length.

    Args:
      xy: (N, 2) points [m], no repeated closing point.
    Returns:
      (spline, s, length): ``spline(u)`` -> (..., 2) points for u in [0, length] (and
      ``spline(u, k)`` the k-th derivative); s (N,) the knot of each point [m]; length the
      period = polygon perimeter [m] (``spline(length) == xy[0]``).
    """
    xy = np.asarray(xy, dtype=np.float64)
    s, length = closed_arclength(xy)
    return periodic_cubic(np.append(s, length), np.vstack([xy, xy[:1]])), s, length


def curvature(d1, d2):
    """Signed curvature (...,) [1/m] from first and second derivatives (..., 2) of a plane
    curve with respect to any parameter: (x' y'' - y' x'') / |c'|^3 (positive turning left).

    Works on numpy and JAX arrays.
    """
    cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
    speed = (d1[..., 0] * d1[..., 0] + d1[..., 1] * d1[..., 1]) ** 0.5
    return cross / speed ** 3


def left_normal(tangent):
    """Unit tangents (..., 2) rotated by +90 deg: the LEFT normals (numpy or JAX)."""
    return tangent[..., ::-1] * np.array([-1.0, 1.0])


def tangents_curvature(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit tangents (N, 2) and signed curvature (N,) [1/m] of a closed polyline (N, 2) [m].

    Derivatives of the periodic cubic spline through the points at its knots (a smooth
    periodic difference; relative error ~(h/R)^2/12 on a sampled circle of radius R with
    spacing h); curvature > 0 turns left.
    """
    spl, s, _ = periodic_spline(xy)
    d1 = spl(s, 1)
    d2 = spl(s, 2)
    speed = np.linalg.norm(d1, axis=1)
    return d1 / speed[:, None], curvature(d1, d2)


def spline_arc_lengths(spline: PeriodicCubic, u: np.ndarray) -> np.ndarray:
    """Arc length of a spline between consecutive parameters (6-point Gauss-Legendre).

    Args:
      spline: a (periodic) cubic spline of a 2-D curve; u: (K+1,) increasing parameters.
    Returns:
      (K,) arc length [m] of the pieces u[k] -> u[k+1] (exact to ~1e-12 relative for
      pieces of a cubic whose speed varies smoothly).
    """
    u = np.asarray(u, dtype=np.float64)
    a, b = u[:-1, None], u[1:, None]
    uq = 0.5 * (b - a) * _GL_X[None, :] + 0.5 * (a + b)
    speed = np.linalg.norm(spline(uq, 1), axis=-1)
    return 0.5 * (b - a)[:, 0] * (speed @ _GL_W)


def spline_length(xy: np.ndarray) -> float:
    """Length [m] of the periodic chord-length spline through the closed polyline xy (N, 2)."""
    spline, s, length = periodic_spline(xy)
    return float(spline_arc_lengths(spline, np.append(s, length)).sum())


def smooth_closed(xy: np.ndarray, noise: float, order: int = 3) -> np.ndarray:
    """Remove sample noise of a known size from a closed polyline (periodic Whittaker smoother).

    Minimises ``sum |f - xy|^2 + lam sum |D^order f|^2`` (D: cyclic difference along the
    points) with ``lam`` chosen by the discrepancy principle: the root-mean-square change
    of the points equals ``noise`` (per coordinate). Solved exactly in Fourier space.

    Rounding the coordinates to a quantum q (a CSV with 4 decimals: q = 1e-4 m, noise =
    q / sqrt(12)) puts ~q / h^2 of noise on the curvature of a line sampled every h m
    (+-0.03 1/m at h = 0.1 m); smoothing within the rounding error removes it and leaves
    the shape (moves the points by ~noise).

    Args:
      xy: (N, 2) points [m], no repeated closing point; noise: [m] >= 0; order: 2 or 3.
    Returns:
      (N, 2) smoothed points (xy itself if noise == 0).
    """
    xy = np.asarray(xy, dtype=np.float64)
    n = len(xy)
    if not noise > 0 or n < 2 * order + 2:
        return xy
    spec = np.fft.rfft(xy, axis=0)
    k = np.arange(spec.shape[0])
    pen = (2.0 * np.sin(np.pi * k / n)) ** (2 * order)
    weight = np.full(spec.shape[0], 2.0)
    weight[0] = 1.0
    if n % 2 == 0:
        weight[-1] = 1.0
    power = (np.abs(spec) ** 2).sum(axis=1) * weight / n     # Parseval: sum over the points
    target = 2.0 * n * noise ** 2

    def change(log_lam):
        g = 10.0 ** log_lam * pen
        return float(np.sum(power * (g / (1.0 + g)) ** 2))

    lo, hi = -16.0, 16.0
    if change(lo) >= target:
        return xy
    if change(hi) > target:
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if change(mid) > target else (mid, hi)
    filt = 1.0 / (1.0 + 10.0 ** lo * pen)
    return np.fft.irfft(filt[:, None] * spec, n=n, axis=0)


# --------------------------------------------------------------------------- resampling


def resample_polyline(xy: np.ndarray, step: float) -> tuple[np.ndarray, float]:
    """Resample a closed polyline at equal steps of its (chord) arc length, linearly.

    Args:
      xy: (N, 2) points [m], no repeated closing point; step: wanted spacing [m].
    Returns:
      (xy_new (M, 2), spacing [m]): M = max(round(length / step), 1) points, xy_new[0] = xy[0],
      spacing = length / M.
    """
    xy = np.asarray(xy, dtype=np.float64)
    s, length = closed_arclength(xy)
    n = max(int(round(length / step)), 1)
    q = np.linspace(0.0, length, n, endpoint=False)
    sc = np.append(s, length)
    pc = np.vstack([xy, xy[:1]])
    return np.column_stack([np.interp(q, sc, pc[:, 0]), np.interp(q, sc, pc[:, 1])]), length / n


def resample_spline(xy: np.ndarray, step: float, *fields, min_points: int = 4
                    ) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """Resample a closed path at uniform arc length of its periodic spline.

    Args:
      xy: (N, 2) points [m], no repeated closing point.
      step: wanted spacing [m] (> 0); the spline's length is split into
        max(round(length / step), min_points) equal parts.
      *fields: (N,) per-point quantities (e.g. wall widths) carried along by periodic
        linear interpolation in arc length.
    Returns:
      (xy_new (M, 2) on the spline, xy_new[0] = xy[0]; the resampled fields, each (M,)).
    Raises:
      ValueError: step not positive, or a field whose shape is not (N,).
    """
    if not step > 0:
        raise ValueError(f"step: must be > 0, got {step}")
    spline, s, period = periodic_spline(xy)
    u = np.append(s, period)
    # arc length as a function of the spline parameter, on a dense grid of each interval
    sub = 16
    frac = np.arange(sub) / sub
    ud = np.append((u[:-1, None] + frac[None, :] * np.diff(u)[:, None]).ravel(), u[-1])
    seg = spline_arc_lengths(spline, ud)
    sd = np.concatenate([[0.0], np.cumsum(seg)])
    length = sd[-1]
    m = max(int(round(length / step)), min_points)
    s_new = np.arange(m) * (length / m)
    u_new = np.interp(s_new, sd, ud)
    s_old = np.interp(u[:-1], ud, sd)
    out = []
    for f in fields:
        f = np.asarray(f, dtype=float)
        if f.shape != (len(u) - 1,):
            raise ValueError(f"resample: field of shape {f.shape} does not match xy ({len(u) - 1} points)")
        out.append(np.interp(s_new, np.append(s_old, length), np.append(f, f[:1])))
    return spline(u_new), tuple(out)


# --------------------------------------------------------------------------- uniform splines


def periodic_spline_operators(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Knot derivatives of the uniform periodic cubic spline as linear maps.

    For knot values p (m,) at parameters 0, 1, ..., m-1 (period m) the interpolating
    C2 spline has first derivatives ``D1 @ p`` and second derivatives ``D2 @ p`` at the knots
    (derivatives with respect to the unit-spacing parameter).

    Returns:
      (D1, D2): (m, m) each (dense: the inverse of a cyclic tridiagonal matrix).
    """
    if m < 3:
        raise ValueError(f"periodic_spline_operators: need m >= 3 knots, got {m}")
    eye = np.eye(m)
    up = np.roll(eye, 1, axis=1)    # (up @ p)[i] = p[i+1]
    down = np.roll(eye, -1, axis=1)  # (down @ p)[i] = p[i-1]
    a = 4.0 * eye + up + down       # M[i-1] + 4 M[i] + M[i+1] = 6 (p[i+1] - 2 p[i] + p[i-1])
    d2 = np.linalg.solve(a, 6.0 * (up - 2.0 * eye + down))
    # S_i'(0) = p[i+1] - p[i] - (2 M[i] + M[i+1]) / 6
    d1 = (up - eye) - (2.0 * eye + up) @ d2 / 6.0
    return d1, d2


def periodic_spline_sparse(m: int):
    """The sparse relations behind ``periodic_spline_operators`` (scipy.sparse CSR, (m, m)).

    For knot values p and knot second derivatives M of the uniform periodic cubic spline:
    ``T @ M = S @ p`` (T: cyclic tridiagonal 1, 4, 1; S: 6 x the cyclic second difference),
    and the knot first derivatives are ``P1 @ p + Q1 @ M`` (P1 = forward difference,
    Q1 = -(2 I + shift) / 6).

    Returns:
      (T, S, P1, Q1).
    """
    import scipy.sparse as sps

    if m < 3:
        raise ValueError(f"periodic_spline_sparse: need m >= 3 knots, got {m}")
    i = np.arange(m)
    nxt, prv = (i + 1) % m, (i - 1) % m

    def mat(cols, vals):
        rows = np.concatenate([i] * len(cols))
        return sps.csr_matrix((np.concatenate(vals), (rows, np.concatenate(cols))), shape=(m, m))

    one = np.ones(m)
    t = mat([prv, i, nxt], [one, 4.0 * one, one])
    s = mat([prv, i, nxt], [6.0 * one, -12.0 * one, 6.0 * one])
    p1 = mat([i, nxt], [-one, one])
    q1 = mat([i, nxt], [-one / 3.0, -one / 6.0])
    return t, s, p1, q1


def periodic_spline_sampler(m: int, n_sub: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear maps from m knot values to the uniform periodic spline at n_sub points per segment.

    Sample j = i*n_sub + k sits at parameter i + k/n_sub (segment i from knot i to i+1).

    Returns:
      (B0, B1, B2): (m*n_sub, m) each; ``B0 @ p`` values, ``B1 @ p`` first and ``B2 @ p``
      second derivatives with respect to the unit-spacing parameter.
    """
    if n_sub < 1:
        raise ValueError(f"periodic_spline_sampler: n_sub must be >= 1, got {n_sub}")
    _, d2 = periodic_spline_operators(m)
    t = np.arange(n_sub) / n_sub
    rows0, rows1, rows2 = [], [], []
    eye = np.eye(m)
    for i in range(m):
        j = (i + 1) % m
        pi, pj, mi, mj = eye[i], eye[j], d2[i], d2[j]
        for tk in t:
            w = 1.0 - tk
            rows0.append(w * pi + tk * pj + ((w ** 3 - w) * mi + (tk ** 3 - tk) * mj) / 6.0)
            rows1.append(pj - pi + ((1.0 - 3.0 * w ** 2) * mi + (3.0 * tk ** 2 - 1.0) * mj) / 6.0)
            rows2.append(w * mi + tk * mj)
    return np.array(rows0), np.array(rows1), np.array(rows2)


def sample_uniform_spline(p: np.ndarray, n_sub: int) -> np.ndarray:
    """Values of the uniform periodic cubic spline through knots p (m, ...) at n_sub points
    per segment, (m * n_sub, ...), without forming dense operators (O(m)).

    Same numbers as ``periodic_spline_sampler(m, n_sub)[0] @ p`` up to rounding.
    """
    from scipy.linalg import solve_circulant

    p = np.asarray(p, dtype=np.float64)
    m = len(p)
    col = np.zeros(m)
    col[0], col[1], col[-1] = 4.0, 1.0, 1.0
    rhs = 6.0 * (np.roll(p, -1, axis=0) - 2.0 * p + np.roll(p, 1, axis=0))
    mm = solve_circulant(col, rhs)
    t = (np.arange(n_sub) / n_sub).reshape((1, n_sub) + (1,) * (p.ndim - 1))
    w = 1.0 - t
    pi, pj = p[:, None], np.roll(p, -1, axis=0)[:, None]
    mi, mj = mm[:, None], np.roll(mm, -1, axis=0)[:, None]
    out = w * pi + t * pj + ((w ** 3 - w) * mi + (t ** 3 - t) * mj) / 6.0
    return out.reshape((m * n_sub,) + p.shape[1:])
