"""IPOPT polish of the static raceline: the time scaling as hard constraints (CasADi).

CMA-ES and the optax polish minimise ``max_k T_k`` through penalties and a soft max; near
the optimum many samples bind at once and both stall 1.5-3 % above the minimum-time OCP.
This stage solves the same problem as a smooth NLP instead:

1. ``refine``: every span of the curve is split into ``factor`` spans by knot insertion.
   The curve does not change (the refined space contains it); the control points grow from
   ``n`` to ``factor * n``, the freedom the single time scale ``u = t / T`` needs where
   the speed changes fast (the curve's parametric speed *is* the velocity profile).
2. With the weights and knots fixed, ``c, c', c''`` are linear in the control points P
   (``c = R0 P``, ``c' = R1 P``, ``c'' = R2 P``, R the rational basis at the samples), so
   every limit of the time scaling at a sample k is a polynomial in (P, T):

       |c'|^2 <= (v_max T)^2
       (c'.c'')^2 <= a_par^2 T^4 |c'|^2,  (c' x c'')^2 <= a_perp^2 T^4 |c'|^2      (box)
       (c'.c'' / a_par)^2 + (c' x c'' / a_perp)^2 <= T^4 |c'|^2                (ellipse)
       (c' x c'')^2 <= kappa_max^2 |c'|^6                                   (steering)
       sdf(c_k) + grad sdf(c_k0) . (c_k - c_k0) >= margin                  (walls)

   ``min T`` under them is the exact min-max of the time scaling; IPOPT solves it to a
   KKT point. The walls and the map's limits are linearised at the current curve ``c_k0``
   and a trust region bounds how far each control point moves.
3. ``rounds`` re-linearise at the new curve with a smaller trust region; a round is kept
   only if the dense check (``optimize.dense_check``) passes and its lap time improves.

Samples: ``per_span`` per span of the refined curve, the first at the span's knot: a
cubic's curvature has its kinks at the knots, so the peaks are there; samples spread
evenly in ``u`` would leave short spans almost unsampled.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.constraint_map import ConstraintMap, limits_at
from jaxrace.grid import bilinear_np
from jaxrace.nurbs_basis import (NurbsSpec, control_net_jit, find_span, local_basis,
                                  logits_from_spacings)
from jaxrace.nurbs_fit import basis_matrix

#: The refinement stops at one control point per this many metres of lap [m]: a finer
#: curve gains nothing, and a curve polished before (a re-optimised one) is not refined again.
MIN_SPACING = 0.3
#: ... and at this many control points: IPOPT's iterations grow with the size (a 350 m track
#: at 175 points: 58 iterations, 6 s; refined to 350: 246 iterations, 30 s, no better; to 700:
#: no convergence in 500), while long smooth tracks are within 0.1 % of the OCP unrefined.
MAX_CONTROL = 256
#: Trust region of each round [m]: the largest move of a control point from the round's start.
TRUST_REGION = (0.3, 0.1)
#: IPOPT's tolerance and iteration budget per round (1e-6: the lap time of 1e-9 to 1e-4 s on
#: Operngasse_9, in 4.6 s instead of 7.2 s).
IPOPT_TOL = 1e-6
IPOPT_MAX_ITER = 500
#: IPOPT's first barrier parameter (its default 0.1): the start is feasible and close to the
#: optimum, while a barrier of 0.1 on thousands of rows outweighs the objective (T / T0 ~ 1),
#: so IPOPT first drove T to its bound and spent ~90 of 130 iterations coming back (kidney).
IPOPT_MU_INIT = 1e-5
#: IPOPT return statuses after which the next round may start from the round's curve.
SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")

#: ``limits_at`` as one compiled program (eager, each operation would compile on its own).
_limits_at_jit = jax.jit(limits_at)


class NlpPolishResult(NamedTuple):
    """Result of ``nlp_polish``.

    Attributes:
      theta: (4 n') parameters of the polished raceline in ``spec`` (n' = factor * n).
      spec: its NurbsSpec.
      lap_time: dense-checked lap time [s] (the start's, refined, if no round improved it).
      start_lap_time: dense-checked lap time of the start [s].
      rounds: list of per-round dicts {"status", "iterations", "lap_time_nlp",
        "lap_time_dense", "feasible", "kept", "wall_s"}.
      wall_time: seconds in all.
      check: the ``optimize.DenseCheck`` of ``theta``.
    """

    theta: np.ndarray
    spec: NurbsSpec
    lap_time: float
    start_lap_time: float
    rounds: list
    wall_time: float
    check: object


# ----------------------------------------------------------------------------- refinement

def refine(theta, spec: NurbsSpec, factor: int) -> tuple[np.ndarray, NurbsSpec]:
    """The same curve with every span split into ``factor`` equal spans (knot insertion).

    Args:
      theta: (4n,) parameters; spec: their NurbsSpec; factor: spans per old span (>= 1).

    Returns:
      (theta' (4 factor n,), spec') with ``c(u)`` unchanged for every u (to rounding): the
      homogeneous control points of the refined basis are the least-squares fit of the old
      homogeneous curve at 8 points per new span, which the refined space holds exactly.
    """
    factor = int(factor)
    if factor < 1:
        raise ValueError(f"refine: factor must be >= 1, got {factor}")
    theta = np.asarray(theta, np.float64)
    if factor == 1:
        return theta, spec
    net = control_net_jit(jnp.asarray(theta), spec)
    P, W, t = (np.asarray(a, np.float64) for a in net)
    n_new = spec.n_control * factor
    frac = np.arange(factor) / factor
    t_new = np.concatenate([(t[:-1, None] + np.diff(t)[:, None] * frac[None, :]).ravel(), [1.0]])
    spec_new = NurbsSpec(n_new, spec.degree, spec.min_spacing)
    u = np.linspace(0.0, 1.0, 8 * n_new, endpoint=False)
    H_old = np.concatenate([P * W[:, None], W[:, None]], axis=1)
    H_new, *_ = np.linalg.lstsq(basis_matrix(spec_new, u, t_new),
                                basis_matrix(spec, u, t) @ H_old, rcond=None)
    W_new = H_new[:, 2]
    if np.any(W_new <= 0):
        raise ValueError("refine: a refined weight is not positive (the curve is degenerate)")
    P_new = H_new[:, :2] / W_new[:, None]
    # a spacing d / factor is above min_spacing / n_new exactly when d is above min_spacing / n
    logits = logits_from_spacings(np.diff(t_new), spec.min_spacing)
    return np.concatenate([P_new.ravel(), np.log(W_new / W_new.max()), logits]), spec_new


def nlp_factor(problem) -> int:
    """The refinement of ``problem``: ``optimizer.nlp_refine``, capped so that the refined
    curve has at most one control point per ``MIN_SPACING`` m of the track and at most
    ``MAX_CONTROL`` control points (>= 1)."""
    n = problem.spec.n_control
    cap = min(int(float(problem.track.length) / MIN_SPACING), MAX_CONTROL) // n
    return max(1, min(int(problem.config.optimizer.nlp_refine), cap))


# ----------------------------------------------------------------------------- the basis

def sample_parameters(t, per_span: int) -> np.ndarray:
    """``per_span`` parameters in every span of breakpoints t (n + 1,), from its knot on: (n per_span,)."""
    frac = np.arange(per_span) / per_span
    return (t[:-1, None] + np.diff(t)[:, None] * frac[None, :]).ravel()


def rational_basis(W, t, degree: int, u):
    """The rational basis and its derivatives at u (S,): three (rows, cols, values) triplets.

    With B-spline basis N (periodic knots from t (n + 1,)) and weights W (n,),
    ``R_i = N_i W_i / w``, ``w = sum_i N_i W_i``; then ``c = R P``, ``c' = R' P`` and
    ``c'' = R'' P`` exactly, with ``R' = (N' W - R w') / w`` and
    ``R'' = (N'' W - 2 R' w' - R w'') / w``. Each row has ``degree + 1`` entries.
    """
    n, p = W.shape[0], degree
    U = np.concatenate([t[n - p:n] - 1.0, t[:n], t[:p + 1] + 1.0])
    span = find_span(t, u, xp=np)
    cols = (span[:, None] + np.arange(p + 1)[None, :]) % n
    N0, N1, N2 = (Nd * W[cols] for Nd in local_basis(U, span, u, p, xp=np))
    w0, w1, w2 = (Nd.sum(axis=1, keepdims=True) for Nd in (N0, N1, N2))
    R0 = N0 / w0
    R1 = (N1 - R0 * w1) / w0
    R2 = (N2 - 2.0 * R1 * w1 - R0 * w2) / w0
    rows = np.repeat(np.arange(u.shape[0]), p + 1)
    return [(rows, cols.ravel(), R.ravel()) for R in (R0, R1, R2)]


def apply_basis(triplet, P, S: int) -> np.ndarray:
    """One ``rational_basis`` triplet applied to control points P (n, 2): (S, 2) samples
    (of c, c' or c'', whichever the triplet is)."""
    _, cols, vals = triplet    # rows are 0..S-1, each with degree + 1 entries in turn
    terms = vals[:, None] * np.asarray(P, np.float64)[cols]
    return terms.reshape(S, -1, 2).sum(axis=1)


# ----------------------------------------------------------------------------- one round

class RoundLimits(NamedTuple):
    """What one round holds fixed, at its S samples.

    Attributes:
      v_max: speed limit [m/s]; a_par, a_perp: (S,) acceleration limits [m/s^2] (the map at
      the round's start curve); kappa_max: curvature limit [1/m]; combined: ellipse (True)
      or box; margin: clearance [m]; sdf0: (S,) signed distance [m] and grad0: (S, 2) its
      gradient at the start curve; c0: (S, 2) the start curve's samples [m] (where the
      walls are linearised).
    """

    v_max: float
    a_par: np.ndarray
    a_perp: np.ndarray
    kappa_max: float
    combined: bool
    margin: float
    sdf0: np.ndarray
    grad0: np.ndarray
    c0: np.ndarray


class RoundNlp(NamedTuple):
    """The NLP of ``nlp_polish``, built once and solved every round (``build_nlp``).

    Attributes:
      solver: the casadi IPOPT solver (x = (Px, Py, T / T0), parameters ``PARAMETERS`` then
        the basis values); cols: (S, degree + 1) the control point of each basis value (the
        basis's sparsity, ``basis_columns``); n, S: control points, samples; n_le: rows of
        the limits (<= 0) before the S wall rows (>= 0).
    """

    solver: object
    cols: np.ndarray
    n: int
    S: int
    n_le: int

    def fits(self, cols: np.ndarray) -> bool:
        """Whether this solver was built for a basis of sparsity ``cols`` (``basis_columns``)."""
        return self.cols.shape == cols.shape and bool(np.array_equal(self.cols, cols))


#: The NLP's parameters, in order: scalars, then (S,) vectors (``RoundLimits`` and the start).
PARAMETERS = ("T0", "q", "v_max", "kappa_max", "margin", "a_par", "a_perp", "sdf0", "grad0_x",
              "grad0_y", "c0_x", "c0_y")


def basis_columns(R) -> np.ndarray:
    """(S, degree + 1) the control point index of every entry of ``rational_basis`` triplets."""
    rows, cols, _ = R[0]
    return np.asarray(cols).reshape(int(rows.max()) + 1, -1)


def basis_pattern(n: int, per_span: int, degree: int = 3) -> np.ndarray:
    """``basis_columns`` of ``per_span`` samples per span from each knot on (the samples of
    ``sample_parameters``): sample k lies in span ``k // per_span``, whose basis functions
    are the ``degree + 1`` control points from it on. The NLP can be built from this before
    the curve is known."""
    span = np.arange(n * per_span) // per_span
    return (span[:, None] + np.arange(degree + 1)[None, :]) % n


def _constraints(B, cols, P, tau, par: dict, combined: bool):
    """The limits of every sample as casadi rows: (g_le <= 0, walls >= 0), each of order 1.

    B: three (S (degree + 1),) SX, the values of R0, R1, R2 (``rational_basis``); cols:
    their control points (``basis_columns``); P: (Px, Py) SX (n,); tau = T / T0 (SX scalar);
    par: the ``PARAMETERS`` as SX (q: mean |c'|^2 of the start [m^2], which scales the rows).
    """
    import casadi as ca

    S, width = cols.shape

    def times(Bd, Pk):   # (R P)_k = sum_j R[k, j] P[cols[k, j]]
        Bm = ca.reshape(Bd, width, S).T
        return sum(Bm[:, j] * Pk[cols[:, j].tolist()] for j in range(width))

    T0, q, k = par["T0"], par["q"], par["kappa_max"]
    (cx, cy), (d1x, d1y), (d2x, d2y) = ([times(Bd, Pk) for Pk in P] for Bd in B)
    sp2 = d1x * d1x + d1y * d1y                   # |c'|^2 = (T v)^2
    dot = (d1x * d2x + d1y * d2y) / T0 ** 2        # |c'| a_par T^2 / T0^2
    crs = (d1x * d2y - d1y * d2x) / T0 ** 2        # |c'| a_perp T^2 / T0^2
    tau4 = tau ** 4 * sp2
    if combined:
        accel = [((dot / par["a_par"]) ** 2 + (crs / par["a_perp"]) ** 2 - tau4) / q]
    else:
        accel = [((dot / par["a_par"]) ** 2 - tau4) / q, ((crs / par["a_perp"]) ** 2 - tau4) / q]
    # |kappa| = |c' x c''| / |c'|^3 <= kappa_max, squared and free of the division
    steer = (crs * crs * T0 ** 4 - k ** 2 * sp2 ** 3) / (k ** 2 * q ** 3)
    g_le = ca.vertcat(sp2 / (par["v_max"] * T0) ** 2 - tau ** 2, *accel, steer)
    walls = (par["sdf0"] + par["grad0_x"] * (cx - par["c0_x"]) + par["grad0_y"] * (cy - par["c0_y"])
             - par["margin"])
    return g_le, walls


def build_nlp(cols: np.ndarray, n: int, combined: bool) -> RoundNlp:
    """The IPOPT solver of ``min T`` over n control points at S samples whose basis has the
    sparsity ``cols`` (S, degree + 1) (``basis_columns`` / ``basis_pattern``). The basis
    values, limits, walls and start are parameters, so every round reuses it, and it can be
    built before the curve is known (building the derivatives costs about a solve)."""
    import casadi as ca

    cols = np.asarray(cols, dtype=np.int64)
    S = cols.shape[0]
    Px, Py, tau = ca.SX.sym("Px", n), ca.SX.sym("Py", n), ca.SX.sym("tau")
    par = {name: ca.SX.sym(name, 1 if i < 5 else S) for i, name in enumerate(PARAMETERS)}
    B = [ca.SX.sym(f"R{d}", cols.size) for d in range(3)]
    g_le, walls = _constraints(B, cols, (Px, Py), tau, par, combined)
    nlp = {"x": ca.vertcat(Px, Py, tau), "f": tau, "g": ca.vertcat(g_le, walls),
           "p": ca.vertcat(*par.values(), *B)}
    solver = ca.nlpsol("raceline_nlp", "ipopt", nlp, {
        "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
        "ipopt.tol": IPOPT_TOL, "ipopt.max_iter": IPOPT_MAX_ITER, "ipopt.mu_init": IPOPT_MU_INIT})
    return RoundNlp(solver, cols, n, S, int(g_le.shape[0]))


def solve_round(nlp: RoundNlp, R, P0: np.ndarray, T0: float, lim: RoundLimits, trust: float):
    """One IPOPT solve: ``min T`` over the control points within ``trust`` of P0 (n, 2).

    Args:
      nlp: ``build_nlp``'s solver; R: the ``rational_basis`` triplets at its samples (their
        sparsity must be ``nlp.cols``); P0: start control points [m]; T0: start lap time [s]
        (scales T); lim: RoundLimits at the start curve; trust [m].

    Returns:
      (P (n, 2), T [s], {"status", "iterations", "lap_time_nlp"}).
    """
    n, S = nlp.n, nlp.S
    if not nlp.fits(basis_columns(R)):
        raise ValueError("solve_round: the basis's sparsity is not the one the NLP was built for")
    c0 = lim.c0
    r1 = apply_basis(R[1], P0, S)
    q = float(np.mean(np.sum(r1 * r1, axis=1)))
    values = [T0, q, lim.v_max, lim.kappa_max, lim.margin, lim.a_par, lim.a_perp, lim.sdf0,
              lim.grad0[:, 0], lim.grad0[:, 1], c0[:, 0], c0[:, 1]]
    p = np.concatenate([np.broadcast_to(np.asarray(v, np.float64), (1 if i < 5 else S,))
                        for i, v in enumerate(values)] + [np.asarray(Rd[2], np.float64) for Rd in R])
    x0 = np.concatenate([P0[:, 0], P0[:, 1], [1.0]])
    box = np.full(2 * n, trust)
    sol = nlp.solver(x0=x0, p=p, lbx=np.concatenate([x0[:-1] - box, [0.5]]),
                     ubx=np.concatenate([x0[:-1] + box, [2.0]]),
                     lbg=np.concatenate([np.full(nlp.n_le, -np.inf), np.zeros(S)]),
                     ubg=np.concatenate([np.zeros(nlp.n_le), np.full(S, np.inf)]))
    stats = nlp.solver.stats()
    x = np.asarray(sol["x"]).ravel()
    T = float(x[-1]) * T0
    return (np.stack([x[:n], x[n:2 * n]], axis=1), T,
            {"status": str(stats.get("return_status", "")), "iterations": int(stats.get("iter_count", -1)),
             "lap_time_nlp": T})


def sdf_and_gradient(values, origin, resolution: float, xy):
    """Bilinear signed distance (S,) [m] and its gradient (S, 2) at xy (S, 2), in float64
    (``jaxrace.grid.bilinear_np``: the objective's interpolation, clamped at the border)."""
    return bilinear_np(values, origin, resolution, xy, gradient=True)


def round_limits(problem, cmap: ConstraintMap, c0: np.ndarray) -> RoundLimits:
    """The limits a round holds fixed at the start curve c0 (S, 2): the map's accelerations
    there, the walls linearised there, the planning margin and curvature (with buffers)."""
    a_par, a_perp = (np.asarray(a, np.float64) for a in
                     _limits_at_jit(jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), cmap),
                                    jnp.asarray(c0, jnp.float32)))
    track = problem.track
    sdf0, grad0 = sdf_and_gradient(track.sdf, track.sdf_origin, float(track.sdf_resolution), c0)
    params = problem.params
    return RoundLimits(float(params.v_max), a_par, a_perp, float(params.kappa_max),
                       bool(problem.combined), float(params.margin), sdf0, grad0,
                       np.asarray(c0, np.float64))


# ----------------------------------------------------------------------------- the stage

def nlp_polish(problem, theta, cmap: ConstraintMap | None = None, *, factor: int = 4,
               per_span: int = 8, rounds: int = 2, nlp: RoundNlp | None = None) -> NlpPolishResult:
    """The IPOPT polish of ``theta`` (4n,) on ``cmap`` (default: the problem's nominal map).

    Args:
      factor: spans per span of the start (``refine``); per_span: samples per refined span;
      rounds: IPOPT rounds (trust regions ``TRUST_REGION``, the last repeated);
      nlp: the solver if built already (``build_nlp(basis_pattern(factor n, per_span), ...)``,
        e.g. beside CMA-ES); rebuilt here if its sparsity is not this curve's.

    Returns:
      NlpPolishResult (the refined start if no round improved the dense-checked lap time).
    """
    from jaxrace.optimize import dense_check   # optimize imports this module

    t_start = time.perf_counter()
    cmap = problem.cmap if cmap is None else cmap
    theta_r, spec = refine(theta, problem.spec, factor)
    problem = dataclasses.replace(problem, spec=spec)
    best = dense_check(problem, theta_r, cmap)
    start_lap_time = best.lap_time
    net = control_net_jit(jnp.asarray(theta_r), spec)
    P, W, t = (np.asarray(a, np.float64) for a in net)
    R = rational_basis(W, t, spec.degree, sample_parameters(t, per_span))
    S = int(R[0][0].max()) + 1
    cols = basis_columns(R)
    if rounds > 0 and (nlp is None or nlp.n != spec.n_control or not nlp.fits(cols)):
        nlp = build_nlp(cols, spec.n_control, bool(problem.combined))
    tail = np.asarray(theta_r)[2 * spec.n_control:]   # weights and knots stay fixed
    best_theta, log, T = theta_r, [], best.lap_time
    for k in range(max(int(rounds), 0)):
        t0 = time.perf_counter()
        if not (math.isfinite(T) and T > 0):
            break
        lim = round_limits(problem, cmap, apply_basis(R[0], P, S))
        P_new, _, info = solve_round(nlp, R, P, T, lim, TRUST_REGION[min(k, len(TRUST_REGION) - 1)])
        candidate = np.concatenate([P_new.ravel(), tail])
        check = dense_check(problem, candidate, cmap)
        kept = bool(check.feasible and check.lap_time < best.lap_time)
        log.append(dict(info, lap_time_dense=check.lap_time, feasible=bool(check.feasible),
                        kept=kept, wall_s=time.perf_counter() - t0))
        if kept:
            best_theta, best = candidate, check
        # the next round starts from this one's curve even where the walls' linearisation let
        # it through one (a sample on the corridor's mid-line ridge, where the distance has no
        # gradient): linearised there, the walls push it back
        P, T = P_new, check.lap_time
        if info["status"] not in SOLVED:
            break
    return NlpPolishResult(np.asarray(best_theta, np.float64), spec, float(best.lap_time),
                           float(start_lap_time), log, time.perf_counter() - t_start, best)
