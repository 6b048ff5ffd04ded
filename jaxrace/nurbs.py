"""Closed (periodic) NURBS racelines: parameter layout, exact evaluation, fitting, JSON.

Closure scheme (a choice; the paper clamps the knot vector and solves the last
three control points from the first three). jaxrace uses a *periodic* knot
vector with ``p`` wrapped control points: ``n`` distinct control points
``P_0..P_{n-1}``, weights ``w_0..w_{n-1}`` and knot spacings ``d_0..d_{n-1}``
(breakpoints ``t_0 = 0 < t_1 < ... < t_n = 1``) extended periodically,
``tau_{k+n} = tau_k + 1`` and ``P_{k+n} = P_k``. Every span then looks like any
other, so the curve is ``C^{p-1}`` at the seam for *any* weights and knots
(the clamped scheme is only C2 at the seam while the first/last three weights
stay 1). No parameter is solved from the others; the seam is not special.

Free parameter vector ``theta`` (length ``4 n``), every real vector is a valid curve:
  * ``theta[0:2n]``: control points ``P`` (n, 2) [m], row-major (x0, y0, x1, ...);
  * ``theta[2n:3n]``: log-weights ``z_w``; ``w = exp(z_w - max z_w)`` in (0, 1]
    (a NURBS is invariant to a common weight factor, so the shift is exact and
    rules out overflow);
  * ``theta[3n:4n]``: knot-spacing logits ``z_d``;
    ``d = (f + (1 - f) n softmax(z_d)) / n`` with ``f = spec.min_spacing``: strictly
    positive spacings summing to 1, at least ``f / n`` each (so ``c''`` stays
    bounded: no near-double knot), knots strictly increasing by construction.
    ``z_d = 0`` is the uniform knot vector.

The curve is evaluated at ``u in [0, 1)`` (``u = t / T``). ``c, c', c''`` are exact
(no autodiff, no finite differences): per curve, the Cox-de Boor triangle gives the
``p + 1`` non-zero basis functions (local support) and all their derivatives at each
span start, hence the power form of the homogeneous curve on every span
(``SpanTable``); per sample, the span's row is picked and evaluated by Horner's rule
with derivatives, then the quotient rule gives ``c, c', c''``. The same triangle at
every sample (``evaluate_net_direct``) is the reference path; both agree to rounding.

JSON (``to_json`` / ``from_json``, keys ``P, W, U, p, T`` of the authors' GUI export with
the p wrapped control points appended and the full periodic knot vector): see
:mod:`jaxrace.nurbs_io`.

Modules: the spec, the layout of ``theta`` and the basis are in :mod:`jaxrace.nurbs_basis`,
the evaluation is here, fitting in :mod:`jaxrace.nurbs_fit`, JSON in :mod:`jaxrace.nurbs_io`;
every public name is importable from ``jaxrace.nurbs``.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.nurbs_basis import (ControlNet, CurveSamples, NurbsSpec, basis_derivatives,
                                 check_spec, control_net, find_span, knot_vector, knot_window,
                                 local_basis, logits_from_spacings, pack, spacings_from_logits,
                                 unpack, wrapped)
from jaxrace.nurbs_fit import (_polish, basis_matrix, chord_parameters, fit_error,  # noqa: F401
                               fit_to_centerline)
from jaxrace.nurbs_io import CurveFormatError, from_json, to_arrays, to_json

__all__ = ["ControlNet", "CurveFormatError", "CurveSamples", "NurbsSpec", "ONEHOT_MAX_N", "SpanTable",
           "basis_derivatives", "basis_matrix", "check_spec", "chord_parameters", "control_net",
           "curvature", "curve_from_theta", "evaluate", "evaluate_at", "evaluate_components",
           "evaluate_net", "evaluate_net_direct", "evaluate_table", "find_span", "fit_error",
           "fit_to_centerline", "from_json", "homogeneous", "knot_vector", "knot_window",
           "local_basis", "logits_from_spacings", "pack", "power_coefficients", "sample_parameters",
           "spacings_from_logits", "span_table", "to_arrays", "to_json", "unpack", "wrapped"]


# ----------------------------------------------------------------------------- evaluation


def homogeneous(net: ControlNet):
    """(n, 3) homogeneous control points (w x, w y, w)."""
    return jnp.concatenate([net.P * net.W[:, None], net.W[:, None]], axis=1)


def power_coefficients(net: ControlNet, degree: int):
    """Per-span power form of the homogeneous curve: (p + 1, n, 3).

    On span j, ``Cw(u) = sum_m a[m, j] (u - t_j)^m`` exactly, with the Taylor coefficients
    ``a[m, j] = Cw^(m)(t_j) / m!`` from the basis derivatives at the span start. The
    O(n p^2) work per curve moves every division of the Cox-de Boor triangle out of the
    per-sample loop; each sample then needs one span pick and a Horner step.
    """
    p = degree
    t = net.t
    n = t.shape[-1] - 1
    U = knot_vector(t, p)
    # all spans at once: static slices instead of gathers (no per-op overhead under vmap)
    kn = [U[1 + m:1 + m + n] for m in range(2 * p)]
    D = basis_derivatives(kn, t[:n], p, p)
    Hw = wrapped(homogeneous(net), p)
    H = [Hw[r:r + n] for r in range(p + 1)]  # control point (j + r) of span j: (n, 3)
    return jnp.stack([sum(D[m][r][:, None] * H[r] for r in range(p + 1)) / math.factorial(m)
                      for m in range(p + 1)])


#: Largest n for which "auto" picks each sample's span row by a product with the span
#: indicator matrix (n multiply-adds per row, vectorised); beyond it a gather is cheaper.
ONEHOT_MAX_N = 40


def _pick_rows(t, table, u, method: str):
    """Per-sample rows of a per-span table: table (K, n) -> (K, S) at each sample's span.

    "onehot": a (K, n) x (n, S) product with the span indicator matrix (exact: one 1 per
    column; a dot is never fused into its consumers, so the rows are computed once);
    "select": a chain of n - 1 selects on ``u >= t_i``; "gather": span search and gather.
    """
    n = table.shape[1]
    if method == "gather":
        return table[:, find_span(t, u)]
    if method == "onehot":
        # span j holds t_j <= u < t_{j+1}; the first span is open below, the last above
        first, last = jnp.arange(n) == 0, jnp.arange(n) == n - 1
        lo = jnp.where(first, -jnp.inf, t[:n])
        hi = jnp.where(last, jnp.inf, t[1:])
        ind = ((u[None, :] >= lo[:, None]) & (u[None, :] < hi[:, None])).astype(table.dtype)
        return jnp.dot(table, ind, precision=jax.lax.Precision.HIGHEST)
    out = jnp.broadcast_to(table[:, :1], (table.shape[0],) + u.shape)
    for i in range(1, n):
        out = jnp.where((u >= t[i])[None, :], table[:, i:i + 1], out)
    return out


_W_FLOOR = 1e-30  # guard of the rational denominator (only reached when weights underflow)


class SpanTable(NamedTuple):
    """Per-span data of a curve, all a sample needs besides its span.

    Attributes:
      t: (n + 1,) breakpoints.
      rows: (1 + 3 (p + 1), n): row 0 the span starts t_j, then the power coefficients
        ``a[m, j, dim]`` (``power_coefficients``) at row ``1 + dim (p + 1) + m`` for
        dim in (w x, w y, w).
    """

    t: jnp.ndarray
    rows: jnp.ndarray


def span_table(net: ControlNet, degree: int) -> SpanTable:
    """The SpanTable of a control net (O(n p^2) work, no per-sample work)."""
    p = degree
    t = net.t
    n = t.shape[-1] - 1
    a = power_coefficients(net, p)  # (p+1, n, 3)
    return SpanTable(t, jnp.concatenate([t[None, :n], jnp.transpose(a, (2, 0, 1)).reshape(3 * (p + 1), n)]))


def _check_method(method: str, n: int) -> str:
    if method == "auto":
        return "onehot" if n <= ONEHOT_MAX_N else "gather"
    if method not in ("onehot", "select", "gather"):
        raise ValueError(f"method must be 'auto', 'onehot', 'select' or 'gather', got {method!r}")
    return method


def evaluate_components(net: ControlNet, u, degree: int, method: str = "auto"):
    """``c, c', c''`` of the closed NURBS at u (S,) in [0, 1], as six (S,) arrays.

    Returns (cx, cy, d1x, d1y, d2x, d2y) (struct of arrays: contiguous, vectorises).
    ``method``: how each sample finds its span's row of the ``SpanTable``: "onehot"
    (product with the span indicator matrix), "select" (chain of selects), "gather",
    or "auto" (onehot for n <= ONEHOT_MAX_N, else gather). All exact; only speed differs.
    """
    return evaluate_table(span_table(net, degree), u, degree, method)


def evaluate_table(table: SpanTable, u, degree: int, method: str = "auto"):
    """``evaluate_components`` from a precomputed ``SpanTable``: six (S,) arrays."""
    p = degree
    t = table.t
    method = _check_method(method, t.shape[-1] - 1)
    rows = _pick_rows(t, table.rows, u, method)
    dl = u - rows[0]
    comps = []
    for dim in range(3):
        coef = [rows[1 + dim * (p + 1) + m] for m in range(p + 1)]
        v0, v1, v2 = coef[p], jnp.zeros_like(dl), jnp.zeros_like(dl)
        for m in range(p - 1, -1, -1):  # Horner with derivatives
            v2 = v2 * dl + 2.0 * v1
            v1 = v1 * dl + v0
            v0 = v0 * dl + coef[m]
        comps.append((v0, v1, v2))
    (x0, x1, x2), (y0, y1, y2), (w0, w1, w2) = comps
    inv = 1.0 / jnp.maximum(w0, _W_FLOOR)
    cx, cy = x0 * inv, y0 * inv
    d1x, d1y = (x1 - w1 * cx) * inv, (y1 - w1 * cy) * inv
    d2x = (x2 - 2.0 * w1 * d1x - w2 * cx) * inv
    d2y = (y2 - 2.0 * w1 * d1y - w2 * cy) * inv
    return cx, cy, d1x, d1y, d2x, d2y


def evaluate_net(net: ControlNet, u, degree: int, method: str = "auto") -> CurveSamples:
    """Exact ``c, c', c''`` (each (S, 2)) of the closed NURBS at parameters u (S,) in [0, 1].

    u = 1 evaluates the left limit at the seam (equal to u = 0 by periodicity).
    """
    cx, cy, d1x, d1y, d2x, d2y = evaluate_components(net, u, degree, method)
    return CurveSamples(jnp.stack([cx, cy], -1), jnp.stack([d1x, d1y], -1),
                        jnp.stack([d2x, d2y], -1))


def evaluate_net_direct(net: ControlNet, u, degree: int) -> CurveSamples:
    """Reference path: the Cox-de Boor triangle at every sample and the quotient rule.

    Same values as ``evaluate_net`` (slower: p (p + 1) / 2 divisions per sample).
    """
    p = degree
    span = find_span(net.t, u)
    N, dN, ddN = local_basis(knot_vector(net.t, p), span, u, p)
    H = wrapped(homogeneous(net), p)[span[:, None] + jnp.arange(p + 1)[None, :]]  # (S, p+1, 3)
    A0, A1, A2 = (jnp.sum(B[:, :, None] * H, axis=1) for B in (N, dN, ddN))
    w0 = jnp.maximum(A0[:, 2:3], _W_FLOOR)
    w1, w2 = A1[:, 2:3], A2[:, 2:3]
    c = A0[:, :2] / w0
    d1 = (A1[:, :2] - w1 * c) / w0
    d2 = (A2[:, :2] - 2.0 * w1 * d1 - w2 * c) / w0
    return CurveSamples(c, d1, d2)


def sample_parameters(n_samples: int, dtype=None):
    """The S uniform samples u_k = k / S, k = 0..S-1 (S,)."""
    return jnp.arange(n_samples, dtype=dtype) / n_samples


def evaluate_at(theta, spec: NurbsSpec, u, method: str = "auto") -> CurveSamples:
    """``c, c', c''`` (S, 2) of the curve of theta (4n,) at parameters u (S,) in [0, 1]."""
    theta = jnp.asarray(theta)
    u = jnp.asarray(u, dtype=theta.dtype)
    return evaluate_net(control_net(theta, spec), u, spec.degree, method)


def evaluate(theta, spec: NurbsSpec, n_samples: int) -> CurveSamples:
    """``c, c', c''`` (S, 2) of the curve of theta (4n,) at u_k = k / S, k = 0..S-1."""
    theta = jnp.asarray(theta)
    return evaluate_at(theta, spec, sample_parameters(n_samples, theta.dtype))


def curvature(d1, d2, eps: float = 1e-12):
    """Signed curvature (S,) [1/m] from c' and c'' (S, 2), positive turning left."""
    cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
    speed = jnp.maximum(jnp.sqrt(jnp.sum(d1 * d1, axis=-1)), eps)
    return cross / speed ** 3


#: ``evaluate`` and ``evaluate_at`` as one compiled program each (spec, n_samples and method
#: static), for host code such as the exports and the figures: called eagerly, every
#: operation compiles on its own (and is traced again even when the persistent cache has it).
evaluate_jit = jax.jit(evaluate, static_argnums=(1, 2))
evaluate_at_jit = jax.jit(evaluate_at, static_argnums=(1, 3))


def curvature_np(d1, d2, eps: float = 1e-12) -> np.ndarray:
    """``curvature`` in numpy (float64), for host code."""
    d1, d2 = np.asarray(d1, np.float64), np.asarray(d2, np.float64)
    cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
    return cross / np.maximum(np.linalg.norm(d1, axis=-1), eps) ** 3


def curve_from_theta(theta, spec: NurbsSpec, n_samples: int = 2000) -> dict:
    """Dense samples for plotting/export (numpy): u, xy, d1, d2, curvature, arc length s.

    Returns a dict of numpy arrays: u (S,), xy (S, 2), d1 (S, 2), d2 (S, 2),
    kappa (S,) [1/m], s (S,) arc length from u = 0 [m] (trapezoid on |c'|), length [m].
    """
    cs = evaluate_jit(jnp.asarray(theta), check_spec(spec), int(n_samples))
    c, d1, d2 = (np.asarray(a) for a in cs)
    speed = np.linalg.norm(d1, axis=1)
    ds = 0.5 * (speed + np.roll(speed, -1)) / n_samples
    s = np.concatenate([[0.0], np.cumsum(ds[:-1])])
    return dict(u=np.arange(n_samples) / n_samples, xy=c, d1=d1, d2=d2,
                kappa=curvature_np(d1, d2), s=s, length=float(ds.sum()))
