"""Minimum-curvature raceline (after Heilmeier et al. 2020), single-shot and iterative.

The raceline is ``r_i = p_i + alpha_i n_i``: the knots ``p_i`` of a reference line resampled
at uniform arc length, moved by ``alpha_i`` along the reference's left normals ``n_i``.
A uniform periodic cubic spline through the ``r_i`` gives the raceline; its curvature at
the knots

    kappa_i = (x'_i y''_i - y'_i x''_i) / (x'_i^2 + y'_i^2)^(3/2)

is nonlinear in alpha because x', y' move with alpha too. Linearised around alpha_k it is
affine, ``kappa ~ A alpha + b``, and ``sum_i kappa_i^2`` becomes the QP

    min_alpha  0.5 alpha^T H alpha + f^T alpha,   H = 2 A^T A,  f = 2 A^T b
    s.t.       -(w_right - margin) <= alpha <= w_left - margin      (and |A alpha + b| <= kappa_max)

written in the solver's 0.5 convention. (Handing a ``0.5``-convention solver ``A^T A`` as H
with ``f = 2 A^T b``, the mistake NOTES.md points out, doubles the unconstrained step.)

Linearisations:
* ``"exact"``: first-order Taylor expansion of kappa(alpha) at alpha_k (x', y' and the
  denominator move with alpha). Default.
* ``"frozen"``: Heilmeier's published one: x', y' (and the denominator) are frozen at
  the reference line and only x'', y'' move. On tracks whose radii are not much larger
  than the offsets (F1TENTH) it is biased: moving outward on a circle scales x'' up with
  the radius while x' stays frozen, so it reads as *more* curvature and the single-shot
  solution hugs the inside of a constant-radius turn.

The iterative variant re-linearises around the last solution until the linearisation's
curvature error ``max_i |kappa_lin_i - kappa_i|`` at the new solution is below ``tol``.

Scaling: the curvature operators D1, D2 are dense (the inverse of a cyclic tridiagonal
matrix), so the dense QP costs O(m^3) (a 350 m track at 0.2 m, m = 1750 knots, ran for
minutes). Beyond ``DENSE_MAX_KNOTS`` knots (``solver="auto"``) the same QP is solved in
sparse form: the knot second derivatives ``Mx, My`` and the curvatures ``r`` become
variables tied by the spline's own banded relations (``T M = S p``, ``jaxrace.path.
periodic_spline_sparse``), so every matrix has a few entries per row,

    min ||r||^2   s.t.  T Mx - S (n_x alpha) = S x0,  T My - S (n_y alpha) = S y0,
                        r - G (alpha, Mx, My) = b,    lo <= alpha <= hi  (|r| <= kappa_max),

solved by a primal-dual interior point method on the sparse KKT system (scipy's SuperLU)
and polished to the exact active-set solution (``solve_box_qp_sparse``). Same optimum as
the dense QP (to ~1e-9 m); O(m) memory, about O(m) time per Newton step.

The minimum-curvature line is the core's first curve (``jaxrace.optimize.initial_path``) as
well as a baseline of the paper's Table I: it lives here, in the core, and
``jaxrace.baselines.mincurv`` re-exports it. The QP solvers are in ``jaxrace.qp_solvers``.
"""
from __future__ import annotations

import functools

import numpy as np

from jaxrace.path import curvature as _curvature
from jaxrace.path import periodic_spline_operators, periodic_spline_sparse, sample_uniform_spline
from jaxrace.qp_solvers import _conic, _quiet_stdout, solve_box_qp_sparse  # noqa: F401  (re-exported)
from jaxrace.speed_profile import BaselineResult, Limits, profile_result, resample_closed


LINEARISATIONS = ("exact", "frozen")
DENSE_MAX_KNOTS = 600   # solver="auto": the dense QP (qpOASES) up to this many knots, sparse beyond


def spline_curvature(px, py, d1, d2):
    """Curvature (m,) at the knots of the uniform periodic spline through (px, py) (m,) each.

    ``d1, d2``: the dense (m, m) operators of ``periodic_spline_operators``, or the
    ``SparseSpline`` of ``sparse_spline(m)`` (then d2 is ignored: pass None).
    """
    if isinstance(d1, SparseSpline):
        xp, yp, xpp, ypp = d1.derivatives(px, py)
    else:
        xp, yp, xpp, ypp = d1 @ px, d1 @ py, d2 @ px, d2 @ py
    return _curvature(np.stack([xp, yp], -1), np.stack([xpp, ypp], -1))


class SparseSpline:
    """The uniform periodic cubic spline through m knots in sparse form.

    ``T M = S p`` gives the knot second derivatives M of knot values p, and ``P1 p + Q1 M``
    the first derivatives (``jaxrace.path.periodic_spline_sparse``); T is factorised once.
    """

    def __init__(self, m: int):
        from scipy.sparse.linalg import splu

        self.m = m
        self.T, self.S, self.P1, self.Q1 = periodic_spline_sparse(m)
        self._lu = splu(self.T.tocsc())

    def second(self, p):
        """Knot second derivatives (m,) of knot values p (m,)."""
        return self._lu.solve(self.S @ np.asarray(p, dtype=float))

    def derivatives(self, px, py):
        """(x', y', x'', y'') at the knots, each (m,)."""
        mx, my = self.second(px), self.second(py)
        return self.P1 @ px + self.Q1 @ mx, self.P1 @ py + self.Q1 @ my, mx, my


@functools.lru_cache(maxsize=8)
def sparse_spline(m: int) -> SparseSpline:
    """A cached ``SparseSpline`` for m knots."""
    return SparseSpline(m)


def linearised_curvature(xy, normal, alpha, d1, d2, linearisation: str = "exact"):
    """Affine model kappa(alpha') ~ A alpha' + b of the knot curvature around alpha.

    Args:
      xy: (m,2) reference knots [m]; normal: (m,2) unit left normals; alpha: (m,) offsets
        [m] to linearise around; d1, d2: (m,m) operators of ``periodic_spline_operators``;
      linearisation: "exact" (Taylor) or "frozen" (Heilmeier: x', y' kept fixed).

    Returns:
      (A (m,m) [1/m^2], b (m,) [1/m]).
    """
    if linearisation not in LINEARISATIONS:
        raise ValueError(f"linearisation: expected one of {LINEARISATIONS}, got {linearisation!r}")
    nx, ny = normal[:, 0], normal[:, 1]
    px, py = xy[:, 0] + alpha * nx, xy[:, 1] + alpha * ny
    xp, yp, xpp, ypp = d1 @ px, d1 @ py, d2 @ px, d2 @ py
    q = xp * xp + yp * yp
    den = q ** 1.5
    # derivatives of x', y', x'', y'' with respect to alpha_j: D @ diag(n)
    dxpp, dypp = d2 * nx[None, :], d2 * ny[None, :]
    a = (xp[:, None] * dypp - yp[:, None] * dxpp) / den[:, None]
    kappa = (xp * ypp - yp * xpp) / den
    if linearisation == "exact":
        dxp, dyp = d1 * nx[None, :], d1 * ny[None, :]
        a = a + (dxp * ypp[:, None] - dyp * xpp[:, None]) / den[:, None] \
            - 3.0 * kappa[:, None] * (xp[:, None] * dxp + yp[:, None] * dyp) / q[:, None]
    b = kappa - a @ alpha
    return a, b


def linearised_curvature_sparse(xy, normal, alpha, linearisation: str = "exact"):
    """Sparse affine model of the knot curvature around alpha (see ``linearised_curvature``).

    Variables z = (alpha, Mx, My) (3m,): the offsets and the knot second derivatives of the
    spline through the moved knots p = xy + alpha n. The curvature is ``G z + b`` subject to
    the spline relations ``E z = e`` (``T M = S p`` for x and y).

    Returns:
      (G (m, 3m), b (m,), E (2m, 3m), e (2m,)) with G, E scipy.sparse CSR, and z (3m,) at alpha.
    """
    import scipy.sparse as sps

    if linearisation not in LINEARISATIONS:
        raise ValueError(f"linearisation: expected one of {LINEARISATIONS}, got {linearisation!r}")
    m = len(xy)
    sp = sparse_spline(m)
    nx, ny = normal[:, 0], normal[:, 1]
    px, py = xy[:, 0] + alpha * nx, xy[:, 1] + alpha * ny
    xp, yp, xpp, ypp = sp.derivatives(px, py)
    q = xp * xp + yp * yp
    den = q ** 1.5
    kappa = (xp * ypp - yp * xpp) / den
    c_xpp, c_ypp = -yp / den, xp / den                   # d kappa / d x'', d y''
    if linearisation == "exact":                          # d kappa / d x', d y'
        c_xp, c_yp = ypp / den - 3.0 * kappa * xp / q, -xpp / den - 3.0 * kappa * yp / q
    else:
        c_xp, c_yp = np.zeros(m), np.zeros(m)
    diag = sps.diags
    g = sps.hstack([diag(c_xp) @ sp.P1 @ diag(nx) + diag(c_yp) @ sp.P1 @ diag(ny),
                    diag(c_xp) @ sp.Q1 + diag(c_xpp), diag(c_yp) @ sp.Q1 + diag(c_ypp)]).tocsr()
    z = np.concatenate([alpha, xpp, ypp])
    b = kappa - g @ z
    e_mat = sps.bmat([[-(sp.S @ diag(nx)), sp.T, None], [-(sp.S @ diag(ny)), None, sp.T]]).tocsr()
    e_vec = np.concatenate([sp.S @ xy[:, 0], sp.S @ xy[:, 1]])
    return g, b, e_mat, e_vec, z


def _offset_bounds(lo, hi, alpha_ref, trust):
    """(lbx, ubx) of the offsets: the corridor [lo, hi] within ``trust`` of ``alpha_ref``
    (no trust region if None); ValueError if they leave no room anywhere."""
    lbx, ubx = np.asarray(lo, float).copy(), np.asarray(hi, float).copy()
    if trust is not None:
        lbx = np.maximum(lbx, alpha_ref - trust)
        ubx = np.minimum(ubx, alpha_ref + trust)
    if np.any(lbx > ubx):
        raise ValueError("solve_curvature_qp: empty bounds (lower > upper somewhere); "
                         "is the margin larger than the half-width?")
    return lbx, ubx


def solve_curvature_qp_sparse(xy, normal, alpha, lo, hi, kappa_max: float | None = None,
                              linearisation: str = "exact", alpha_ref=None,
                              trust: float | None = None):
    """The QP of ``solve_curvature_qp`` for the model ``linearised_curvature_sparse`` at alpha,
    in sparse form (see the module doc): ``min ||r||^2`` over (alpha, Mx, My, r).

    Returns:
      (alpha_new (m,), (G, b) of the model, so that the linearised curvature of any z is
      ``G z + b``, z_new (3m,), and the info of ``solve_box_qp_sparse``).
    """
    import scipy.sparse as sps

    m = len(xy)
    g_mat, b_vec, e_mat, e_vec, z0 = linearised_curvature_sparse(xy, normal, alpha, linearisation)
    lbx, ubx = _offset_bounds(lo, hi, alpha_ref, trust)
    pinned = ubx - lbx <= 1e-12
    ubx = np.where(pinned, lbx + 1e-9, ubx)     # a zero-width corridor: pin (nearly) exactly
    # x = (alpha, Mx, My, r): H = 2 I on r; E z = e; r - G z = b
    n3 = 3 * m
    h = sps.block_diag([sps.csr_matrix((n3, n3)), 2.0 * sps.identity(m)], format="csc")
    a = sps.bmat([[e_mat, None], [-g_mat, sps.identity(m)]], format="csc")
    rhs = np.concatenate([e_vec, b_vec])
    kmax = np.inf if kappa_max is None else float(kappa_max)
    lo_x = np.concatenate([lbx, np.full(2 * m, -np.inf), np.full(m, -kmax)])
    hi_x = np.concatenate([ubx, np.full(2 * m, np.inf), np.full(m, kmax)])
    x0 = np.concatenate([z0, g_mat @ z0 + b_vec])
    x, info = solve_box_qp_sparse(h, np.zeros(4 * m), a, rhs, lo_x, hi_x, x0)
    return np.clip(x[:m], lbx, ubx), (g_mat, b_vec), x[:n3], info


def solve_curvature_qp(a, b, lo, hi, kappa_max: float | None = None, solver: str = "qpoases",
                       alpha_ref=None, trust: float | None = None):
    """Bounded least squares ``min ||A alpha + b||^2`` as a QP through casadi's conic interface.

    Args:
      a: (m,m); b: (m,); lo, hi: (m,) bounds on alpha [m]; kappa_max: optional bound on the
        linearised |curvature| [1/m]; solver: casadi conic plugin ("qpoases" default, active
        set; "osqp", "proxqp", ...). If the solver reports failure, OSQP (polished) is tried.
      alpha_ref, trust: optional trust region |alpha - alpha_ref| <= trust [m].

    Returns:
      alpha (m,) [m].
    """
    import casadi as ca

    m = a.shape[1]
    h = 2.0 * a.T @ a             # 0.5 a^T H a convention of casadi's conic interface
    g = 2.0 * a.T @ b
    lbx, ubx = _offset_bounds(lo, hi, alpha_ref, trust)
    if kappa_max is not None:
        amat, lba, uba = a, -kappa_max - b, kappa_max - b
    else:
        amat, lba, uba = np.zeros((0, m)), np.zeros(0), np.zeros(0)
    status = ""
    for name in dict.fromkeys([solver, "osqp"]):
        qp = _conic(name, m, amat.shape[0])
        sol = qp(h=ca.DM(0.5 * (h + h.T)), g=g, a=ca.DM(amat), lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        stats = qp.stats()
        if stats.get("success", False):
            return np.clip(np.asarray(sol["x"]).ravel(), lbx, ubx)
        status += f"{name}: {stats.get('return_status')}; "
    raise RuntimeError(f"solve_curvature_qp: QP failed ({status})")


def _curvature_operators(m: int, solver: str):
    """(use_sparse, dense_solver, d1, d2) of ``mincurv_offsets`` for m knots and ``solver``."""
    use_sparse = solver == "sparse" or (solver == "auto" and m > DENSE_MAX_KNOTS)
    dense_solver = "qpoases" if solver in ("auto", "sparse") else solver
    if use_sparse:
        d1, d2 = sparse_spline(m), None
    else:
        d1, d2 = periodic_spline_operators(m)
    return use_sparse, dense_solver, d1, d2


def _linearised_qp(xy, normal, alpha, lo, hi, kappa_max, linearisation, trust, ops):
    """One QP on the curvature linearised around alpha: (new alpha, its linearised knot
    curvature, the sparse solver's info or None)."""
    use_sparse, dense_solver, d1, d2 = ops
    if use_sparse:
        new, (g_mat, b_vec), _, qp_info = solve_curvature_qp_sparse(
            xy, normal, alpha, lo, hi, kappa_max, linearisation, alpha, trust)
        px, py = xy[:, 0] + new * normal[:, 0], xy[:, 1] + new * normal[:, 1]
        return new, g_mat @ np.concatenate([new, d1.second(px), d1.second(py)]) + b_vec, qp_info
    a, b = linearised_curvature(xy, normal, alpha, d1, d2, linearisation)
    new = solve_curvature_qp(a, b, lo, hi, kappa_max, dense_solver, alpha, trust)
    return new, a @ new + b, None


def mincurv_offsets(xy, normal, lo, hi, *, iterative: bool = False, linearisation: str = "exact",
                    kappa_max: float | None = None, tol: float = 1e-3, max_iter: int = 30,
                    solver: str = "auto"):
    """Offsets alpha along the normals that minimise the sum of squared knot curvatures.

    Args:
      xy: (m,2) reference knots at uniform arc length [m]; normal: (m,2) unit left normals;
      lo, hi: (m,) bounds on alpha [m]; iterative: re-linearise until converged;
      linearisation: "exact" or "frozen"; kappa_max: optional |kappa| bound [1/m];
      tol: curvature error [1/m] that stops the iteration; max_iter: cap on QPs;
      solver: "auto" (dense qpOASES up to ``DENSE_MAX_KNOTS`` knots, "sparse" beyond),
        "sparse" (the sparse interior point of the module doc, O(m) per step) or a casadi
        conic plugin for the dense QP ("qpoases", "osqp", ...; O(m^3)).

    Returns:
      (alpha (m,), info dict with iterations, curvature error history, final knot curvature,
      and the solver used).
    """
    xy, normal = np.asarray(xy, float), np.asarray(normal, float)
    m = xy.shape[0]
    ops = _curvature_operators(m, solver)
    alpha = np.zeros(m)

    def knot_kappa(al):
        return spline_curvature(xy[:, 0] + al * normal[:, 0], xy[:, 1] + al * normal[:, 1], *ops[2:])

    f = float(np.sum(knot_kappa(alpha) ** 2))
    errors, objectives, qp_stats = [], [f], []
    trust = None
    it = 0
    for it in range(1, (max_iter if iterative else 1) + 1):
        new, lin, qp_info = _linearised_qp(xy, normal, alpha, lo, hi, kappa_max, linearisation,
                                           trust, ops)
        if qp_info is not None:
            qp_stats.append(qp_info)
        err = float(np.max(np.abs(lin - knot_kappa(new))))
        f_new = float(np.sum(knot_kappa(new) ** 2))
        errors.append(err)
        if iterative and linearisation == "exact" and f_new > f:
            # Gauss-Newton step made things worse: retry from alpha in a smaller trust region
            trust = 0.5 * float(np.max(np.abs(new - alpha)))
            if trust < 1e-6:
                break
            continue
        step = float(np.max(np.abs(new - alpha)))
        alpha, f = new, f_new
        objectives.append(f)
        trust = None if trust is None else 2.0 * trust
        if err < tol or step < 1e-6:
            break
    info = {"iterations": it, "curvature_error": errors, "objective": objectives,
            "knot_kappa": knot_kappa(alpha), "converged": bool(errors[-1] < tol),
            "solver": "sparse" if ops[0] else ops[1]}
    if qp_stats:
        info["qp"] = qp_stats
    return alpha, info


def mincurv(track, limits: Limits = Limits(), margin: float = 0.3, *, step: float = 0.2,
            iterative: bool = False, linearisation: str = "exact", kappa_max: float | None = None,
            tol: float = 1e-3, max_iter: int = 30, n_sub: int = 4, solver: str = "auto",
            scale=1.0) -> BaselineResult:
    """Minimum-curvature raceline on a Track, scored by the speed profile.

    Args:
      track: a jaxrace Track (xy, w_right, w_left used).
      limits: point-mass limits for the lap time; margin: clearance from the walls [m].
      step: knot spacing on the resampled centerline [m]; n_sub: raceline samples per knot
        interval in the result (spacing step/n_sub).
      iterative, linearisation, kappa_max, tol, max_iter, solver: see ``mincurv_offsets``.
      scale: scalar factor on the acceleration limits (a per-point map needs the result's
        points: score ``result.xy`` with ``profile_result`` instead).

    Returns:
      BaselineResult named "mincurv" or "mincurv_iterative"; info holds alpha, the knots and
      the solver history.
    """
    path, (wr, wl) = resample_closed(np.asarray(track.xy), step, track.w_right, track.w_left)
    lo, hi = -(wr - margin), wl - margin
    if np.any(lo > hi):
        raise ValueError(f"mincurv: margin {margin} m leaves no room where the track is "
                         f"{float(np.min(wr + wl)):.3f} m wide")
    alpha, info = mincurv_offsets(path.xy, path.normal, lo, hi, iterative=iterative,
                                  linearisation=linearisation, kappa_max=kappa_max, tol=tol,
                                  max_iter=max_iter, solver=solver)
    knots = path.xy + alpha[:, None] * path.normal
    name = "mincurv_iterative" if iterative else "mincurv"
    return profile_result(name, sample_uniform_spline(knots, n_sub), limits, scale, alpha=alpha, knots=knots,
                          reference=path.xy, lo=lo, hi=hi, margin=margin, **info)
