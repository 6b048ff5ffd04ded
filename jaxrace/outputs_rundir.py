"""An open output folder (``RunDir``): its lock held, every file written atomically and
listed in ``manifest.json``, which says what the run is (kind, version, status, sessions,
wall time) and exactly which files it wrote.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Iterable, Iterator

from jaxrace.outputs_files import (COMPANION_SUFFIXES, MANIFEST, MANIFEST_FORMAT, MANIFEST_VERSION,
                                   OutputError, _check_arrays, _check_rel, _now, _safe_relative,
                                   atomic_path, atomic_write_bytes)
from jaxrace.outputs_json import dumps_strict, strict_json
from jaxrace.outputs_lock import _Lock


def _version() -> str:
    try:
        from jaxrace import __version__
        return str(__version__)
    except Exception:  # pragma: no cover - a broken install still writes its results
        return "unknown"


def read_manifest(path: str | os.PathLike) -> dict | None:
    """The manifest of output folder ``path`` (None if it has none); OutputError if unreadable."""
    m = Path(path) / MANIFEST
    if not m.is_file():
        return None
    try:
        data = json.loads(m.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise OutputError(f"{m}: unreadable run manifest ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise OutputError(f"{m}: not a jaxrace run manifest")
    return data


class RunDir:
    """An open output folder: lock held, files written atomically and listed in manifest.json.

    Use :func:`prepare_out_dir` to get one; close it with ``with`` (or :meth:`close`).

    Attributes:
      path: the folder. kind: the run's kind ("optimize", "adapt", ...).
      resumed: True when continuing an earlier run (``resume`` and a manifest was found).
      previous: the earlier run's manifest (resume) or None.
      files: relative paths written (or kept) by this run, in order.
      warnings: messages for the user (foreign files left alone, stale files removed, ...).
      status: "running", then "complete" (finish), "stopped" or "failed" (close).
    """

    def __init__(self, path: Path, kind: str, *, previous: dict | None, lock: _Lock,
                 warnings: list[str]):
        self.path = path
        self.kind = kind
        self.previous = previous
        self.resumed = previous is not None
        self.files: list[str] = []
        self.warnings = warnings
        self.status = "running"
        self.summary: dict | None = None
        self._lock = lock
        self._t0 = time.monotonic()
        self._session = {"started": _now(), "pid": os.getpid()}
        self._closed = False
        prev = previous or {}
        w = prev.get("wall_time_s")
        ok = isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w) and w >= 0
        self.previous_wall_time_s = float(w) if ok else 0.0
        self.started = prev.get("started") if isinstance(prev.get("started"), str) else self._session["started"]
        sessions = prev.get("sessions")
        self._sessions = [s for s in sessions if isinstance(s, dict)] if isinstance(sessions, list) else []
        self._write_manifest()

    # -- context manager

    def __enter__(self) -> "RunDir":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None or issubclass(exc_type, (KeyboardInterrupt, SystemExit)):
            self.close("stopped" if self.status == "running" else None)
        else:
            self.close("failed", error=f"{exc_type.__name__}: {exc}")

    # -- time

    @property
    def session_wall_time_s(self) -> float:
        """Seconds since this session opened the folder."""
        return time.monotonic() - self._t0

    @property
    def wall_time_s(self) -> float:
        """Wall time of the whole run: earlier sessions (from the manifest) plus this one [s]."""
        return self.previous_wall_time_s + self.session_wall_time_s

    # -- files

    def file(self, rel: str | os.PathLike) -> Path:
        """Absolute path of ``rel`` in the folder (for reading; write through the methods below)."""
        return self.path / _check_rel(rel)

    def record(self, rel: str | os.PathLike) -> Path:
        """List ``rel`` (a file this run wrote by other means) in the manifest; returns its path."""
        self._check_open()
        rel_s = _check_rel(rel)
        target = self.path / rel_s
        if not target.is_file():
            raise OutputError(f"{target}: recorded as written but there is no such file")
        if rel_s not in self.files:
            self.files.append(rel_s)
        self._write_manifest()
        return target

    def keep(self, rel: str | os.PathLike) -> bool:
        """Resume: carry a file an earlier session wrote (and this one does not rewrite) into
        this run's list. Returns False (and lists nothing) if it was not the earlier run's or is gone."""
        rel_s = _check_rel(rel)
        if rel_s in self.previous_files() and (self.path / rel_s).is_file():
            self.record(rel_s)
            return True
        return False

    def previous_files(self) -> list[str]:
        """Files listed by the earlier session's manifest (resume), else []."""
        files = (self.previous or {}).get("files")
        return [f for f in files if isinstance(f, str)] if isinstance(files, list) else []

    @contextlib.contextmanager
    def atomic(self, rel: str | os.PathLike) -> Iterator[Path]:
        """Yields a temporary path (same folder and suffix) for any writer that takes a path;
        on success it replaces ``rel`` and is recorded. Parent folders are created."""
        self._check_open()
        rel_s = _check_rel(rel)
        target = self.path / rel_s
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{target.parent}: cannot create folder ({exc.strerror or exc})") from None
        with atomic_path(target) as tmp:
            yield tmp
        self.record(rel_s)

    def write_bytes(self, rel: str | os.PathLike, data: bytes) -> Path:
        """Write ``data`` to ``rel`` atomically and record it."""
        with self.atomic(rel) as tmp:
            with open(tmp, "wb") as fh:
                fh.write(data)
        return self.path / _check_rel(rel)

    def write_text(self, rel: str | os.PathLike, text: str) -> Path:
        """Write ``text`` (UTF-8) to ``rel`` atomically and record it."""
        return self.write_bytes(rel, text.encode("utf-8"))

    def write_json(self, rel: str | os.PathLike, obj: Any, notes: dict | None = None) -> Path:
        """Write ``obj`` as strict JSON (NaN/Infinity -> null, listed under ``"notes"``, with
        the caller's ``notes`` {key: reason}); see :func:`dumps_strict`."""
        return self.write_text(rel, dumps_strict(obj, notes))

    def write_npz(self, rel: str | os.PathLike, arrays: dict) -> Path:
        """``np.savez`` of numeric/bool/str arrays (object arrays refused: never pickled)."""
        import numpy as np

        checked = _check_arrays(arrays, str(self.path / _check_rel(rel)))
        with self.atomic(rel) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **checked)
        return self.path / _check_rel(rel)

    def save_figure(self, rel: str | os.PathLike, fig, **savefig_kwargs) -> Path:
        """``fig.savefig`` to ``rel`` atomically (format from the suffix); default dpi 120 and
        tight bounding box, as the plots module uses."""
        savefig_kwargs.setdefault("dpi", 120)
        savefig_kwargs.setdefault("bbox_inches", "tight")
        with self.atomic(rel) as tmp:
            fig.savefig(tmp, **savefig_kwargs)
        return self.path / _check_rel(rel)

    def save_checkpoint(self, rel: str | os.PathLike, arrays: dict, identity: dict) -> Path:
        """``jaxrace.checkpoint.save`` into the folder; records the file and its ``.prev``."""
        from jaxrace import checkpoint

        self._check_open()
        rel_s = _check_rel(rel)
        target = checkpoint.save(self.path / rel_s, arrays, identity)
        self.record(rel_s)
        if (self.path / (rel_s + ".prev")).is_file():
            self.record(rel_s + ".prev")
        return target

    # -- end

    def finish(self, summary_fields: dict | None = None, *, remove_stale: bool = True) -> Path:
        """Mark the run complete: manifest.json lists exactly the files of this run, with
        ``summary_fields`` (strict JSON) under ``"summary"``. On resume, files of the earlier
        sessions that this one neither wrote nor kept are removed (``remove_stale``) and named
        in ``warnings``. Releases the lock. Returns the manifest path."""
        self._check_open()
        if remove_stale and self.resumed:
            stale = [f for f in self.previous_files() if f not in self.files]
            removed = _remove_files(self.path, stale, keep=self.files)
            if removed:
                self.warnings.append(f"{self.path}: removed {', '.join(removed)} of the earlier "
                                     "session (not written again by this one)")
        self.summary = strict_json(summary_fields) if summary_fields is not None else None
        self.status = "complete"
        self.close()
        return self.path / MANIFEST

    def close(self, status: str | None = None, *, error: str | None = None) -> None:
        """Write the final manifest (status ``stopped`` unless finished) and release the lock."""
        if self._closed:
            return
        if status is not None:
            self.status = status
        elif self.status == "running":
            self.status = "stopped"
        if error:
            self._session["error"] = error
        try:
            self._write_manifest(final=True)
        finally:
            self._closed = True
            self._lock.release()

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise OutputError(f"{self.path}: the run folder is closed")

    def manifest(self, final: bool = False) -> dict:
        """The manifest as written now (plain JSON values)."""
        session = dict(self._session, wall_time_s=round(self.session_wall_time_s, 3),
                       status=self.status)
        if final:
            session["ended"] = _now()
        data = {
            "format": MANIFEST_FORMAT,
            "format_version": MANIFEST_VERSION,
            "kind": self.kind,
            "jaxrace_version": _version(),
            "status": self.status,
            "started": self.started,
            "updated": _now(),
            "wall_time_s": round(self.wall_time_s, 3),
            "resumed": len(self._sessions),
            "sessions": self._sessions + [session],
            "files": self._listed_files(),
        }
        if self.summary is not None:
            data["summary"] = self.summary
        return data

    def _listed_files(self) -> list[str]:
        """This run's files: until the run is complete, files of earlier sessions still on
        disk stay listed too (a stopped resume must not forget them)."""
        if self.status == "complete":
            return list(self.files)
        carried = [f for f in self.previous_files() if f not in self.files
                   and (p := _safe_relative(self.path, f)) is not None and p.is_file()]
        return carried + list(self.files)

    def _write_manifest(self, final: bool = False) -> None:
        atomic_write_bytes(self.path / MANIFEST, dumps_strict(self.manifest(final)).encode("utf-8"))


def _companions(rel: str) -> list[str]:
    return [rel] + [rel + s for s in COMPANION_SUFFIXES]


def _remove_files(folder: Path, rels: Iterable[str], keep: Iterable[str] = ()) -> list[str]:
    """Remove the files ``rels`` (and their companions) inside ``folder``, except ``keep``;
    returns those removed. Entries escaping ``folder`` and non-files are skipped."""
    removed = []
    keep = set(keep)
    for rel in rels:
        for name in _companions(rel):
            if name in keep:
                continue
            p = _safe_relative(folder, name)
            if p is None or not (p.is_file() or p.is_symlink()):
                continue
            try:
                p.unlink()
            except OSError as exc:
                raise OutputError(f"{p}: cannot remove the old result ({exc.strerror or exc})") from None
            removed.append(name)
    return removed
