"""TUM / f1tenth_racetracks raceline CSV (``write_tum_csv``, ``read_tum_csv``).

Three comment lines and ``"; "``-separated rows, exactly as the TUM optimiser and the
``f1tenth_racetracks`` files (e.g. ``Spielberg/Spielberg_raceline.csv``)::

    # <id>                      (a uuid in TUM's files)
    # <ggv / vehicle description> (a hash in TUM's files; jaxrace writes the limits used)
    # s_m; x_m; y_m; psi_rad; kappa_radpm; vx_mps; ax_mps2
    0.0; 1.25; ...

``psi_rad`` is TUM's heading, 0 pointing north (+y): ``psi_TUM = wrap(heading - pi/2)``
in [-pi, pi) (checked on ``Spielberg_raceline.csv``: its first point moves towards
heading -2.88 rad and lists psi 1.83 = -2.88 + 2 pi - pi/2). Readers that skip three rows
get every point: f1tenth_gym's ``Raceline.from_raceline_file`` (``np.loadtxt(...,
delimiter=";", skiprows=3)``, columns [s, x, y, psi, k, vx, ax]) and its older example
config (``wpt_delim: ';'``, ``wpt_rowskip: 3``, x/y/theta/v in columns 1/2/3/5). The
f1tenth_gym file is therefore the same file, named ``<track>_raceline.csv`` (what
``Track.from_track_name`` looks for). Values are written in their shortest exact form
(``repr``), so a round trip is exact.
"""
from __future__ import annotations

from pathlib import Path

from jaxrace.formats_common import (TUM_COLUMNS, TUM_HEADER, RacelineFormatError, RacelineSamples,
                                    _columns, _fmt, _one_line, _write_text, heading_to_tum,
                                    tum_to_heading)
from jaxrace.formats_table import _is_tum_names, _read_text_table


def write_tum_csv(path, samples, header_id: str, ggv: str) -> Path:
    """Write a TUM / f1tenth_racetracks raceline CSV (three comment lines, ``"; "``).

    Args:
      path: output file (its folder must exist).
      samples: ``RacelineSamples`` (or anything with s, x, y, psi, kappa, vx, ax (N,)
        attributes), psi = heading from +x; written as TUM psi (0 = north).
      header_id: first comment line (an id; newlines are folded into spaces).
      ggv: second comment line: what limits the speed profile used.

    Returns:
      the path. Raises ValueError on inconsistent or non-finite columns.
    """
    data = _columns(samples)
    data[:, 3] = heading_to_tum(data[:, 3])
    lines = [f"# {_one_line(header_id)}", f"# {_one_line(ggv)}", TUM_HEADER]
    lines += ["; ".join(_fmt(v) for v in row) for row in data]
    return _write_text(path, "\n".join(lines) + "\n")


def read_tum_csv(path) -> RacelineSamples:
    """Read a raceline CSV in the TUM column order (any number of ``#`` lines, ``;`` or ``,``).

    Returns ``RacelineSamples`` with psi converted back to the heading from +x. Raises
    ``RacelineFormatError`` naming the file if it does not hold the seven TUM columns.
    """
    table = _read_text_table(path)
    if table.ncols != len(TUM_COLUMNS) or (table.names and not _is_tum_names(table.names)):
        raise RacelineFormatError(
            f"{path}: expected the TUM raceline columns {'; '.join(TUM_COLUMNS)}, got "
            f"{'; '.join(table.names) if table.names else f'{table.ncols} unnamed columns'}")
    a = table.data
    return RacelineSamples(s=a[:, 0].copy(), x=a[:, 1].copy(), y=a[:, 2].copy(),
                           psi=tum_to_heading(a[:, 3]), kappa=a[:, 4].copy(),
                           vx=a[:, 5].copy(), ax=a[:, 6].copy())

