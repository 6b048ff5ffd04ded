"""CMA-ES strategy constants (Hansen's tutorial, arXiv:1604.00772, eq. 48-58).

:func:`default_params` -> :class:`CMAParams`, each constant overridable. The population
size lambda is ``params.weights.shape[-1]``: a shape, so ``jit`` sees it as static, while
every constant is an array leaf (a batch of runs may ``vmap`` over them). Everything here
runs once per (re)start on the host (NumPy, float64), then becomes arrays in
:func:`float_dtype`. Re-exported by :mod:`jaxrace.cmaes.strategy` and :mod:`jaxrace.cmaes`.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


def float_dtype():
    """The widest float dtype JAX can make now (float64 with jax_enable_x64, else float32)."""
    return jax.dtypes.canonicalize_dtype(jnp.float64)


class CMAParams(NamedTuple):
    """Strategy constants of CMA-ES (all array leaves; lambda = ``weights.shape[-1]``).

    Attributes:
      weights: (lambda,) recombination weights w_i for the ranks 1..lambda (eq. 53):
        mu positive ones summing to 1, then zeros (plain CMA) or negative ones (active).
      mu_eff: () variance effective selection mass of the positive weights.
      c_m: () learning rate of the mean (eq. 54).
      c_sigma, d_sigma: () cumulation and damping of the step size (eq. 55).
      c_c: () cumulation of the rank-one evolution path (eq. 56).
      c1: () rank-one learning rate (eq. 57).
      c_mu: () rank-mu learning rate (eq. 58).
      chi_n: () E||N(0, I)|| ~ sqrt(n) (1 - 1/(4n) + 1/(21 n^2)).
      eigen_gap: () evaluations between two eigen-decompositions of C (the tutorial's
        lazy update, ``lambda / (c1 + c_mu) / n / 10``, its Appendix B code): below
        lambda, every generation decomposes; 0 decomposes always.
      elitist_x0: () bool, initial-point elitism (see :func:`ask` and :func:`tell`).
    """

    weights: Array
    mu_eff: Array
    c_m: Array
    c_sigma: Array
    d_sigma: Array
    c_c: Array
    c1: Array
    c_mu: Array
    chi_n: Array
    eigen_gap: Array
    elitist_x0: Array

    @property
    def popsize(self) -> int:
        """Population size lambda (static: a shape)."""
        return self.weights.shape[-1]

    @property
    def mu(self) -> int:
        """Number of positive weights (parents); needs concrete (non-traced) weights."""
        return int(np.max(np.sum(np.asarray(self.weights) > 0, axis=-1)))


def default_popsize(n: int) -> int:
    """Default population size lambda = 4 + floor(3 ln n) (eq. 48)."""
    return 4 + int(math.floor(3 * math.log(n)))


def _check_params_args(n, popsize, overrides) -> tuple[int, int]:
    """Validated (n, lambda) of :func:`default_params`; rejects unknown overrides."""
    if int(n) != n or n < 1:
        raise ValueError(f"default_params: n must be a positive integer, got {n!r}")
    n = int(n)
    lam = default_popsize(n) if popsize is None else int(popsize)
    if lam < 2:
        raise ValueError(f"default_params: popsize must be >= 2, got {popsize!r}")
    unknown = set(overrides) - set(CMAParams._fields) - {"elitist_x0"}
    if unknown:
        raise TypeError(f"default_params: unknown override(s) {sorted(unknown)}; "
                        f"allowed: {list(CMAParams._fields[:-1])}")
    return n, lam


class _RawWeights(NamedTuple):
    """The preliminary weights of eq. 49 and what mu_eff is computed from."""

    mu: int
    w_raw: np.ndarray           # (lambda,) w'_i of eq. 49
    w_user: Optional[np.ndarray]  # (lambda,) the overridden weights, else None
    w_pos_for_mueff: np.ndarray   # the positive weights mu_eff is measured on
    w_neg_raw: np.ndarray         # the negative w'_i (active CMA)


def _raw_weights(lam: int, overrides) -> _RawWeights:
    """(eq. 49): w'_i = ln((lambda + 1) / 2) - ln i, or the user's weights."""
    mu = lam // 2
    ranks = np.arange(1, lam + 1)
    w_raw = math.log((lam + 1) / 2) - np.log(ranks)            # (eq. 49)
    if "weights" in overrides:
        w_user = np.asarray(overrides["weights"], dtype=np.float64)
        if w_user.shape != (lam,):
            raise ValueError(f"default_params: weights must have shape ({lam},), got {w_user.shape}")
        w_pos_for_mueff = np.maximum(w_user, 0.0)
    else:
        w_user = None
        w_pos_for_mueff = w_raw[:mu]
    return _RawWeights(mu, w_raw, w_user, w_pos_for_mueff, w_raw[mu:][w_raw[mu:] < 0])


def _learning_rates(n: int, mu_eff: float, overrides) -> tuple[float, ...]:
    """(eq. 54-58): c_m, c_sigma, d_sigma, c_c, c1, c_mu (each overridable)."""
    c_m = float(overrides.get("c_m", 1.0))                                   # (eq. 54)
    c_sigma = float(overrides.get("c_sigma", (mu_eff + 2) / (n + mu_eff + 5)))  # (eq. 55)
    d_sigma = float(overrides.get(
        "d_sigma", 1 + 2 * max(0.0, math.sqrt((mu_eff - 1) / (n + 1)) - 1) + c_sigma))  # (eq. 55)
    c_c = float(overrides.get("c_c", (4 + mu_eff / n) / (n + 4 + 2 * mu_eff / n)))  # (eq. 56)
    alpha_cov = 2.0
    c1 = float(overrides.get("c1", alpha_cov / ((n + 1.3) ** 2 + mu_eff)))   # (eq. 57)
    c_mu = float(overrides.get("c_mu", min(                                   # (eq. 58)
        1 - c1, alpha_cov * (mu_eff - 2 + 1 / mu_eff) / ((n + 2) ** 2 + alpha_cov * mu_eff / 2))))
    return c_m, c_sigma, d_sigma, c_c, c1, c_mu


def _final_weights(raw: _RawWeights, n: int, lam: int, mu_eff: float, mu_eff_minus: float,
                   c1: float, c_mu: float, active: bool) -> np.ndarray:
    """(eq. 50-53): positive weights summing to 1, negative ones scaled by alpha (active)."""
    if raw.w_user is not None:
        return raw.w_user
    w_raw, w_neg_raw = raw.w_raw, raw.w_neg_raw
    w_pos = np.where(w_raw > 0, w_raw, 0.0) / w_raw[w_raw > 0].sum()
    if active and w_neg_raw.size:
        alpha_mu = 1 + c1 / c_mu if c_mu > 0 else np.inf                # (eq. 50)
        alpha_mueff = 1 + 2 * mu_eff_minus / (mu_eff + 2)               # (eq. 51)
        alpha_posdef = (1 - c1 - c_mu) / (n * c_mu) if c_mu > 0 else np.inf  # (eq. 52)
        alpha = min(alpha_mu, alpha_mueff, alpha_posdef)
        w_neg = np.where(w_raw < 0, w_raw, 0.0) * alpha / np.abs(w_neg_raw).sum()
    else:
        w_neg = np.zeros(lam)
    return w_pos + w_neg                                                  # (eq. 53)


def _check_rates(c_sigma: float, c_c: float, c1: float, c_mu: float) -> None:
    for name, v in (("c_sigma", c_sigma), ("c_c", c_c), ("c1", c1), ("c_mu", c_mu)):
        if not 0 <= v <= 1:
            raise ValueError(f"default_params: {name} must lie in [0, 1], got {v}")
    if c1 + c_mu > 1 + 1e-12:
        raise ValueError(f"default_params: c1 + c_mu must be <= 1, got {c1 + c_mu}")


def default_params(n: int, popsize: Optional[int] = None, *, active: bool = True,
                   elitist_x0: bool = False, **overrides) -> CMAParams:
    """Strategy constants with the tutorial defaults (eq. 48-58), each overridable.

    Args:
      n: search-space dimension.
      popsize: lambda; default 4 + floor(3 ln n) (eq. 48).
      active: negative weights for the lambda - mu worst (active CMA, eq. 50-53, as pycma
        and the PyPI ``cmaes`` package do by default); False sets them to zero.
      elitist_x0: initial-point elitism (see :func:`ask`, :func:`tell`).
      **overrides: any :class:`CMAParams` field (``weights`` of shape (lambda,),
        ``mu_eff``, ``c_m``, ``c_sigma``, ``d_sigma``, ``c_c``, ``c1``, ``c_mu``,
        ``chi_n``, ``eigen_gap``). Constants computed later from an overridden one use the override
        (e.g. ``c_mu`` enters the negative weights of eq. 53).

    Returns:
      CMAParams in :func:`float_dtype`.
    """
    n, lam = _check_params_args(n, popsize, overrides)
    raw = _raw_weights(lam, overrides)
    w_pos, w_neg_raw = raw.w_pos_for_mueff, raw.w_neg_raw
    mu_eff = float(overrides.get("mu_eff", w_pos.sum() ** 2 / (w_pos ** 2).sum()))
    mu_eff_minus = w_neg_raw.sum() ** 2 / (w_neg_raw ** 2).sum() if w_neg_raw.size else 0.0
    c_m, c_sigma, d_sigma, c_c, c1, c_mu = _learning_rates(n, mu_eff, overrides)
    weights = _final_weights(raw, n, lam, mu_eff, mu_eff_minus, c1, c_mu, active)
    chi_n = float(overrides.get("chi_n", math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n * n))))
    _check_rates(c_sigma, c_c, c1, c_mu)
    # the tutorial's O(n^2) lazy update (Appendix B: "if counteval - eigeneval >
    # lambda/(c1+cmu)/N/10"): C is decomposed once per that many evaluations
    eigen_gap = float(overrides.get("eigen_gap", lam / (c1 + c_mu + 1e-23) / n / 10))
    if not eigen_gap >= 0:
        raise ValueError(f"default_params: eigen_gap must be >= 0, got {eigen_gap}")
    dt = float_dtype()
    f = lambda v: jnp.asarray(v, dtype=dt)  # noqa: E731
    return CMAParams(weights=f(weights), mu_eff=f(mu_eff), c_m=f(c_m), c_sigma=f(c_sigma),
                     d_sigma=f(d_sigma), c_c=f(c_c), c1=f(c1), c_mu=f(c_mu), chi_n=f(chi_n),
                     eigen_gap=f(eigen_gap), elitist_x0=jnp.asarray(bool(elitist_x0)))
