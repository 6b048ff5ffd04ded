"""What a track source must satisfy: the limits, the local frame, and how a source that
breaks them is refused (``TrackError``) or repaired with a message (``TrackWarning``).

The shared base of the track modules (``track``, ``track_checks``, ``track_repair``,
``track_sdf``, ``track_map``); everything here is re-exported by ``jaxrace.track``.
"""
from __future__ import annotations

import warnings

import numpy as np

from jaxrace import io as _io

MIN_POINTS = 4            # fewest distinct centerline points that still make a lap
SDF_RESOLUTION = 0.05     # [m] node spacing of the signed-distance grid
SDF_PAD = 1.0             # [m] margin around the corridor covered by the grid
INNER_WIDTH_FRACTION = 0.8  # from_map: width on the inside of a turn <= this x turn radius
LOCAL_FRAME_LIMIT = 1.0e3   # [m] coordinates beyond this move the track to a local frame
MAX_SDF_NODES = 2 ** 23     # largest corridor sdf grid (8.4 M nodes, 67 MB)
MAX_SDF_RESOLUTION = 0.2    # [m] coarsest corridor sdf grid before a track is refused
MAX_MAP_PIXELS = 2 ** 24    # from_map: larger free areas are extracted at a coarser cell size
REPAIR_STRETCH = 0.1        # a repaired boundary advances >= this x the centerline segment
REPAIR_MAX_FRACTION = 0.5   # more narrowed points than this fraction of the lap is refused
CLOSING_POINT_FRACTION = 0.05  # a last point this close (x median spacing) to the first repeats it


#: Largest corridor half-width [m] a track may have (widths beyond it are an error, not a track).
MAX_WIDTH = 1000.0


class TrackError(_io.FileFormatError):
    """A track source (file, map or arrays) is missing or does not describe a valid lap.

    A ``ValueError``; the message names the source and the problem.
    """


class TrackWarning(UserWarning):
    """A track source was usable only after a change the message names: widths narrowed
    where the corridor folded over, a coarser grid or map cell, one lap of several kept,
    an approximately repeated closing point dropped."""


def _warn(message: str, depth: int = 0) -> None:
    """Issue a TrackWarning. ``depth``: helper frames between the function that used to
    warn and this call (added when long functions were split into helpers), so that the
    warning is still attributed to the same caller's line."""
    warnings.warn(message, TrackWarning, stacklevel=4 + depth)


def local_origin(xy: np.ndarray) -> np.ndarray:
    """World position (2,) [m] of the local frame's (0, 0) for a centerline in world
    coordinates xy (N, 2): zero when every |coordinate| <= ``LOCAL_FRAME_LIMIT`` (the track
    keeps its coordinates bit for bit), else the centre of its bounding box rounded to
    whole metres (so that world - origin is exact in float64)."""
    xy = np.asarray(xy, dtype=np.float64)
    if not xy.size or float(np.max(np.abs(xy))) <= LOCAL_FRAME_LIMIT:
        return np.zeros(2)
    return np.round(0.5 * (xy.min(axis=0) + xy.max(axis=0)))
