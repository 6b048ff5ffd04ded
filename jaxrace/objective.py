"""The penalised raceline objective, batched over a CMA-ES population.

    cost = T + lambda_dist * Phi_dist + lambda_curv * Phi_curv

* ``T``: minimum lap time of the time scaling on the constraint map (``jaxrace.timing``).
* ``Phi_dist = mean_k max(0, margin - sdf(c(u_k)))^2`` [m^2]: squared depth by which a
  sample, widened by the car's half-width ``margin``, leaves the corridor (``sdf`` > 0
  inside). Monotone in the violation, unlike the authors' L1 sum over samples near the
  margin, so CMA-ES is always pulled back inside.
* ``Phi_curv = int_0^1 max(0, |kappa| - kappa_max)^2 du`` [1/m^2] (mean over the uniform
  samples), ``kappa_max = tan(delta_max) / wheelbase``.

A bad candidate (degenerate curve, overflow) gets the finite cost ``BAD_COST``, never NaN.
Everything a run may change (track grid, map, limits, weights) is an argument of the
jitted function, so it compiles once per (spec, S, population size, dtype).
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace import nurbs, timing
from jaxrace.config import OptimizerConfig as _O, VehicleConfig as _V
from jaxrace.constraint_map import ConstraintMap, lateral_scale_at, scale_at
from jaxrace.grid import bilinear

#: Cost of a candidate whose cost is not finite [s]; representable in float32.
BAD_COST = 1e9


class ObjectiveParams(NamedTuple):
    """Limits and penalty weights (arrays: changing them recompiles nothing).

    Attributes:
      v_max: () speed limit [m/s].
      kappa_max: () curvature limit [1/m].
      margin: () required clearance of the car's centre from the walls [m].
      lambda_dist: () weight of Phi_dist [s/m^2].
      lambda_curv: () weight of Phi_curv [s m^2].
    """

    v_max: jnp.ndarray
    kappa_max: jnp.ndarray
    margin: jnp.ndarray
    lambda_dist: jnp.ndarray
    lambda_curv: jnp.ndarray

    @classmethod
    def create(cls, v_max: float = _V.v_max, wheelbase: float = _V.wheelbase,
               delta_max: float = _V.delta_max, margin: float = _V.margin,
               lambda_dist: float = _O.lambda_dist,
               lambda_curv: float = _O.lambda_curv) -> "ObjectiveParams":
        """Params from physical values (defaults: ``jaxrace.config`` defaults).

        kappa_max = tan(delta_max) / wheelbase. Raises ValueError naming a bad value.
        """
        for name, val, ok in (("v_max", v_max, v_max > 0), ("wheelbase", wheelbase, wheelbase > 0),
                              ("delta_max", delta_max, 0 < delta_max < math.pi / 2),
                              ("margin", margin, margin >= 0),
                              ("lambda_dist", lambda_dist, lambda_dist >= 0),
                              ("lambda_curv", lambda_curv, lambda_curv >= 0)):
            if not (math.isfinite(float(val)) and ok):
                raise ValueError(f"ObjectiveParams.create: invalid {name} = {val!r}")
        return cls(v_max=jnp.asarray(float(v_max)),
                   kappa_max=jnp.asarray(math.tan(delta_max) / wheelbase),
                   margin=jnp.asarray(float(margin)), lambda_dist=jnp.asarray(float(lambda_dist)),
                   lambda_curv=jnp.asarray(float(lambda_curv)))

    @classmethod
    def from_config(cls, config) -> "ObjectiveParams":
        """Params from a ``jaxrace.config.Config`` (vehicle limits, optimizer weights;
        ``kappa_max`` is ``VehicleConfig.kappa_max``, the steering less ``steer_reserve``)."""
        v, o = config.vehicle, config.optimizer
        # the planner's steering: the car's limit less the reserve left to the tracker
        return cls.create(v_max=v.v_max, wheelbase=v.wheelbase,
                          delta_max=v.delta_max - v.steer_reserve,
                          margin=v.margin, lambda_dist=o.lambda_dist, lambda_curv=o.lambda_curv)


class ObjectiveTerms(NamedTuple):
    """Cost and its parts, each () for one candidate or (lambda,) for a population.

    Attributes:
      cost: total cost [s] (BAD_COST where not finite).
      T: lap time [s].
      phi_dist: corridor penalty [m^2].
      phi_curv: curvature penalty [1/m^2].
    """

    cost: jnp.ndarray
    T: jnp.ndarray
    phi_dist: jnp.ndarray
    phi_curv: jnp.ndarray


def _finite(x):
    return jnp.where(jnp.isfinite(x), x, BAD_COST)


def penalties(curve: nurbs.CurveSamples, sdf, sdf_origin, sdf_resolution, params: ObjectiveParams):
    """(Phi_dist, Phi_curv) () of a sampled curve (c, c', c'') (S, 2).

    Args:
      curve: samples of the raceline at uniform u.
      sdf: (NX, NY) signed distance [m] to the corridor walls, positive inside.
      sdf_origin: (2,) [m]; sdf_resolution: () [m] (``jaxrace.grid`` convention).
      params: margin and kappa_max are used.
    """
    (cx, cy), (d1x, d1y), (d2x, d2y) = ((a[..., 0], a[..., 1]) for a in curve)
    return _penalties_xy(cx, cy, d1x, d1y, d2x, d2y, sdf, sdf_origin, sdf_resolution, params)


def _penalties_xy(cx, cy, d1x, d1y, d2x, d2y, sdf, sdf_origin, sdf_resolution, params):
    dist = bilinear(sdf, sdf_origin, sdf_resolution, jnp.stack([cx, cy], axis=-1))
    violation = jnp.maximum(0.0, params.margin - dist)
    speed2 = jnp.maximum(d1x * d1x + d1y * d1y, timing.SPEED_FLOOR ** 2)
    kappa = (d1x * d2y - d1y * d2x) / (speed2 * jnp.sqrt(speed2))
    excess = jnp.maximum(0.0, jnp.abs(kappa) - params.kappa_max)
    return jnp.mean(violation * violation, axis=-1), jnp.mean(excess * excess, axis=-1)


def _terms_xy(comps, sdf, sdf_origin, sdf_resolution, cmap, params, combined: bool = False) -> ObjectiveTerms:
    cx, cy, d1x, d1y, d2x, d2y = comps
    xy = jnp.stack([cx, cy], axis=-1)
    scale_perp = lateral_scale_at(cmap, xy) if cmap.split else None
    T = timing.lap_time_scaled_xy(d1x, d1y, d2x, d2y, scale_at(cmap, xy), cmap.a_par_nominal,
                                  cmap.a_perp_nominal, params.v_max, combined, scale_perp)
    phi_dist, phi_curv = _penalties_xy(cx, cy, d1x, d1y, d2x, d2y, sdf, sdf_origin,
                                       sdf_resolution, params)
    cost = T + params.lambda_dist * phi_dist + params.lambda_curv * phi_curv
    return ObjectiveTerms(_finite(cost), _finite(T), _finite(phi_dist), _finite(phi_curv))


def terms_of_curve(curve: nurbs.CurveSamples, sdf, sdf_origin, sdf_resolution,
                   cmap: ConstraintMap, params: ObjectiveParams, combined: bool = False) -> ObjectiveTerms:
    """ObjectiveTerms () of one sampled curve (c, c', c'') (S, 2) (e.g. an analytic one).

    ``combined``: elliptic instead of box acceleration limits (``jaxrace.timing``)."""
    comps = tuple(x for a in curve for x in (a[..., 0], a[..., 1]))
    return _terms_xy(comps, sdf, sdf_origin, sdf_resolution, cmap, params, combined)


def objective_terms(theta, spec: nurbs.NurbsSpec, n_samples: int, sdf, sdf_origin, sdf_resolution,
                    cmap: ConstraintMap, params: ObjectiveParams, method: str = "auto",
                    combined: bool = False) -> ObjectiveTerms:
    """ObjectiveTerms () of one parameter vector theta (4n,), S = n_samples uniform samples.

    ``method``: span pick of ``nurbs.evaluate_components`` (speed only; same values).
    ``combined``: elliptic instead of box acceleration limits (``jaxrace.timing``).
    """
    theta = jnp.asarray(theta)
    u = nurbs.sample_parameters(n_samples, theta.dtype)
    comps = nurbs.evaluate_components(nurbs.control_net(theta, spec), u, spec.degree, method)
    return _terms_xy(comps, sdf, sdf_origin, sdf_resolution, cmap, params, combined)


#: Candidates evaluated together inside the population loop (see ``make_objective``).
DEFAULT_CHUNK = 8


def make_objective(spec: nurbs.NurbsSpec, n_samples: int, chunk: int = DEFAULT_CHUNK,
                   method: str = "auto", combined: bool = False):
    """The jitted population objective.

    Args:
      spec: NURBS layout (static).
      n_samples: S, samples u_k = k / S of the lap (static).
      chunk: candidates vectorised together; the per-sample work is a ``lax.map`` over
        chunks. Small chunks keep every per-sample intermediate in the L1/L2 cache: on
        the 2-core CPU, chunks of 4-8 ran 2-3x faster than one vmap over the population
        (whose (lambda, S) intermediates stream through memory) at lambda = 64, S = 1000.
      method: span pick of ``nurbs.evaluate_components`` (speed only; same values).
      combined: elliptic instead of box acceleration limits (static; ``jaxrace.timing``).

    Returns:
      ``f(thetas, sdf, sdf_origin, sdf_resolution, cmap, params) -> ObjectiveTerms``
      with thetas (lambda, 4n) and every field of the result (lambda,). The dtype follows
      thetas (float32 or float64). Arrays are arguments: changing the track grid, the map
      values or the params recompiles nothing (only a new shape or dtype does).
    """
    nurbs.check_spec(spec)
    if int(n_samples) < 4:
        raise ValueError(f"make_objective: n_samples must be >= 4, got {n_samples}")
    if int(chunk) < 1:
        raise ValueError(f"make_objective: chunk must be >= 1, got {chunk}")
    n_samples, chunk = int(n_samples), int(chunk)

    @jax.jit
    def population_objective(thetas, sdf, sdf_origin, sdf_resolution, cmap, params):
        dt = thetas.dtype
        cast = lambda x: jnp.asarray(x, dt)  # noqa: E731 -- one dtype through the whole graph
        sdf, sdf_origin, sdf_resolution = cast(sdf), cast(sdf_origin), cast(sdf_resolution)
        cmap = jax.tree_util.tree_map(cast, cmap)
        params = jax.tree_util.tree_map(cast, params)
        u = nurbs.sample_parameters(n_samples, dt)
        # per-candidate work for the whole population at once (a few small fused ops) ...
        tables = jax.vmap(lambda th: nurbs.span_table(nurbs.control_net(th, spec), spec.degree))(thetas)

        # ... then the per-sample work chunk by chunk, so that it stays in cache
        def one(table):
            comps = nurbs.evaluate_table(table, u, spec.degree, method)
            return _terms_xy(comps, sdf, sdf_origin, sdf_resolution, cmap, params, combined)

        if thetas.shape[0] <= chunk:
            return jax.vmap(one)(tables)
        return jax.lax.map(one, tables, batch_size=chunk)

    return population_objective


def shard_population(population_fn: Callable, devices: Sequence | None = None) -> Callable:
    """Split the population axis of a population function over several devices.

    Args:
      population_fn: ``f(thetas (lambda, D), *args) -> pytree of (lambda, ...)``, e.g.
        the result of ``make_objective``; the args are replicated on every device.
      devices: the devices (default ``jax.devices()``). On CPU, JAX offers one device
        unless ``jax.config.update("jax_num_cpu_devices", k)`` ran before its first use
        (``benchmarks/bench_objective.py`` does; the library never sets it).

    Returns:
      The same function, jitted (and usable inside other jitted code, e.g. CMA-ES scan
      blocks), that evaluates
      lambda / k candidates on each of the k devices with ``shard_map``: XLA:CPU runs one
      program on one core, so two CPU devices use both cores of a 2-core machine
      (S = 1000: 1.3x at lambda = 64, 1.8x at lambda = 256). lambda not divisible by k is padded with
      copies of the last candidate, whose results are dropped. With one device,
      ``population_fn`` itself is returned.
    """
    devices = list(jax.devices() if devices is None else devices)
    if len(devices) <= 1:
        return population_fn
    k = len(devices)
    mesh = jax.sharding.Mesh(np.asarray(devices), ("population",))
    P = jax.sharding.PartitionSpec

    def sharded(thetas, *args):
        lam = thetas.shape[0]
        pad = (-lam) % k
        if pad:
            thetas = jnp.concatenate([thetas, jnp.repeat(thetas[-1:], pad, axis=0)], axis=0)
        fn = jax.shard_map(lambda th, *a: population_fn(th, *a), mesh=mesh,
                           in_specs=(P("population"),) + (P(),) * len(args),
                           out_specs=P("population"), check_vma=False)
        out = fn(thetas, *args)
        return jax.tree_util.tree_map(lambda x: x[:lam], out) if pad else out

    return jax.jit(sharded)
