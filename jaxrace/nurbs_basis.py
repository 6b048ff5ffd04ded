"""Closed (periodic) NURBS: the spec, the parameter layout of ``theta`` and the B-spline basis.

The building blocks of :mod:`jaxrace.nurbs` (which re-exports every name here; see its
docstring for the closure scheme and the layout of ``theta``): :class:`NurbsSpec`,
``theta`` <-> (control points, weights, knots), the periodic knot vector, and the
Cox-de Boor triangle of the non-zero basis functions and their derivatives.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class NurbsSpec(NamedTuple):
    """Static layout of a closed NURBS (hashable; close over it, do not trace it).

    Attributes:
      n_control: number of distinct control points n (>= degree + 1).
      degree: degree p (3: C2 racelines).
      min_spacing: smallest knot spacing as a fraction f of the uniform spacing 1/n, 0 <= f < 1.
    """

    n_control: int
    degree: int = 3
    min_spacing: float = 0.05

    @property
    def size(self) -> int:
        """Length of the parameter vector theta: 4 n."""
        return 4 * self.n_control


class ControlNet(NamedTuple):
    """The curve behind a parameter vector.

    Attributes:
      P: (n, 2) control points [m].
      W: (n,) weights in (0, 1].
      t: (n + 1,) breakpoints, t[0] = 0 < t[1] < ... < t[n] = 1.
    """

    P: jnp.ndarray
    W: jnp.ndarray
    t: jnp.ndarray


class CurveSamples(NamedTuple):
    """The curve and its exact parametric derivatives at the samples.

    Attributes:
      c: (S, 2) position [m].
      d1: (S, 2) dc/du [m].
      d2: (S, 2) d^2c/du^2 [m].
    """

    c: jnp.ndarray
    d1: jnp.ndarray
    d2: jnp.ndarray


def check_spec(spec: NurbsSpec) -> NurbsSpec:
    """Validate a spec; raises ValueError naming the field."""
    if not isinstance(spec, NurbsSpec):
        raise TypeError(f"spec must be a NurbsSpec, got {type(spec).__name__}")
    if int(spec.degree) < 1:
        raise ValueError(f"NurbsSpec.degree must be >= 1, got {spec.degree}")
    if int(spec.n_control) < int(spec.degree) + 1:
        raise ValueError(f"NurbsSpec.n_control must be >= degree + 1 = {spec.degree + 1} "
                         f"for a closed curve, got {spec.n_control}")
    if not 0.0 <= float(spec.min_spacing) < 1.0:
        raise ValueError(f"NurbsSpec.min_spacing must be in [0, 1), got {spec.min_spacing}")
    return spec


# ----------------------------------------------------------------------------- layout

def pack(P, log_w, knot_logits):
    """(n, 2) control points, (n,) log-weights, (n,) knot logits -> theta (4n,)."""
    P = jnp.asarray(P)
    return jnp.concatenate([P.reshape(-1), jnp.asarray(log_w), jnp.asarray(knot_logits)])


def unpack(theta, spec: NurbsSpec):
    """theta (4n,) -> (P (n, 2), log-weights (n,), knot-spacing logits (n,))."""
    n = spec.n_control
    theta = jnp.asarray(theta)
    return theta[:2 * n].reshape(n, 2), theta[2 * n:3 * n], theta[3 * n:4 * n]


def spacings_from_logits(knot_logits, min_spacing: float):
    """Knot spacings (n,) from logits (n,): positive, >= min_spacing / n, summing to 1."""
    n = knot_logits.shape[-1]
    return (min_spacing + (1.0 - min_spacing) * n * jax.nn.softmax(knot_logits, axis=-1)) / n


def logits_from_spacings(spacings, min_spacing: float) -> np.ndarray:
    """Inverse of ``spacings_from_logits`` (numpy, float64), mean-zero logits.

    Raises ValueError if a spacing is not above ``min_spacing / n`` or they do not sum to 1.
    """
    d = np.asarray(spacings, dtype=np.float64)
    n = d.shape[-1]
    if not np.all(np.isfinite(d)) or abs(d.sum() - 1.0) > 1e-9:
        raise ValueError(f"knot spacings must be finite and sum to 1, got sum {d.sum()!r}")
    excess = n * d - min_spacing
    if np.any(excess <= 0):
        raise ValueError(f"knot spacings must exceed min_spacing / n = {min_spacing / n:.6g}; "
                         f"smallest is {d.min():.6g}")
    z = np.log(excess)
    return z - z.mean()


def control_net(theta, spec: NurbsSpec) -> ControlNet:
    """theta (4n,) -> ControlNet(P (n,2), W (n,) in (0,1], t (n+1,) breakpoints in [0,1])."""
    P, zw, zd = unpack(theta, spec)
    W = jnp.exp(zw - jax.lax.stop_gradient(jnp.max(zw)))
    d = spacings_from_logits(zd, spec.min_spacing)
    t = jnp.concatenate([jnp.zeros((1,), d.dtype), jnp.cumsum(d[:-1]), jnp.ones((1,), d.dtype)])
    return ControlNet(P, W, t)


#: ``control_net`` as one compiled program (spec static), for host code: called eagerly,
#: each of its operations would compile (and re-trace from the persistent cache) on its own.
control_net_jit = jax.jit(control_net, static_argnums=1)


def knot_vector(t, degree: int):
    """Full periodic knot vector U (n + 2p + 1,) from breakpoints t (n + 1,): U[k + p] = tau_k."""
    p = degree
    n = t.shape[-1] - 1
    return jnp.concatenate([t[n - p:n] - 1.0, t[:n], t[:p + 1] + 1.0])


def wrapped(a, degree: int):
    """(n, ...) per-control-point array -> (n + p, ...) with the first p rows appended."""
    return jnp.concatenate([a, a[:degree]], axis=0)


# ----------------------------------------------------------------------------- basis

def find_span(t, u, xp=jnp):
    """Span index j (S,) int32 with t[j] <= u < t[j+1], clamped to [0, n-1] (u = 1 -> n - 1).

    Args: t: (n + 1,) breakpoints; u: (S,) parameters in [0, 1]; xp: jnp or np.
    """
    n = t.shape[-1] - 1
    # A comparison against all n-1 interior breakpoints: cheap for racing-size n and,
    # unlike a binary search, one fused elementwise op under vmap.
    return xp.sum(u[:, None] >= t[None, 1:n], axis=1).astype(xp.int32)


def knot_window(U, span, degree: int):
    """The 2p knots ``tau_{j-p+1} .. tau_{j+p}`` around each span: list of 2p (S,) arrays."""
    return [U[span + 1 + m] for m in range(2 * degree)]


def basis_derivatives(kn, u, degree: int, order: int, xp=jnp):
    """The p + 1 non-zero B-spline basis functions at u and their derivatives up to ``order``.

    Cox-de Boor triangle, vectorised over samples and unrolled over the (static) degree:
    with ``q_i = N_{i,k-1} / (tau_{i+k} - tau_i)``,
    ``N_{i,k} = (u - tau_i) q_i + (tau_{i+k+1} - u) q_{i+1}``, and the same ``q`` built from
    ``N^(d-1)_{i,k-1}`` gives ``N^(d)_{i,k} = k (q_i - q_{i+1})``.

    Args:
      kn: the 2p knots ``tau_{j-p+1} .. tau_{j+p}`` of each sample's span j (``knot_window``),
        a list of (S,) arrays.
      u: (S,) parameters, ``tau_j <= u <= tau_{j+1}``.
      degree: p.
      order: highest derivative (<= p; higher ones vanish on a span).
      xp: array namespace, jnp (default) or np.

    Returns:
      list over d = 0..order of lists over r = 0..p of (S,) arrays: the d-th derivative
      of the basis function of control point ``(j + r) mod n``.
    """
    p = degree

    def tau(i):  # tau_{j+i}, i in [-(p-1), p]
        return kn[i + p - 1]

    zero = xp.zeros_like(u)
    # D[d][r]: d-th derivative of N_{j-k+r,k} at the current level k (degree 0: N_{j,0} = 1)
    D = [[xp.ones_like(u)]] + [[zero] for _ in range(order)]
    for k in range(1, p + 1):
        # q_{j-k+1+m} = . / (tau_{j+1+m} - tau_{j-k+1+m}), m = 0..k-1;
        # q_{j-k} = q_{j+1} = 0 (those functions vanish on this span)
        inv = [1.0 / (tau(1 + m) - tau(1 - k + m)) for m in range(k)]
        new = []
        q = [zero] + [D[0][m] * inv[m] for m in range(k)] + [zero]
        vals = []
        for r in range(k + 1):  # N_{j-k+r,k}
            term = 0.0
            if r > 0:
                term = term + (u - tau(r - k)) * q[r]
            if r < k:
                term = term + (tau(r + 1) - u) * q[r + 1]
            vals.append(term)
        new.append(vals)
        for d in range(1, order + 1):
            qd = [zero] + [D[d - 1][m] * inv[m] for m in range(k)] + [zero]
            new.append([k * (qd[r] - qd[r + 1]) for r in range(k + 1)])
        D = new
    return D


def local_basis(U, span, u, degree: int, xp=jnp):
    """N, N', N'' (each (S, p + 1)) of the non-zero basis functions at u (S,) in span (S,).

    U: (n + 2p + 1,) periodic knot vector. See ``basis_derivatives``.
    """
    D = basis_derivatives(knot_window(U, span, degree), u, degree, 2, xp)
    return tuple(xp.stack(Dd, axis=1) for Dd in D)
