"""`optimize` end to end on a demo track, against the CasADi minimum-time OCP."""
import dataclasses
import json

import numpy as np
import pytest

from jaxrace import export, io, optimize
from jaxrace.baselines.mintime import mintime
from jaxrace.config import load
from jaxrace.problem import RacelineProblem, suggest_resolution, terms
from jaxrace.track import Track


@pytest.fixture(scope="module")
def oval_run(tmp_path_factory):
    track = Track.builtin("oval")
    config = load(None, {"optimizer": {"n_control": 16, "n_samples": 400, "generations": 40,
                                       "polish_steps": 1500, "dtype": "float64"}})
    problem = RacelineProblem.create(config, track)
    result = optimize.optimize(problem)
    out = tmp_path_factory.mktemp("opt")
    info = export.raceline_summary(result, track)
    export.write_raceline(result, track, out, summary=info)
    from jaxrace import plots
    plots.save_raceline_figures(result, track, out)
    return track, problem, result, info, out


def test_lap_time_near_the_physical_optimum(oval_run):
    track, problem, result, info, _ = oval_run
    config = problem.config
    ocp = mintime(track, margin=config.vehicle.margin).lap_time
    assert result.check.feasible, result.check.violations
    # the OCP is the optimum of the same point-mass limits: we may not beat it by more
    # than its discretisation error, and must come within 5 % of it
    assert result.lap_time > 0.99 * ocp
    assert result.lap_time < 1.05 * ocp, (result.lap_time, ocp)
    assert result.lap_time < result.initial_lap_time


def test_exports_agree_with_summary(oval_run):
    track, problem, result, info, out = oval_run
    config = problem.config
    for name in ("raceline.csv", "nurbs.json", "summary.json", "config.toml", "raceline.png",
                 "profiles.png", "track.csv"):
        assert (out / name).is_file(), name
    rl = io.read_raceline_csv(out / "raceline.csv")
    length = rl.s[-1] + np.linalg.norm(rl.xy[0] - rl.xy[-1])
    t_csv = export.lap_time_of_samples(rl.s, rl.vx, length)
    assert t_csv == pytest.approx(info["lap_time_s"], rel=0.01)
    # spacing of the exported table: 0.05-0.1 m
    assert 0.04 < np.median(np.diff(rl.s)) < 0.1
    assert load(out / "config.toml") == config
    assert json.loads((out / "summary.json").read_text())["feasible"] is True


def test_dense_profiles_are_the_lap(oval_run):
    """The dense check's samples (what the figures draw) integrate to its lap time and to the
    exported raceline's length, and stay within their limits."""
    track, problem, result, _, out = oval_run
    prof = result.check.profiles
    rl = io.read_raceline_csv(out / "raceline.csv")
    length = rl.s[-1] + np.linalg.norm(rl.xy[0] - rl.xy[-1])
    closed = lambda a: np.append(a, a[0])  # noqa: E731
    s = np.append(prof.s, prof.s[-1] + np.linalg.norm(prof.c[0] - prof.c[-1]))
    assert s[-1] == pytest.approx(length, rel=1e-4)
    v = closed(prof.v)
    assert np.sum(np.diff(s) * 2.0 / (v[1:] + v[:-1])) == pytest.approx(result.lap_time, rel=1e-3)
    assert np.all(np.abs(prof.a_par) <= prof.a_par_max * (1 + 1e-6))
    assert np.all(np.abs(prof.a_perp) <= prof.a_perp_max * (1 + 1e-6))
    assert np.max(np.abs(prof.a_perp) / prof.a_perp_max) > 0.99   # the lap is limit-bound somewhere


def test_dense_check_reports_a_violation(oval_run):
    """A raceline pushed 0.5 m outward is reported infeasible, with the clearance named."""
    track, problem, result, _, _ = oval_run
    problem = dataclasses.replace(problem, spec=result.spec)   # the IPOPT polish refined it
    theta = np.array(result.theta)
    n = result.spec.n_control
    P = theta[:2 * n].reshape(n, 2)
    centre = P.mean(axis=0)
    theta[:2 * n] = (centre + 1.3 * (P - centre)).reshape(-1)
    check = optimize.dense_check(problem, theta, result.constraint_map)
    assert not check.feasible
    assert "clearance" in check.violations[0]
    # the objective's terms the check computes in its program are those of problem.terms
    ref = terms(problem, theta, result.constraint_map)
    assert check.terms.keys() == ref.keys()
    for k in ref:
        assert check.terms[k] == pytest.approx(ref[k], rel=1e-9), k
    assert check.terms["phi_dist"] > 0   # the pushed line breaks the margin at the samples too


def test_the_result_holds_the_ipopt_polish_and_its_terms(oval_run):
    """By default the last stage is the IPOPT polish on a refined curve: the result's spec is
    the refined one, its lap time the polish's dense check, its cost that curve's terms."""
    track, problem, result, _, _ = oval_run
    assert result.nlp is not None and result.spec.n_control > problem.spec.n_control
    assert result.lap_time == result.nlp.lap_time <= result.nlp.start_lap_time
    ref = terms(dataclasses.replace(problem, spec=result.spec), result.theta, result.constraint_map)
    assert result.cost == pytest.approx(ref["cost"], rel=1e-9)


def test_suggest_resolution_counts_length_and_turning():
    """A circle turns 360 deg: length decides; a wiggly lap of the same length needs more points."""
    from jaxrace.track import Track

    R = 10.0
    a = np.linspace(0, 2 * np.pi, 600, endpoint=False)
    circle = Track.from_arrays(np.c_[R * np.cos(a), R * np.sin(a)], np.full(600, 1.0), np.full(600, 1.0))
    n, samples = suggest_resolution(circle)
    assert n == round(2 * np.pi * R / 2.0) and samples == 1100   # 31 points, 35 * 31 -> 1100
    r = R + 0.5 * np.sin(12 * a)                                  # same size, 12 wiggles
    wiggly = Track.from_arrays(np.c_[r * np.cos(a), r * np.sin(a)], np.full(600, 0.8), np.full(600, 0.8))
    turning = np.degrees(np.sum(np.abs(wiggly.curvature) * np.diff(wiggly.s, append=wiggly.length)))
    n2, _ = suggest_resolution(wiggly)
    assert turning > 1000 and n2 == round(turning / 30.0) > n


def test_evaluate_reproduces_the_summary_lap_time(oval_run):
    """``jaxrace evaluate`` on our own raceline.csv gives the summary's lap time to 0.1 %, and its
    time-optimal profile on the same path is no slower (the time scaling is one feasible profile)."""
    from jaxrace.evaluate import evaluate_raceline
    from jaxrace.formats import read_any_raceline

    track, problem, result, info, out = oval_run
    xy, vx, layout = read_any_raceline(out / "raceline.csv")
    assert layout == "tum"
    ev = evaluate_raceline(xy, vx, track, problem.config)
    assert ev.lap_time_own_s == pytest.approx(info["lap_time_s"], rel=1e-3)
    assert ev.lap_time_optimal_s <= ev.lap_time_own_s * (1 + 1e-3)
    assert ev.max_a_par_ratio <= 1.01 and ev.max_a_perp_ratio <= 1.01


@pytest.mark.parametrize("violated", ["curvature", "clearance"])
def test_polish_to_dense_check_repairs_what_happens_between_samples(oval_run, violated):
    """A line whose curvature peaks 1 % above ``kappa_max``, or whose clearance falls 3 mm short
    of the margin, at the dense check is re-polished with that limit tightened by the
    overshoot: the result passes the dense check (computed there at 10x the samples); a line
    that passes is returned as it is."""
    import math

    track, problem, result, _, _ = oval_run
    theta = optimize.polish(problem, optimize.initial_theta(problem), steps=300)
    first = optimize.dense_check(problem, theta)
    assert first.feasible
    np.testing.assert_array_equal(optimize.polish_to_dense_check(problem, theta, problem.cmap),
                                  theta)
    v = problem.config.vehicle
    if violated == "curvature":   # a steering reserve: the limit 1 % below this line's peak
        change = {"steer_reserve": v.delta_max - math.atan(0.99 * first.max_curvature * v.wheelbase)}
    else:
        change = {"margin": first.min_clearance + 0.003}
    config = load(None, {"optimizer": dataclasses.asdict(problem.config.optimizer), "vehicle": change})
    tight = RacelineProblem.create(config, track)
    before = optimize.dense_check(tight, theta)
    assert not before.feasible and len(before.violations) == 1 and violated in before.violations[0]
    after = optimize.dense_check(tight, optimize.polish_to_dense_check(tight, theta, tight.cmap))
    assert after.feasible, after.violations
    assert after.max_curvature <= config.vehicle.kappa_max * (1 + optimize.CURVATURE_TOL)
    assert after.min_clearance >= config.vehicle.margin - optimize.CLEARANCE_TOL


def test_progress_line_reports_the_objective_terms_of_the_best(oval_run):
    """The progress line reads the terms from the dense check's program (no program of its
    own): its lap and penalty are ``problem.terms`` of the best so far."""
    import io as _io
    import re

    from jaxrace import cmaes
    from jaxrace.run_callbacks import ProgressPrinter

    _, problem, result, _, _ = oval_run
    x = np.asarray(result.cma_state.mean, float).copy()
    x[: problem.spec.n_control] += 1.0   # shifted into the walls: a penalty to compare
    expect = terms(problem, x)
    stream = _io.StringIO()
    printer = ProgressPrinter(problem, problem.cmap, 40, stream=stream)
    state = result.cma_state._replace(generation=np.asarray(20))
    printer(cmaes.Progress(0, problem.popsize, state, np.zeros(20), x, expect["cost"], 20))
    lap, penalty = map(float, re.search(r"lap\s+([\d.]+) s\s+penalty\s+(\S+)",
                                        stream.getvalue()).groups())
    assert "gen    20/40" in stream.getvalue() and expect["cost"] - expect["T"] > 1e-6
    assert lap == pytest.approx(expect["T"], abs=5e-4)
    assert penalty == pytest.approx(expect["cost"] - expect["T"], rel=1e-2, abs=1e-12)
