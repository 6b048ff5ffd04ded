"""Strict JSON: results as plain JSON values that ``json.dumps(..., allow_nan=False)`` always
accepts, with non-finite floats written as null and named under ``"notes"``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any


def strict_json(obj: Any, notes: dict | None = None, _where: str = "") -> Any:
    """``obj`` as plain JSON values: ``json.dumps(result, allow_nan=False)`` always succeeds.

    Floats that JSON cannot hold (NaN, +-Infinity) become ``None``; if ``notes`` is a dict,
    ``notes[path] = "NaN"`` / ``"Infinity"`` / ``"-Infinity"`` records each one (path like
    ``laps[3].max_e_hat``), so a reader can tell "not measured" from "not finite".
    numpy scalars and arrays become Python numbers and lists, tuples and sets lists,
    ``pathlib`` paths strings, dict keys strings; NamedTuples become dicts of their fields.
    Anything else raises TypeError naming the path.
    """
    def where(key) -> str:
        if isinstance(key, int):
            return f"{_where}[{key}]"
        return f"{_where}.{key}" if _where else str(key)

    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        if math.isfinite(obj):
            return float(obj)
        if notes is not None:
            notes[_where or "value"] = "NaN" if math.isnan(obj) else ("Infinity" if obj > 0 else "-Infinity")
        return None
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, dict):
        return {str(k): strict_json(v, notes, where(str(k))) for k, v in obj.items()}
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):  # NamedTuple
        return {k: strict_json(v, notes, where(k)) for k, v in zip(obj._fields, obj)}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v, notes, where(i)) for i, v in enumerate(obj)]
    if isinstance(obj, (set, frozenset)):
        return [strict_json(v, notes, where(i)) for i, v in enumerate(sorted(obj, key=repr))]
    try:  # numpy (and JAX, via __array__) without importing them here
        import numpy as np
    except ImportError:  # pragma: no cover
        np = None
    if np is not None:
        if isinstance(obj, np.generic):
            return strict_json(obj.item(), notes, _where)
        if isinstance(obj, np.ndarray) or hasattr(obj, "__array__"):
            arr = np.asarray(obj)
            if arr.dtype.kind in "biufcUS":
                return strict_json(arr.tolist(), notes, _where)
    raise TypeError(f"strict_json: {_where or 'value'}: cannot store a {type(obj).__name__} in JSON")


def dumps_strict(obj: Any, notes: dict | None = None, *, indent: int | None = 2) -> str:
    """JSON text of ``strict_json(obj)``; if non-finite floats were found and ``obj`` is a dict,
    they are listed under its ``"notes"`` key (merged with ``notes`` given by the caller:
    ``{"wall_time_s": "not measured: resumed run"}`` records why a value is null)."""
    found: dict = {}
    data = strict_json(obj, found)
    extra = dict(strict_json(notes or {}))
    extra.update({k: f"{v} (not representable in JSON; written as null)" for k, v in found.items()})
    if extra:
        if isinstance(data, dict):
            old = data.get("notes")
            data["notes"] = {**old, **extra} if isinstance(old, dict) else extra
        else:
            data = {"value": data, "notes": extra}
    return json.dumps(data, indent=indent, allow_nan=False) + "\n"
