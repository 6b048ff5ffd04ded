"""CMA-ES checked against the tutorial table, the PyPI `cmaes` package and pycma's figures."""
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cmaes import CMA

from jaxrace import cmaes as C

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# objectives at module level: one function object = one compiled block per shape
def sphere(x):
    return jnp.sum(x ** 2, axis=1)


def rosenbrock(x):
    return jnp.sum(100.0 * (x[:, 1:] - x[:, :-1] ** 2) ** 2 + (1.0 - x[:, :-1]) ** 2, axis=1)


def ellipsoid(x, R, c):
    """f(x) = sum_i c_i (R x)_i^2 ; R a rotation passed as an argument (no recompile)."""
    return jnp.sum(c * (x @ R.T) ** 2, axis=1)


def rastrigin(x):
    return 10.0 * x.shape[1] + jnp.sum(x ** 2 - 10.0 * jnp.cos(2 * jnp.pi * x), axis=1)


# --------------------------------------------------------------------------------------
# constants
# --------------------------------------------------------------------------------------
NOTES_TABLE = {  # ../shared/reference/NOTES.md section 4
    10: dict(popsize=10, mu=5, mu_eff=3.1673, c_sigma=0.2844, d_sigma=1.2844, c_c=0.2950,
             c1=0.01528, c_mu=0.02015, w1=0.4563),
    40: dict(popsize=15, mu=7, mu_eff=4.5409, c_sigma=0.1320, d_sigma=1.1320, c_c=0.0930,
             c1=0.00117, c_mu=0.00312, w1=0.3448),
}


@pytest.mark.parametrize("n", [10, 40])
def test_constants_equal_notes_table(n):
    p = C.default_params(n)
    t = NOTES_TABLE[n]
    assert p.popsize == t["popsize"] and p.mu == t["mu"]
    for name in ("mu_eff", "c_sigma", "d_sigma", "c_c", "c1", "c_mu"):
        # the table has 4 significant digits
        assert float(getattr(p, name)) == pytest.approx(t[name], rel=6e-4, abs=6e-6), name
    assert float(p.weights[0]) == pytest.approx(t["w1"], rel=3e-4)
    assert float(jnp.sum(jnp.maximum(p.weights, 0))) == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize("n,lam", [(2, None), (10, None), (40, None), (52, 45), (120, 64)])
def test_constants_equal_cmaes_package(n, lam):
    p = C.default_params(n, lam)
    o = CMA(mean=np.zeros(n), sigma=1.0, population_size=lam)
    np.testing.assert_allclose(np.asarray(p.weights), o._weights, rtol=0, atol=1e-15)
    for mine, theirs in (("mu_eff", "_mu_eff"), ("c_sigma", "_c_sigma"), ("d_sigma", "_d_sigma"),
                         ("c_c", "_cc"), ("c1", "_c1"), ("c_mu", "_cmu"), ("chi_n", "_chi_n"),
                         ("c_m", "_cm")):
        assert float(getattr(p, mine)) == pytest.approx(getattr(o, theirs), rel=1e-14), mine


def test_overrides_and_plain_weights():
    active, plain = C.default_params(10), C.default_params(10, active=False)
    w_a, w_p = np.asarray(active.weights), np.asarray(plain.weights)
    np.testing.assert_array_equal(w_a[:5], w_p[:5])
    assert np.all(w_p[5:] == 0) and np.all(w_a[5:] < 0)
    # eq. 53: negative weights sum to -min(alpha_mu, alpha_mueff, alpha_posdef) (eq. 50-52)
    mu_eff_m = np.sum(w_a[5:]) ** 2 / np.sum(w_a[5:] ** 2)
    c1, cmu, n = float(active.c1), float(active.c_mu), 10
    alpha = min(1 + c1 / cmu, 1 + 2 * mu_eff_m / (float(active.mu_eff) + 2), (1 - c1 - cmu) / (n * cmu))
    assert np.sum(w_a[5:]) == pytest.approx(-alpha, rel=1e-13)
    # an override feeds the later constants: c_mu enters the negative weights
    q = C.default_params(10, c_mu=0.01, c_sigma=0.5)
    assert float(q.c_sigma) == 0.5 and float(q.c_mu) == 0.01
    assert float(q.d_sigma) == pytest.approx(float(active.d_sigma) - float(active.c_sigma) + 0.5)
    assert not np.allclose(np.asarray(q.weights)[5:], w_a[5:])
    with pytest.raises(TypeError, match="c_sgima"):
        C.default_params(10, c_sgima=0.3)
    with pytest.raises(ValueError, match="popsize"):
        C.default_params(10, popsize=1)


# --------------------------------------------------------------------------------------
# one tell against the PyPI cmaes package
# --------------------------------------------------------------------------------------
def _compare_tells(n, lam, active, generations, big_p_sigma=False, seed=0):
    rng = np.random.default_rng(seed)
    cov = np.diag(rng.uniform(0.3, 2.0, n))
    o = CMA(mean=rng.normal(size=n), sigma=0.7, cov=cov.copy(), seed=seed, population_size=lam)
    p = C.default_params(n, lam, active=active)
    if not active:  # the package is always active; plain CMA = its update with zero negative weights
        o._weights = np.asarray(p.weights).copy()
    # a copy: on CPU jnp.asarray may alias a numpy buffer, and cmaes updates its mean in place
    # (``_mean +=``), possibly before our asynchronously dispatched tell has read it
    st = C.init(o._mean.copy(), o._sigma, p, stds=np.sqrt(np.diag(cov)))
    if big_p_sigma:  # ||p_sigma|| far above the h_sigma threshold -> h_sigma = 0 branch
        v = 3.0 * np.sqrt(n) * rng.normal(size=n) / np.sqrt(n)
        v *= 5 * np.sqrt(n) / np.linalg.norm(v)
        o._p_sigma = v.copy()
        st = st._replace(p_sigma=jnp.asarray(v))
    worst = 0.0
    A = rng.normal(size=(n, n))
    for _ in range(generations):
        x = np.array([o.ask() for _ in range(lam)])
        f = np.sum((x @ A) ** 2, axis=1)
        # cmaes increments its counter before the h_sigma rule: its g is ours + 1
        st = st._replace(generation=jnp.int32(o.generation + 1))
        st = C.tell(st, p, x, f)
        o.tell(list(zip(x, f)))
        for mine, theirs in ((st.mean, o._mean), (st.sigma, o._sigma), (st.C, o._C),
                             (st.p_sigma, o._p_sigma), (st.p_c, o._pc)):
            err = np.max(np.abs(np.asarray(mine) - theirs))
            assert err < 1e-10, (err, mine, theirs)
            worst = max(worst, err)
    return worst


@pytest.mark.parametrize("n,lam,active", [(10, 10, True), (10, 10, False), (52, 45, True)])
def test_tell_equals_cmaes_package(n, lam, active):
    _compare_tells(n, lam, active, generations=4)


def test_tell_equals_cmaes_package_h_sigma_zero():
    _compare_tells(10, 10, True, generations=2, big_p_sigma=True, seed=3)


def test_lazy_eigen_gap_is_the_tutorials_and_schedules_the_decompositions():
    # tutorial Appendix B: decompose when counteval - eigeneval > lambda / (c1 + cmu) / N / 10
    for n, lam in ((10, 10), (96, 64), (100, 6), (1200, 64)):
        p = C.default_params(n, lam)
        assert float(p.eigen_gap) == pytest.approx(lam / (float(p.c1) + float(p.c_mu)) / n / 10,
                                                   rel=1e-12)
    assert float(C.default_params(96, 64).eigen_gap) < 64       # decomposes every generation
    p = C.default_params(100, 6)
    gap = float(p.eigen_gap)
    assert 18 < gap < 24                                        # every fourth generation
    st = C.init(np.ones(100), 0.5, p)
    key = jax.random.PRNGKey(1)
    count_since, decomposed = 0, []
    for g in range(8):
        x = C.ask(jax.random.fold_in(key, g), st, p)
        new = C.tell(st, p, x, sphere(x))
        count_since += 6
        due = count_since > gap
        changed = not np.array_equal(np.asarray(new.B), np.asarray(st.B))
        assert changed == due, (g, count_since, gap)
        assert int(new.eigen_age) == (0 if due else count_since)
        assert not np.array_equal(np.asarray(new.C), np.asarray(st.C))   # C updates every tell
        count_since = 0 if due else count_since
        decomposed.append(due)
        st = new
    assert decomposed == [False, False, False, True] * 2
    with pytest.raises(ValueError, match="eigen_gap"):
        C.default_params(10, eigen_gap=-1.0)


def test_lazy_update_equals_cmaes_package_with_the_stale_decomposition():
    """Between decompositions the package's tell, handed our older B and D, gives the same
    mean, step size, C and paths; the decomposition, when due, its eigh of the same C."""
    n, lam, gap = 8, 6, 15.0                                    # decompose every 3rd tell
    rng = np.random.default_rng(4)
    o = CMA(mean=rng.normal(size=n), sigma=0.6, seed=2, population_size=lam)
    p = C.default_params(n, lam, eigen_gap=gap)
    st = C.init(o._mean.copy(), o._sigma, p)   # a copy: see _compare_tells
    A = rng.normal(size=(n, n))
    ages = []
    for _ in range(9):
        o._B, o._D = np.asarray(st.B).copy(), np.asarray(st.D).copy()  # ours, maybe stale
        x = np.array([o.ask() for _ in range(lam)])
        f = np.sum((x @ A) ** 2, axis=1)
        st = st._replace(generation=jnp.int32(o.generation + 1))
        o._B, o._D = np.asarray(st.B).copy(), np.asarray(st.D).copy()
        st = C.tell(st, p, x, f)
        o.tell(list(zip(x, f)))
        ages.append(int(st.eigen_age))
        for mine, theirs in ((st.mean, o._mean), (st.sigma, o._sigma), (st.C, o._C),
                             (st.p_sigma, o._p_sigma), (st.p_c, o._pc)):
            assert np.max(np.abs(np.asarray(mine) - theirs)) < 1e-10
        if ages[-1] == 0:   # decomposed: B D^2 B^T is the package's C (its own eigh)
            np.testing.assert_allclose((np.asarray(st.B) * np.asarray(st.D) ** 2) @ np.asarray(st.B).T,
                                       o._C, atol=1e-12)
    assert ages == [6, 12, 0] * 3


def test_nonfinite_fitness_ranks_last_and_never_poisons():
    n, lam = 10, 10   # the shapes of the other ask/tell tests: no extra compile
    rng = np.random.default_rng(1)
    p = C.default_params(n, lam)
    st = C.init(rng.normal(size=n), 0.5, p)
    x = np.asarray(C.ask(jax.random.PRNGKey(0), st, p))
    f = np.sum(x ** 2, axis=1)
    bad = np.array([1, 4, 6])
    f_bad = f.copy()
    f_bad[bad] = [np.nan, np.inf, -np.inf]
    x_bad = x.copy()
    x_bad[2, 0] = np.nan  # a non-finite candidate, too
    new = C.tell(st, p, x_bad, f_bad)
    # reference: the cmaes package told the invalid candidates as zero steps with a huge fitness
    o = CMA(mean=np.asarray(st.mean), sigma=0.5, population_size=lam)
    x_ref, f_ref = x.copy(), f_bad.copy()
    for i in [1, 2, 4, 6]:
        x_ref[i], f_ref[i] = np.asarray(st.mean), 1e300
    o._g = -1  # our generation 0 convention in the h_sigma rule
    o.tell(list(zip(x_ref, f_ref)))
    for mine, theirs in ((new.mean, o._mean), (new.sigma, o._sigma), (new.C, o._C),
                         (new.p_sigma, o._p_sigma), (new.p_c, o._pc)):
        np.testing.assert_allclose(np.asarray(mine), theirs, rtol=0, atol=1e-12)
    ok = np.setdiff1d(np.arange(lam), [1, 2, 4, 6])
    assert float(new.best_f) == np.min(f[ok])
    np.testing.assert_array_equal(np.asarray(new.best_x), x[ok][np.argmin(f[ok])])
    # an all-NaN generation leaves a finite state and no best
    st2 = C.tell(st, p, x, np.full(lam, np.nan))
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in (st2.mean, st2.sigma, st2.C, st2.B, st2.D))
    assert float(st2.best_f) == np.inf


def test_elitist_x0_first_generation_and_injection():
    n, lam = 10, 10
    x0 = np.linspace(-1, 1, n)
    pe = C.default_params(n, lam, elitist_x0=True)
    pp = C.default_params(n, lam)
    st = C.init(x0, 0.4, pe)
    x = np.asarray(C.ask(jax.random.PRNGKey(2), st, pe))
    np.testing.assert_array_equal(x[-1], x0)                      # x0 is evaluated in gen 0
    np.testing.assert_array_equal(x[:-1], np.asarray(C.ask(jax.random.PRNGKey(2), st, pp))[:-1])
    f = np.sum((x - 0.3) ** 2, axis=1)
    s1 = C.tell(st, pe, x, f)
    assert float(s1.f0) == f[-1] and float(s1.best_f) == f.min()
    # generation 1, every candidate worse than f(x0): x0 replaces the worst candidate,
    # ranked first, its Mahalanobis step clipped to sqrt(n) + 2n/(n+2)
    x1 = np.asarray(C.ask(jax.random.PRNGKey(3), s1, pe))
    f1 = np.full(lam, f[-1]) + 1.0 + np.arange(lam)
    got = C.tell(s1, pe, x1, f1)
    y0 = (x0 - np.asarray(s1.mean)) / float(s1.sigma)
    B, D = np.asarray(s1.B), np.asarray(s1.D)
    m = np.linalg.norm((B.T @ y0) / D)
    c_y = np.sqrt(n) + 2 * n / (n + 2)
    x_inj = np.asarray(s1.mean) + float(s1.sigma) * y0 * min(1.0, c_y / m)
    x_ref, f_ref = x1.copy(), f1.copy()
    k = np.argmax(f1)
    x_ref[k], f_ref[k] = x_inj, f[-1]
    ref = C.tell(s1, pp, x_ref, f_ref)                             # plain tell, no elitism
    for a, b in ((got.mean, ref.mean), (got.sigma, ref.sigma), (got.C, ref.C), (got.p_c, ref.p_c)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-14)
    # a better candidate ends the injection: then it is the plain update
    f2 = f1.copy()
    f2[0] = f[-1] - 1.0
    np.testing.assert_array_equal(np.asarray(C.tell(s1, pe, x1, f2).C),
                                  np.asarray(C.tell(s1, pp, x1, f2).C))


def test_elitist_never_worse_than_x0():
    # a needle at x0 in a bowl whose floor lies above f(x0): only x0 itself scores 0
    def needle(x):
        d2 = np.sum(x ** 2, axis=1)
        return np.where(d2 == 0.0, 0.0, 1.0 + d2)
    x0 = np.zeros(10)
    for elitist in (True, False):
        p = C.default_params(10, elitist_x0=elitist)
        st = C.init(x0, 0.5, p)
        for g in range(20):
            x = np.asarray(C.ask(jax.random.PRNGKey(g), st, p))
            st = C.tell(st, p, x, needle(x))
        if elitist:
            assert float(st.best_f) == 0.0 and np.all(np.asarray(st.best_x) == 0.0)
            # x0 injected every generation keeps the mean near it
            assert np.linalg.norm(np.asarray(st.mean)) < 0.5 * np.sqrt(10)
        else:
            assert float(st.best_f) > 1.0


# --------------------------------------------------------------------------------------
# convergence (pycma's doctest figures, NOTES section 4)
# --------------------------------------------------------------------------------------
def _cmaes_package_evals(fun, x0, sigma0, ftarget, seed, max_gen=5000):
    o = CMA(mean=np.array(x0, float), sigma=sigma0, seed=seed)
    for _ in range(max_gen):
        x = np.array([o.ask() for _ in range(o.population_size)])
        f = fun(x)
        o.tell(list(zip(x, f)))
        if f.min() <= ftarget:
            return o.generation * o.population_size
    return np.inf


def test_sphere_10d_like_cmaes_package():
    evals = []
    for seed in range(3):
        r = C.run(sphere, np.ones(10), 0.5, ftarget=1e-8, generations=3000, seed=seed)
        assert r.best_f <= 1e-8 and r.stop_reason == "ftarget"
        assert r.best_f == pytest.approx(float(sphere(r.best_x[None])[0]), rel=1e-12)
        evals.append(r.evaluations)
    ref = [_cmaes_package_evals(lambda x: np.sum(x ** 2, axis=1), np.ones(10), 0.5, 1e-8, s)
           for s in range(3)]
    assert 0.7 < np.median(evals) / np.median(ref) < 1.4, (evals, ref)


def test_ellipsoid_1e6_and_rotation_invariance():
    n = 10
    c = 1e6 ** (np.arange(n) / (n - 1))
    R, _ = np.linalg.qr(np.random.default_rng(7).normal(size=(n, n)))
    evals = {}
    for name, rot in (("axis", np.eye(n)), ("rotated", R)):
        ev = []
        for seed in range(3):
            r = C.run(ellipsoid, np.ones(n), 1.0, objective_args=(rot, c), ftarget=1e-8,
                      generations=3000, seed=seed)
            assert r.best_f <= 1e-8, (name, seed, r.best_f)
            ev.append(r.evaluations)
        evals[name] = np.median(ev)
    assert evals["rotated"] < 2 * evals["axis"], evals
    # the rotation is an argument: one compiled block served both
    assert C._block_fn(ellipsoid, None, 50, False)._cache_size() == 1


def test_warm_start_keeps_the_learned_covariance():
    n = 10
    c, eye = 1e6 ** (np.arange(n) / (n - 1)), np.eye(n)
    first = C.run(ellipsoid, np.ones(n), 1.0, objective_args=(eye, c), ftarget=1e-10,
                  generations=3000)
    x1 = first.best_x + 1e-3
    ws = C.warm_start(first.state, x1)
    for name in ("sigma", "C", "B", "D", "p_sigma", "p_c"):
        np.testing.assert_array_equal(np.asarray(getattr(ws, name)), np.asarray(getattr(first.state, name)))
    np.testing.assert_array_equal(np.asarray(ws.mean), x1)
    np.testing.assert_array_equal(np.asarray(ws.x0), x1)
    assert int(ws.generation) == int(ws.evaluations) == int(ws.stall) == 0
    assert float(ws.best_f) == float(ws.f0) == np.inf and np.all(np.isinf(np.asarray(ws.f_hist)))
    warm, cold = [], []
    for seed in range(3):
        warm.append(C.run(ellipsoid, x1, 1e-3, objective_args=(eye, c), ftarget=1e-8,
                          initial_state=ws, seed=seed).evaluations)
        cold.append(C.run(ellipsoid, x1, 1e-3, objective_args=(eye, c), ftarget=1e-8,
                          seed=seed).evaluations)
    # the adapted covariance saves most of the learning a cold start has to redo
    assert np.median(warm) < 0.7 * np.median(cold), (warm, cold)


def test_rosenbrock_10d_pycma_doctest():
    evals, fs = [], []
    for seed in range(5):
        r = C.run(rosenbrock, 0.1 * np.ones(10), 0.3, ftarget=1e-12, generations=2000, seed=seed)
        evals.append(r.evaluations if r.best_f <= 1e-12 else np.inf)
        fs.append(r.best_f)
    assert np.median(evals) < 8000, (evals, fs)
    assert np.median(fs) <= 1e-12


def test_stops_by_convergence_without_target():
    r = C.run(sphere, np.ones(10), 0.5, generations=3000)
    assert r.stop_reason in C.RESTART_REASONS
    assert r.best_f < 1e-10 and r.generations < 3000
    assert len(r.history) == r.generations == int(r.state.generation)
    assert r.best_f == np.min(r.history)


# --------------------------------------------------------------------------------------
# stopping rules on hand-made states
# --------------------------------------------------------------------------------------
def test_should_stop_rules():
    n, lam = 3, 6
    p = C.default_params(n, lam)
    st = C.init(np.zeros(n), 1.0, p, fun_history=4)
    f64 = lambda v: jnp.asarray(v, jnp.float64)
    i32 = jnp.int32
    flat = jnp.ones((4, 2)) * 3.0
    d_ill, d_ok = f64([1.0, 1.0, 9e-8]), f64([1.0, 1.0, 1e-6])   # cond(C) 1.2e14 and 1e12
    cases = [
        (st, "none"),
        (st._replace(generation=i32(100)), "max_generations"),
        (st._replace(evaluations=i32(1000)), "max_evaluations"),
        (st._replace(best_f=f64(0.0)), "ftarget"),
        (st._replace(generation=i32(4), f_hist=flat.at[0, 1].set(3 + 5e-13)), "tolfun"),
        (st._replace(generation=i32(3), f_hist=flat), "none"),                 # history not full
        (st._replace(generation=i32(4), f_hist=flat.at[0, 1].set(3 + 2e-12)), "none"),
        (st._replace(sigma=f64(5e-13)), "tolx"),
        (st._replace(sigma=f64(5e-13), p_c=f64([0., 0., 4.])), "none"),        # p_c still long
        (st._replace(D=d_ill, C=jnp.diag(d_ill ** 2)), "conditioncov"),
        (st._replace(D=d_ok, C=jnp.diag(d_ok ** 2)), "none"),
        (st._replace(mean=f64([1e20, 0., 0.])), "noeffectcoord"),
        (st._replace(stall=i32(50)), "stagnation"),
        (st._replace(sigma=f64(2e4)), "tolxup"),
    ]
    states = jax.tree_util.tree_map(lambda *v: jnp.stack(v), *[c[0] for c in cases])
    opts = C.default_stop(n, lam, max_generations=100, max_evaluations=1000, ftarget=0.0,
                          tolstagnation=50)
    stop, code = C.batch_should_stop(states, p, opts)
    assert [C.stop_reason_name(c) for c in code] == [c[1] for c in cases]
    np.testing.assert_array_equal(np.asarray(stop), [c[1] != "none" for c in cases])
    # the single-state function agrees, and rules can be switched off
    assert C.stop_reason_name(C.should_stop(cases[9][0], p, opts)[1]) == "conditioncov"
    off = C.default_stop(n, lam, **{k: None for k in C.StopOptions._fields})
    stop, _ = C.batch_should_stop(states, p, off)
    assert not np.any(np.asarray(stop))


# --------------------------------------------------------------------------------------
# host loop: resume, callback, restarts, batch
# --------------------------------------------------------------------------------------
def test_resume_is_bit_identical(tmp_path):
    ck = tmp_path / "run.npz"
    kw = dict(block=50, seed=3)   # 2 blocks + resume 2 blocks == 4 blocks
    full = C.run(rosenbrock, np.zeros(10), 0.3, generations=200, **kw)
    half = C.run(rosenbrock, np.zeros(10), 0.3, generations=100, checkpoint=ck, **kw)
    assert half.generations == 100 and half.stop_reason == "max_generations"
    rest = C.run(rosenbrock, np.zeros(10), 0.3, generations=200, resume_from=ck, **kw)
    for a, b in zip(rest.state, full.state):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(rest.history, full.history)
    assert rest.best_f == full.best_f and rest.evaluations == full.evaluations == 2000
    with pytest.raises(ValueError, match="seed"):
        C.run(rosenbrock, np.zeros(10), 0.3, generations=200, resume_from=ck, block=50, seed=4)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        C.run(rosenbrock, np.zeros(10), 0.3, resume_from=tmp_path / "nope.npz")


def test_callback_progress_and_stop():
    seen = []

    def cb(prog):
        seen.append((prog.state.generation, prog.best_f, len(prog.history)))
        return len(seen) == 2

    r = C.run(rosenbrock, np.zeros(10), 0.3, generations=1000, callback=cb)
    assert r.stop_reason == "callback" and r.generations == 100
    assert [s[0] for s in seen] == [50, 100] and [s[2] for s in seen] == [50, 100]
    assert seen[1][1] == r.best_f == np.min(r.history)


def test_ipop_restarts_double_the_population():
    x0 = np.full(3, 3.0)
    r = C.run(rastrigin, x0, 0.5, restarts=1, generations=500, seed=0,
              stop={"tolfun": 1e-6})
    lam0 = C.default_popsize(3)
    assert r.restarts == 1 and r.popsize == 2 * lam0
    rh = r.restart_history
    assert np.all(np.diff(rh) >= 0) and set(rh.tolist()) == {0, 1}
    # the first restart is the plain run that stopped by local convergence
    first = C.run(rastrigin, x0, 0.5, generations=500, seed=0, stop={"tolfun": 1e-6})
    assert first.stop_reason in C.RESTART_REASONS
    np.testing.assert_array_equal(r.history[rh == 0], first.history)
    assert r.evaluations == sum(np.sum(rh == k) * lam0 * 2 ** k for k in range(2))
    assert r.best_f == np.min(r.history)


def test_batch_of_8_equals_single_runs():
    n, B = 10, 8
    rng = np.random.default_rng(0)
    cs = 10.0 ** (rng.uniform(0, 3, (B, 1)) * np.arange(n) / (n - 1))
    Rs = np.stack([np.linalg.qr(rng.normal(size=(n, n)))[0] for _ in range(B)])
    x0 = rng.normal(size=(B, n))
    seeds = np.arange(B) + 10
    rb = C.run_batch(ellipsoid, x0, 0.5, objective_args=(Rs, cs), seeds=seeds,
                     ftarget=1e-10, generations=1000)
    assert np.all(rb.best_f <= 1e-10)
    assert len(set(rb.generations.tolist())) > 1          # members stopped individually
    for b in range(B):
        r = C.run(ellipsoid, x0[b], 0.5, objective_args=(Rs[b], cs[b]), seed=int(seeds[b]),
                  ftarget=1e-10, generations=1000)
        assert r.generations == rb.generations[b] and r.stop_reason == rb.stop_reason[b]
        for name in ("mean", "sigma", "C", "p_sigma", "p_c", "best_x", "best_f"):
            a, bb = np.asarray(getattr(r.state, name)), np.asarray(getattr(rb.state, name))[b]
            np.testing.assert_allclose(a, bb, rtol=1e-12, atol=0, err_msg=name)
        np.testing.assert_allclose(r.history, rb.history[: r.generations, b], rtol=1e-12)
        assert np.all(np.isnan(rb.history[r.generations:, b]))


def test_batch_resume_is_bit_identical(tmp_path):
    n, B = 10, 8
    rng = np.random.default_rng(1)
    cs = np.ones((B, n))
    Rs = np.stack([np.linalg.qr(rng.normal(size=(n, n)))[0] for _ in range(B)])
    x0 = rng.normal(size=(B, n))
    kw = dict(objective_args=(Rs, cs), seeds=np.arange(B))
    full = C.run_batch(ellipsoid, x0, 0.5, generations=100, **kw)
    C.run_batch(ellipsoid, x0, 0.5, generations=50, checkpoint=tmp_path / "b.npz", **kw)
    rest = C.run_batch(ellipsoid, x0, 0.5, generations=100, resume_from=tmp_path / "b.npz", **kw)
    for a, b in zip(rest.state, full.state):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(rest.history, full.history)


def test_batch_ask_tell_vmaps_single_functions():
    n, B = 10, 3
    p = C.default_params(n)
    states = C.batch_init(np.arange(B * n, dtype=float).reshape(B, n), np.array([0.1, 0.2, 0.3]), p)
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    x = C.batch_ask(keys, states, p)
    f = jnp.sum(x ** 2, axis=2)
    new = C.batch_tell(states, p, x, f)
    for b in range(B):
        sb = jax.tree_util.tree_map(lambda a: a[b], states)
        np.testing.assert_array_equal(np.asarray(C.ask(keys[b], sb, p)), np.asarray(x[b]))
        one = C.tell(sb, p, x[b], f[b])
        np.testing.assert_array_equal(np.asarray(one.C), np.asarray(new.C[b]))


# --------------------------------------------------------------------------------------
# dtypes and input errors
# --------------------------------------------------------------------------------------
def test_objective_dtype_float32_with_float64_state():
    seen = []

    def f32_sphere(x):
        seen.append(x.dtype)
        return jnp.sum(x ** 2, axis=1)

    r = C.run(f32_sphere, np.ones(6), 0.5, ftarget=1e-8, generations=2000,
              objective_dtype=jnp.float32)
    assert seen and all(d == jnp.float32 for d in seen)
    assert r.state.C.dtype == jnp.float64 and r.best_f <= 1e-8


def test_float32_mode_stays_finite():
    """x64 off (a fresh process, as a user who never enables it)."""
    code = textwrap.dedent("""
        import numpy as np, jax, jax.numpy as jnp
        from jaxrace import cmaes as C
        assert C.float_dtype() == jnp.float32
        def ell(x, c):
            return jnp.sum(c * x ** 2, axis=1)
        n = 10
        r = C.run(ell, np.ones(n), 1.0, objective_args=(jnp.asarray(1e6 ** (np.arange(n) / (n - 1)), jnp.float32),),
                  ftarget=1e-8, generations=3000)
        assert r.state.C.dtype == jnp.float32 and r.best_f <= 1e-8, r.best_f
        r = C.run(ell, np.ones(n), 1.0, objective_args=(jnp.asarray(1e10 ** (np.arange(n) / (n - 1)), jnp.float32),),
                  generations=3000)
        assert r.stop_reason == "conditioncov", r.stop_reason
        assert all(bool(jnp.all(jnp.isfinite(v))) for v in (r.state.C, r.state.B, r.state.D, r.state.mean))
        print("OK", r.generations)
    """)
    env = dict(os.environ, JAX_ENABLE_X64="0", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-3000:]


def test_bad_inputs_give_clear_errors():
    p = C.default_params(3)
    with pytest.raises(ValueError, match="x0 must be a non-empty 1-D"):
        C.init(np.ones((2, 3)), 0.3, p)
    with pytest.raises(ValueError, match="sigma0"):
        C.run(sphere, np.ones(3), 0.0)
    with pytest.raises(ValueError, match="stds"):
        C.run(sphere, np.ones(3), 0.1, stds=[1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="objective must map"):
        C.run(lambda x: jnp.sum(x), np.ones(3), 0.1, generations=5)
    with pytest.raises(ValueError, match=r"tell: fitness must have shape \(7,\)"):
        C.tell(C.init(np.ones(3), 0.1, p), p, np.ones((7, 3)), np.ones(6))
    with pytest.raises(ValueError, match="leading axis"):
        C.run_batch(ellipsoid, np.ones((2, 3)), 0.1, objective_args=(np.eye(3), np.ones(3)))


def test_per_coordinate_stds_convention():
    stds = np.array([0.55, 0.05, 0.0015])
    p = C.default_params(3, 2000)
    st = C.init(np.zeros(3), 2.0, p, stds=stds)
    np.testing.assert_array_equal(np.asarray(st.C), np.diag(stds ** 2))
    x = np.asarray(C.ask(jax.random.PRNGKey(0), st, p))
    np.testing.assert_allclose(x.std(axis=0), 2.0 * stds, rtol=0.05)   # 2000 samples: ~1.6 % std error
