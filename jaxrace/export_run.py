"""``export_run(run_dir, fmt, ds, out_dir)`` (behind ``jaxrace export``): resample a run's
NURBS every ``ds`` metres and write the files of ``jaxrace.formats`` for TUM-format readers,
f1tenth_gym and ForzaETH's race_stack. ``jaxrace.evaluate`` re-exports every name here.

The run folder holds ``nurbs.json`` (the raceline; required), ``track.csv`` (the
centerline the run used, jaxrace's centerline CSV in world coordinates; required),
``config.toml`` (limits; default Config if missing), ``summary.json`` (its
``lap_time_s`` is the lap time T the curve is timed at; else the NURBS' own T), and for
closed-loop runs ``constraint_map.npz`` (``M, V, origin (2,), resolution ()``, in the
frame of the NURBS; a split map's ``M_perp, V_perp`` are merged into one scale, the lower
of the two channels per node). The NURBS may be in the track's local frame (see
``_curve_frame``: ``"frame"`` in nurbs.json, else whichever frame puts it inside the
corridor); the exports are shifted to world.

Files (in ``out_dir``, default ``RUN_DIR/export``; world coordinates):
  tum: ``raceline_tum.csv`` (``formats.write_tum_csv``);
  f1tenth-gym: ``<track>_raceline.csv``: the same file under the name f1tenth_gym's
    ``Track.from_track_name`` reads (its ``Raceline.from_raceline_file`` parses the TUM
    layout with ``skip_rows=3``);
  forzaeth: ``global_waypoints.json`` and ``speed_scaling.yaml``;
  all: all of them;
  and with a constraint map, for every format: ``constraint_map.png/.yaml/.csv``.
"""
from __future__ import annotations

import hashlib
import json
import math
import uuid
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxrace import formats
from jaxrace import speed_profile as sp
from jaxrace.config import Config
from jaxrace.export import lap_time_of_samples
from jaxrace.io import FileFormatError
from jaxrace.raceline_geometry import (_limits, _sdf_at, lateral_offset, sample_nurbs, to_local,
                                       to_world, wall_distances)

EXPORT_FORMATS = ("tum", "forzaeth", "f1tenth-gym", "all")


class ExportError(FileFormatError):
    """A run folder cannot be exported: a file is missing or inconsistent (message names it)."""


class ExportResult(NamedTuple):
    """Files written by ``export_run`` and what they hold.

    Attributes: files: list of Paths; info: dict (lap times, points, frame, notes, ...).
    """

    files: list
    info: dict


def _curve_frame(nurbs_doc: dict, track, xy: np.ndarray):
    """How the run's curve maps to world: ("world" | "local", shift (2,) added to local points).

    A run's NURBS lives in the frame its optimiser planned in, which for tracks with a local
    frame is the track's. ``nurbs.json`` may say so itself (``"frame": "local"`` or
    ``"world"``); otherwise the interpretation under which more of the curve lies inside
    the corridor (then: the larger minimum clearance) wins. Both coincide for tracks
    without a local frame (or with ``origin_world = 0``), which are "world".
    """
    if not hasattr(track, "to_world"):
        return "world", np.zeros(2)
    shift = to_world(track, np.zeros((1, 2)))[0]
    declared = nurbs_doc.get("frame") if isinstance(nurbs_doc, dict) else None
    if declared in ("local", "world"):
        return declared, shift if declared == "local" else np.zeros(2)
    if not np.any(shift):
        return "world", np.zeros(2)
    as_local = _sdf_at(track, xy)
    as_world = _sdf_at(track, to_local(track, xy))
    score_local = (float(np.mean(as_local > 0)), float(as_local.min()))
    score_world = (float(np.mean(as_world > 0)), float(as_world.min()))
    return ("local", shift) if score_local > score_world else ("world", np.zeros(2))


def _read_json(path: Path, what: str) -> dict:
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ExportError(f"{path}: cannot read {what} ({exc})") from None
    if not isinstance(doc, dict):
        raise ExportError(f"{path}: {what} must be a JSON object")
    return doc


def _load_constraint_map(path: Path):
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("M", "V", "origin", "resolution") if k not in z.files]
            if missing:
                raise ExportError(f"{path}: missing array(s) {', '.join(missing)} "
                                  f"(expected M, V, origin (2,), resolution ())")
            M, V = np.asarray(z["M"], np.float64), np.asarray(z["V"], np.float64)
            if "M_perp" in z.files and "V_perp" in z.files:
                # a split map (adapt.limit_map = "split"): the exports carry one scale per
                # point, so they take the lower of the two channels (the safe one)
                M_perp = np.asarray(z["M_perp"], np.float64)
                if M_perp.shape == M.shape:
                    M = np.minimum(M, M_perp)
                    V = np.maximum(V, np.asarray(z["V_perp"], np.float64))
            origin = np.asarray(z["origin"], np.float64).reshape(-1)
            res = float(np.asarray(z["resolution"]).reshape(()))
    except (OSError, ValueError) as exc:
        if isinstance(exc, ExportError):
            raise
        raise ExportError(f"{path}: cannot read the constraint map ({exc})") from None
    if M.ndim != 2 or V.shape != M.shape or origin.shape != (2,) or not res > 0:
        raise ExportError(f"{path}: expected M, V (NX, NY) of one shape, origin (2,), resolution > 0; "
                          f"got {M.shape}, {V.shape}, {origin.shape}, {res}")
    if not (np.all(np.isfinite(M)) and np.all(np.isfinite(V)) and np.all(np.isfinite(origin))):
        raise ExportError(f"{path}: constraint map contains non-finite values")
    return M, V, origin, res


def _ggv(config: Config, m_along=None) -> str:
    from jaxrace import __version__

    v = config.vehicle
    text = (f"jaxrace {__version__} ggv: {getattr(v, 'limits', 'box')} a_par={v.a_par:g} "
            f"a_perp={v.a_perp:g} m/s^2 v_max={v.v_max:g} m/s")
    if m_along is not None:
        text += (f", scaled by the learnt constraint map (M {float(np.min(m_along)):.3f}-"
                 f"{float(np.max(m_along)):.3f} along the raceline)")
    return text


def export_run(run_dir, fmt: str = "all", ds: float = 0.1, out_dir=None, *,
               sector_scaling: str = "planned") -> ExportResult:
    """Export a run folder for TUM-format readers, f1tenth_gym and ForzaETH's race_stack
    (the folder's files and the files written: see the module's docstring).

    The raceline is resampled every ~``ds`` m (``sample_nurbs``) at T; its lap time is
    recomputed from the samples (``info["lap_time_samples_s"]``). ``d_right``/``d_left``:
    shortest distance of each raceline point to the track's right/left boundary polyline
    (as ForzaETH computes them); ``d_m``: signed offset from the centerline (left > 0).

    Args:
      sector_scaling: the speed_scaling.yaml sectors' ``scaling``: "planned" (1.0: the
        waypoint speeds of a closed-loop run were planned on the map already) or "map"
        (sqrt of the sector's min M); see ``formats.speed_scaling_sectors``.

    Returns:
      ExportResult(files, info).

    Raises:
      ExportError / TrackError / ConfigError (FileFormatError, ValueError) naming the file.
    """
    ds = _checked_request(fmt, ds)
    run = Path(run_dir)
    files_in = _read_run(run)
    T = _run_lap_time(files_in)
    track = files_in.track
    smp = sample_nurbs(files_in.theta, files_in.spec, T, ds)
    frame, shift, samples, world, local = _placed_samples(smp, files_in.nurbs_doc, track)
    length = float(smp.s[1] * len(smp.s))   # the curve's length: s_k = k length / m
    lap_samples = lap_time_of_samples(samples.s, samples.vx, length)
    d_right, d_left = wall_distances(local, track)
    d_m = lateral_offset(local, track.xy)
    cmap, m_along = _constraint_map_along(run, frame, shift, world)
    out = _out_folder(run, out_dir)
    ggv = _ggv(files_in.config, m_along)
    header_id = _header_id(files_in.nurbs_path, T)
    name = str(files_in.summary.get("track") or track.name)
    want = {"tum", "forzaeth", "f1tenth-gym"} if fmt == "all" else {fmt}
    try:
        written = _write_exports(want, out, name, samples, header_id, ggv, files_in, T,
                                 (d_m, d_right, d_left), m_along, cmap, sector_scaling)
    except OSError as exc:
        raise ExportError(f"{out}: cannot write the export ({exc})") from None
    except ValueError as exc:
        if isinstance(exc, FileFormatError):
            raise
        raise ExportError(f"{run}: cannot export ({exc})") from None
    sectors = written.sectors
    info = {"run": str(run), "out": str(out), "format": fmt, "track": name, "points": len(samples.s),
            "ds_m": length / len(samples.s), "length_m": length, "lap_time_s": T,
            "lap_time_nurbs_s": float(files_in.T_nurbs), "lap_time_samples_s": lap_samples,
            "max_speed_mps": float(np.max(samples.vx)), "frame": frame,
            "origin_world": shift.tolist(), "min_d_right_m": float(d_right.min()),
            "min_d_left_m": float(d_left.min()), "ggv": ggv, "header_id": header_id,
            "sectors": None if sectors is None else [s._asdict() for s in sectors],
            "constraint_map": written.cm_info, "notes": files_in.notes,
            "files": [str(f) for f in written.files]}
    return ExportResult(files=written.files, info=info)


class _RunFiles(NamedTuple):
    """What ``export_run`` reads from a run folder (``notes``: what it had to assume)."""

    theta: np.ndarray
    spec: object
    T_nurbs: float
    nurbs_doc: dict
    nurbs_path: Path
    track: object
    config: Config
    summary: dict
    notes: list


class _ExportFiles(NamedTuple):
    """What ``_write_exports`` wrote: the files, the ForzaETH sectors, the map's numbers."""

    files: list
    sectors: list | None
    cm_info: dict | None


def _checked_request(fmt: str, ds) -> float:
    """``ds`` as a float, once the format and the spacing are valid (ExportError if not)."""
    if fmt not in EXPORT_FORMATS:
        raise ExportError(f"--format: expected one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}")
    ds = float(ds)
    if not (math.isfinite(ds) and 0.001 <= ds <= 10.0):
        raise ExportError(f"--ds: expected a spacing between 0.001 and 10 m, got {ds}")
    return ds


def _read_run(run: Path) -> _RunFiles:
    """The run folder's NURBS, centerline, config and summary (ExportError naming a missing
    or unreadable file; a default Config and no summary are noted)."""
    from jaxrace import config as config_mod
    from jaxrace import nurbs
    from jaxrace.track import Track

    if not run.is_dir():
        raise ExportError(f"{run}: not a run folder (expected nurbs.json, track.csv, config.toml, "
                          f"summary.json)")
    notes = []
    nurbs_path = run / "nurbs.json"
    if not nurbs_path.is_file():
        raise ExportError(f"{nurbs_path}: file not found (the run's raceline)")
    try:
        theta, spec, T_nurbs = nurbs.from_json(nurbs_path)
    except nurbs.CurveFormatError as exc:
        raise ExportError(str(exc)) from None
    nurbs_doc = _read_json(nurbs_path, "nurbs.json")
    track_path = run / "track.csv"
    if not track_path.is_file():
        raise ExportError(f"{track_path}: file not found (the centerline the run used, "
                          f"'# x_m,y_m,w_tr_right_m,w_tr_left_m' in world coordinates)")
    track = Track.from_csv(track_path)
    cfg_path = run / "config.toml"
    if cfg_path.is_file():
        config = config_mod.load(cfg_path)
    else:
        config = Config()
        notes.append("no config.toml: default limits assumed")
    summary = {}
    if (run / "summary.json").is_file():
        summary = _read_json(run / "summary.json", "summary.json")
    else:
        notes.append("no summary.json: the lap time is the NURBS' own T")
    return _RunFiles(theta, spec, T_nurbs, nurbs_doc, nurbs_path, track, config, summary, notes)


def _run_lap_time(files_in: _RunFiles) -> float:
    """The lap time T the curve is timed at: the summary's ``lap_time_s``, else the NURBS'
    own T (noted in ``files_in.notes``); ExportError unless it is > 0."""
    summary, T_nurbs, notes = files_in.summary, files_in.T_nurbs, files_in.notes
    T = summary.get("lap_time_s")
    if isinstance(T, (int, float)) and not isinstance(T, bool) and math.isfinite(T) and T > 0:
        T = float(T)
        if abs(T - T_nurbs) > 1e-6 * max(T, 1.0):
            notes.append(f"summary lap time {T:.6f} s differs from the NURBS T {T_nurbs:.6f} s; "
                         f"the summary's is used")
    else:
        if summary:
            notes.append("summary.json has no finite lap_time_s: the NURBS' own T is used")
        T = float(T_nurbs)
    if not (math.isfinite(T) and T > 0):
        raise ExportError(f"{files_in.nurbs_path}: lap time T must be > 0, got {T}")
    return T


def _placed_samples(smp, nurbs_doc: dict, track):
    """The samples in world coordinates and the curve's frame: (frame, shift, samples in
    world, their points (K, 2) in world and in the track's frame)."""
    curve = np.column_stack([smp.x, smp.y])
    frame, shift = _curve_frame(nurbs_doc, track, curve)
    if frame == "local":
        local = curve
        world = curve + shift
    else:
        world = curve
        local = to_local(track, curve)
    samples = smp._replace(x=world[:, 0].copy(), y=world[:, 1].copy())
    return frame, shift, samples, world, local


def _out_folder(run: Path, out_dir) -> Path:
    """The output folder (default ``RUN_DIR/export``), made if missing."""
    out = Path(out_dir) if out_dir is not None else run / "export"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"{out}: cannot create the output folder ({exc})") from None
    return out


def _header_id(nurbs_path: Path, T: float) -> str:
    """The exports' id: a UUID of the NURBS file's bytes and the lap time."""
    digest = hashlib.sha256(nurbs_path.read_bytes() + repr(T).encode()).hexdigest()
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"jaxrace:{digest}"))


def _constraint_map_along(run: Path, frame: str, shift, world):
    """The run's learnt map in world coordinates, (M, V, origin, resolution), and M at the
    raceline's points; (None, None) without ``constraint_map.npz``."""
    cm_path = run / "constraint_map.npz"
    if not cm_path.is_file():
        return None, None
    from jaxrace.grid import bilinear

    M, V, origin, res = _load_constraint_map(cm_path)
    origin_world = origin + shift if frame == "local" else origin
    m_along = np.asarray(bilinear(M, origin_world, res, world), np.float64)
    return (M, V, origin_world, res), m_along


def _write_exports(want: set, out: Path, name: str, samples, header_id: str, ggv: str,
                   files_in: _RunFiles, T: float, offsets, m_along, cmap,
                   sector_scaling: str) -> _ExportFiles:
    """Write the formats in ``want`` (and the constraint map, if any) to ``out``;
    ``offsets``: (d_m, d_right, d_left) of the samples."""
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name) or "track"
    files = []
    if "tum" in want:
        files.append(formats.write_tum_csv(out / "raceline_tum.csv", samples, header_id, ggv))
    if "f1tenth-gym" in want:
        files.append(formats.write_tum_csv(out / f"{safe}_raceline.csv", samples, header_id, ggv))
    sectors = None
    if "forzaeth" in want:
        sectors = _write_forzaeth(out, samples, files_in, T, offsets, ggv, m_along,
                                  sector_scaling, files)
    cm_info = None
    if cmap is not None:
        written = formats.write_constraint_map(out, *cmap)
        files += [written["png"], written["yaml"], written["csv"]]
        cm_info = {"quantisation_step": written["scale"], "offset": written["offset"],
                   "M_along_min": float(m_along.min()), "M_along_max": float(m_along.max())}
    return _ExportFiles(files, sectors, cm_info)


def _write_forzaeth(out: Path, samples, files_in: _RunFiles, T: float, offsets, ggv: str,
                    m_along, sector_scaling: str, files: list):
    """``global_waypoints.json`` and ``speed_scaling.yaml`` (appended to ``files``); returns
    the speed-scaling sectors."""
    track = files_in.track
    d_m, d_right, d_left = offsets
    race = formats.Waypoints.from_samples(samples, d_m=d_m, d_right=d_right, d_left=d_left)
    centre = _centerline_waypoints(track, files_in.config)
    info_str = (f"jaxrace raceline lap time: {T:.4f}s; maximum speed: "
                f"{float(np.max(samples.vx)):.4f}m/s; {ggv}; ")
    files.append(formats.write_forzaeth_json(
        out / "global_waypoints.json", race, centre, to_world(track, track.right_boundary),
        to_world(track, track.left_boundary), T, info_str))
    m_sec = m_along if m_along is not None else np.ones(len(samples.s))
    sectors = formats.speed_scaling_sectors(m_sec, samples.s, scaling=sector_scaling)
    comment = ("jaxrace: sectors where the learnt constraint map M along the raceline "
               "departs from 1 (|M - 1| > 0.05)" if m_along is not None else
               "jaxrace: no constraint map in this run: one sector")
    comment += ("\nscaling 1.0: the waypoint speeds already follow the map"
                if sector_scaling == "planned" else "\nscaling: sqrt(min M) of each sector")
    files.append(formats.write_speed_scaling_yaml(out / "speed_scaling.yaml", sectors,
                                                  comment=comment))
    return sectors


def _centerline_waypoints(track, config: Config) -> "formats.Waypoints":
    """The track's centerline as ForzaETH centerline waypoints (world frame): widths as
    d_right/d_left, heading, curvature, and its time-optimal speed under the limits."""
    xy = np.asarray(track.xy, np.float64)
    heading = np.arctan2(track.tangent[:, 1], track.tangent[:, 0])
    try:
        path = sp.closed_path(xy)
        prof = sp.speed_profile(path.ds, path.kappa, _limits(config))
        v, ax = prof.v, prof.ax
    except (ValueError, RuntimeError):
        v = ax = None
    w = to_world(track, xy)
    return formats.Waypoints.build(w[:, 0], w[:, 1], s=track.s, psi=formats.wrap_angle(heading),
                                   kappa=track.curvature, vx=v, ax=ax,
                                   d_right=track.w_right, d_left=track.w_left)
