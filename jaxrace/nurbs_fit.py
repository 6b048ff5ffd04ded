"""Fitting a closed NURBS raceline to a closed centerline (linear least squares, optional Adam).

Re-exported by :mod:`jaxrace.nurbs`. The evaluation it measures the fit with
(``nurbs.evaluate_at``) lives in :mod:`jaxrace.nurbs`, which imports this module, so it is
imported at call time.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.nurbs_basis import NurbsSpec, check_spec, find_span, local_basis


def basis_matrix(spec: NurbsSpec, u, t=None) -> np.ndarray:
    """Dense (S, n) periodic B-spline basis (unit weights, float64 numpy) at u (S,).

    t: (n + 1,) breakpoints (uniform if None).
    """
    n, p = spec.n_control, spec.degree
    u = np.asarray(u, dtype=np.float64)
    t = np.linspace(0.0, 1.0, n + 1) if t is None else np.asarray(t, dtype=np.float64)
    U = np.concatenate([t[n - p:n] - 1.0, t[:n], t[:p + 1] + 1.0])
    span = find_span(t, u, xp=np)
    N, _, _ = local_basis(U, span, u, p, xp=np)
    B = np.zeros((u.shape[0], n))
    rows = np.repeat(np.arange(u.shape[0]), p + 1)
    cols = ((span[:, None] + np.arange(p + 1)[None, :]) % n).reshape(-1)
    np.add.at(B, (rows, cols), N.reshape(-1))
    return B


def chord_parameters(xy: np.ndarray) -> np.ndarray:
    """Chord-length parameters u_i in [0, 1) of a closed polyline (N, 2) (u_0 = 0)."""
    seg = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
    return np.concatenate([[0.0], np.cumsum(seg[:-1])]) / seg.sum()


def fit_to_centerline(xy, spec: NurbsSpec | int, *, polish_steps: int = 0,
                      learning_rate: float = 1e-3) -> jnp.ndarray:
    """Initial raceline: a closed NURBS fitted to a closed centerline.

    Linear least squares for the control points at uniform knots and unit weights,
    at chord-length parameters (consistent with the uniform knots: u grows with arc
    length), then optionally ``polish_steps`` of optax Adam on all of theta
    (control points, weights, knots) minimising the same mean squared distance.

    Args:
      xy: (N, 2) closed centerline [m] without repeated closing point, or an object with
        an ``xy`` attribute (a ``Track``); N >= n_control.
      spec: NurbsSpec, or n_control (int) for a cubic with default settings.
      polish_steps: Adam steps after the linear fit (0: none).
      learning_rate: Adam step size.

    Returns:
      theta (4n,) as a float64 numpy-backed jnp array if x64 is on, else float32.
    """
    if isinstance(spec, (int, np.integer)):
        spec = NurbsSpec(int(spec))
    spec = check_spec(spec)
    xy = np.asarray(getattr(xy, "xy", xy), dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"fit_to_centerline: xy must have shape (N, 2), got {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise ValueError("fit_to_centerline: xy contains non-finite values")
    if np.allclose(xy[0], xy[-1]) and xy.shape[0] > 1:
        xy = xy[:-1]  # tolerate a repeated closing point
    n = spec.n_control
    if xy.shape[0] < n:
        raise ValueError(f"fit_to_centerline: need at least n_control = {n} centerline points, "
                         f"got {xy.shape[0]}")
    u = chord_parameters(xy)
    B = basis_matrix(spec, u)
    P, *_ = np.linalg.lstsq(B, xy, rcond=None)
    theta = np.concatenate([P.reshape(-1), np.zeros(n), np.zeros(n)])
    if polish_steps > 0:
        theta = _polish(theta, spec, xy, u, polish_steps, learning_rate)
    return jnp.asarray(theta)


def fit_error(theta, spec: NurbsSpec, xy, u=None) -> float:
    """RMS distance [m] between c(u_i) and xy_i (N, 2) at chord parameters u_i."""
    from jaxrace.nurbs import evaluate_at  # nurbs imports this module

    xy = np.asarray(getattr(xy, "xy", xy), dtype=np.float64)
    u = chord_parameters(xy) if u is None else u
    c = np.asarray(evaluate_at(jnp.asarray(theta), spec, jnp.asarray(u)).c)
    return float(np.sqrt(np.mean(np.sum((c - xy) ** 2, axis=1))))


def _polish(theta, spec, xy, u, steps, learning_rate):
    import optax

    from jaxrace.nurbs import evaluate_at  # nurbs imports this module

    theta = jnp.asarray(theta)
    xy_j = jnp.asarray(xy, dtype=theta.dtype)
    u_j = jnp.asarray(u, dtype=theta.dtype)

    def loss(th, xy_a, u_a):
        c = evaluate_at(th, spec, u_a).c
        return jnp.mean(jnp.sum((c - xy_a) ** 2, axis=1))

    opt = optax.adam(learning_rate)

    @jax.jit
    def run(th, xy_a, u_a):
        def step(carry, _):
            th, state = carry
            g = jax.grad(loss)(th, xy_a, u_a)
            upd, state = opt.update(g, state, th)
            return (optax.apply_updates(th, upd), state), None

        (th, _), _ = jax.lax.scan(step, (th, opt.init(th)), None, length=steps)
        return th

    best = run(theta, xy_j, u_j)
    # keep the linear fit if the polish did not help (it never should, but never make it worse)
    if float(loss(best, xy_j, u_j)) < float(loss(theta, xy_j, u_j)):
        theta = best
    return np.asarray(theta, dtype=np.float64)
