"""What an output folder holds and how a file gets there: the names jaxrace writes
(manifest, lock, result files), ``OutputError``, and atomic writes (a temporary file beside
the target, fsync, ``os.replace``), so a reader or a crash sees the old file or the new one,
never half of one.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import os
from pathlib import Path
from typing import Iterator

MANIFEST = "manifest.json"
LOCK_FILE = ".jaxrace.lock"
MANIFEST_FORMAT = "jaxrace-run"
MANIFEST_VERSION = 1

RESULT_FILES = frozenset({
    "summary.csv", "summary.md", "sweep.toml", "identity.json",
    # jaxrace optimize (optimize.write_outputs, plots.save_raceline_figures)
    "raceline.csv", "nurbs.json", "summary.json", "config.toml", "raceline.png", "profiles.png",
    "checkpoint.npz",
    # jaxrace adapt (cli.cmd_adapt, plots.save_adapt_figures, adapt.adapt)
    "laps.csv", "convergence.png", "lap_times.png", "constraint_map.png", "laps.png",
    "adapt_checkpoint.npz", "static_checkpoint.npz",
    # jaxrace gui
    "gui.png",
    MANIFEST,
})
"""Names jaxrace writes into an output folder; finding one marks the folder as holding results
(also from versions that wrote no manifest)."""

COMPANION_SUFFIXES = (".prev", ".new")
"""Files ``F.prev`` / ``F.new`` belong to ``F`` (``jaxrace.checkpoint`` swaps through them)."""

_TMP_MARK = ".jaxrace-tmp-"


class OutputError(ValueError):
    """An output folder or file cannot be used; the message names the path and the problem."""


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).astimezone().isoformat(timespec="seconds")


# ----------------------------------------------------------------------------- atomic files

def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def temporary_path(target: str | os.PathLike) -> Path:
    """A fresh name beside ``target`` that keeps its suffix (``.x.jaxrace-tmp-PID-N.png``),
    so writers that go by the suffix (matplotlib, np.savez) write the right format."""
    target = Path(target)
    return target.with_name(f".{target.stem}{_TMP_MARK}{os.getpid()}-{next(_COUNTER)}{target.suffix}")


def _counter():
    n = 0
    while True:
        n += 1
        yield n


_COUNTER = _counter()


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike, *, fsync: bool = True) -> Iterator[Path]:
    """Context manager: yields a temporary path beside ``target``; on a clean exit the file
    written there replaces ``target`` in one step (``os.replace``), on an exception it is
    removed and ``target`` is untouched. OSError -> OutputError naming ``target``."""
    target = Path(target)
    tmp = temporary_path(target)
    try:
        yield tmp
        if not tmp.is_file():
            raise OutputError(f"{target}: the writer produced no file")
        if fsync:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        os.replace(tmp, target)
    except OSError as exc:
        raise OutputError(f"{target}: cannot write ({exc.strerror or exc})") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()
    if fsync:
        _fsync_dir(target.parent)


def atomic_write_bytes(target: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``target`` atomically (temporary file + fsync + os.replace)."""
    with atomic_path(target) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)


def _check_arrays(arrays: dict, where: str) -> dict:
    import numpy as np

    out = {}
    for name, value in arrays.items():
        arr = np.asarray(value)
        if arr.dtype.kind not in "biufcUS":
            raise OutputError(f"{where}: array {name!r} has dtype {arr.dtype} "
                              "(only numbers, booleans and strings are stored, never pickled objects)")
        out[str(name)] = arr
    return out


# ----------------------------------------------------------------------------- names in the folder

def _safe_relative(folder: Path, rel: str) -> Path | None:
    """``folder / rel`` if ``rel`` is a plain relative path staying inside ``folder``, else None."""
    if not isinstance(rel, str) or not rel or "\x00" in rel:
        return None
    p = Path(rel)
    if p.is_absolute() or any(part in ("..", "") for part in p.parts) or rel.startswith("~"):
        return None
    return folder / p


def _check_rel(rel: str | os.PathLike) -> str:
    rel_s = Path(rel).as_posix()
    if _safe_relative(Path("."), rel_s) is None or rel_s in (".", MANIFEST, LOCK_FILE):
        raise OutputError(f"{rel}: not a file name inside the output folder")
    return rel_s
