"""ROS ``map_server`` occupancy maps -> the single closed lap they contain.

Semantics (map_server, trinary mode): for a grey value v in [0, 255],
``p = (255 - v) / 255`` if ``negate == 0`` else ``v / 255``; a cell is occupied if
``p > occupied_thresh``, free if ``p < free_thresh`` (default 0.196), unknown otherwise;
unknown is not drivable. ``origin`` is the world pose of the lower-left corner of the
lower-left pixel; image row 0 is the top. Colour images are averaged over RGB as
map_server does.

Finding the lap (no per-map tuning):
  1. Background: a free grey level that reaches the image border marks "outside" (e.g. a
     light-grey page around a drawn circuit); cells of that level are not drivable
     (a lap never runs off the map's edge). If that leaves no lap, the step is skipped.
  2. Specks: non-free blobs smaller than ``speck_area`` that lie inside free space
     (checkered squares, text, SLAM noise) are markings, not walls: they become free.
  3. The lap region is the largest free component (4-connected) that encloses a hole:
     the largest enclosed non-free region is the inner wall, everything else outer wall.
     If no such region exists, a second pass treats diagonal contacts of free cells as
     connected (a checkered flag across the corridor) before giving up.
  4. Centerline = zero level set of d_inner - d_outer (distances to the two walls):
     a closed curve around the hole that leaves dead-end branches out by construction.
All arrays here are numpy in image layout (row, col) unless stated otherwise.

Modules: ``occupancy_map`` reads the map (``read_map``, ``coarsen``, pixel <-> world);
``occupancy_lap`` finds the lap (``lap_region``, ``find_lap_region``,
``centerline_pixels``). Every name of both is importable from here.
"""
from __future__ import annotations

from jaxrace.occupancy_lap import (_EIGHT, _FOUR, LapRegion, OtherLap, _component_lap,  # noqa: F401
                                   _other_lap, _placed_region, _touches_border,  # noqa: F401
                                   background_levels, centerline_pixels, find_lap_region,  # noqa: F401
                                   lap_region)  # noqa: F401
from jaxrace.occupancy_map import (DEFAULT_FREE_THRESH, DEFAULT_OCCUPIED_THRESH,  # noqa: F401
                                   MAX_RESOLUTION, MapError, OccupancyMap, _cropped, _grey,  # noqa: F401
                                   _image_path, _map_values, _read_image, _read_yaml,  # noqa: F401
                                   _trinary, coarsen, pixel_to_world, read_map,  # noqa: F401
                                   world_to_pixel)  # noqa: F401
