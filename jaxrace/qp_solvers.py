"""The QP solvers of the minimum-curvature line (:mod:`jaxrace.min_curvature`).

* ``solve_box_qp_sparse``: a convex QP with sparse H, A, equality constraints and box
  bounds; Mehrotra predictor-corrector interior point on the sparse KKT system (scipy's
  SuperLU), polished to the exact active-set solution. O(m) memory.
* ``_conic``: a cached casadi conic (qpOASES, OSQP, ...) for the dense QP, built with
  qpOASES's licence banner silenced (``_quiet_stdout``).

casadi is imported when a dense solver is first built, so importing the core (which uses
the minimum-curvature line as its first curve) does not load it.
"""
from __future__ import annotations

import contextlib
import functools
from typing import NamedTuple

import numpy as np


# --------------------------------------------------------------------------------------
# sparse: interior point and active-set polish
# --------------------------------------------------------------------------------------
class _BoxQP(NamedTuple):
    """``min 0.5 x^T H x + g^T x  s.t.  A x = b,  lo <= x <= hi`` (H, A, A^T sparse CSC)."""

    h: object
    g: np.ndarray
    a: object
    at: object
    b: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    L: np.ndarray        # finite lower bounds
    U: np.ndarray        # finite upper bounds


def _box_qp(h, g, a, b, lo, hi) -> _BoxQP:
    import scipy.sparse as sps

    h, a = sps.csc_matrix(h), sps.csc_matrix(a)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    L, U = np.isfinite(lo), np.isfinite(hi)
    if np.any(lo[L & U] >= hi[L & U]):
        raise ValueError("solve_box_qp_sparse: empty or degenerate bounds (lo >= hi somewhere)")
    return _BoxQP(h, g, a, a.T.tocsc(), b, lo, hi, L, U)


def _interior_start(qp: _BoxQP, x0) -> np.ndarray:
    """A start strictly inside the finite bounds (1 % of the span from each)."""
    lo, hi, L, U = qp.lo, qp.hi, qp.L, qp.U
    x = np.zeros(qp.h.shape[0]) if x0 is None else np.asarray(x0, float).copy()
    span = np.where(L & U, hi - lo, 1.0)
    x = np.where(L, np.maximum(x, lo + 0.01 * span), x)
    x = np.where(U, np.minimum(x, hi - 0.01 * span), x)
    both = L & U & ((x <= lo) | (x >= hi))
    x[both] = 0.5 * (lo[both] + hi[both])
    return x


def _frac(v, dv):
    """Largest step in (0, 1] that keeps v + step dv >= 0."""
    neg = dv < 0
    return min(1.0, float(np.min(-v[neg] / dv[neg]))) if np.any(neg) else 1.0


def _newton_step(qp: _BoxQP, x, y, zl, zu, sl, su, rd, rp, mu, n_bounds, reg):
    """One Mehrotra predictor-corrector step on the KKT system: the new (x, y, zl, zu, sl, su)."""
    import scipy.sparse as sps
    from scipy.sparse.linalg import splu

    L, U, n = qp.L, qp.U, qp.h.shape[0]
    sig = np.where(L, zl / sl, 0.0) + np.where(U, zu / su, 0.0)
    kkt = sps.bmat([[qp.h + sps.diags(sig), qp.at], [qp.a, reg]], format="csc")
    lu = splu(kkt)

    def solve(tau_l, tau_u):
        rhs_x = -rd + np.where(L, tau_l / sl, 0.0) - np.where(U, tau_u / su, 0.0)
        sol = lu.solve(np.concatenate([rhs_x, -rp]))
        dx, dy = sol[:n], sol[n:]
        dzl = np.where(L, (tau_l - zl * dx) / sl, 0.0)
        dzu = np.where(U, (tau_u + zu * dx) / su, 0.0)
        return dx, dy, dzl, dzu

    # predictor (affine scaling): complementarity targets 0
    dx, dy, dzl, dzu = solve(np.where(L, -sl * zl, 0.0), np.where(U, -su * zu, 0.0))
    ap = min(_frac(sl[L], dx[L]), _frac(su[U], -dx[U]))
    ad = min(_frac(zl[L], dzl[L]), _frac(zu[U], dzu[U]))
    mu_aff = float((np.sum(((sl + ap * dx) * (zl + ad * dzl))[L])
                    + np.sum(((su - ap * dx) * (zu + ad * dzu))[U])) / max(n_bounds, 1))
    sigma = (mu_aff / mu) ** 3 if mu > 0 else 0.0
    # corrector: centring plus the second-order term of the predictor
    tau_l = np.where(L, sigma * mu - sl * zl - dx * dzl, 0.0)
    tau_u = np.where(U, sigma * mu - su * zu + dx * dzu, 0.0)
    dx, dy, dzl, dzu = solve(tau_l, tau_u)
    ap = 0.995 * min(_frac(sl[L], dx[L]), _frac(su[U], -dx[U]))
    ad = 0.995 * min(_frac(zl[L], dzl[L]), _frac(zu[U], dzu[U]))
    x, y = x + ap * dx, y + ad * dy
    sl = np.where(L, sl + ap * dx, 1.0)
    su = np.where(U, su - ap * dx, 1.0)
    return x, y, zl + ad * dzl, zu + ad * dzu, sl, su


def _interior_point(qp: _BoxQP, x, tol: float, max_iter: int):
    """Iterate to tolerance: (x, sl, su, zl, zu, iterations); RuntimeError if not converged."""
    import scipy.sparse as sps

    L, U, k = qp.L, qp.U, qp.a.shape[0]
    y = np.zeros(k)
    zl, zu = np.where(L, 1.0, 0.0), np.where(U, 1.0, 0.0)
    n_bounds = int(L.sum() + U.sum())
    scale_g = 1.0 + float(np.max(np.abs(qp.g), initial=0.0))
    scale_b = 1.0 + float(np.max(np.abs(qp.b), initial=0.0))
    reg = sps.diags(np.full(k, -1e-13))
    sl, su = np.where(L, x - qp.lo, 1.0), np.where(U, qp.hi - x, 1.0)   # slacks, kept as variables
    it = 0
    for it in range(1, max_iter + 1):
        rd = qp.h @ x + qp.g + qp.at @ y - zl + zu
        rp = qp.a @ x - qp.b
        mu = float((np.sum((sl * zl)[L]) + np.sum((su * zu)[U])) / max(n_bounds, 1))
        if (np.max(np.abs(rd)) <= tol * scale_g and np.max(np.abs(rp), initial=0.0) <= tol * scale_b
                and mu <= tol):
            break
        x, y, zl, zu, sl, su = _newton_step(qp, x, y, zl, zu, sl, su, rd, rp, mu, n_bounds, reg)
    else:
        raise RuntimeError(f"solve_box_qp_sparse: interior point not converged after {max_iter} "
                           f"iterations (mu {mu:.2e}, primal {np.max(np.abs(rp)):.2e}, "
                           f"dual {np.max(np.abs(rd)):.2e})")
    return x, sl, su, zl, zu, it


def _active_set_polish(qp: _BoxQP, x_ip, sl, su, zl, zu) -> tuple[np.ndarray, bool]:
    """Fix the bounds the interior point found active and solve the equality-constrained QP
    exactly, repeated while bounds or multiplier signs disagree: (x, polished)."""
    import scipy.sparse as sps
    from scipy.sparse.linalg import splu

    h, a, lo, hi, L, U = qp.h, qp.a, qp.lo, qp.hi, qp.L, qp.U
    n, k = h.shape[0], a.shape[0]
    sl, su = np.where(L, sl, np.inf), np.where(U, su, np.inf)
    state = np.zeros(n, dtype=np.int8)
    state[L & (sl < zl)] = -1
    state[U & (su < zu)] = 1
    for _ in range(20):
        act = np.flatnonzero(state)
        sel = sps.csr_matrix((np.ones(act.size), (np.arange(act.size), act)), shape=(act.size, n))
        kkt = sps.bmat([[h, qp.at, sel.T], [a, None, None], [sel, None, None]], format="csc")
        v = np.where(state[act] > 0, hi[act], lo[act])
        try:
            sol = splu(kkt).solve(np.concatenate([-qp.g, qp.b, v]))
        except RuntimeError:      # singular (e.g. a bound made an equality redundant)
            break
        xp, nu = sol[:n], sol[n + k:]
        new = state.copy()
        free = state == 0
        slack = 1e-9 * np.maximum(1.0, np.where(L & U, hi - lo, 1.0))
        new[free & L & (xp < lo - slack)] = -1
        new[free & U & (xp > hi + slack)] = 1
        # multiplier signs: at a lower bound nu <= 0, at an upper bound nu >= 0
        mult = np.zeros(n)
        mult[act] = nu
        new[(state == -1) & (mult > 0)] = 0
        new[(state == 1) & (mult < 0)] = 0
        if np.array_equal(new, state):
            return np.clip(xp, lo, hi), True
        state = new
    return np.clip(x_ip, lo, hi), False


def solve_box_qp_sparse(h, g, a, b, lo, hi, x0=None, *, tol: float = 1e-9, max_iter: int = 100):
    """Convex QP ``min 0.5 x^T H x + g^T x  s.t.  A x = b,  lo <= x <= hi`` with sparse H, A.

    Bounds may be -inf / +inf (unbounded variables). Mehrotra predictor-corrector
    interior point on the sparse KKT system (SuperLU), then a polish: the bounds the
    interior point found active are fixed and the equality-constrained QP is solved
    exactly (repeated, primal-dual active set style, while bounds or multiplier signs
    disagree), so the answer is the active-set solution, not an interior approximation.

    Args:
      h: (n, n) sparse positive semidefinite; g: (n,); a: (k, n) sparse full row rank;
      b: (k,); lo, hi: (n,) with lo < hi where finite; x0: optional start (n,).
    Returns:
      (x (n,), info dict: iterations, polished, primal/dual residuals).
    Raises:
      RuntimeError if the interior point does not converge.
    """
    qp = _box_qp(h, g, a, b, lo, hi)
    x, sl, su, zl, zu, it = _interior_point(qp, _interior_start(qp, x0), tol, max_iter)
    x, polished = _active_set_polish(qp, x.copy(), sl, su, zl, zu)
    return x, {"iterations": it, "polished": polished,
               "primal_residual": float(np.max(np.abs(qp.a @ x - b), initial=0.0))}


# --------------------------------------------------------------------------------------
# dense: casadi's conic interface
# --------------------------------------------------------------------------------------
@contextlib.contextmanager
def _quiet_stdout():
    """Discard what is printed to stdout for the duration (Python's ``sys.stdout`` and the
    process's C-level fd 1).

    qpOASES prints its licence banner from the constructor of its QP object, i.e. while
    casadi builds the ``conic``, before any option applies (``printLevel = "none"`` silences
    the solves, not the banner; casadi's wheels are built without
    ``WITH_NO_QPOASES_BANNER``). casadi sends it to C++ ``std::cout`` or, when
    ``sys.stdout`` is not the process's own (pytest, Jupyter), through ``sys.stdout``; both
    are swapped for sinks here. Only output, never results, is affected; if fd 1 cannot be
    redirected, only ``sys.stdout`` is.
    """
    import ctypes
    import io
    import os
    import sys

    with contextlib.suppress(Exception):
        sys.stdout.flush()                 # what was printed before still goes out
    with contextlib.redirect_stdout(io.StringIO()):
        try:
            libc = ctypes.CDLL(None)
            libc.fflush(None)
            saved = os.dup(1)
        except (OSError, ValueError, AttributeError):
            yield
            return
        try:
            with open(os.devnull, "wb") as null:
                os.dup2(null.fileno(), 1)
            yield
        finally:
            libc.fflush(None)  # the banner may still sit in the C stdio buffer: drop it here
            os.dup2(saved, 1)
            os.close(saved)


@functools.lru_cache(maxsize=16)
def _conic(solver: str, m: int, n_con: int):
    """A casadi QP solver for dense (m x m) H and (n_con x m) A, cached (qpOASES prints a
    banner at construction, and building the interface costs more than a small solve).

    Solver chatter: qpOASES ``printLevel = "none"`` (no iteration output), OSQP
    ``verbose = False``; the construction banner of qpOASES is discarded by
    ``_quiet_stdout`` (no option reaches it)."""
    import casadi as ca

    opts = {"error_on_fail": False}
    if solver == "osqp":
        # polishing turns ADMM's approximate answer into the active-set solution
        opts["osqp"] = {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 200000,
                        "polish": True}
    elif solver == "qpoases":
        opts.update(printLevel="none", enableRegularisation=True)
    with _quiet_stdout():
        return ca.conic("mincurv", solver, {"h": ca.Sparsity.dense(m, m),
                                            "a": ca.Sparsity.dense(n_con, m)}, opts)
