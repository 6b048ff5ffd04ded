"""What every raceline file format shares: the raceline table, its error, angle
conventions and atomic writes.

Raceline table
--------------
``RacelineSamples`` (defined here, field for field the same as ``jaxrace.optimize.
RacelineSamples``, so either works): ``s, x, y, psi, kappa, vx, ax``, each (N,), in
metres, radians, 1/m, m/s, m/s^2, the closed lap without a repeated closing point.
``psi`` is the *heading from +x* (ROS REP 103 yaw, counter-clockwise), ``kappa`` is
positive turning left, ``ax`` the longitudinal acceleration.

Every file is written to a temporary file in its own folder and then renamed over the
target (``os.replace``, ``atomic_path``), so a reader never sees half a file.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np

from jaxrace.io import FileFormatError

TUM_COLUMNS = ("s_m", "x_m", "y_m", "psi_rad", "kappa_radpm", "vx_mps", "ax_mps2")
TUM_HEADER = "# " + "; ".join(TUM_COLUMNS)
#: Fewest points a raceline file must hold to describe a lap.
MIN_RACELINE_POINTS = 8


class RacelineFormatError(FileFormatError):
    """A raceline or map file is missing, unreadable or not in any layout jaxrace knows.

    A ``jaxrace.io.FileFormatError`` (a ValueError); the message names the file, and for
    a layout mismatch the columns or keys that were expected.
    """


class RacelineSamples(NamedTuple):
    """A raceline table (the TUM columns), all (N,) float64, closed lap, no repeated end.

    Attributes: s [m] arc length from the first point; x, y [m]; psi [rad] heading from
    +x (REP 103); kappa [1/m] (positive left); vx [m/s]; ax [m/s^2].
    """

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    kappa: np.ndarray
    vx: np.ndarray
    ax: np.ndarray


# ----------------------------------------------------------------------------- helpers

def wrap_angle(a):
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a, np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def heading_to_tum(heading):
    """Heading from +x -> TUM psi (0 = north), wrapped to [-pi, pi)."""
    return wrap_angle(np.asarray(heading, np.float64) - 0.5 * np.pi)


def tum_to_heading(psi):
    """TUM psi (0 = north) -> heading from +x, wrapped to [-pi, pi)."""
    return wrap_angle(np.asarray(psi, np.float64) + 0.5 * np.pi)


@contextlib.contextmanager
def atomic_path(target) -> Iterator[Path]:
    """A temporary path in the target's folder; renamed over ``target`` if the block succeeds.

    The folder must exist. On an exception the temporary file is removed and ``target``
    is left as it was.
    """
    target = Path(target)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _write_text(path, text: str) -> Path:
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            tmp.write_text(text)
    except OSError as exc:
        raise RacelineFormatError(f"{path}: cannot write ({exc})") from None
    return path


def _fmt(v) -> str:
    return repr(float(v))


def _columns(samples) -> np.ndarray:
    cols = [np.asarray(getattr(samples, f), np.float64).reshape(-1)
            for f in ("s", "x", "y", "psi", "kappa", "vx", "ax")]
    n = len(cols[0])
    if any(len(c) != n for c in cols):
        raise ValueError(f"raceline columns have different lengths {[len(c) for c in cols]}")
    if n < MIN_RACELINE_POINTS:
        raise ValueError(f"a raceline needs at least {MIN_RACELINE_POINTS} points, got {n}")
    data = np.column_stack(cols)
    if not np.all(np.isfinite(data)):
        raise ValueError("raceline contains non-finite values")
    return data


def _one_line(text: str) -> str:
    return " ".join(str(text).split())

