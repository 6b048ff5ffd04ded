"""Files other F1TENTH stacks read as they are: TUM raceline CSV, ForzaETH JSON, map images.

Pure writers and readers (numpy, Pillow, pyyaml): nothing here prints, every file is written
to a temporary file in its own folder and then renamed over the target (``os.replace``), so
a reader never sees half a file. Geometry (resampling, wall distances) lives in
``jaxrace.evaluate``; these functions write what they are given.

Every name is importable from here; each format is documented (and implemented) in its own
module:

- ``formats_common``: the raceline table ``RacelineSamples`` (psi = heading from +x),
  ``RacelineFormatError``, angle conversions, ``atomic_path``;
- ``formats_tum``: TUM / f1tenth_racetracks raceline CSV (``write_tum_csv``,
  ``read_tum_csv``; TUM's psi is 0 pointing north);
- ``formats_forzaeth``: ForzaETH race_stack ``global_waypoints.json``
  (``write_forzaeth_json``, ``read_forzaeth_json``, ``Waypoints``);
- ``formats_sectors``: ForzaETH ``speed_scaling.yaml`` (``speed_scaling_sectors``,
  ``write_speed_scaling_yaml``, ``read_speed_scaling_yaml``);
- ``formats_map_image``: the constraint map as a ROS ``map_server`` PNG/YAML pair plus a CSV
  (``write_constraint_map``, ``read_constraint_map_png``);
- ``formats_any``: a raceline in any of these layouts (``read_any_raceline``), on the CSV
  table reader of ``formats_table``.
"""
from __future__ import annotations

from jaxrace.formats_any import (_close_and_check, _raceline_from_json,  # noqa: F401
                                 _raceline_from_table, read_any_raceline)  # noqa: F401
from jaxrace.formats_common import (MIN_RACELINE_POINTS, TUM_COLUMNS, TUM_HEADER,  # noqa: F401
                                    FileFormatError, RacelineFormatError, RacelineSamples,  # noqa: F401
                                    _columns, _fmt, _one_line, _write_text, atomic_path,  # noqa: F401
                                    heading_to_tum, tum_to_heading, wrap_angle)  # noqa: F401
from jaxrace.formats_forzaeth import (FORZAETH_KEYS, MARKER_CYLINDER, MARKER_SPHERE,  # noqa: F401
                                      WPNT_FIELDS, _LEFT_COLOR, _RIGHT_COLOR, ForzaethData,  # noqa: F401
                                      Waypoints, _bounds_from_markers, _header, _load_json,  # noqa: F401
                                      _marker, _point_markers, _trajectory_markers,  # noqa: F401
                                      _wpnt_array, _wpnts_from_json, read_forzaeth_json,  # noqa: F401
                                      write_forzaeth_json)  # noqa: F401
from jaxrace.formats_map_image import (ConstraintMapImage, read_constraint_map_png,  # noqa: F401
                                       write_constraint_map)  # noqa: F401
from jaxrace.formats_sectors import (Sector, _runs, read_speed_scaling_yaml,  # noqa: F401
                                     speed_scaling_sectors, write_speed_scaling_yaml)  # noqa: F401
from jaxrace.formats_table import (_V_NAMES, _X_NAMES, _Y_NAMES, _is_tum_names,  # noqa: F401
                                   _read_text, _read_text_table, _split, _Table)  # noqa: F401
from jaxrace.formats_tum import read_tum_csv, write_tum_csv  # noqa: F401
