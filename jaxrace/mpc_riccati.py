"""The Riccati backward pass of the MPC's iLQR (box-DDP) on small matrices of scalars.

Split from ``jaxrace.mpc`` (the OCP, the model and the solver loop live there); the
structure of the KS Jacobians it hard-codes is checked in ``tests/test_mpc.py``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


# ---------------------------------------------------------------------------
# Small matrices as nested lists of scalars. Entries are Python numbers (known
# structural zeros and ones, skipped at trace time) or traced scalars; under
# vmap every traced entry becomes one (B,) vector, so a Riccati step compiles to
# a few fused elementwise loops over the laps. XLA on CPU runs the batched tiny
# dot_generals that vmap makes of ``@`` (and stacked (B, 7, 7) slices) some
# 5-40x slower than this form.
# ---------------------------------------------------------------------------

def _const(a, value):
    return isinstance(a, (int, float)) and a == value


def _mul(a, b):
    if _const(a, 0) or _const(b, 0):
        return 0.0
    if _const(a, 1):
        return b
    if _const(b, 1):
        return a
    return a * b


def _add(a, b):
    if _const(a, 0):
        return b
    if _const(b, 0):
        return a
    return a + b


def _dot(xs, ys):
    out = 0.0
    for x, y in zip(xs, ys):
        out = _add(out, _mul(x, y))
    return out


def _smm(a, b):
    cols = list(zip(*b))
    return [[_dot(row, col) for col in cols] for row in a]


def _smv(a, v):
    return [_dot(row, v) for row in a]


def _st(a):
    return [list(col) for col in zip(*a)]


def _sadd(*ms):
    out = ms[0]
    for m in ms[1:]:
        out = [[_add(x, y) for x, y in zip(r, q)] for r, q in zip(out, m)]
    return out


def _vadd(*vs):
    out = vs[0]
    for v in vs[1:]:
        out = [_add(x, y) for x, y in zip(out, v)]
    return out


def _hold(tree, one):
    """Divide the traced entries by a runtime 1.0 (exact): XLA does not duplicate a division
    into its consumers, so each entry is computed once instead of inside every later entry."""
    return jax.tree.map(lambda e: e if isinstance(e, (int, float)) else e / one, tree)


def _dense(m, dtype):
    """Nested list -> array (traced or constant entries)."""
    return jnp.stack([jnp.stack([jnp.asarray(e, dtype) for e in row]) for row in m])


def stage_step(Quu, Qu, lo, hi):
    """Projected Newton step of one stage QP  min 0.5 k'Quu k + Qu'k  s.t. lo <= k <= hi (2-D).

    An input at a bound whose gradient points out of the box is held there
    (active); the Newton step is taken in the others and clipped into the box.
    This is one iteration of Bertsekas' projected Newton method: the backward
    pass stays a plain Riccati recursion, and the outer iterations (with the
    line search) converge to the constrained optimum, where the active set is
    exact. Scalar entries (see the note on small matrices).

    Args:
      Quu: 2 x 2 nested list, positive definite; Qu, lo, hi: length-2 lists with
        lo <= 0 <= hi (the box of the step around the current inputs).
    Returns:
      (k, free, inv): the step [k0, k1], the free masks [f0, f1] as 0/1 floats,
      and the inverse of the free block of Quu (2 x 2, identity on held inputs).
    """
    f = []
    for i in range(2):
        tol = 1e-6 * (hi[i] - lo[i])
        held = ((lo[i] >= -tol) & (Qu[i] > 0)) | ((hi[i] <= tol) & (Qu[i] < 0))
        f.append(1.0 - held.astype(Qu[i].dtype))
    q00 = Quu[0][0] * f[0] + (1.0 - f[0])
    q11 = Quu[1][1] * f[1] + (1.0 - f[1])
    q01 = Quu[0][1] * f[0] * f[1]
    det = q00 * q11 - q01 * q01
    inv = [[q11 / det, -q01 / det], [-q01 / det, q00 / det]]
    g = [Qu[0] * f[0], Qu[1] * f[1]]
    k = [jnp.clip(-(inv[i][0] * g[0] + inv[i][1] * g[1]) * f[i], lo[i], hi[i]) for i in range(2)]
    return k, f, inv


def _augmented_jacobians(jm, dt):
    """A (7 x 7) and B (7 x 2) of the augmented state z = [x, u_prev] from the non-trivial
    KS entries ``jm[i, r]`` = d(x, y, theta)_r / d(theta, delta, v, a, delta_dot)_i."""
    A = [[1.0, 0.0, jm[0, 0], jm[1, 0], jm[2, 0], 0.0, 0.0],
         [0.0, 1.0, jm[0, 1], jm[1, 1], jm[2, 1], 0.0, 0.0],
         [0.0, 0.0, 1.0, jm[1, 2], jm[2, 2], 0.0, 0.0],
         [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
         [0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
         [0.0] * 7, [0.0] * 7]
    B = [[jm[3, 0], jm[4, 0]], [jm[3, 1], jm[4, 1]], [jm[3, 2], jm[4, 2]],
         [0.0, dt], [dt, 0.0], [1.0, 0.0], [0.0, 1.0]]
    return A, B


def _augmented_jacobians_dst(jm, dt):
    """A (9 x 9) and B (9 x 2) of z = [x, u_prev] for the dynamic single track ("dst") from
    ``jm[i, r]`` = d x_r / d(theta, delta, v, r, beta, a, delta_dot)_i. Structure (checked
    in the tests): x and y enter nothing, theta enters only x and y, delta integrates
    delta_dot; the rest is dense."""
    n = 7
    A = [[1.0 if r == c else 0.0 for c in range(2)]
         + [jm[0, r] if r < 2 else (1.0 if r == 2 else 0.0)]
         + [(1.0 if c == 3 else 0.0) if r == 3 else jm[c - 2, r] for c in range(3, n)]
         + [0.0, 0.0] for r in range(n)] + [[0.0] * (n + 2), [0.0] * (n + 2)]
    B = ([[0.0, dt] if r == 3 else [jm[5, r], jm[6, r]] for r in range(n)]
         + [[1.0, 0.0], [0.0, 1.0]])
    return A, B


def _value_hessian(Qzz, Quz, Quu, K, Kt, Quzt, one):
    """V_zz = Q_zz + K^T Q_uu K + K^T Q_uz + Q_uz^T K (nz x nz), symmetric: the upper triangle
    is built and mirrored."""
    KQ = _hold(_smm(Kt, Quu), one)
    nz = len(Qzz)
    Vzz_new = [[None] * nz for _ in range(nz)]
    for i in range(nz):
        for j in range(i, nz):
            e = _add(Qzz[i][j], _add(_dot(KQ[i], [K[0][j], K[1][j]]),
                                     _add(_dot(Kt[i], [Quz[0][j], Quz[1][j]]),
                                          _dot(Quzt[i], [K[0][j], K[1][j]]))))
            Vzz_new[i][j] = Vzz_new[j][i] = e
    return Vzz_new


def backward_pass(lin, U, lo, hi, w: "MPCWeights", dt: float, mu_reg: float = 1e-6):
    """Riccati recursion of the Gauss-Newton LQ subproblem with projected stage steps (box-DDP).

    Augmented state ``z = [x (5), u_prev (2)]`` so that the input-rate cost is a
    stage cost. Structure of the nominal KS step used here (checked in the
    tests against the dense Jacobian): x and y enter nothing (translation
    invariance), theta enters only x and y, delta and v move by dt * input.
    With the dynamic single track's Jacobians (``lin``'s J (N, 7, 7)) z is
    ``[x (7), u_prev (2)]`` (``_augmented_jacobians_dst``).

    Args:
      lin: output of ``_linearise``; U: (N, 2) inputs; lo, hi: (2,) input box;
      w: weights; dt: step [s] (static).
    Returns:
      k (N, 2) feed-forward steps (U + k inside the box) and K (N, 2, nz)
      feedback gains, zero in the rows of inputs held at a bound.
    """
    Jm, g, h, du = lin
    wr = [w.r_da, w.r_ddd]
    wm = [w.r_a, w.r_dd]
    n, nx = g.shape
    nz = nx + 2
    augmented = _augmented_jacobians if nx == 5 else _augmented_jacobians_dst
    # stage k carries the state cost of x_k (k >= 1); x_N is the terminal cost
    g_st = jnp.concatenate([jnp.zeros_like(g[:1]), g[:-1]])
    h_st = jnp.concatenate([jnp.zeros_like(h[:1]), h[:-1]])

    def step(carry, inp):
        Vz_a, Vzz_a = carry
        jm, gs, hs, d, u = inp          # jm[i, r]: d x_r / d direction_i (``augmented``'s layout)
        one = 1.0 + 0.0 * hs[0]          # a runtime 1.0 that XLA cannot fold (see _hold)
        Vz = [Vz_a[i] for i in range(nz)]
        Vzz = [[Vzz_a[i, j] for j in range(nz)] for i in range(nz)]
        A, B = augmented(jm, dt)
        lz = [gs[i] for i in range(nx)] + [-wr[0] * d[0], -wr[1] * d[1]]
        lu = [wr[0] * d[0] + wm[0] * u[0], wr[1] * d[1] + wm[1] * u[1]]
        lzz = [[hs[i] if (i == j and i < nx) else (wr[i - nx] if i == j else 0.0)
                for j in range(nz)] for i in range(nz)]
        luz = [[0.0] * nx + [-wr[0], 0.0], [0.0] * (nx + 1) + [-wr[1]]]
        luu = [[wr[0] + wm[0] + mu_reg, 0.0], [0.0, wr[1] + wm[1] + mu_reg]]

        At, Bt = _st(A), _st(B)
        Qz = _vadd(lz, _smv(At, Vz))
        Qu = _vadd(lu, _smv(Bt, Vz))
        VA = _hold(_smm(Vzz, A), one)
        Qzz = _sadd(lzz, _smm(At, VA))
        Quz = _sadd(luz, _smm(Bt, VA))
        Quu = _sadd(luu, _smm(Bt, _smm(Vzz, B)))
        Qz, Qu, Qzz, Quz, Quu = _hold((Qz, Qu, Qzz, Quz, Quu), one)
        kk, (f0, f1), inv = stage_step(Quu, Qu, [lo[0] - u[0], lo[1] - u[1]],
                                       [hi[0] - u[0], hi[1] - u[1]])
        # feedback only in the free inputs
        Kf = _smm(inv, [[e * f0 for e in Quz[0]], [e * f1 for e in Quz[1]]])
        K = _hold([[-e * f0 for e in Kf[0]], [-e * f1 for e in Kf[1]]], one)
        Kt, Quzt = _st(K), _st(Quz)
        Vz = _vadd(Qz, _smv(Kt, _smv(Quu, kk)), _smv(Kt, Qu), _smv(Quzt, kk))
        Vzz_new = _value_hessian(Qzz, Quz, Quu, K, Kt, Quzt, one)
        dtype = U.dtype
        out = (jnp.stack(kk), _dense(K, dtype))
        return (jnp.stack([jnp.asarray(e, dtype) for e in Vz]), _dense(Vzz_new, dtype)), out

    init = (jnp.concatenate([g[-1], jnp.zeros(2, g.dtype)]),
            jnp.diag(jnp.concatenate([h[-1], jnp.zeros(2, h.dtype)])))
    _, (k, K) = jax.lax.scan(step, init, (Jm, g_st, h_st, du, U), reverse=True, length=n)
    return k, K
