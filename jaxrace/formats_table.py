"""The numeric table of a raceline CSV, whatever its layout: optional ``#`` comment lines,
one optional line of column names, rows separated by ``;``, ``,``, tabs or spaces.

The readers of TUM (``formats_tum``) and of any raceline (``formats_any``) start from it.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxrace.formats_common import TUM_COLUMNS, TUM_HEADER, RacelineFormatError


class _Table(NamedTuple):
    data: np.ndarray          # (N, C)
    names: tuple              # column names (lower case) or ()
    ncols: int
    n_comments: int           # leading '#' lines
    sep: str                  # ";", ",", "\t" or " "
    header_line: bool         # a non-comment line of names


_X_NAMES = ("x_m", "x")
_Y_NAMES = ("y_m", "y")
_V_NAMES = ("vx_mps", "v_mps", "vx", "v", "speed_mps", "speed")


def _split(line: str) -> tuple[list[str], str]:
    for sep in (";", ",", "\t"):
        if sep in line:
            return [f.strip() for f in line.split(sep)], sep
    return line.split(), " "


def _is_tum_names(names) -> bool:
    return tuple(names) == TUM_COLUMNS


def _read_text(path) -> str:
    path = Path(path)
    if not path.is_file():
        raise RacelineFormatError(f"{path}: file not found")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise RacelineFormatError(f"{path}: cannot read ({exc})") from None
    if b"\x00" in raw[:4096]:
        raise RacelineFormatError(f"{path}: not a text file")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise RacelineFormatError(f"{path}: not a UTF-8 text file") from None


def _read_text_table(path) -> _Table:
    """Numeric table of a CSV with optional ``#`` lines and one optional line of names."""
    text = _read_text(path)
    lines = text.splitlines()
    n_comments, last_comment = 0, None
    names, header_line, rows, sep, ncols = (), False, [], None, None
    seen_data = False
    for lineno, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            if not seen_data and not header_line:
                n_comments += 1
                last_comment = line.lstrip("#").strip()
            continue
        fields, line_sep = _split(line)
        if fields and fields[-1] == "":
            fields = fields[:-1]   # a trailing separator
        try:
            values = [float(f) for f in fields]
        except ValueError:
            if not seen_data and not header_line:
                names = tuple(f.lower() for f in fields)
                header_line = True
                continue
            raise RacelineFormatError(f"{path}:{lineno}: non-numeric value in a data row: "
                                      f"{line[:80]!r}") from None
        if ncols is None:
            ncols, sep = len(values), line_sep
        elif len(values) != ncols:
            raise RacelineFormatError(f"{path}:{lineno}: {len(values)} columns, the rows before "
                                      f"have {ncols}")
        bad = [v for v in values if not math.isfinite(v)]
        if bad:
            raise RacelineFormatError(f"{path}:{lineno}: non-finite value ({bad[0]}) in a data row")
        rows.append(values)
        seen_data = True
    if not rows:
        raise RacelineFormatError(f"{path}: no data rows (expected a raceline CSV such as "
                                  f"'{TUM_HEADER}' or 'x_m, y_m')")
    if not names and last_comment is not None:
        # the last comment line names the columns if it splits like the data rows (same
        # separator) or names an x column: "# s_m; x_m; ...", "# a; b; c", "# x y"
        cand, cand_sep = _split(last_comment)
        cand = tuple(c.lower() for c in cand if c)
        if len(cand) == ncols and (any(c in _X_NAMES for c in cand)
                                   or (cand_sep == sep and cand_sep != " ")):
            names = cand
    if names and len(names) != ncols:
        raise RacelineFormatError(f"{path}: the header names {len(names)} columns "
                                  f"({', '.join(names)}), the rows have {ncols}")
    return _Table(np.asarray(rows, np.float64), names, int(ncols), n_comments, sep, header_line)

