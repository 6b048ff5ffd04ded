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

The frame: the curvilinear coordinates hold only where 1 - n kappa > 0 (the car on the near
side of the reference line's centre of curvature); beyond it SF turns negative and the OCP
"gains" time (a real map's centerline spline has spikes of kappa ~ 2 1/m where the car may
go a metre from it). So every node keeps n kappa <= ``nk_max`` (a bound on n, the guard),
and with the SDF walls, where the frame is free (the walls are the SDF at the car's
position, not offsets along the normals), the reference line is the centerline low-pass
filtered just enough that n kappa <= ``frame_nk`` over the free space the car may reach.
"""
from __future__ import annotations

import time

import casadi as ca
import numpy as np
from scipy.ndimage import gaussian_filter1d

from jaxrace.baselines.speed_profile import (BaselineResult, Limits, _check_friction, closed_path,
                                             resample_closed, speed_profile)
from jaxrace.grid import Grid, bilinear_np, node_coordinates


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


#: Standard deviations [m] of the Gaussian low-pass tried (in order) for the SDF frame.
SMOOTHING_WIDTHS = (0.2, 0.4, 0.6, 0.8, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0)


def _sdf_values(track, pts) -> np.ndarray:
    """The track's signed distance [m] at points (..., 2) (``jaxrace.grid.bilinear_np``)."""
    return bilinear_np(track.sdf, track.sdf_origin, float(track.sdf_resolution), pts)


def _free_reach(track, path, lo, hi, margin: float, dn: float = 0.02) -> np.ndarray:
    """The largest n kappa (N,) the car may reach at each node: over the offsets of [lo, hi]
    (sampled every dn m along the normal) with sdf >= margin, in the free run nearest the
    reference line (a run behind a wall is out of reach); -inf where none is free."""
    ns = np.arange(np.floor(np.min(lo) / dn), np.ceil(np.max(hi) / dn) + 1) * dn
    pts = path.xy[:, None, :] + ns[None, :, None] * path.normal[:, None, :]
    free = (_sdf_values(track, pts) >= margin) & (ns >= lo[:, None]) & (ns <= hi[:, None])
    run = np.cumsum(~free, axis=1)          # free samples of one run share a count
    near = np.argmin(np.where(free, np.abs(ns), np.inf), axis=1)
    mine = free & (run == run[np.arange(len(run)), near][:, None])
    return np.max(np.where(mine, ns[None, :] * path.kappa[:, None], -np.inf), axis=1)


def _smoothed_frame(path0, width: float, step: float, lo, hi, fields):
    """path0 (resampled centerline) low-pass filtered by a periodic Gaussian of standard
    deviation ``width`` [m], resampled at ``step``: (path, lo, hi, index, fields). lo, hi
    (N0,) are moved by the line's displacement along path0's normals; index (M,) is the
    fractional path0 node each new node came from; fields (N0,) are carried along."""
    n0 = len(path0.xy)
    q = gaussian_filter1d(path0.xy, width / (path0.length / n0), axis=0, mode="wrap")
    d = np.einsum("ij,ij->i", q - path0.xy, path0.normal)
    phase = 2 * np.pi * np.arange(n0) / n0     # the node index, carried as a periodic field
    path, out = resample_closed(q, step, lo - d, hi - d, np.cos(phase), np.sin(phase), *fields)
    index = np.unwrap(np.arctan2(out[3], out[2])) * n0 / (2 * np.pi)
    return path, out[0], out[1], index, out[4:]


def _frame(track, path0, lo, hi, margin: float, sigma, step: float, frame_nk):
    """The reference line of the SDF walls' frame: path0 itself, or smoothed by the first of
    ``SMOOTHING_WIDTHS`` whose free reach (``_free_reach``) has n kappa <= frame_nk (else
    the lowest found). Returns (path, lo, hi, sigma, index, {"frame_smoothing_m",
    "frame_reach_nk"}); index (M,): the fractional path0 node of each node."""
    fields = () if sigma is None else (sigma,)
    cand = (path0, lo, hi, np.arange(len(path0.xy), dtype=float), fields)
    best = None
    for width in (0.0,) + (SMOOTHING_WIDTHS if frame_nk is not None else ()):
        if width > 0:
            cand = _smoothed_frame(path0, width, step, lo, hi, fields)
        reach = float(np.max(_free_reach(track, cand[0], cand[1], cand[2], margin)))
        if best is None or reach < best[0]:
            best = (reach, width, cand)
        if frame_nk is None or reach <= frame_nk:
            break
    reach, width, (path, lo_f, hi_f, index, fields) = best
    return (path, lo_f, hi_f, fields[0] if fields else None, index,
            {"frame_smoothing_m": width, "frame_reach_nk": reach})


def _guarded(lo, hi, kappa, nk_max: float):
    """The bounds (lo, hi) on n narrowed to n kappa <= nk_max at every node (the guard: the
    car never reaches the reference line's centre of curvature, so SF > 0)."""
    with np.errstate(divide="ignore"):
        lim = nk_max / kappa
    lo_g = np.where(kappa < 0, np.maximum(lo, lim), lo)
    hi_g = np.where(kappa > 0, np.minimum(hi, lim), hi)
    if np.any(lo_g >= hi_g):
        i = int(np.argmax(lo_g >= hi_g))
        raise ValueError(f"mintime: the corridor at node {i} lies beyond the reference line's "
                         f"centre of curvature (kappa {kappa[i]:.3f} 1/m, n in [{lo[i]:.3f}, "
                         f"{hi[i]:.3f}] m)")
    return lo_g, hi_g


def _periodic(field, s, path):
    """A per-node field (M, ...) of ``path`` at arc lengths s (K,), periodic linear."""
    f = np.asarray(field, dtype=float).reshape(len(path.s), -1)
    cols = [np.interp(s, path.s, f[:, k], period=path.length) for k in range(f.shape[1])]
    return np.column_stack(cols)


def _project(points, s, path, iters: int = 5):
    """Foot points on the reference polyline of points (K, 2) near arc lengths s (K,):
    (s, n), n the offset along the (interpolated) left normal."""
    for _ in range(iters):   # Newton on the tangential error; converges in 2-3 steps
        t = _periodic(path.tangent, s, path)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        s = np.mod(s + np.einsum("ij,ij->i", points - _periodic(path.xy, s, path), t), path.length)
    nrm = _periodic(path.normal, s, path)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return s, np.einsum("ij,ij->i", points - _periodic(path.xy, s, path), nrm)


def _warm_in_frame(warm, path0, path, index) -> np.ndarray:
    """The start point (n, xi, v, a_long, a_lat) (5M,) on the frame ``path`` of the width
    solution ``warm`` (on path0's nodes): its positions projected onto the new reference
    line, headings measured against its tangent; v and the accelerations need no change."""
    n0 = len(path0.xy)
    if path is path0:
        return np.concatenate([warm.info["n"], warm.info["xi"], warm.v, warm.ax, warm.info["a_lat"]])
    s0 = np.interp(np.arange(n0), np.append(index, n0), np.append(path.s, path.length))
    s, n = _project(np.asarray(warm.xy), s0, path)
    t = _periodic(path.tangent, s, path)
    psi = np.arctan2(path0.tangent[:, 1], path0.tangent[:, 0]) + warm.info["xi"]
    xi = np.angle(np.exp(1j * (psi - np.arctan2(t[:, 1], t[:, 0]))))
    cols = (n, xi, warm.v, warm.ax, warm.info["a_lat"])
    return np.concatenate([np.interp(path.s, s, c, period=path.length) for c in cols])


def path_lap_time(xy, v) -> float:
    """Lap time [s] of a closed path's nodes xy (N, 2) [m] at speeds v (N,) [m/s]: the sum
    of chord length / mean node speed over the N segments (the OCP's own path, re-timed)."""
    xy, v = np.asarray(xy, dtype=float), np.asarray(v, dtype=float)
    chord = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
    return float(np.sum(chord / (0.5 * (v + np.roll(v, -1)))))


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


def _start_point(prof, v0, kappa, bounds, n_nodes: int) -> np.ndarray:
    """Cold initial guess of (n, xi, v, a_long, a_lat): the centerline at its best speed."""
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


def _result(track, sol, stats, path, n_nodes, lo, hi, margin, wall, prof, extra) -> BaselineResult:
    """The BaselineResult of a solved NLP (RuntimeError if IPOPT did not converge)."""
    xs = np.asarray(sol["x"]).ravel().reshape(5, n_nodes)
    n_o, xi_o, v_o, at_o, an_o = xs
    h, kappa = path.length / n_nodes, path.kappa
    sf_o = (1.0 - n_o * kappa) / (v_o * np.cos(xi_o))
    lap_time = float(h * sf_o.sum())
    dt = 0.5 * h * (sf_o + np.roll(sf_o, -1))
    xy = path.xy + n_o[:, None] * path.normal
    status = stats.get("return_status", "")
    if not stats.get("success", False):
        raise RuntimeError(f"mintime on {getattr(track, 'name', 'track')}: IPOPT did not converge ({status})")
    nk = n_o * kappa
    return BaselineResult(
        name="mintime", xy=xy, v=v_o, s=closed_path(xy).s, ax=at_o, lap_time=lap_time,
        info={"n": n_o, "xi": xi_o, "a_lat": an_o, "t": np.concatenate([[0.0], np.cumsum(dt[:-1])]),
              "s_center": path.s, "center_xy": path.xy, "kappa": kappa, "step": h, "lo": lo,
              "hi": hi, "margin": margin, "status": status,
              "iterations": int(stats.get("iter_count", -1)), "solve_time_s": wall,
              "centerline_lap_time": prof.lap_time, "path_lap_time": path_lap_time(xy, v_o),
              "max_n_kappa": float(nk.max()),
              "guard_active": int(np.sum(nk >= extra["nk_max"] - 1e-6)), **extra})


def _setup(track, limits: Limits, margin: float, scale, walls: str, step: float, sdf_slack: float,
           frame_nk, nk_max: float, widths_solve):
    """The frame and the start: (path, lo, hi, sigma, prof, x0, info). path: the reference
    line (the resampled centerline, or its smoothed version with the SDF walls); lo, hi: the
    bounds on n with the guard; sigma: per-node grip (None for a Grid); prof: the centerline's
    speed profile; x0: the warm start (5M,) from ``widths_solve()`` (SDF walls) or None."""
    if not 0 < nk_max < 1 or (frame_nk is not None and not 0 < frame_nk <= nk_max):
        raise ValueError(f"nk_max, frame_nk: expected 0 < frame_nk <= nk_max < 1, got "
                         f"{frame_nk}, {nk_max}")
    path0, lo, hi = _corridor(track, step, margin, walls, sdf_slack)
    sigma = _scale_at_nodes(scale, track, path0.s, path0.length)
    n0 = len(path0.xy)
    prof = speed_profile(np.full(n0, path0.length / n0), path0.kappa, limits,
                         1.0 if sigma is None else sigma)
    path, x0, info = path0, None, {"frame_smoothing_m": 0.0, "frame_reach_nk": None}
    if walls == "sdf":
        # the bilinear SDF's kinks make a cold start slow: start from the width solution
        path, lo, hi, sigma, index, info = _frame(track, path0, lo, hi, margin, sigma, step, frame_nk)
        x0 = _warm_in_frame(widths_solve(), path0, path, index)
    lo, hi = _guarded(lo, hi, path.kappa, nk_max)
    return path, lo, hi, sigma, prof, x0, {**info, "nk_max": nk_max}


def mintime(track, limits: Limits = Limits(), margin: float = 0.3, *, step: float = 0.2,
            scale=1.0, walls: str = "widths", sdf_slack: float = 1.0, sdf_method: str = "bspline",
            kappa_max: float | None = None, xi_max: float = 1.2,
            v_min: float = 0.5, reg: float = 1e-6, nk_max: float = 0.85, frame_nk: float | None = 0.8,
            max_iter: int = 3000, tol: float = 1e-8, verbose: bool = False) -> BaselineResult:
    """Minimum-lap-time raceline of a point mass on a Track (trapezoidal collocation, IPOPT).

    Args:
      track: a jaxrace Track (xy, w_right, w_left, s; sdf with walls="sdf").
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
      nk_max: the guard n kappa <= nk_max at every node (< 1: the frame never folds).
      frame_nk: walls="sdf" only: smooth the reference line until n kappa <= frame_nk over
        the free space within reach (``SMOOTHING_WIDTHS``); None keeps the centerline.
      max_iter, tol: IPOPT settings; verbose: print IPOPT's log.

    Returns:
      BaselineResult "mintime": xy (N,2) raceline at the nodes, v, s (raceline arc length),
      ax = a_long, lap_time [s]; info holds n, xi, a_lat, the node time t, the reference line
      (center_xy, s_center, kappa), path_lap_time (the nodes re-timed by chords, ``path_lap_time``),
      max_n_kappa, guard_active (nodes at the guard), frame_smoothing_m, the solver status,
      iterations and wall time.
    """
    _check_friction(limits.friction)
    path, lo, hi, sigma, prof, x0, extra = _setup(
        track, limits, margin, scale, walls, step, sdf_slack, frame_nk, nk_max,
        lambda: mintime(track, limits, margin, step=step, scale=scale, walls="widths",
                        kappa_max=kappa_max, xi_max=xi_max, v_min=v_min, reg=reg, nk_max=nk_max,
                        max_iter=max_iter, tol=tol))
    n_nodes = len(path.xy)
    n, xi, v = ca.SX.sym("n", n_nodes), ca.SX.sym("xi", n_nodes), ca.SX.sym("v", n_nodes)
    at, an = ca.SX.sym("a_long", n_nodes), ca.SX.sym("a_lat", n_nodes)
    cons = _Constraints()
    lap, smooth = _dynamics(n, xi, v, at, an, path.kappa, path.length / n_nodes, n_nodes, cons)
    bounds = _grip_limits(at, an, n, limits, sigma, scale, path, n_nodes, cons)
    _path_constraints(n, v, an, track, path, margin, kappa_max, sdf_method, walls, n_nodes, cons)

    lbx, ubx = _variable_bounds(lo, hi, xi_max, v_min, limits.v_max, bounds, n_nodes)
    nlp = {"x": ca.vertcat(n, xi, v, at, an), "f": lap + reg * smooth, "g": ca.vertcat(*cons.g)}
    if x0 is None:
        x0 = _start_point(prof, np.clip(prof.v, v_min, limits.v_max), path.kappa, bounds, n_nodes)
    sol, stats, wall = _solve(nlp, x0, lbx, ubx, cons, max_iter, tol, verbose)
    return _result(track, sol, stats, path, n_nodes, lo, hi, margin, wall, prof, extra)
