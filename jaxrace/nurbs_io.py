"""Closed NURBS racelines as JSON files (``to_json`` / ``from_json``), re-exported by :mod:`jaxrace.nurbs`.

JSON layout (keys of the authors' GUI export, ``P, W, U, p, T``): ``P`` is the
(n + p, 2) list of control points *with the p wrapped points appended*
(``P[n + i] == P[i]``), ``W`` the (n + p,) weights likewise, ``U`` the full
(n + 2p + 1,) knot vector ``tau_{-p} .. tau_{n+p}`` (``U[k + p] = tau_k``,
``U[p] = 0``, ``U[n + p] = 1``), ``p`` the degree and ``T`` the lap time [s].
Any standard B-spline evaluator on homogeneous coordinates (e.g.
``scipy.interpolate.BSpline(U, W[:, None] * [P, 1], p)``, then divide by the last
coordinate) reproduces the closed curve over ``[U[p], U[len(P)]] = [0, 1]``.
"""
from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxrace.nurbs_basis import (NurbsSpec, check_spec, control_net_jit,
                                  logits_from_spacings)


class CurveFormatError(ValueError):
    """A raceline JSON file does not follow the periodic P, W, U, p, T layout."""


def to_arrays(theta, spec: NurbsSpec) -> dict:
    """theta -> the JSON layout as numpy float64: P (n+p, 2), W (n+p,), U (n+2p+1,), p."""
    net = control_net_jit(jnp.asarray(theta), check_spec(spec))
    p = spec.degree
    P = np.asarray(net.P, dtype=np.float64)
    W = np.asarray(net.W, dtype=np.float64)
    t = np.asarray(net.t, dtype=np.float64)
    n = spec.n_control
    U = np.concatenate([t[n - p:n] - 1.0, t[:n], t[:p + 1] + 1.0])
    return dict(P=np.concatenate([P, P[:p]]), W=np.concatenate([W, W[:p]]), U=U, p=p)


def to_json(path, theta, spec: NurbsSpec, T: float) -> None:
    """Write the raceline as JSON with keys ``P, W, U, p, T`` (see the module docstring).

    Args:
      path: output file.
      theta: (4n,) parameters.
      spec: the layout of theta.
      T: lap time [s].
    """
    arr = to_arrays(theta, spec)
    data = {"P": arr["P"].tolist(), "W": arr["W"].tolist(), "U": arr["U"].tolist(),
            "p": int(arr["p"]), "T": float(T)}
    Path(path).write_text(json.dumps(data, indent=1))


def _read_json(path: Path, fail) -> dict:
    """The JSON object of the file with all five keys (``fail(msg)`` raises otherwise)."""
    if not path.is_file():
        fail("file not found")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        fail(f"not valid JSON ({exc})")
    if not isinstance(data, dict):
        fail("expected a JSON object with keys P, W, U, p, T")
    missing = [k for k in ("P", "W", "U", "p", "T") if k not in data]
    if missing:
        fail(f"missing key(s) {', '.join(missing)} (layout: P, W, U, p, T)")
    return data


def _parse_arrays(data: dict, fail):
    """(p, P, W, U, T) of the JSON object, with their types and shapes checked."""
    p = data["p"]
    if isinstance(p, bool) or not isinstance(p, (int, float)) or int(p) != p or int(p) < 1:
        fail(f"'p' must be a positive integer degree, got {p!r}")
    p = int(p)
    try:
        P = np.asarray(data["P"], dtype=np.float64)
        W = np.asarray(data["W"], dtype=np.float64)
        U = np.asarray(data["U"], dtype=np.float64)
        T = float(data["T"])
    except (TypeError, ValueError) as exc:
        fail(f"P, W, U must be numeric lists and T a number ({exc})")
    if P.ndim != 2 or P.shape[1] != 2:
        fail(f"'P' must be a list of [x, y] pairs, got shape {P.shape}")
    m = P.shape[0]
    n = m - p
    if W.shape != (m,):
        fail(f"'W' must have one weight per control point ({m}), got shape {W.shape}")
    if U.shape != (m + p + 1,):
        fail(f"'U' must have len(P) + p + 1 = {m + p + 1} knots, got {U.shape[0] if U.ndim else U}")
    if n < p + 1:
        fail(f"need at least {2 * p + 1} control points (n >= p + 1 distinct plus p wrapped), got {m}")
    for name, a in (("P", P), ("W", W), ("U", U)):
        if not np.all(np.isfinite(a)):
            fail(f"'{name}' contains non-finite values")
    return p, P, W, U, T


def _check_periodic(P, W, U, p: int, fail) -> None:
    """The curve must be closed and periodic: wrapped points, domain [0, 1], periodic knots."""
    n = P.shape[0] - p
    if not np.all(W > 0):
        fail("weights 'W' must be positive")
    if np.all(U[:p + 1] == U[0]):
        fail("clamped knot vector (the first p+1 knots are equal, as in the authors' export); "
             "jaxrace reads periodic curves: P and W with the first p points appended, "
             "U = tau_{-p}..tau_{n+p} with U[k+n] = U[k] + 1")
    scale = max(1.0, float(np.abs(P).max()))
    if np.abs(P[n:] - P[:p]).max() > 1e-12 * scale or np.abs(W[n:] - W[:p]).max() > 1e-12 * W.max():
        fail("not a closed periodic curve: the last p control points/weights must repeat the first p")
    if abs(U[p]) > 1e-12 or abs(U[n + p] - 1.0) > 1e-12:
        fail(f"the curve's domain [U[p], U[len(P)]] must be [0, 1], got [{U[p]!r}, {U[n + p]!r}]")
    if np.any(np.diff(U) <= 0):
        fail("knots 'U' must be strictly increasing")
    if np.abs(U[n:] - U[:p + 1 + p] - 1.0).max() > 1e-12:
        fail("knots are not periodic: U[k + n] must equal U[k] + 1")


def from_json(path, min_spacing: float = NurbsSpec._field_defaults["min_spacing"]):
    """Read a raceline JSON written by ``to_json`` (or any periodic curve in that layout).

    Args:
      path: JSON file with keys P (n+p, 2), W (n+p,), U (n+2p+1,), p, T.
      min_spacing: the ``NurbsSpec.min_spacing`` of the returned spec.

    Returns:
      (theta (4n,) float64 numpy, NurbsSpec, T [s]).

    Raises:
      CurveFormatError naming the file and the problem if the content is not a closed
      periodic curve in this layout (e.g. the authors' clamped knot vector).
    """
    path = Path(path)

    def fail(msg):
        raise CurveFormatError(f"{path}: {msg}")

    p, P, W, U, T = _parse_arrays(_read_json(path, fail), fail)
    _check_periodic(P, W, U, p, fail)
    n = P.shape[0] - p
    spec = NurbsSpec(n, p, min_spacing)
    try:
        z = logits_from_spacings(np.diff(U[p:n + p + 1]), min_spacing)
    except ValueError as exc:
        fail(str(exc))
    theta = np.concatenate([P[:n].reshape(-1), np.log(W[:n]), z])
    return theta, spec, T
