"""Finding the single closed lap of a map: the lap region (background rule, specks, the
largest free component around a wall) and its centerline (steps in ``jaxrace.occupancy``).
Arrays are numpy in image layout (row, col) unless stated otherwise.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import ndimage as ndi

from jaxrace.occupancy_map import MapError, OccupancyMap

_FOUR = ndi.generate_binary_structure(2, 1)
_EIGHT = ndi.generate_binary_structure(2, 2)


class LapRegion(NamedTuple):
    """The drivable region of the lap in image layout.

    Attributes:
      drivable: (H, W) bool, the lap's free component with its specks filled.
      inner: (H, W) bool, the enclosed non-free region (inner wall side).
      outer: (H, W) bool, every other non-drivable cell (outer wall side).
    """

    drivable: np.ndarray
    inner: np.ndarray
    outer: np.ndarray
    others: tuple = ()


class OtherLap(NamedTuple):
    """A closed lap the map also contains but ``find_lap_region`` did not keep.

    Attributes:
      area_px: free cells of its region; hole_px: cells of the wall it goes round;
      length_px: length of its centerline [pixels] (0 if it could not be traced);
      centre_rc: (row, col) of the centre of its bounding box [pixels].
    """

    area_px: int
    hole_px: int
    length_px: float
    centre_rc: tuple


def background_levels(om: OccupancyMap, tol: float = 2.0) -> np.ndarray:
    """(H, W) bool: free cells whose grey level equals (within tol) a free level on the border."""
    raw, free = om.raw, om.free
    border = np.zeros_like(free)
    border[0, :] = border[-1, :] = border[:, 0] = border[:, -1] = True
    levels = np.unique(np.round(raw[border & free]))
    out = np.zeros_like(free)
    for v in levels:
        out |= free & (np.abs(raw - v) <= tol)
    return out


def _touches_border(mask: np.ndarray) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def find_lap_region(free: np.ndarray, resolution: float, speck_area: float = 0.25,
                    min_hole_area: float = 1.0, diagonal: bool = False,
                    other_fraction: float = 0.02, max_others: int = 5) -> LapRegion | None:
    """The lap's drivable region in a free-space mask, or None if no free component encloses a hole.

    Args:
      free: (H, W) bool drivable cells.
      resolution: cell size [m].
      speck_area: non-free blobs enclosed by free space smaller than this [m^2] are markings
        and become drivable.
      min_hole_area: smallest enclosed region [m^2] that can be the inner side of a lap.
      diagonal: count diagonal contacts of free cells as connections.
      other_fraction, max_others: free components of at least ``other_fraction`` x the
        kept one's size that also go round a wall are reported in ``LapRegion.others``
        (at most ``max_others``), so that the caller can say which lap it kept.
    The kept lap is the largest free component (4-connected) that encloses a hole.
    """
    conn_free, conn_wall = (_EIGHT, _FOUR) if diagonal else (_FOUR, _EIGHT)
    # Pad with a ring of non-free cells so that "outside the image" is one region.
    f = np.pad(free, 1, constant_values=False)
    labels, n = ndi.label(f, structure=conn_free)
    if n == 0:
        return None
    sizes = np.bincount(labels.ravel())
    speck_px = speck_area / resolution**2
    hole_px = min_hole_area / resolution**2
    objects = ndi.find_objects(labels)
    best = None
    others = []
    for lab in np.argsort(sizes[1:])[::-1] + 1:  # largest components first
        if sizes[lab] < hole_px:  # too small to go round anything
            break
        if best is not None and sizes[lab] < other_fraction * best[0]:
            break
        sl = tuple(slice(max(s.start - 1, 0), s.stop + 1) for s in objects[lab - 1])
        c = labels[sl] == lab
        lap = _component_lap(c, conn_wall, speck_px, hole_px)
        if lap is None:
            continue
        drivable, inner, inner_px = lap
        if best is None:
            best = (sizes[lab], sl, drivable, inner)
            continue
        others.append(_other_lap(c, sl, drivable, inner, sizes[lab], inner_px))
        if len(others) >= max_others:
            break
    if best is None:
        return None
    return _placed_region(f, best, others)


def _component_lap(c: np.ndarray, conn_wall, speck_px: float, hole_px: float):
    """(drivable, inner, inner size [cells]) of the free component ``c`` (a bool window):
    its largest enclosed non-free region of at least ``hole_px`` cells is the inner wall,
    smaller enclosed ones below ``speck_px`` become drivable; None if it encloses none."""
    rest, m = ndi.label(~c, structure=conn_wall)
    if m < 2:
        return None
    rest_sizes = np.bincount(rest.ravel())
    outside = set(np.unique(np.concatenate([rest[0], rest[-1], rest[:, 0], rest[:, -1]])).tolist())
    holes = [k for k in range(1, m + 1) if k not in outside]
    big = [k for k in holes if rest_sizes[k] >= hole_px]
    if not big:
        return None
    inner_lab = max(big, key=lambda k: rest_sizes[k])
    drivable = c.copy()
    for k in holes:
        if k != inner_lab and rest_sizes[k] < speck_px:
            drivable |= rest == k
    return drivable, rest == inner_lab, rest_sizes[inner_lab]


def _other_lap(c, sl, drivable, inner, area_px, wall_px) -> OtherLap:
    """Another closed lap of the map (window ``sl`` of the padded image), with the length of
    its centerline measured for the caller's warning."""
    length = 0.0
    if c.size <= 4_000_000:        # bounded work: a huge second lap is reported without length
        try:
            rc, _ = centerline_pixels(LapRegion(drivable, inner, ~(drivable | inner)))
            length = float(np.linalg.norm(np.diff(np.vstack([rc, rc[:1]]), axis=0), axis=1).sum())
        except MapError:
            pass
    centre = (0.5 * (sl[0].start + sl[0].stop) - 1.0, 0.5 * (sl[1].start + sl[1].stop) - 1.0)
    return OtherLap(int(area_px), int(wall_px), length, centre)


def _placed_region(padded: np.ndarray, best, others) -> LapRegion:
    """The kept lap ``best`` = (size, window, drivable, inner) placed in the full image (the
    padded image without its ring)."""
    _, sl, drivable, inner = best
    full_d = np.zeros_like(padded)
    full_i = np.zeros_like(padded)
    full_d[sl] = drivable
    full_i[sl] = inner
    full_d, full_i = full_d[1:-1, 1:-1], full_i[1:-1, 1:-1]
    return LapRegion(drivable=full_d, inner=full_i, outer=~(full_d | full_i), others=tuple(others))


def lap_region(om: OccupancyMap, speck_area: float = 0.25, min_hole_area: float = 1.0) -> LapRegion:
    """Apply the background rule and find the lap region of a map (see module doc).

    Raises:
      MapError: no free space, or free space without a closed lap.
    """
    if not om.free.any():
        raise MapError(f"{om.yaml_path}: the map image {om.image_path.name} has no free space "
                       f"(no cell below free_thresh)")
    bg = background_levels(om)
    candidates = [om.free & ~bg] if bg.any() else []
    candidates.append(om.free)
    for diagonal in (False, True):
        for free in candidates:
            if not free.any():
                continue
            region = find_lap_region(free, om.resolution, speck_area, min_hole_area, diagonal)
            if region is not None:
                return region
    raise MapError(f"{om.yaml_path}: the free space has no closed lap (no free region goes "
                   f"round an enclosed wall of at least {min_hole_area:g} m^2)")


def centerline_pixels(region: LapRegion) -> tuple[np.ndarray, np.ndarray]:
    """Closed centerline of the lap region in pixel coordinates, and the wall distance field.

    Returns:
      rc: (M, 2) (row, col) points of the zero level set of d_inner - d_outer [pixels],
        closed (no repeated point), at sub-pixel precision;
      dist: (H, W) distance [pixels] from each cell centre to the nearest non-drivable
        cell centre (0 on walls).
    """
    # contourpy (matplotlib's marching-squares engine) returns (x, y) = (col, row) lines, closed
    # loops with the first point repeated at the end.
    import contourpy

    drivable = region.drivable
    rows = np.flatnonzero(drivable.any(axis=1))
    cols = np.flatnonzero(drivable.any(axis=0))
    r0, r1 = max(rows[0] - 2, 0), min(rows[-1] + 3, drivable.shape[0])
    c0, c1 = max(cols[0] - 2, 0), min(cols[-1] + 3, drivable.shape[1])
    d_in = ndi.distance_transform_edt(~region.inner[r0:r1, c0:c1])
    d_out = ndi.distance_transform_edt(~region.outer[r0:r1, c0:c1])
    phi = d_in - d_out
    lines = contourpy.contour_generator(z=phi, line_type="Separate").lines(0.0)
    contours = [c[:, ::-1] for c in lines if len(c) > 3 and np.allclose(c[0], c[-1])]
    if not contours:
        raise MapError("no closed level set between the inner and outer walls")

    def length(c):
        return float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum())

    rc = max(contours, key=length)[:-1] + np.array([r0, c0])
    dist = np.zeros(drivable.shape)
    dist[r0:r1, c0:c1] = ndi.distance_transform_edt(drivable[r0:r1, c0:c1])
    return rc, dist
