"""Reading a ROS ``map_server`` map: its YAML, its image and the trinary free / occupied /
unknown cells (semantics in ``jaxrace.occupancy``), coarsening, and pixel <-> world
coordinates. Arrays are numpy in image layout (row, col) unless stated otherwise.
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

DEFAULT_FREE_THRESH = 0.196
DEFAULT_OCCUPIED_THRESH = 0.65
#: Largest map resolution [m per pixel] accepted: coarser "maps" cannot hold a race track.
MAX_RESOLUTION = 5.0


class MapError(ValueError):
    """The map YAML / image is missing or has no usable closed lap."""


class OccupancyMap(NamedTuple):
    """A map_server map in image layout.

    Attributes:
      raw: (H, W) grey values in [0, 255] (float64).
      free, occupied: (H, W) bool (unknown = neither).
      resolution: cell size [m]; origin: (2,) world position [m] of the lower-left corner
      of the lower-left pixel; yaml_path, image_path: the files.
    """

    raw: np.ndarray
    free: np.ndarray
    occupied: np.ndarray
    resolution: float
    origin: np.ndarray
    yaml_path: Path
    image_path: Path


def read_map(yaml_path, crop: bool = False, margin_px: int = 2) -> OccupancyMap:
    """Read a map_server YAML and its image; apply negate / thresholds.

    Args:
      yaml_path: the YAML file.
      crop: keep only the bounding box of the free cells plus ``margin_px`` cells (clipped
        to the image); ``origin`` is moved with it, so world coordinates stay the same.
        Nothing a lap can use is lost: the lap lies in free cells, and the free cells on
        the image border (the background rule of ``lap_region``) stay on the border.
    Raises:
      MapError naming the file for: missing YAML, unreadable YAML, no ``image`` key,
      missing / unreadable image, bad resolution.
    """
    yaml_path = Path(yaml_path)
    meta = _read_yaml(yaml_path)
    image_path = _image_path(yaml_path, meta)
    resolution, origin, negate, occ_th, free_th = _map_values(yaml_path, meta)
    raw = _read_image(yaml_path, image_path)
    free, occupied = _trinary(raw, negate, occ_th, free_th)
    if crop and free.any():
        raw, free, occupied, origin = _cropped(raw, free, occupied, origin, resolution, margin_px)
    raw = raw.astype(np.float64)
    return OccupancyMap(raw=raw, free=free, occupied=occupied, resolution=resolution,
                        origin=origin, yaml_path=yaml_path, image_path=image_path)


def _read_yaml(yaml_path: Path) -> dict:
    """The map YAML's mapping of keys; MapError if missing, unparsable or not a mapping."""
    import yaml

    if not yaml_path.is_file():
        raise MapError(f"{yaml_path}: map YAML file not found")
    try:
        meta = yaml.safe_load(yaml_path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError, RecursionError) as exc:
        raise MapError(f"{yaml_path}: cannot parse map YAML ({type(exc).__name__}: "
                       f"{str(exc)[:200]})") from None
    if not isinstance(meta, dict):
        raise MapError(f"{yaml_path}: map YAML is not a mapping of keys")
    return meta


def _image_path(yaml_path: Path, meta: dict) -> Path:
    """The map image the YAML names (relative to the YAML's folder); MapError if none or missing."""
    if not meta.get("image"):
        raise MapError(f"{yaml_path}: map YAML has no 'image' entry")
    image_path = Path(str(meta["image"]))
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    if not image_path.is_file():
        raise MapError(f"{yaml_path}: map image {image_path} not found")
    return image_path


def _map_values(yaml_path: Path, meta: dict):
    """(resolution, origin (2,), negate, occupied_thresh, free_thresh) of the YAML, checked."""
    try:
        resolution = float(meta.get("resolution"))
        origin = np.asarray(meta.get("origin", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(-1)[:2]
        negate = int(meta.get("negate", 0))
        occ_th = float(meta.get("occupied_thresh", DEFAULT_OCCUPIED_THRESH))
        free_th = float(meta.get("free_thresh", DEFAULT_FREE_THRESH))
    except (TypeError, ValueError) as exc:
        raise MapError(f"{yaml_path}: bad map YAML value ({exc})") from None
    if not (np.isfinite(resolution) and resolution > 0):
        raise MapError(f"{yaml_path}: resolution must be a positive number, got {meta.get('resolution')!r}")
    if resolution > MAX_RESOLUTION:
        raise MapError(f"{yaml_path}: resolution {resolution:g} m per pixel is not a race-track map "
                       f"(at most {MAX_RESOLUTION:g} m; F1TENTH maps use about 0.05 m)")
    if origin.shape != (2,) or not np.all(np.isfinite(origin)):
        raise MapError(f"{yaml_path}: origin must be [x, y, yaw], got {meta.get('origin')!r}")
    return resolution, origin, negate, occ_th, free_th


def _read_image(yaml_path: Path, image_path: Path) -> np.ndarray:
    """(H, W) grey values of the map image: uint8 for 8-bit greyscale, else float64 (``_grey``)."""
    from PIL import Image

    Image.MAX_IMAGE_PIXELS = None      # large SLAM maps are legitimate input
    try:
        with Image.open(image_path) as im:
            im.load()
            if im.mode == "L":
                raw = np.asarray(im)          # uint8: thresholds through a 256-entry table
            else:
                raw = _grey(im)
    except (OSError, ValueError, MemoryError, SyntaxError, Image.DecompressionBombError) as exc:
        # Pillow reports a corrupt PNG chunk as SyntaxError
        raise MapError(f"{yaml_path}: cannot read map image {image_path} ({type(exc).__name__}: "
                       f"{exc})") from None
    return raw


def _trinary(raw: np.ndarray, negate: int, occ_th: float, free_th: float):
    """(free, occupied) (H, W) bool of the grey values, map_server's trinary mode."""
    if raw.dtype == np.uint8:
        v = np.arange(256, dtype=np.float64)
        p = v / 255.0 if negate else (255.0 - v) / 255.0
        return (p < free_th)[raw], (p > occ_th)[raw]
    p = raw / 255.0 if negate else (255.0 - raw) / 255.0
    return p < free_th, p > occ_th


def _cropped(raw, free, occupied, origin, resolution: float, margin_px: int):
    """(raw, free, occupied, origin) cropped to the free cells' bounding box plus
    ``margin_px`` cells; ``origin`` moves with the lower-left corner."""
    h, w = raw.shape
    rows = np.flatnonzero(free.any(axis=1))
    cols = np.flatnonzero(free.any(axis=0))
    r0, r1 = max(rows[0] - margin_px, 0), min(rows[-1] + margin_px + 1, h)
    c0, c1 = max(cols[0] - margin_px, 0), min(cols[-1] + margin_px + 1, w)
    if (r0, r1, c0, c1) != (0, h, 0, w):
        raw, free, occupied = (np.ascontiguousarray(a[r0:r1, c0:c1]) for a in (raw, free, occupied))
        origin = origin + np.array([c0 * resolution, (h - r1) * resolution])
    return raw, free, occupied, origin


def coarsen(om: OccupancyMap, factor: int) -> OccupancyMap:
    """The map at ``factor`` x its cell size (blocks of factor x factor cells).

    Walls are kept: a block is occupied if any of its cells is, free if none is occupied
    and at least half of them are free, unknown otherwise; ``raw`` is the block mean. The
    image is padded with unknown cells to a multiple of ``factor`` at the right and top
    (``origin``, the lower-left corner, stays where it is).
    """
    if factor <= 1:
        return om
    h, w = om.raw.shape
    ph, pw = (-h) % factor, (-w) % factor

    def blocks(a, fill):
        a = np.pad(a, ((ph, 0), (0, pw)), constant_values=fill)
        return a.reshape(a.shape[0] // factor, factor, a.shape[1] // factor, factor)

    occupied = blocks(om.occupied, False).any(axis=(1, 3))
    nfree = blocks(om.free, False).sum(axis=(1, 3))
    free = (nfree * 2 >= factor * factor) & ~occupied
    raw = blocks(om.raw, 205.0).mean(axis=(1, 3))
    return om._replace(raw=raw, free=free, occupied=occupied, resolution=om.resolution * factor)


def _grey(im) -> np.ndarray:
    """Image -> (H, W) float64 grey values in [0, 255] (RGB averaged, alpha ignored)."""
    a = np.asarray(im)
    if a.ndim == 3:
        a = a[..., :3].astype(np.float64).mean(axis=-1) if a.shape[-1] >= 3 else a[..., 0].astype(np.float64)
    a = a.astype(np.float64)
    if im.mode in ("I;16", "I;16B", "I;16L", "I") and a.max() > 255:
        a = a * (255.0 / 65535.0)
    return a


def pixel_to_world(rc: np.ndarray, shape: tuple[int, int], origin, resolution: float) -> np.ndarray:
    """(…, 2) (row, col) pixel-centre coordinates -> (…, 2) world (x, y) [m]."""
    rc = np.asarray(rc, dtype=np.float64)
    x = origin[0] + (rc[..., 1] + 0.5) * resolution
    y = origin[1] + (shape[0] - rc[..., 0] - 0.5) * resolution
    return np.stack([x, y], axis=-1)


def world_to_pixel(xy: np.ndarray, shape: tuple[int, int], origin, resolution: float) -> np.ndarray:
    """(…, 2) world (x, y) [m] -> (…, 2) (row, col) pixel-centre coordinates (inverse of pixel_to_world)."""
    xy = np.asarray(xy, dtype=np.float64)
    col = (xy[..., 0] - origin[0]) / resolution - 0.5
    row = shape[0] - 0.5 - (xy[..., 1] - origin[1]) / resolution
    return np.stack([row, col], axis=-1)
