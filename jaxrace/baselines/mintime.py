"""Minimum-lap-time optimal control of a point mass in curvilinear coordinates (CasADi/IPOPT).

The physical limit for any raceline under a given constraint model. Independent variable:
the arc length s of the (resampled) centerline. States: lateral offset n [m] along the left
normal, heading error xi [rad] of the velocity against the centerline tangent, speed v [m/s].
Controls: tangential acceleration a_long and lateral (centripetal) acceleration a_lat [m/s^2].
With centerline curvature kappa(s):

    dt/ds  = SF = (1 - n kappa) / (v cos xi)
    dn/ds  = SF v sin xi
    dxi/ds = SF a_lat / v - kappa
    dv/ds  = SF a_long

Limits (the baselines' ``Limits``): v <= v_max; box model |a_long| <= a_par_max sigma,
|a_lat| <= a_perp_max sigma (or the friction ellipse), where sigma is an optional grip /
constraint-map factor (the oracle that knows the friction): a scalar, one value per track
point (interpolated along s), or a ``jaxrace.grid.Grid`` evaluated at the car's position.
Walls: -(w_right - margin) <= n <= w_left - margin. Periodic boundary conditions close the lap.

Discretisation: N nodes at spacing h, trapezoidal collocation with the controls at the
nodes; the lap time is the trapezoidal sum of SF, i.e. h * sum(SF).
"""
from __future__ import annotations

import time

import casadi as ca
import numpy as np

from jaxrace.baselines.speed_profile import (BaselineResult, Limits, _check_friction, closed_path,
                                             resample_closed, speed_profile)
from jaxrace.grid import Grid, node_coordinates


def _scale_at_nodes(scale, track, s_nodes, length):
    """Per-node grip factor (N,) for a scalar / per-track-point scale; None for a Grid."""
    if isinstance(scale, Grid):
        return None
    arr = np.asarray(scale, dtype=float)
    if arr.ndim == 0:
        out = np.full(len(s_nodes), float(arr))
    else:
        n_track = len(np.asarray(track.xy))
        if arr.shape != (n_track,):
            raise ValueError(f"scale: expected a scalar, a Grid or shape ({n_track},) (one per track "
                             f"point), got {arr.shape}")
        s_tr = np.asarray(track.s, dtype=float)
        out = np.interp(s_nodes, np.concatenate([s_tr, [length]]), np.concatenate([arr, arr[:1]]))
    if not np.all(np.isfinite(out)) or np.any(out <= 0):
        raise ValueError("scale: grip factors must be finite and > 0")
    return out


def _grid_interpolant(grid: Grid, positive: bool = True, name: str = "grip", method: str = "linear"):
    """Bilinear casadi interpolant of a node grid (same convention as jaxrace.grid.bilinear)."""
    values = np.asarray(grid.values, dtype=float)
    what = "scale" if name == "grip" else "track.sdf"
    if values.ndim != 2 or min(values.shape) < 2:
        raise ValueError(f"{what}: Grid values must be (NX>=2, NY>=2), got {values.shape}")
    if not np.all(np.isfinite(values)) or (positive and np.any(values <= 0)):
        raise ValueError(f"{what}: Grid values must be finite" + (" and > 0" if positive else ""))
    gx, gy = node_coordinates(values.shape, np.asarray(grid.origin), float(grid.resolution))
    # casadi wants the values flattened with the first dimension fastest (Fortran order)
    return ca.interpolant(name, method, [gx, gy], values.ravel(order="F"))


def _corridor(track, step: float, margin: float, walls: str, sdf_slack: float):
    """The resampled centerline and the bounds (lo, hi) on the lateral offset n [m]."""
    path, (wr, wl) = resample_closed(np.asarray(track.xy), step, track.w_right, track.w_left)
    if walls not in ("widths", "sdf"):
        raise ValueError(f"walls: expected 'widths' or 'sdf', got {walls!r}")
    lo, hi = -(wr - margin), wl - margin
    if walls == "sdf":
        lo, hi = lo - sdf_slack, hi + sdf_slack
    if np.any(lo >= hi):
        raise ValueError(f"mintime: margin {margin} m leaves no room where the track is "
                         f"{float(np.min(wr + wl)):.3f} m wide")
    return path, lo, hi


class _Constraints:
    """The NLP's constraint rows g and their bounds lbg, ubg (lists, stacked at the end)."""

    def __init__(self):
        self.g, self.lbg, self.ubg = [], [], []

    def add(self, expr, lb, ub):
        self.g.append(expr)
        self.lbg.append(lb)
        self.ubg.append(ub)

    def add_nonneg_pair(self, lower_expr, upper_expr, n_nodes: int):
        """``lower_expr <= 0 <= upper_expr`` (a two-sided bound written as two rows)."""
        self.add(ca.vertcat(lower_expr, upper_expr),
                 np.concatenate([-np.inf * np.ones(n_nodes), np.zeros(n_nodes)]),
                 np.concatenate([np.zeros(n_nodes), np.inf * np.ones(n_nodes)]))


def _dynamics(n, xi, v, at, an, kappa, h: float, n_nodes: int, cons: _Constraints):
    """Trapezoidal collocation of the curvilinear point mass (periodic): adds the defects to
    ``cons``; returns (lap time h * sum(SF), sum of squared control changes)."""
    k = ca.DM(kappa)
    sf = (1.0 - n * k) / (v * ca.cos(xi))
    f_n = sf * v * ca.sin(xi)
    f_xi = sf * an / v - k
    f_v = sf * at

    def nxt(e):
        return ca.vertcat(e[1:], e[0])

    cons.g += [nxt(n) - n - 0.5 * h * (f_n + nxt(f_n)),
               nxt(xi) - xi - 0.5 * h * (f_xi + nxt(f_xi)),
               nxt(v) - v - 0.5 * h * (f_v + nxt(f_v))]
    cons.lbg.append(np.zeros(3 * n_nodes))
    cons.ubg.append(np.zeros(3 * n_nodes))
    lap = h * ca.sum1(sf)
    smooth = ca.sumsqr(nxt(at) - at) + ca.sumsqr(nxt(an) - an)
    return lap, smooth


def _car_position(path, n):
    """The car's position (N, 2) at offset n along the centerline's left normals."""
    return ca.horzcat(ca.DM(path.xy[:, 0]) + n * ca.DM(path.normal[:, 0]),
                      ca.DM(path.xy[:, 1]) + n * ca.DM(path.normal[:, 1]))


def _grip_limits(at, an, n, limits: Limits, sigma, scale, path, n_nodes: int, cons: _Constraints):
    """The acceleration limits (box or ellipse, scaled by the grip): rows added to ``cons``
    where they are not plain bounds; returns the bounds (lbx_at, ubx_at, lbx_an, ubx_an)."""
    a_par, a_perp = float(limits.a_par_max), float(limits.a_perp_max)
    lbx_at, ubx_at = -np.inf * np.ones(n_nodes), np.inf * np.ones(n_nodes)
    lbx_an, ubx_an = lbx_at.copy(), ubx_at.copy()
    if sigma is None:
        grip = _grid_interpolant(scale)
        pos = _car_position(path, n)
        sig = ca.vertcat(*[grip(pos[i, :].T) for i in range(n_nodes)])
    else:
        sig = ca.DM(sigma)
    if limits.friction == "ellipse":
        cons.add((at / (a_par * sig)) ** 2 + (an / (a_perp * sig)) ** 2,
                 -np.inf * np.ones(n_nodes), np.ones(n_nodes))
        if sigma is not None:   # bounds implied by the ellipse help IPOPT
            lbx_at, ubx_at = -a_par * sigma, a_par * sigma
            lbx_an, ubx_an = -a_perp * sigma, a_perp * sigma
    elif sigma is None:
        for val, lim in ((at, a_par), (an, a_perp)):
            cons.add_nonneg_pair(val - lim * sig, val + lim * sig, n_nodes)
    else:
        lbx_at, ubx_at = -a_par * sigma, a_par * sigma
        lbx_an, ubx_an = -a_perp * sigma, a_perp * sigma
    return lbx_at, ubx_at, lbx_an, ubx_an


def _path_constraints(n, v, an, track, path, margin: float, kappa_max, sdf_method: str,
                      walls: str, n_nodes: int, cons: _Constraints) -> None:
    """The optional curvature bound |a_lat| <= kappa_max v^2 and the SDF walls."""
    if kappa_max is not None:
        if not kappa_max > 0:
            raise ValueError(f"kappa_max: must be > 0, got {kappa_max}")
        cons.add_nonneg_pair(an - kappa_max * v * v, an + kappa_max * v * v, n_nodes)
    if walls == "sdf":
        sdf = _grid_interpolant(Grid(np.asarray(track.sdf), np.asarray(track.sdf_origin),
                                     float(track.sdf_resolution)), positive=False, name="sdf",
                                method=sdf_method)
        cons.add(sdf(_car_position(path, n).T).T, np.full(n_nodes, margin),
                 np.full(n_nodes, np.inf))


def _variable_bounds(lo, hi, xi_max: float, v_min: float, v_max: float, bounds, n_nodes: int):
    """(lbx, ubx) of the decision variables (n, xi, v, a_long, a_lat)."""
    lbx_at, ubx_at, lbx_an, ubx_an = bounds
    lbx = np.concatenate([lo, -xi_max * np.ones(n_nodes), v_min * np.ones(n_nodes), lbx_at, lbx_an])
    ubx = np.concatenate([hi, xi_max * np.ones(n_nodes), v_max * np.ones(n_nodes), ubx_at, ubx_an])
    return lbx, ubx


def _start_point(prof, v0, kappa, bounds, warm, n_nodes: int) -> np.ndarray:
    """Initial guess of (n, xi, v, a_long, a_lat): the centerline at its best speed, or the
    width solution ``warm`` (SDF walls)."""
    if warm is not None:
        return np.concatenate([warm.info["n"], warm.info["xi"], warm.v, warm.ax, warm.info["a_lat"]])
    lbx_at, ubx_at, lbx_an, ubx_an = bounds
    an0 = v0 ** 2 * kappa
    return np.concatenate([np.zeros(n_nodes), np.zeros(n_nodes), v0,
                           np.clip(prof.ax, lbx_at + 1e-6, ubx_at - 1e-6) if np.all(np.isfinite(lbx_at)) else prof.ax,
                           np.clip(an0, lbx_an + 1e-6, ubx_an - 1e-6) if np.all(np.isfinite(lbx_an)) else an0])


def _solve(nlp: dict, x0, lbx, ubx, cons: _Constraints, max_iter: int, tol: float, verbose: bool):
    """IPOPT on the NLP: (solution, solver stats, wall time of the solve [s])."""
    opts = {"ipopt.print_level": 5 if verbose else 0, "print_time": verbose,
            "ipopt.max_iter": max_iter, "ipopt.tol": tol, "ipopt.sb": "yes"}
    solver = ca.nlpsol("mintime", "ipopt", nlp, opts)
    t0 = time.perf_counter()
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=np.concatenate(cons.lbg), ubg=np.concatenate(cons.ubg))
    wall = time.perf_counter() - t0
    return sol, solver.stats(), wall


def _result(track, sol, stats, path, kappa, h, n_nodes, lo, hi, margin, wall, prof) -> BaselineResult:
    """The BaselineResult of a solved NLP (RuntimeError if IPOPT did not converge)."""
    xs = np.asarray(sol["x"]).ravel().reshape(5, n_nodes)
    n_o, xi_o, v_o, at_o, an_o = xs
    sf_o = (1.0 - n_o * kappa) / (v_o * np.cos(xi_o))
    lap_time = float(h * sf_o.sum())
    dt = 0.5 * h * (sf_o + np.roll(sf_o, -1))
    xy = path.xy + n_o[:, None] * path.normal
    status = stats.get("return_status", "")
    if not stats.get("success", False):
        raise RuntimeError(f"mintime on {getattr(track, 'name', 'track')}: IPOPT did not converge ({status})")
    return BaselineResult(
        name="mintime", xy=xy, v=v_o, s=closed_path(xy).s, ax=at_o, lap_time=lap_time,
        info={"n": n_o, "xi": xi_o, "a_lat": an_o, "t": np.concatenate([[0.0], np.cumsum(dt[:-1])]),
              "s_center": path.s, "center_xy": path.xy, "step": h, "lo": lo, "hi": hi,
              "margin": margin, "status": status, "iterations": int(stats.get("iter_count", -1)),
              "solve_time_s": wall, "centerline_lap_time": prof.lap_time})


def mintime(track, limits: Limits = Limits(), margin: float = 0.3, *, step: float = 0.2,
            scale=1.0, walls: str = "widths", sdf_slack: float = 1.0, sdf_method: str = "bspline",
            kappa_max: float | None = None, xi_max: float = 1.2,
            v_min: float = 0.5, reg: float = 1e-6,
            max_iter: int = 3000, tol: float = 1e-8, verbose: bool = False) -> BaselineResult:
    """Minimum-lap-time raceline of a point mass on a Track (trapezoidal collocation, IPOPT).

    Args:
      track: a jaxrace Track (xy, w_right, w_left, s used).
      limits: v_max, a_par_max, a_perp_max and the friction model ("box" or "ellipse").
      margin: clearance of the car's centre from the walls [m].
      step: node spacing along the centerline [m] (0.1-0.25 m is accurate on F1TENTH tracks).
      scale: grip factor on both acceleration limits: scalar, (N_track,) per track point, or
        a ``Grid`` of factors in world coordinates (evaluated at the car's position).
      walls: "widths" (|n| within the track widths minus the margin, the default) or "sdf"
        (the track's signed-distance grid >= margin at the car's position: the real walls of
        a map, whose widths along the normals are conservative; n then may go ``sdf_slack``
        metres beyond the widths; warm-started from the width solution). ``sdf_method``:
        "bspline" (default: smooth, IPOPT converges in tens of iterations, but building the
        interpolant of a whole map takes 20-90 s) or "linear" (bilinear as jaxrace.grid; its
        kinks often stall IPOPT on real maps).
      kappa_max: optional bound on the path curvature |a_lat| / v^2 [1/m] (the steering limit
        tan(delta_max) / wheelbase of the planner's config).
      xi_max: bound on |heading error| [rad]; v_min: lower speed bound [m/s] (keeps dt/ds finite).
      reg: weight [s^3/m^2 per node] of a small penalty on control changes between nodes
        (suppresses the trapezoid's control ringing; changes the lap time by far under 0.1 %).
      max_iter, tol: IPOPT settings; verbose: print IPOPT's log.

    Returns:
      BaselineResult "mintime": xy (N,2) raceline at the nodes, v, s (raceline arc length),
      ax = a_long, lap_time [s]; info holds n, xi, a_lat, the node time t, s_center, solver
      status, iterations and wall time.
    """
    _check_friction(limits.friction)
    path, lo, hi = _corridor(track, step, margin, walls, sdf_slack)
    n_nodes = len(path.xy)
    h = path.length / n_nodes
    kappa = path.kappa
    sigma = _scale_at_nodes(scale, track, path.s, path.length)

    # initial guess: the centerline at its best speed (or, for the SDF walls, the solution
    # with the width walls: the bilinear SDF's kinks make a cold start slow)
    prof = speed_profile(np.full(n_nodes, h), kappa, limits, 1.0 if sigma is None else sigma)
    v0 = np.clip(prof.v, v_min, limits.v_max)
    warm = None
    if walls == "sdf":
        warm = mintime(track, limits, margin, step=step, scale=scale, walls="widths",
                       kappa_max=kappa_max, xi_max=xi_max,
                       v_min=v_min, reg=reg, max_iter=max_iter, tol=tol)

    n, xi, v = ca.SX.sym("n", n_nodes), ca.SX.sym("xi", n_nodes), ca.SX.sym("v", n_nodes)
    at, an = ca.SX.sym("a_long", n_nodes), ca.SX.sym("a_lat", n_nodes)
    cons = _Constraints()
    lap, smooth = _dynamics(n, xi, v, at, an, kappa, h, n_nodes, cons)
    bounds = _grip_limits(at, an, n, limits, sigma, scale, path, n_nodes, cons)
    _path_constraints(n, v, an, track, path, margin, kappa_max, sdf_method, walls, n_nodes, cons)

    lbx, ubx = _variable_bounds(lo, hi, xi_max, v_min, limits.v_max, bounds, n_nodes)
    nlp = {"x": ca.vertcat(n, xi, v, at, an), "f": lap + reg * smooth, "g": ca.vertcat(*cons.g)}
    sol, stats, wall = _solve(nlp, _start_point(prof, v0, kappa, bounds, warm, n_nodes), lbx, ubx,
                              cons, max_iter, tol, verbose)
    return _result(track, sol, stats, path, kappa, h, n_nodes, lo, hi, margin, wall, prof)
