"""The forward-backward speed profile in JAX: jittable, vmappable over candidate paths.

The JAX twin of ``jaxrace.speed_profile.speed_profile`` (NumPy), which re-exports it; the
homeomorphism baseline scores its whole population with it in one compiled call.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def speed_profile_jax(ds, kappa, v_max, a_par_max, a_perp_max, ellipse: bool = False):
    """Forward-backward speed profile in JAX; jit/vmap friendly, float32 safe.

    The closed lap is handled exactly in one backward and one forward pass by starting
    both at the point with the lowest cornering speed limit: no profile can be faster
    than its own limit there, and no pass can push a speed below the global minimum of
    the limit, so the speed at that point is known before the passes.

    Args:
      ds: (N,) segment lengths [m]; kappa: (N,) curvature [1/m].
      v_max: scalar [m/s]; a_par_max, a_perp_max: scalar or (N,) limits [m/s^2] (a
        constraint-map factor already multiplied in).
      ellipse: static; friction ellipse instead of the box model.

    Returns:
      (v (N,), lap_time ()) in the dtype of ``ds``.
    """
    ds = jnp.asarray(ds)
    kappa = jnp.asarray(kappa, ds.dtype)
    n = ds.shape[0]
    a_par = jnp.broadcast_to(jnp.asarray(a_par_max, ds.dtype), (n,))
    a_perp = jnp.broadcast_to(jnp.asarray(a_perp_max, ds.dtype), (n,))
    absk = jnp.abs(kappa)
    safe_k = jnp.where(absk > 0, absk, 1.0)
    v_lim = jnp.where(absk > 0, jnp.minimum(v_max, jnp.sqrt(a_perp / safe_k)), v_max)
    k0 = jnp.argmin(v_lim)
    idx = (jnp.arange(n) + k0) % n
    ds_r, k_r, ap_r, aq_r, vl_r = ds[idx], absk[idx], a_par[idx], a_perp[idx], v_lim[idx]

    def a_avail(a_p, a_q, k, v):
        if not ellipse:
            return a_p
        r = v * v * k / a_q
        return a_p * jnp.sqrt(jnp.maximum(0.0, 1.0 - r * r))

    # backward over i = N-1 .. 0 with v[N] = v[0] = v_lim[0] (the wrap point)
    def bwd(v_next, xs):
        d, vl, ap_n, aq_n, k_n = xs
        v = jnp.minimum(vl, jnp.sqrt(v_next * v_next + 2.0 * a_avail(ap_n, aq_n, k_n, v_next) * d))
        return v, v

    nxt = jnp.roll(jnp.arange(n), -1)
    _, v_b = jax.lax.scan(bwd, vl_r[0], (ds_r, vl_r, ap_r[nxt], aq_r[nxt], k_r[nxt]), reverse=True)

    def fwd(v_prev, xs):
        d, vb_next, ap, aq, k = xs
        v = jnp.minimum(vb_next, jnp.sqrt(v_prev * v_prev + 2.0 * a_avail(ap, aq, k, v_prev) * d))
        return v, v

    _, v_f = jax.lax.scan(fwd, v_b[0], (ds_r[:-1], v_b[1:], ap_r[:-1], aq_r[:-1], k_r[:-1]))
    v_r = jnp.concatenate([v_b[:1], v_f])
    lap = jnp.sum(2.0 * ds_r / (v_r + jnp.roll(v_r, -1)))
    v = jnp.zeros_like(v_r).at[idx].set(v_r)
    return v, lap
