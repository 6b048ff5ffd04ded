"""The app's state outside the jobs: workspace, loaded tracks, the editor's curve, scenarios.

Everything here is plain Python called from the HTTP handlers (``jaxrace.app.server``) and
the job threads (``jaxrace.app.jobs``); it returns JSON-ready dicts and raises
:class:`AppError` with the message the page shows. The friction scenarios are
``jaxrace.app.scenario_io`` (its names are importable from here).

Workspace layout (``--out``, default ``out/app``)::

    out/app/uploads/u1/my_map.yaml      an upload: folder named by the server, file names
    out/app/uploads/u1/my_map.png       reduced to [A-Za-z0-9._-] (``safe_name``)
    out/app/optimize-oval-001/          a job: the same files as ``jaxrace optimize --out``
    out/app/adapt-oval-002/             ... as ``jaxrace adapt --out``

Coordinates on the page are the track's local frame (``Track.xy``; the world frame for
every track within 1 km of its origin); scenario patches are in the frame
``scenarios.friction_field`` reads them in.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import re
import threading
import tomllib  # noqa: F401  (importable from here, as before the split)
import unicodedata
import warnings
from pathlib import Path

import numpy as np

# the scenarios (re-exported: the handlers and the jobs use them as ``studio.<name>``)
from jaxrace.app.scenario_io import (_toml, builtin_scenario_data, checked_scenario,  # noqa: F401
                                     parse_scenario_text, resolved_patches, scenario_choices,
                                     scenario_json, scenario_table, scenario_toml)

#: Largest upload (all files of one request together) [bytes].
MAX_UPLOAD_BYTES = 20 * 1024 * 1024
#: Longest file name kept from an upload.
MAX_NAME_LENGTH = 100
TRACK_SUFFIXES = (".csv", ".yaml", ".yml", ".png", ".pgm")
SCENARIO_SUFFIXES = (".toml", ".yaml", ".yml")
#: Samples of the raceline drawn on the page.
VIEW_SAMPLES = 400
#: Most points of a path (executed lap, reference) sent to the page.
PATH_POINTS = 800
#: RacelineProblems kept per track (one per config the page ran or drew with).
PROBLEM_CACHE = 8


class AppError(Exception):
    """A request the app refuses; ``str(err)`` is shown in the page, ``status`` is the HTTP code."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = int(status)


# ----------------------------------------------------------------------------- names and paths

def safe_name(name, suffixes) -> str:
    """A plain file name from an uploaded name: the last path component (``/`` or ``\\``),
    NFKC-normalised, every character outside ``[A-Za-z0-9._-]`` replaced by ``_``, no
    leading dots, at most ``MAX_NAME_LENGTH`` characters, ending in one of ``suffixes``.

    Raises AppError for a name that is empty afterwards or has another suffix.
    """
    raw = str(name or "")
    base = re.split(r"[\\/]", unicodedata.normalize("NFKC", raw))[-1]
    base = re.sub(r"[^A-Za-z0-9._-]", "_", base).lstrip(".")
    if len(base) > MAX_NAME_LENGTH:
        stem, dot, suffix = base.rpartition(".")
        base = stem[:MAX_NAME_LENGTH - len(suffix) - 1] + dot + suffix if dot else base[:MAX_NAME_LENGTH]
    suffix = Path(base).suffix.lower()
    if not base or not Path(base).stem.strip("._-") or suffix not in suffixes:
        raise AppError(f"{raw[:80]!r}: expected a file named *{', *'.join(suffixes)}")
    return base


def inside(root: Path, *parts: str) -> Path:
    """``root / parts`` resolved, refused (AppError 400) unless it stays inside ``root``."""
    root = Path(root).resolve()
    path = root.joinpath(*parts).resolve()
    if path != root and root not in path.parents:
        raise AppError(f"{'/'.join(parts)!r}: not a name inside the workspace")
    return path


class Workspace:
    """The folder the app writes to: ``uploads/`` and one folder per job."""

    def __init__(self, root):
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "uploads").mkdir(exist_ok=True)
        self._lock = threading.Lock()

    def new_upload_dir(self) -> tuple[str, Path]:
        """A fresh ``uploads/u<N>`` folder (N above every existing one): (id, path)."""
        with self._lock:
            base = self.root / "uploads"
            used = [int(m.group(1)) for p in base.iterdir() if (m := re.fullmatch(r"u(\d+)", p.name))]
            n = max(used, default=0) + 1
            path = base / f"u{n}"
            path.mkdir()
            return f"u{n}", path

    def new_job_dir(self, kind: str, slot_id: str) -> tuple[str, Path]:
        """A fresh job folder ``<kind>-<slot>-<NNN>`` (NNN above every job of the workspace)."""
        with self._lock:
            used = [int(m.group(1)) for p in self.root.iterdir()
                    if (m := re.fullmatch(r"[a-z]+-.+-(\d{3,})", p.name))]
            n = max(used, default=0) + 1
            job_id = f"{kind}-{slot_id}-{n:03d}"
            path = self.root / job_id
            path.mkdir()
            return job_id, path


# ----------------------------------------------------------------------------- JSON helpers

def rounded(a, digits: int = 4) -> list:
    """A float array as nested lists rounded to ``digits`` decimals (non-finite -> None)."""
    a = np.round(np.asarray(a, dtype=np.float64), digits)
    out = a.tolist()
    if not np.all(np.isfinite(a)):
        from jaxrace.export import strict_json
        out = strict_json(out)
    return out


def thin(xy, most: int = PATH_POINTS) -> np.ndarray:
    """At most ``most`` evenly spaced rows of ``xy`` (the last one kept)."""
    xy = np.asarray(xy)
    if len(xy) <= most:
        return xy
    idx = np.unique(np.linspace(0, len(xy) - 1, most).round().astype(int))
    return xy[idx]


def finite(x) -> float | None:
    """float(x), or None when it is not finite (JSON null)."""
    x = float(x)
    return x if math.isfinite(x) else None


# ----------------------------------------------------------------------------- tracks

def transformed(track, reverse: bool, start):
    """A CSV or built-in track driven the other way and/or started at another point.

    ``reverse``: the centerline in reverse order (widths swapped), its first point kept;
    ``start``: (x, y) local [m]: the nearest centerline point becomes the start. Built from
    the world coordinates with ``Track.from_arrays`` (the same checks as any track).
    """
    from jaxrace.track import Track

    if not reverse and start is None:
        return track
    xy = np.asarray(track.to_world(track.xy))
    wr, wl = np.asarray(track.w_right), np.asarray(track.w_left)
    notes = []
    if reverse:
        xy, wr, wl = (np.roll(a[::-1], 1, axis=0) for a in (xy, wl, wr))
        notes.append("reversed")
    if start is not None:
        k = int(np.argmin(np.linalg.norm(xy - track.to_world(np.asarray(start, float)), axis=1)))
        xy, wr, wl = (np.roll(a, -k, axis=0) for a in (xy, wr, wl))
        notes.append(f"start at point {k}")
    return Track.from_arrays(xy, wr, wl, name=track.name,
                             source=f"{track.source} ({', '.join(notes)})")


_LOAD_LOCK = threading.Lock()


def load_with_warnings(load):
    """``load()`` with its warnings collected: (result, list of messages)."""
    with _LOAD_LOCK, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = load()
    return result, [str(w.message) for w in caught]


@dataclasses.dataclass
class Curve:
    """The editor's raceline: parameters, their layout, where they came from, and the
    Config it is drawn and re-optimised with (``optimizer.n_control`` = ``spec.n_control``)."""

    theta: np.ndarray
    spec: object
    origin: str
    config: object


@dataclasses.dataclass(eq=False)
class TrackSlot:
    """A track the page has loaded: its source, direction and start, the Track, the curve.

    Attributes:
      id: the slot's name in URLs and job folders ("oval", "u3"): made by the server.
      kind: "builtin", "csv" or "map"; path: the workspace file (None for a built-in);
      label: what the page calls the source; reverse, start: direction and start point
      (local (x, y) [m] or None); track: the Track; notes: warnings of its loading;
      curve: the editor's Curve (None until a job ends or the first curve is asked for).
    """

    id: str
    kind: str
    label: str
    path: Path | None = None
    reverse: bool = False
    start: tuple | None = None
    track: object = None
    notes: list = dataclasses.field(default_factory=list)
    curve: Curve | None = None
    problems: dict = dataclasses.field(default_factory=dict)
    lock: threading.RLock = dataclasses.field(default_factory=threading.RLock)

    def load(self, reverse: bool | None = None, start="keep") -> None:
        """(Re)build the Track with the given direction and start (TrackError if invalid);
        the slot changes only if that succeeds. Resets the curve."""
        from jaxrace.track import Track

        reverse = self.reverse if reverse is None else bool(reverse)
        start = self.start if isinstance(start, str) else start
        if self.kind == "map":
            world = None if start is None else tuple(float(v) for v in self._to_world(start))
            track, notes = load_with_warnings(lambda: Track.from_map(
                self.path, reverse=reverse, start=world, name=self.path.stem))
        else:
            def build():
                base = Track.builtin(self.id) if self.kind == "builtin" else \
                    Track.from_csv(self.path, name=self.path.stem)
                return transformed(base, reverse, start)
            track, notes = load_with_warnings(build)
        with self.lock:
            self.track, self.notes, self.reverse, self.start = track, notes, reverse, start
            self.curve, self.problems = None, {}

    def _to_world(self, xy):
        return self.track.to_world(np.asarray(xy, float)) if self.track is not None else xy

    def problem(self, config):
        """The RacelineProblem of ``config`` on this slot's track (cached per config)."""
        from jaxrace.problem import RacelineProblem

        with self.lock:
            key = (id(self.track), config)
            if key not in self.problems:
                while len(self.problems) >= PROBLEM_CACHE:
                    self.problems.pop(next(iter(self.problems)))
                self.problems[key] = RacelineProblem.create(config, self.track)
            return self.problems[key]

    def to_json(self, geometry: bool = True) -> dict:
        t = self.track
        out = {"id": self.id, "kind": self.kind, "label": self.label, "name": t.name,
               "reverse": self.reverse, "start": None if self.start is None else list(self.start),
               "notes": list(self.notes), "can_reverse": True,
               "summary": _summary(t)}
        if geometry:
            out["geometry"] = track_geometry(t)
        return out


def _summary(track) -> dict:
    from jaxrace.export import strict_json
    info = track.summary()
    return strict_json({k: info[k] for k in ("name", "source", "points", "length_m", "width_min_m",
                                             "width_median_m", "width_max_m", "min_turn_radius_m",
                                             "direction", "origin_world_m")})


def track_geometry(track) -> dict:
    """What the page draws of a track: centerline, walls, start and direction (local frame)."""
    lo = np.minimum(track.left_boundary.min(0), track.right_boundary.min(0))
    hi = np.maximum(track.left_boundary.max(0), track.right_boundary.max(0))
    return {"xy": rounded(track.xy), "left": rounded(track.left_boundary),
            "right": rounded(track.right_boundary), "tangent0": rounded(track.tangent[0]),
            "s": rounded(track.s, 3), "length": float(track.length),
            "bounds": [rounded(lo), rounded(hi)]}


# ----------------------------------------------------------------------------- the curve's view

@functools.lru_cache(maxsize=16)
def _view_fn(spec, n_samples: int, combined: bool):
    import jax

    from jaxrace import nurbs, timing
    from jaxrace.problem import map_limits

    def view(theta, cmap, v_max, T):
        cs = nurbs.evaluate(theta, spec, n_samples)
        a_par, a_perp = map_limits(cmap, cs.c)
        prof = timing.profiles(cs.d1, cs.d2, a_par, a_perp, v_max, T=T, combined=combined)
        return cs.c, prof.v, prof.ratios.max(), nurbs.control_net(theta, spec).P

    return jax.jit(view)


def curve_view(problem, theta, spec=None, cmap=None) -> dict:
    """The raceline ``theta`` as the page draws it: VIEW_SAMPLES points coloured by speed,
    its control points, and its lap time and penalty at the optimiser's samples."""
    import jax.numpy as jnp

    from jaxrace.problem import terms, wide_dtype

    if spec is not None and spec != problem.spec:   # a refined curve (the IPOPT polish)
        problem = dataclasses.replace(problem, spec=spec)
    spec = problem.spec
    cmap = problem.cmap if cmap is None else cmap
    theta = np.asarray(theta, dtype=np.float64)
    t = terms(problem, theta, cmap)
    wide = wide_dtype()
    c, v, ratio, P = _view_fn(spec, VIEW_SAMPLES, problem.combined)(
        jnp.asarray(theta, wide), jax_tree_cast(cmap, wide),
        jnp.asarray(problem.config.vehicle.v_max, wide), jnp.asarray(t["T"], wide))
    return {"xy": rounded(c), "v": rounded(v, 3), "P": rounded(P), "n_control": spec.n_control,
            "lap_time": finite(t["T"]), "cost": finite(t["cost"]),
            "penalty": finite(t["cost"] - t["T"]), "max_ratio": finite(ratio),
            "v_min": finite(np.min(v)), "v_max": finite(np.max(v))}


def jax_tree_cast(tree, dtype):
    import jax
    import jax.numpy as jnp
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), tree)


def limits_json(config) -> dict:
    """The planner's limits the page lists beside the result."""
    v = config.vehicle
    return {"v_max": v.v_max, "a_par": v.a_par, "a_perp": v.a_perp, "margin": v.margin,
            "kappa_max": round(v.kappa_max, 4), "limits": v.limits}
