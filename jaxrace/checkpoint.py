"""Checkpoints that carry their identity and never unpickle.

A checkpoint is an ``.npz`` archive of plain arrays (numbers, booleans, strings) plus one
more member, ``__jaxrace_identity__``: the UTF-8 bytes of a JSON object saying what run the
arrays belong to::

    {"format_version": 1, "kind": "optimize", "track_fingerprint": "3f2a...",
     "track_name": "oval", "config": {"optimizer.n_control": 24, ...},
     "shapes": {"theta": [96], ...}, "jaxrace_version": "0.1.0", "saved": "2026-..."}

:func:`load` reads it with ``allow_pickle=False`` after checking every member's header
(no object dtype, declared size within the member's size), so a crafted file can neither
run code nor make the reader allocate more memory than the file holds. It compares the
identity with what the resuming run expects and names every field that differs.

:func:`save` writes ``PATH.new`` (fsynced), keeps the current checkpoint as ``PATH.prev``
(a hard link, else a copy) and renames ``PATH.new`` over ``PATH``: a crash at any moment
leaves a loadable ``PATH`` (old or new), and a damaged ``PATH`` falls back to ``PATH.prev``
with a warning.

Identity helpers: :func:`track_fingerprint` (geometry of a Track), :func:`config_identity`
(the config without the keys that only change the budget, :data:`BUDGET_KEYS`),
:func:`fingerprint` (any arrays, e.g. a friction field).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import struct
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_VERSION = 1
IDENTITY_KEY = "__jaxrace_identity__"
MAX_MEMBERS = 100_000
MAX_BYTES = 1 << 34
"""Largest total uncompressed size load() accepts (16 GiB): a crafted archive cannot make it
read more than that."""
INFORMATIONAL = frozenset({"track_name", "jaxrace_version", "saved", "note", "scenario_name"})
"""Identity fields shown in messages but never compared (names, versions, times)."""

BUDGET_KEYS: dict[str, tuple[str, ...]] = {
    # a static run continues with more generations or polish; block only sets how often
    # progress/checkpoints happen (generation g always samples with fold_in(key, g))
    "optimize": ("optimizer.generations", "optimizer.block", "optimizer.polish_steps",
                 "optimizer.nlp_refine", "optimizer.nlp_rounds", "optimizer.nlp_per_span"),
    # the closed loop continues with more laps; the static phase (optimizer.*) is done and
    # every lap so far used generations_per_lap / polish_steps, so those must match
    "adapt": ("adapt.laps", "optimizer.block"),
    "sweep": ("adapt.laps", "optimizer.block"),
}
"""Per run kind, the ``section.key`` config entries a resumed run may change: they only set
how long it runs (resuming with more generations or laps is the point of resuming)."""

_READ_ERRORS = (zipfile.BadZipFile, zlib.error, ValueError, EOFError, OSError, KeyError,
                struct.error, NotImplementedError, RuntimeError, MemoryError, OverflowError,
                TypeError, IndexError)


class CheckpointError(ValueError):
    """A checkpoint is unreadable, damaged, or belongs to another run; the message names the
    file and the problem (for another run: each field that differs)."""


# ----------------------------------------------------------------------------- identity

def fingerprint(*arrays, extra: Any = None, length: int = 16) -> str:
    """sha256 (first ``length`` hex digits) over arrays (as float64, C order, with their
    shapes) and an optional JSON-able ``extra``."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    if extra is not None:
        h.update(json.dumps(extra, sort_keys=True, allow_nan=False).encode())
    return h.hexdigest()[:length]


def track_fingerprint(track) -> str:
    """16 hex digits of sha256 over a Track's centerline xy, widths (w_right, w_left), sdf
    grid (float64, C order) and sdf origin / resolution: equal exactly when the geometry
    the optimiser sees is equal (the name and the source path do not count)."""
    return fingerprint(track.xy, track.w_right, track.w_left, track.sdf, track.sdf_origin,
                       np.asarray([float(track.sdf_resolution)]))


def flatten(d: dict, prefix: str = "") -> dict:
    """Nested ``{a: {b: v}}`` -> flat ``{"a.b": v}`` (config sections and keys)."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def config_identity(config, kind: str = "optimize") -> dict:
    """Flat ``{"section.key": value}`` of a ``jaxrace.config.Config`` (or its ``to_dict``)
    without :data:`BUDGET_KEYS` ``[kind]``: what must match for a checkpoint to be resumed."""
    from jaxrace import config as config_mod

    if kind not in BUDGET_KEYS:
        raise ValueError(f"config_identity: unknown run kind {kind!r} (known: {', '.join(BUDGET_KEYS)})")
    data = config if isinstance(config, dict) else config_mod.to_dict(config)
    flat = flatten(data)
    return {k: v for k, v in sorted(flat.items()) if k not in BUDGET_KEYS[kind]}


def identity(kind: str, *, track=None, config=None, **extra) -> dict:
    """Convenience: ``{"format_version", "kind", "track_fingerprint", "track_name", "config",
    **extra}`` for ``save`` and (the same call on the resuming side) ``load``'s ``expect``.
    ``extra`` holds whatever else fixes the run and is not in the config (seed, ``explore``,
    ``friction_fingerprint=grid_fingerprint(friction)``, ``scenario_name``, ...)."""
    ident: dict[str, Any] = {"format_version": FORMAT_VERSION, "kind": kind}
    if track is not None:
        ident["track_fingerprint"] = track_fingerprint(track)
        ident["track_name"] = str(getattr(track, "name", ""))
    if config is not None:
        ident["config"] = config_identity(config, kind)
    ident.update(extra)
    return ident


def grid_fingerprint(grid) -> str:
    """Fingerprint of a ``jaxrace.grid.Grid`` (values, origin, resolution), e.g. the friction
    field of a scenario, so a closed loop never resumes on other grip than it started on."""
    return fingerprint(np.asarray(grid.values), np.asarray(grid.origin),
                       np.asarray(grid.resolution).reshape(-1))


def _short(v: Any, n: int = 60) -> str:
    s = json.dumps(v) if not isinstance(v, str) else repr(v)
    return s if len(s) <= n else s[: n - 3] + "..."


def _dict_diff(field: str, have: dict, want: dict, keys=None) -> list[str]:
    keys = sorted(set(have) | set(want)) if keys is None else sorted(keys)
    parts = []
    for k in keys:
        if k not in have:
            parts.append(f"{k} (missing in the checkpoint; this run {_short(want[k])})")
        elif k not in want:
            parts.append(f"{k} (checkpoint {_short(have[k])}; not in this run)")
        elif _normal(have[k]) != _normal(want[k]):
            parts.append(f"{k}: checkpoint {_short(have[k])}, this run {_short(want[k])}")
    return [f"{field}: {'; '.join(parts)}"] if parts else []


def _normal(v: Any) -> Any:
    """Compare as JSON sees it (tuples = lists, 1 == 1.0)."""
    return json.loads(json.dumps(v, allow_nan=False, sort_keys=True, default=str))


def write_run_identity(run, ident: dict, flag: str = "--resume", there: str = "run",
                       other: str = "problem", hint: str = "") -> None:
    """Write ``identity.json`` into the run folder ``run`` (an ``outputs.RunDir``); when the
    folder was resumed and holds another identity, raise CheckpointError naming each field
    that differs: ``"<folder>: <flag>: the <there> there is another <other>: ...<hint>"``."""
    if run.resumed and run.file("identity.json").is_file():
        have = json.loads(run.file("identity.json").read_text())
        diff = identity_differences(have, ident)
        if diff:
            raise CheckpointError(f"{run.path}: {flag}: the {there} there is another {other}: "
                                  + "; ".join(diff) + hint)
    run.write_json("identity.json", ident)


def open_run_dir(folder, kind: str, ident: dict, *, resume: bool, overwrite: bool = False,
                 flag: str = "--resume", hint: str = ""):
    """The run's output folder, checked and locked before any work (``outputs.prepare_out_dir``),
    with its ``identity.json`` (``write_run_identity``); closed as failed if that refuses it."""
    from jaxrace.outputs import prepare_out_dir

    run = prepare_out_dir(folder, resume=resume, overwrite=overwrite, kind=kind)
    try:
        write_run_identity(run, ident, flag=flag, hint=hint)
    except BaseException:
        run.close("failed")
        raise
    return run


def identity_differences(have: dict, expect: dict) -> list[str]:
    """Human lines naming each identity field that differs (``expect``'s fields, less the
    informational ones; ``shapes`` compares only the arrays ``expect`` names)."""
    out = []
    for key in expect:
        if key in INFORMATIONAL:
            continue
        want = expect[key]
        if key not in have:
            out.append(f"{key}: missing in the checkpoint (this run: {_short(want)})")
            continue
        got = have[key]
        if key == "track_fingerprint":
            if got != want:
                hn = f" ({have['track_name']})" if have.get("track_name") else ""
                wn = f" ({expect['track_name']})" if expect.get("track_name") else ""
                out.append(f"track: checkpoint is for track fingerprint {got}{hn}, this run is {want}{wn}")
        elif key == "shapes" and isinstance(got, dict) and isinstance(want, dict):
            out += _dict_diff("shapes", got, want, keys=want.keys())
        elif isinstance(got, dict) and isinstance(want, dict):
            out += _dict_diff(key, got, want)
        elif _normal(got) != _normal(want):
            out.append(f"{key}: checkpoint {_short(got)}, this run {_short(want)}")
    return out


# ----------------------------------------------------------------------------- save

def _plain_arrays(arrays: dict, path: Path) -> dict[str, np.ndarray]:
    if not isinstance(arrays, dict):
        raise CheckpointError(f"{path}: arrays must be a dict of name -> array")
    out = {}
    for name, value in arrays.items():
        if not isinstance(name, str) or not name or name == IDENTITY_KEY or "/" in name:
            raise CheckpointError(f"{path}: bad array name {name!r}")
        try:
            arr = np.asarray(value)
        except Exception as exc:  # ragged lists and the like
            raise CheckpointError(f"{path}: array {name!r} is not a plain array ({exc})") from None
        if arr.dtype.kind not in "biufcUS" or arr.dtype.hasobject:
            raise CheckpointError(f"{path}: array {name!r} has dtype {arr.dtype}; checkpoints hold "
                                  "only numbers, booleans and strings (objects would need pickle)")
        out[name] = arr
    return out


def _fsync(path: Path) -> None:
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def save(path, arrays: dict, identity: dict) -> Path:
    """Write a checkpoint: ``arrays`` (plain numeric/bool/str arrays; object arrays are
    refused) and ``identity`` (JSON object; ``shapes`` of all arrays and ``format_version``
    are filled in). The previous checkpoint is kept as ``PATH.prev``. Returns ``PATH``.

    Raises CheckpointError (bad arrays or identity, or the file cannot be written)."""
    from jaxrace.outputs import strict_json

    path = Path(path)
    plain = _plain_arrays(arrays, path)
    if not isinstance(identity, dict):
        raise CheckpointError(f"{path}: identity must be a dict")
    ident = dict(identity)
    ident.setdefault("format_version", FORMAT_VERSION)
    ident["shapes"] = {k: list(v.shape) for k, v in plain.items()}
    ident.setdefault("dtypes", {k: v.dtype.str for k, v in plain.items()})
    try:
        from jaxrace import __version__
        ident.setdefault("jaxrace_version", __version__)
    except ImportError:  # pragma: no cover
        pass
    try:
        blob = json.dumps(strict_json(ident), allow_nan=False, sort_keys=True).encode("utf-8")
    except TypeError as exc:
        raise CheckpointError(f"{path}: identity is not JSON ({exc})") from None
    new = path.with_name(path.name + ".new")
    prev = path.with_name(path.name + ".prev")
    try:
        with open(new, "wb") as fh:
            np.savez(fh, **plain, **{IDENTITY_KEY: np.frombuffer(blob, dtype=np.uint8)})
            fh.flush()
            os.fsync(fh.fileno())
        if path.is_file():
            # PATH stays in place (old content) until the final rename: never a moment without it
            tmp_prev = path.with_name(path.name + ".prev.tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp_prev.unlink()
            try:
                os.link(path, tmp_prev)
            except OSError:
                shutil.copyfile(path, tmp_prev)
            os.replace(tmp_prev, prev)
        os.replace(new, path)
        _fsync_dir(path.parent)
    except OSError as exc:
        with contextlib.suppress(OSError):
            new.unlink()
        raise CheckpointError(f"{path}: cannot write the checkpoint ({exc.strerror or exc})") from None
    return path


# ----------------------------------------------------------------------------- load

def _check_members(path: Path) -> None:
    """Open ``path`` as a zip and check every member's .npy header before numpy reads it."""
    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
        if len(infos) > MAX_MEMBERS:
            raise CheckpointError(f"{path}: {len(infos)} archive members; not a jaxrace checkpoint")
        total = sum(i.file_size for i in infos)
        if total > MAX_BYTES:
            raise CheckpointError(f"{path}: archive unpacks to {total} bytes (more than {MAX_BYTES})")
        for info in infos:
            if not info.filename.endswith(".npy"):
                raise CheckpointError(f"{path}: member {info.filename!r} is not an array")
            with zf.open(info) as fh:
                version = np.lib.format.read_magic(fh)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                elif version in ((2, 0), (3, 0)):
                    shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
                else:
                    raise CheckpointError(f"{path}: member {info.filename!r} has .npy version {version}")
            if dtype.hasobject or dtype.kind not in "biufcUS":
                raise CheckpointError(f"{path}: array {info.filename[:-4]!r} has dtype {dtype} "
                                      "(object arrays are never unpickled)")
            count = 1
            for n in shape:
                count *= int(n)
            if count * dtype.itemsize > info.file_size:
                raise CheckpointError(f"{path}: array {info.filename[:-4]!r} declares {shape} "
                                      f"{dtype} but its member holds {info.file_size} bytes (truncated?)")


def _read(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """Arrays and identity of one file; CheckpointError on anything wrong with it."""
    if not path.exists():
        raise CheckpointError(f"{path}: no checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a file")
    try:
        _check_members(path)
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):  # pragma: no cover - zip checked above
                raise CheckpointError(f"{path}: not an npz archive")
            arrays = {k: np.array(z[k]) for k in z.files}
    except CheckpointError:
        raise
    except _READ_ERRORS as exc:
        raise CheckpointError(f"{path}: damaged or not a checkpoint ({type(exc).__name__}: "
                              f"{str(exc)[:200]})") from None
    blob = arrays.pop(IDENTITY_KEY, None)
    if blob is None:
        raise CheckpointError(f"{path}: no identity record (written by an older jaxrace or "
                              "not a jaxrace checkpoint); start the run afresh")
    try:
        if blob.dtype != np.uint8 or blob.ndim != 1:
            raise ValueError(f"identity stored as {blob.dtype} {blob.shape}")
        ident = json.loads(blob.tobytes().decode("utf-8"))
        if not isinstance(ident, dict):
            raise ValueError("identity is not a JSON object")
    except (ValueError, RecursionError) as exc:
        raise CheckpointError(f"{path}: damaged identity record ({exc})") from None
    shapes = ident.get("shapes")
    if not isinstance(shapes, dict):
        raise CheckpointError(f"{path}: identity record has no array shapes")
    actual = {k: list(v.shape) for k, v in arrays.items()}
    if actual != {k: list(v) if isinstance(v, list) else v for k, v in shapes.items()}:
        missing = sorted(set(shapes) - set(actual))
        raise CheckpointError(f"{path}: arrays do not match the identity record"
                              + (f" (missing {', '.join(missing[:5])})" if missing else ""))
    version = ident.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version!r}; this jaxrace reads "
                              f"up to {FORMAT_VERSION} (upgrade jaxrace or start afresh)")
    return arrays, ident


def exists(path) -> bool:
    """True if a checkpoint (``PATH`` or its fallback ``PATH.prev``) is there to resume."""
    path = Path(path)
    return path.is_file() or path.with_name(path.name + ".prev").is_file()


def load(path, expect: dict | None) -> tuple[dict[str, np.ndarray], dict]:
    """Read a checkpoint written by :func:`save` -> ``(arrays, identity)``.

    Never unpickles (``allow_pickle=False``; object arrays are refused before numpy reads
    them). If ``PATH`` is missing or damaged and ``PATH.prev`` is good, that one is loaded
    with a ``warnings.warn`` saying so. ``expect`` (None: no check) is compared with the
    stored identity field by field (:func:`identity_differences`).

    Raises:
      CheckpointError naming the file and the problem: unreadable, damaged, truncated, not
      a checkpoint, or of another run (each differing field: kind, track, config keys, ...).
    """
    path = Path(path)
    prev = path.with_name(path.name + ".prev")
    try:
        arrays, ident = _read(path)
        used = path
    except CheckpointError as main_err:
        if not prev.is_file():
            raise
        try:
            arrays, ident = _read(prev)
        except CheckpointError as prev_err:
            raise CheckpointError(f"{main_err}; the previous checkpoint is no better: {prev_err}") from None
        used = prev
        warnings.warn(f"{main_err}; loaded the previous checkpoint {prev} instead "
                      "(the run resumes one block or lap earlier)", RuntimeWarning, stacklevel=2)
    if expect is not None:
        diffs = identity_differences(ident, expect)
        if diffs:
            raise CheckpointError(f"{used}: belongs to another run: " + "; ".join(diffs)
                                  + " (start afresh with --overwrite, or use another --out)")
    return arrays, ident
