"""Output folders of a run: checked before any work, locked, written atomically, listed.

A run (``jaxrace optimize``, ``jaxrace adapt``, a sweep) writes its results through a
:class:`RunDir` obtained from :func:`prepare_out_dir`::

    with prepare_out_dir(args.out, resume=args.resume, overwrite=args.overwrite,
                         kind="optimize") as run, StopRequest() as stop:
        ...                                        # work; callback=stop stops CMA-ES
        run.write_json("summary.json", info)       # strict JSON, atomic
        with run.atomic("raceline.csv") as tmp:    # any writer that takes a path
            io.write_raceline_csv(tmp, ...)
        run.finish({"lap_time_s": ...})            # manifest.json: exactly these files

Semantics of an output folder ``DIR``:

- checked before any work starts: a path that exists and is not a folder, a folder that
  cannot be created (its parent is a file, a read-only place) or one that cannot be written
  raises :class:`OutputError` naming the path and the problem.
- a lock (``fcntl.flock`` on ``DIR/.jaxrace.lock``, non-blocking) is held while the RunDir
  is open: a second run into the same folder gets ``OutputError("another jaxrace run (pid
  N, kind K, started T) is writing to DIR")``. The lock dies with its process (flock), so a
  killed run never blocks the next one; the lock file is removed on close.
- ``DIR/manifest.json`` describes the run: its kind, jaxrace version, status (``running``,
  ``stopped``, ``failed``, ``complete``), the sessions (first run and each resume, with
  their wall times), the accumulated ``wall_time_s`` and ``files``: exactly the files this
  run wrote (relative paths). It is rewritten atomically whenever a file is written, so
  even a killed run leaves a manifest naming what it wrote.
- a folder that already holds results (a manifest, or any of :data:`RESULT_FILES`) is
  refused unless

  - ``resume``: continue that run; it must have a manifest of the same ``kind``
    (a folder with no run to resume is an error too, so ``--resume`` never silently starts
    afresh). Its wall time carries over (:attr:`RunDir.wall_time_s` is the total over all
    sessions). Files the earlier sessions wrote stay listed only if this session writes
    them again or :meth:`RunDir.keep` s them; at :meth:`RunDir.finish` the others are
    removed as stale (they describe an earlier state, e.g. the figures of a session run
    with plots when this one ran with ``--no-plots``) and named in :attr:`RunDir.warnings`.
  - ``overwrite``: start afresh: before any work, the files the old manifest lists (with
    their checkpoint companions ``.prev``/``.new``) and the known result files are removed,
    so old and new results never mix. Other files (not written by jaxrace) are left alone
    and named in :attr:`RunDir.warnings`. Entries of a manifest that point outside DIR are
    never touched.

  ``resume`` and ``overwrite`` together are an error.
- every write goes to a temporary file in the same folder and is then renamed over the
  target (``os.replace``), so a reader (or a crash) sees the old file or the new one,
  never half of one.

:class:`StopRequest` turns SIGINT/SIGTERM into a flag the runners poll between blocks and
laps, so that a stopped run writes its checkpoint and the CLI can exit with
:data:`STOP_EXIT_CODE` and the command that resumes it (:func:`resume_command`).

Pure library code: nothing here prints; messages for the user are in the exceptions and in
``RunDir.warnings``.

Modules: this one checks and prepares the folder and re-exports the others' names, so that
everything is importable from ``jaxrace.outputs``: ``outputs_files`` (names, OutputError,
atomic writes), ``outputs_json`` (strict JSON), ``outputs_lock`` (the folder's lock),
``outputs_rundir`` (RunDir and the manifest) and ``outputs_stop`` (StopRequest).
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

from jaxrace.outputs_files import (COMPANION_SUFFIXES, LOCK_FILE, MANIFEST, RESULT_FILES,
                                   _TMP_MARK, OutputError, _safe_relative)
from jaxrace.outputs_lock import _Lock
from jaxrace.outputs_rundir import RunDir, _remove_files, read_manifest

# Re-exported: every name that was importable from jaxrace.outputs before the split still is.
from jaxrace.outputs_files import (MANIFEST_FORMAT, MANIFEST_VERSION, _COUNTER, _check_arrays,  # noqa: F401
                                   _check_rel, _counter, _fsync_dir, _now, atomic_path,  # noqa: F401
                                   atomic_write_bytes, temporary_path)  # noqa: F401
from jaxrace.outputs_json import dumps_strict, strict_json  # noqa: F401
from jaxrace.outputs_lock import _read_lock_info, lock_holder  # noqa: F401
from jaxrace.outputs_rundir import _companions, _version  # noqa: F401
from jaxrace.outputs_stop import STOP_EXIT_CODE, StopRequest, resume_command  # noqa: F401


# ----------------------------------------------------------------------------- preparing the folder

def _existing_results(folder: Path) -> list[str]:
    try:
        names = sorted(p.name for p in folder.iterdir())
    except OSError as exc:
        raise OutputError(f"{folder}: cannot list the output folder ({exc.strerror or exc})") from None
    known = set(RESULT_FILES) | {n + s for n in RESULT_FILES for s in COMPANION_SUFFIXES}
    return [n for n in names if n in known]


def _create_folder(path: Path) -> None:
    if path.exists() or path.is_symlink():
        if not path.is_dir():
            what = "a broken link" if path.is_symlink() and not path.exists() else "a file"
            raise OutputError(f"{path}: output folder exists as {what}; remove it or choose another --out")
        return
    for parent in path.parents:  # the first existing ancestor must be a folder
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"{path}: cannot create the output folder: {parent} is a file")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{path}: cannot create the output folder ({exc.strerror or exc})") from None


def prepare_out_dir(path: str | os.PathLike, *, resume: bool = False, overwrite: bool = False,
                    kind: str) -> RunDir:
    """Check, create and lock the output folder of a run of ``kind``; call before any work.

    Args:
      path: the folder (created with its parents if missing).
      resume: continue the run of the same kind found there (error if there is none).
      overwrite: start afresh, removing the results of the run found there.
      kind: "optimize", "adapt", "sweep", ...: what this run is.
    Returns:
      an open :class:`RunDir` (holds the folder's lock until closed).
    Raises:
      OutputError naming the folder and the problem (see the module docstring).
    """
    if resume and overwrite:
        raise OutputError(f"{path}: --resume and --overwrite exclude each other "
                          "(continue the run, or start it afresh)")
    if not isinstance(kind, str) or not kind:
        raise ValueError(f"prepare_out_dir: kind must be a non-empty string, got {kind!r}")
    folder = Path(os.path.abspath(os.fspath(path)))
    _create_folder(folder)
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{folder}: output folder is not writable")
    lock = _Lock(folder, kind)  # also the real write test (root passes os.access everywhere)
    try:
        warnings: list[str] = []
        results = _existing_results(folder)
        previous = None
        if resume:
            previous = _run_to_resume(folder, kind, results)
        elif results:
            if not overwrite:
                raise OutputError(f"{folder}: already holds the results of another run "
                                  f"({', '.join(results[:6])}{', ...' if len(results) > 6 else ''}); "
                                  "use --resume to continue it, --overwrite to replace it, "
                                  "or choose another --out")
            _remove_old_results(folder, results, warnings)
        foreign = _foreign_files(folder, previous)
        if foreign and (overwrite or resume):
            warnings.append(f"{folder}: left alone files not written by jaxrace: "
                            f"{', '.join(foreign[:10])}{', ...' if len(foreign) > 10 else ''}")
        for p in folder.glob(f".*{_TMP_MARK}*"):  # temporary files of a killed run
            with contextlib.suppress(OSError):
                p.unlink()
        return RunDir(folder, kind, previous=previous, lock=lock, warnings=warnings)
    except BaseException:
        lock.release()
        raise


def _run_to_resume(folder: Path, kind: str, results: list[str]) -> dict:
    """The manifest of the run of ``kind`` in ``folder`` that ``resume`` continues;
    OutputError if there is none, it is unreadable or of another kind."""
    try:
        previous = read_manifest(folder)
    except OutputError as exc:
        raise OutputError(f"{exc}; cannot resume (use --overwrite to start afresh)") from None
    if previous is None:
        detail = (f" (it holds {', '.join(results)} but no {MANIFEST})" if results else "")
        raise OutputError(f"{folder}: no jaxrace run to resume{detail}; "
                          "run without --resume to start one")
    if previous.get("kind") != kind:
        raise OutputError(f"{folder}: holds a jaxrace {previous.get('kind')!r} run, not "
                          f"{kind!r}; cannot resume it (choose another --out)")
    return previous


def _remove_old_results(folder: Path, results: list[str], warnings: list[str]) -> None:
    """``overwrite``: remove the files the old manifest lists (inside the folder) and the
    known result files ``results``, with their companions; say so in ``warnings``."""
    try:
        old = read_manifest(folder)
    except OutputError as exc:
        old = None
        warnings.append(f"{exc}; removing the known result files only")
    listed = []
    if old is not None and isinstance(old.get("files"), list):
        for f in old["files"]:
            if _safe_relative(folder, f) is None:
                warnings.append(f"{folder / MANIFEST}: ignored entry {f!r} (outside the folder)")
            else:
                listed.append(f)
    removed = _remove_files(folder, listed + results)
    if removed:
        warnings.append(f"{folder}: removed the old results {', '.join(sorted(set(removed)))}")


def _foreign_files(folder: Path, previous: dict | None) -> list[str]:
    """Names in ``folder`` that jaxrace did not write: neither the lock, a result file, a
    temporary file nor one the previous run (``previous`` manifest) listed."""
    prev_files = (previous or {}).get("files")
    prev_files = {f for f in prev_files if isinstance(f, str)} if isinstance(prev_files, list) else set()
    # a folder counts as the run's when a file it listed lies inside it (sweep cells)
    prev_tops = prev_files | {f.split("/", 1)[0] for f in prev_files if "/" in f}
    return sorted(p.name for p in folder.iterdir()
                  if p.name != LOCK_FILE and p.name not in RESULT_FILES
                  and _TMP_MARK not in p.name and p.name not in prev_tops)
