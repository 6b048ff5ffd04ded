"""Checks of a track's arrays before any geometry: numeric shapes, finite coordinates, the
closing point, enough distinct points, positive widths, no self-intersection.

Each refusal is a ``TrackError`` naming the source and the first offending points.
"""
from __future__ import annotations

import numpy as np

from jaxrace.path import segment_lengths
from jaxrace.track_crossings import closed_polyline_crossings
from jaxrace.track_rules import CLOSING_POINT_FRACTION, MAX_WIDTH, MIN_POINTS, TrackError, _warn


def _as_arrays(xy, w_right, w_left, src) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """float64 copies with checked shapes and finite coordinates."""
    try:
        xy = np.array(xy, dtype=np.float64)
        w_right = np.array(w_right, dtype=np.float64).reshape(-1)
        w_left = np.array(w_left, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise TrackError(f"{src}: track arrays are not numeric ({exc})") from None
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise TrackError(f"{src}: centerline must have shape (N, 2), got {xy.shape}")
    if len(w_right) != len(xy) or len(w_left) != len(xy):
        raise TrackError(f"{src}: {len(xy)} centerline points but {len(w_right)} right and "
                         f"{len(w_left)} left widths")
    if not np.all(np.isfinite(xy)):
        bad = np.flatnonzero(~np.all(np.isfinite(xy), axis=1))
        raise TrackError(f"{src}: centerline has non-finite coordinates at point(s) {bad[:5].tolist()}")
    return xy, w_right, w_left


def _validated(xy, w_right, w_left, src, strict: bool = True):
    """Closing point, point count, positivity, distinct points, no self-intersection.

    Returns (xy, w_right, w_left, dropped): ``dropped`` is the distance [m] of an
    approximately repeated closing point that was removed (not strict only), else None.
    """
    dropped = None
    if len(xy) > 1 and np.all(np.abs(xy[-1] - xy[0]) <= 1e-9):
        xy, w_right, w_left = xy[:-1], w_right[:-1], w_left[:-1]
    if not strict and len(xy) > MIN_POINTS + 1:
        seg = segment_lengths(xy)
        if seg[-1] < CLOSING_POINT_FRACTION * float(np.median(seg)):
            dropped = float(seg[-1])
            _warn(f"{src}: the last centerline point repeats the first one approximately "
                  f"({dropped:.3g} m apart, median spacing {float(np.median(seg)):.3g} m): dropped it")
            xy, w_right, w_left = xy[:-1], w_right[:-1], w_left[:-1]
    if len(xy) < MIN_POINTS:
        raise TrackError(f"{src}: a lap needs at least {MIN_POINTS} distinct centerline points, got {len(xy)}")
    for side, w in (("right", w_right), ("left", w_left)):
        bad = np.flatnonzero(~np.isfinite(w))
        if bad.size:
            raise TrackError(f"{src}: {side} width is NaN/inf at point(s) {bad[:5].tolist()}")
        bad = np.flatnonzero(w <= 0)
        if bad.size:
            raise TrackError(f"{src}: {side} width must be positive, got {w[bad[0]]:g} m at point(s) "
                             f"{bad[:5].tolist()}")
        bad = np.flatnonzero(w > MAX_WIDTH)
        if bad.size:
            raise TrackError(f"{src}: {side} width {w[bad[0]]:g} m at point(s) {bad[:5].tolist()} "
                             f"is not a race track's (at most {MAX_WIDTH:g} m)")
    seg = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
    scale = max(float(np.ptp(xy, axis=0).max()), 1e-300)
    dup = np.flatnonzero(seg <= 1e-12 * scale)
    if dup.size:
        raise TrackError(f"{src}: repeated consecutive centerline points at index(es) {dup[:5].tolist()}")
    cross = closed_polyline_crossings(xy)
    if len(cross):
        i, j = cross[0]
        raise TrackError(f"{src}: the centerline intersects itself (segment {i} at "
                         f"({xy[i, 0]:.3f}, {xy[i, 1]:.3f}) crosses segment {j} at "
                         f"({xy[j, 0]:.3f}, {xy[j, 1]:.3f}); {len(cross)} crossing(s))")
    return xy, w_right, w_left, dropped
