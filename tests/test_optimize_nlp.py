"""The IPOPT polish (`jaxrace.optimize_nlp`): exact refinement and basis, the NLP's limits
against `jaxrace.timing`, and an annulus whose minimum lap time is known in closed form."""
import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import nurbs, optimize, timing
from jaxrace.config import load
from jaxrace.grid import bilinear
from jaxrace.optimize_nlp import (basis_columns, build_nlp, nlp_factor, nlp_polish, rational_basis, refine,
                                  round_limits, sample_parameters, sdf_and_gradient, solve_round)
from jaxrace.problem import RacelineProblem, loop_config
from jaxrace.track import Track


def _wavy_theta(n=9, seed=0):
    """A closed curve with uneven weights and knots (every part of the layout exercised)."""
    rng = np.random.default_rng(seed)
    phi = 2 * np.pi * np.arange(n) / n
    P = np.stack([4 * np.cos(phi), 2.5 * np.sin(phi)], 1) + 0.3 * rng.standard_normal((n, 2))
    return np.concatenate([P.ravel(), 0.4 * rng.standard_normal(n), 0.5 * rng.standard_normal(n)])


def _apply(triplet, P, S):
    rows, cols, vals = triplet
    out = np.zeros((S, 2))
    np.add.at(out, rows, vals[:, None] * P[cols])
    return out


@pytest.mark.parametrize("factor", [2, 3])
def test_refine_keeps_the_curve_and_its_derivatives(factor):
    spec = nurbs.NurbsSpec(9)
    theta = _wavy_theta()
    theta_r, spec_r = refine(theta, spec, factor)
    assert spec_r.n_control == 9 * factor and theta_r.shape == (4 * 9 * factor,)
    u = jnp.asarray(np.random.default_rng(1).uniform(0, 1, 500))
    a = nurbs.evaluate_at(jnp.asarray(theta), spec, u)
    b = nurbs.evaluate_at(jnp.asarray(theta_r), spec_r, u)
    for x, y in zip(a, b):   # c, c', c'': the refined space holds the curve exactly
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), atol=1e-8 * float(np.abs(x).max()))
    assert refine(theta, spec, 1)[1] == spec
    with pytest.raises(ValueError, match="factor"):
        refine(theta, spec, 0)


def test_rational_basis_reproduces_the_nurbs_evaluation():
    spec = nurbs.NurbsSpec(9)
    theta = _wavy_theta(seed=2)
    P, W, t = (np.asarray(a) for a in nurbs.control_net(jnp.asarray(theta), spec))
    u = sample_parameters(t, 7)
    assert u.shape == (63,) and np.all(np.diff(u) > 0) and np.allclose(u[::7], t[:-1])
    ref = nurbs.evaluate_at(jnp.asarray(theta), spec, jnp.asarray(u))
    for triplet, x in zip(rational_basis(W, t, spec.degree, u), ref):
        np.testing.assert_allclose(_apply(triplet, P, u.size), np.asarray(x),
                                   atol=1e-9 * float(np.abs(x).max()))


def test_sdf_and_gradient_match_bilinear_and_finite_differences():
    rng = np.random.default_rng(3)
    values = rng.standard_normal((12, 9))
    origin, res = np.array([-1.0, 2.0]), 0.25
    xy = origin + rng.uniform(0.1, 1.9, (40, 2))
    val, grad = sdf_and_gradient(values, origin, res, xy)
    np.testing.assert_allclose(val, np.asarray(bilinear(values, origin, res, xy)), atol=1e-12)
    h = 1e-6   # inside a cell (probability of straddling an edge is ~1e-5 per point)
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        fd = (np.asarray(bilinear(values, origin, res, xy + e))
              - np.asarray(bilinear(values, origin, res, xy - e))) / (2 * h)
        np.testing.assert_allclose(grad[:, k], fd, atol=1e-6)


@pytest.fixture(scope="module")
def annulus():
    """A circular track, centerline radius 6 m, 0.7 m either side; margin 0.3 m."""
    phi = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    xy = 6.0 * np.stack([np.cos(phi), np.sin(phi)], 1)
    track = Track.from_arrays(xy, np.full(400, 0.7), np.full(400, 0.7), name="annulus")
    config = load(None, {"vehicle": {"v_max": 20.0, "a_par": 5.0, "a_perp": 7.0, "margin": 0.3},
                         "optimizer": {"n_control": 12, "n_samples": 400, "dtype": "float64",
                                       "nlp_refine": 4}})
    problem = RacelineProblem.create(config, track)
    theta = nurbs.fit_to_centerline(xy, problem.spec)
    return track, problem, np.asarray(theta)


def test_the_nlp_limits_are_the_time_scaling_of_jaxrace_timing(annulus):
    """At the solution of one round the NLP's lap time is ``timing.lap_time`` of its curve at
    the NLP's samples: the polynomial rows are the same limits, not a variant of them."""
    _, problem, theta = annulus
    P, W, t = (np.asarray(a) for a in nurbs.control_net(jnp.asarray(theta), problem.spec))
    u = sample_parameters(t, 8)
    R = rational_basis(W, t, 3, u)
    lim = round_limits(problem, problem.cmap, _apply(R[0], P, u.size))
    T0 = float(optimize.dense_check(problem, theta).lap_time)
    P_new, T, info = solve_round(build_nlp(basis_columns(R), P.shape[0], False), R, P, T0, lim,
                                 trust=0.1)
    assert info["status"] == "Solve_Succeeded", info
    d1, d2 = _apply(R[1], P_new, u.size), _apply(R[2], P_new, u.size)
    T_ref = float(timing.lap_time(jnp.asarray(d1), jnp.asarray(d2), lim.a_par, lim.a_perp,
                                  lim.v_max, False))
    assert T == pytest.approx(T_ref, rel=1e-6)
    assert T < T0   # the centerline circle is not the fastest line
    assert np.abs(P_new - P).max() <= 0.1 + 1e-6   # the trust region holds


def test_the_annulus_converges_to_the_inner_circle(annulus):
    """On an annulus the minimum lap is the innermost circle r = 5.3 + margin buffer at the
    lateral limit: T = 2 pi sqrt(r / a_perp) (a larger circle is longer by more than its
    speed gains, since T grows as sqrt(r))."""
    track, problem, theta = annulus
    out = nlp_polish(problem, theta, factor=2, per_span=8, rounds=5)
    r = 6.0 - 0.7 + float(problem.params.margin)
    T_star = 2 * math.pi * math.sqrt(r / 7.0)
    assert out.spec.n_control == 24
    assert out.start_lap_time > 1.03 * T_star   # the start drives the centerline circle
    assert T_star * 0.999 < out.lap_time < T_star * 1.003, (out.lap_time, T_star, out.rounds)
    assert all(row["feasible"] for row in out.rounds if row["kept"])
    check = optimize.dense_check(dataclasses.replace(problem, spec=out.spec), out.theta)
    assert check.feasible and check.lap_time == pytest.approx(out.lap_time, rel=1e-9)


def test_refinement_is_capped_and_the_loop_keeps_its_dimension(annulus, monkeypatch):
    from jaxrace import optimize_nlp

    track, problem, _ = annulus
    assert nlp_factor(problem) == 4   # 37.7 m / 0.3 m = 125 points >= 4 x 12
    monkeypatch.setattr(optimize_nlp, "MAX_CONTROL", 30)
    assert nlp_factor(problem) == 2   # 30 // 12
    monkeypatch.undo()
    small = dataclasses.replace(problem.config.optimizer, n_control=60)
    capped = dataclasses.replace(problem, spec=nurbs.NurbsSpec(60),
                                 config=dataclasses.replace(problem.config, optimizer=small))
    assert nlp_factor(capped) == 2   # 125 // 60
    assert loop_config(problem.config).optimizer.nlp_refine == 0
    one = load(None, {"optimizer": {"nlp_refine": 1}})
    assert loop_config(one).optimizer.nlp_refine == 1


def test_a_refined_raceline_cannot_start_the_loop(annulus):
    from jaxrace.loop import init_state

    _, problem, theta = annulus
    refined, _ = refine(theta, problem.spec, 2)
    with pytest.raises(ValueError, match="loop_config"):
        init_state(problem, refined, None)
