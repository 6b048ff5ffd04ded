"""The oracle of a sweep cell: the minimum-time OCP on the scenario's true friction.

``baselines.mintime`` with ``Limits(v_max, a_par_max=g, a_perp_max=g, friction="ellipse")``
and ``scale`` = the friction field: a point mass on a friction circle of radius ``mu(x) g``
at its position, the walls less the planner's margin (or the plant's, ``oracle_margin``)
and the steering limit (``kappa_steer``: no planner reserve). That is the physical limit the closed loop learns toward (the planner
starts from the nominal 5 / 7 m/s^2 box or ellipse and the map M scales it towards
``mu g``); the car's own limits (tyre saturation knee, drive limit) make the gap of even a
perfect loop a few percent.

How the friction enters (``method`` in the result):

- ``uniform``: a field with one value is a scalar scale (exact);
- ``grid``: otherwise the field itself (bilinear in the car's position, as the simulator
  reads it), with at most ``GRID_MAX_ITER`` IPOPT iterations: the kinks of the bilinear
  interpolant at a patch's edge often keep IPOPT from converging (two_patches on oval
  and kidney hit 3000 iterations without);
- ``centerline``: if that fails, the field sampled at the centerline point of each node
  (the patches are circles around the centerline's apexes, so this is close, but not the
  car's position: the OCP may cut a patch's edge the car would feel).

One solve per (track, scenario) (seconds to a minute), cached in the sweep folder as
``oracle/<track>/<scenario>.json`` with an identity (track and friction fingerprints, the
limits, margin, step, walls): a resumed or repeated sweep into the same folder reuses it.
"""
from __future__ import annotations

import math
import time

import numpy as np

#: Gravity [m/s^2] (the friction circle's radius is mu g).
G = 9.81
#: IPOPT iterations of the solve on the friction grid before the centerline fallback.
GRID_MAX_ITER = 400


#: ``oracle_margin``: the planner's wall margin (``vehicle.margin``, the corridor the raceline
#: has), or the plant's: half the car's width (``sim.width / 2``), the closest the centre can
#: come to a wall without a crash, so that the OCP is a lower bound of any lap the car drives.
ORACLE_MARGINS = ("planner", "plant")


def margin_of(config, which: str = "planner") -> float:
    """The oracle's wall margin [m] for ``which`` in ``ORACLE_MARGINS``."""
    if which not in ORACLE_MARGINS:
        raise ValueError(f"oracle margin must be one of {ORACLE_MARGINS}, got {which!r}")
    return float(config.vehicle.margin if which == "planner" else 0.5 * config.sim.width)


def describe(config, margin: str = "planner", walls: str = "widths") -> str:
    """The oracle's corridor in words, for a summary's footnote."""
    who = "the planner" if margin == "planner" else "the plant"
    corridor = "the track's widths" if walls == "widths" else "the map's sdf"
    return f"{who}'s margin {margin_of(config, margin):.3f} m, from {corridor}"


def identity(track, friction, config, step: float, walls: str, margin: str = "planner") -> dict:
    """What an oracle depends on (the cache key)."""
    from jaxrace import checkpoint

    v = config.vehicle
    return {"track_fingerprint": checkpoint.track_fingerprint(track),
            "friction_fingerprint": checkpoint.grid_fingerprint(friction),
            "v_max": float(v.v_max), "g": G, "margin": margin_of(config, margin),
            "kappa_max": float(v.kappa_steer), "step": float(step), "walls": str(walls),
            "grid_max_iter": GRID_MAX_ITER}


def solve(track, friction, config, step: float = 0.2, walls: str = "widths",
          margin: str = "planner") -> dict:
    """Minimum lap time of the scenario: ``{"lap_time_s", "method", "status", "iterations",
    "solve_time_s", "error"}`` (``lap_time_s`` None and ``error`` set if IPOPT fails);
    ``margin``: "planner" or "plant" (``ORACLE_MARGINS``)."""
    from jaxrace.baselines.mintime import mintime
    from jaxrace.baselines.speed_profile import Limits
    from jaxrace.grid import Grid

    v = config.vehicle
    values = np.asarray(friction.values, float)
    grid = Grid(values, np.asarray(friction.origin, float), float(np.asarray(friction.resolution)))
    limits = Limits(v_max=v.v_max, a_par_max=G, a_perp_max=G, friction="ellipse")
    t0 = time.perf_counter()
    attempts = [("uniform", float(values.flat[0]), {})] if np.ptp(values) == 0 else \
        [("grid", grid, {"max_iter": GRID_MAX_ITER}), ("centerline", _along_centerline(grid, track), {})]
    errors = []
    for method, scale, extra in attempts:
        try:
            res = mintime(track, limits, margin_of(config, margin), step=step, scale=scale,
                          walls=walls, kappa_max=v.kappa_steer, **extra)
        except (RuntimeError, ValueError) as exc:
            errors.append(f"{method}: {exc}")
            continue
        lap = float(res.lap_time)
        return {"lap_time_s": lap if math.isfinite(lap) else None, "method": method,
                "status": res.info["status"], "iterations": res.info["iterations"],
                "solve_time_s": time.perf_counter() - t0, "error": "; ".join(errors) or None}
    return {"lap_time_s": None, "method": None, "status": "failed", "iterations": None,
            "solve_time_s": time.perf_counter() - t0, "error": "; ".join(errors)}


def _along_centerline(grid, track) -> np.ndarray:
    """The friction at each centerline point (N,) (``mintime``'s per-track-point scale)."""
    from jaxrace.sweep.fields import _bilinear64

    g = (np.asarray(track.xy, float) - np.asarray(grid.origin, float)) / float(grid.resolution)
    return _bilinear64(np.asarray(grid.values, float), g)
