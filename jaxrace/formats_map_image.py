"""The constraint map as a ROS ``map_server`` pair (``write_constraint_map``,
``read_constraint_map_png``).

``<name>.png``: 16-bit greyscale (Pillow mode ``I;16``), one pixel per map node, row 0 at
the top (largest y) as map_server expects; grey value ``q`` gives ``M = q * value_scale +
value_offset`` (quantisation step ``value_scale``, error <= half of it). ``<name>.yaml``:
the map_server keys ``image, resolution, origin: [x, y, 0.0], negate, occupied_thresh,
free_thresh`` (origin = lower-left corner of the lower-left pixel, i.e. node (0, 0) minus
half a cell, so pixel centres sit on the nodes) plus ``value_scale``, ``value_offset``,
``value_bits: 16``, ``node_origin`` (node (0, 0) [m]) and ``quantity``. It is a map of scale
factors, not an occupancy grid: a map_server loads it, the two value keys turn its grey
values back into M. ``<name>.csv``: ``x_m,y_m,M,V`` per node (x major), full precision.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxrace.formats_common import RacelineFormatError, _fmt, _write_text, atomic_path


class ConstraintMapImage(NamedTuple):
    """A constraint map read back from its PNG/YAML pair.

    Attributes: M (NX, NY) node values (``M[ix, iy]`` at ``origin + (ix, iy) * resolution``,
    the ``jaxrace.grid`` convention); origin (2,) [m] node (0, 0); resolution [m];
    scale, offset: ``M = grey * scale + offset`` (the quantisation step is ``scale``).
    """

    M: np.ndarray
    origin: np.ndarray
    resolution: float
    scale: float
    offset: float


def write_constraint_map(out_dir, M, V, origin, resolution: float,
                         name: str = "constraint_map") -> dict:
    """Write the constraint map as ``<name>.png`` + ``<name>.yaml`` (map_server) + ``<name>.csv``.

    Args:
      out_dir: existing folder.
      M, V: (NX, NY) scale factors and variances at the nodes (``M[ix, iy]`` at
        ``origin + (ix, iy) * resolution``, world frame).
      origin: (2,) node (0, 0) [m]; resolution: node spacing [m].
      name: file stem.

    Returns:
      {"png": Path, "yaml": Path, "csv": Path, "scale": quantisation step, "offset": float}.
    """
    import yaml
    from PIL import Image

    out = Path(out_dir)
    M, V, origin, res = _checked_map(M, V, origin, resolution)
    lo, scale, img = _quantised(M)
    png, yml, csv = out / f"{name}.png", out / f"{name}.yaml", out / f"{name}.csv"
    with atomic_path(png) as tmp:
        Image.fromarray(img).save(tmp, format="PNG")
    _write_text(yml, "# M = grey value * value_scale + value_offset; pixel centres on the map "
                     "nodes (origin = node_origin - resolution / 2)\n"
                + yaml.safe_dump(_map_yaml(png.name, origin, res, scale, lo), sort_keys=False))
    _write_text(csv, _node_csv(M, V, origin, res))
    return {"png": png, "yaml": yml, "csv": csv, "scale": float(scale), "offset": lo}


def _checked_map(M, V, origin, resolution):
    """(M, V, origin, resolution) as float64 arrays and a float; ValueError unless M and V
    are (NX, NY) of one shape and finite, origin (2,) finite and resolution > 0."""
    M = np.asarray(M, np.float64)
    V = np.asarray(V, np.float64)
    origin = np.asarray(origin, np.float64).reshape(-1)
    res = float(resolution)
    if M.ndim != 2 or V.shape != M.shape:
        raise ValueError(f"M and V must be (NX, NY) of one shape, got {M.shape} and {V.shape}")
    if origin.shape != (2,) or not np.all(np.isfinite(origin)) or not (math.isfinite(res) and res > 0):
        raise ValueError(f"origin must be (2,) finite and resolution > 0, got {origin} and {res}")
    if not (np.all(np.isfinite(M)) and np.all(np.isfinite(V))):
        raise ValueError("M and V must be finite")
    return M, V, origin, res


def _quantised(M: np.ndarray):
    """(offset, scale, image): M as 16-bit grey values q with M ~ q * scale + offset, in
    image layout (uint16, rows from the top = largest y, columns x) as map_server reads it."""
    lo, hi = float(M.min()), float(M.max())
    scale = (hi - lo) / 65535.0 if hi > lo else 1.0
    q = np.clip(np.rint((M - lo) / scale), 0, 65535).astype(np.uint16)
    img = np.ascontiguousarray(q.T[::-1, :])          # rows top (max y) -> bottom, columns x
    return lo, scale, img


def _map_yaml(image: str, origin: np.ndarray, res: float, scale: float, lo: float) -> dict:
    """The map_server keys of the map's YAML and the keys that turn grey values back into M."""
    return {
        "image": image,
        "resolution": res,
        "origin": [float(origin[0] - 0.5 * res), float(origin[1] - 0.5 * res), 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
        "quantity": "jaxrace constraint map M (acceleration scale factor), not an occupancy grid",
        "value_bits": 16,
        "value_scale": float(scale),
        "value_offset": lo,
        "node_origin": [float(origin[0]), float(origin[1])],
    }


def _node_csv(M: np.ndarray, V: np.ndarray, origin: np.ndarray, res: float) -> str:
    """``x_m,y_m,M,V`` per node (x major), full precision."""
    nx, ny = M.shape
    xs = origin[0] + res * np.arange(nx)
    ys = origin[1] + res * np.arange(ny)
    rows = ["x_m,y_m,M,V"]
    for ix in range(nx):
        for iy in range(ny):
            rows.append(f"{_fmt(xs[ix])},{_fmt(ys[iy])},{_fmt(M[ix, iy])},{_fmt(V[ix, iy])}")
    return "\n".join(rows) + "\n"


def read_constraint_map_png(yaml_path) -> ConstraintMapImage:
    """Read a constraint map written by ``write_constraint_map`` from its YAML (+ the PNG).

    Raises ``RacelineFormatError`` naming the file if keys are missing or the image is not
    16-bit greyscale.
    """
    import yaml
    from PIL import Image, UnidentifiedImageError

    yaml_path = Path(yaml_path)
    try:
        meta = yaml.safe_load(yaml_path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise RacelineFormatError(f"{yaml_path}: cannot read map YAML ({exc})") from None
    need = ("image", "resolution", "origin", "value_scale", "value_offset")
    if not isinstance(meta, dict) or any(k not in meta for k in need):
        raise RacelineFormatError(f"{yaml_path}: expected the keys {', '.join(need)}")
    png = yaml_path.parent / str(meta["image"])
    try:
        with Image.open(png) as im:
            mode = im.mode
            img = np.asarray(im)
    except (OSError, UnidentifiedImageError) as exc:
        raise RacelineFormatError(f"{png}: cannot read the map image ({exc})") from None
    if img.ndim != 2 or mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise RacelineFormatError(f"{png}: expected a 16-bit greyscale image, got mode {mode}")
    res = float(meta["resolution"])
    q = img[::-1, :].T.astype(np.float64)
    M = q * float(meta["value_scale"]) + float(meta["value_offset"])
    if "node_origin" in meta:
        origin = np.asarray(meta["node_origin"], np.float64)
    else:
        origin = np.asarray(meta["origin"][:2], np.float64) + 0.5 * res
    return ConstraintMapImage(M=M, origin=origin, resolution=res, scale=float(meta["value_scale"]),
                              offset=float(meta["value_offset"]))

