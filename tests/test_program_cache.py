"""jaxrace.program_cache: a traced program kept on disk gives the plain jit's result bit for
bit, a fresh process does not trace it again, and the key follows everything a trace reads."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import program_cache
from jaxrace.program_cache import CachedJit, cached_jit

TRACES = []


def poly(x, power, scale=1.0):
    """The function under test; every trace appends to TRACES (a Python side effect that a
    program loaded from disk never runs)."""
    TRACES.append(power)
    return {"y": scale * jnp.sin(x) ** power + jnp.cumsum(x), "n": jnp.sum(x > 0)}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scaled:
    """A pytree with a static field: the field is part of the trace, hence of the key."""

    values: jax.Array
    gain: float = dataclasses.field(metadata=dict(static=True))


def halved(x):
    """A function only one test compiles (jit's own cache is shared by every wrapper of one
    function, so ``_cache_size`` counts other tests' calls of ``poly``)."""
    TRACES.append("halved")
    return 0.5 * x + 1.0


def tripled(x):
    TRACES.append("tripled")
    return 3.0 * x


def scaled(p: Scaled):
    TRACES.append("scaled")
    return p.values * p.gain


@pytest.fixture
def folder(tmp_path):
    program_cache.enable(tmp_path / "programs")
    TRACES.clear()
    yield tmp_path / "programs"
    program_cache.disable()


def _files(folder):
    return sorted(folder.glob("*.jaxprog"))


def test_a_new_process_loads_the_program_without_tracing_and_gets_the_same_bits(folder):
    x = jnp.linspace(-1.0, 2.0, 7)
    plain = jax.jit(poly, static_argnums=(1,))(x, 3)
    TRACES.clear()
    first = cached_jit(poly, static_argnums=(1,))(x, 3)
    assert TRACES == [3] and len(_files(folder)) == 1       # traced once, written
    fresh = cached_jit(poly, static_argnums=(1,))           # a new process: nothing in memory
    again = fresh(x, 3)
    assert TRACES == [3]                                    # loaded, not traced
    for out in (first, again):
        assert set(out) == {"y", "n"}
        np.testing.assert_array_equal(np.asarray(out["y"]), np.asarray(plain["y"]))
        assert int(out["n"]) == int(plain["n"])


def test_outputs_fed_back_reuse_one_compiled_program(folder):
    """An exported program's outputs are committed arrays; a loop that feeds them back (the
    closed loop's state, lap after lap) must not compile a second program (it did: the
    second lap of ``jaxrace adapt`` compiled the step again, 15 s)."""
    f = cached_jit(halved)
    x = np.linspace(-1.0, 2.0, 7)                            # numpy: uncommitted
    for _ in range(3):
        x = f(x)
    assert f._cache_size() == 1 and TRACES == ["halved"]
    np.testing.assert_allclose(np.asarray(x), ((np.linspace(-1.0, 2.0, 7) * 0.5 + 1.0) * 0.5 + 1.0) * 0.5 + 1.0)


def test_the_key_follows_statics_shapes_dtypes_and_static_pytree_fields(folder):
    x = jnp.linspace(-1.0, 2.0, 7)
    f = cached_jit(poly, static_argnums=(1,), static_argnames=("scale",))
    f(x, 3)
    f(x, 4)                                   # another static argument
    f(x, 3, scale=2.0)                        # a static keyword
    f(jnp.linspace(-1.0, 2.0, 9), 3)          # another shape
    f(x.astype(jnp.int32), 3)                 # another dtype
    assert len(_files(folder)) == 5
    g = cached_jit(scaled)
    a = g(Scaled(jnp.ones(3), 2.0))
    b = g(Scaled(jnp.ones(3), 3.0))           # same leaves, another static field
    assert len(_files(folder)) == 7
    np.testing.assert_array_equal(np.asarray(a), 2.0 * np.ones(3))
    np.testing.assert_array_equal(np.asarray(b), 3.0 * np.ones(3))


def test_the_key_is_pickled_once_per_structure(folder, monkeypatch):
    """A repeated call with the same structure reuses its key (no pickling of the static
    parts again); a new static value, shape or x64 flag still gets its own key."""
    pickled = []
    real = program_cache._structure_bytes
    monkeypatch.setattr(program_cache, "_structure_bytes", lambda obj: pickled.append(1) or real(obj))
    g = cached_jit(scaled)
    for _ in range(3):
        g(Scaled(jnp.ones(3), 2.0))
    assert len(pickled) == 1
    g(Scaled(jnp.ones(3), 5.0))
    g(Scaled(jnp.ones(4), 2.0))
    assert len(pickled) == 3
    digests = {g._key((Scaled(jnp.ones(3), 2.0),), ())[0]}
    with jax.enable_x64(not jax.config.jax_enable_x64):
        digests.add(g._key((Scaled(jnp.ones(3, jnp.float32), 2.0),), ())[0])
    assert len(digests) == 2 and len(pickled) == 4


def test_a_damaged_file_is_exported_again(folder):
    x = jnp.arange(5.0)
    cached_jit(poly, static_argnums=(1,))(x, 2)
    (path,) = _files(folder)
    path.write_bytes(b"not a program")
    TRACES.clear()
    out = cached_jit(poly, static_argnums=(1,))(x, 2)
    assert TRACES == [2]                                    # traced again
    np.testing.assert_allclose(np.asarray(out["y"]), np.sin(np.arange(5.0)) ** 2 + np.cumsum(np.arange(5.0)),
                               rtol=1e-6)
    TRACES.clear()
    cached_jit(poly, static_argnums=(1,))(x, 2)
    assert TRACES == []                                     # and the file is whole again


def test_off_by_default_and_a_closure_without_a_key_runs_plain_jit(tmp_path):
    assert program_cache.folder() is None
    x = jnp.arange(4.0)
    TRACES.clear()
    f = cached_jit(tripled)
    f(x)
    f(x)
    assert TRACES == ["tripled"] and f._cache_size() == 1   # the plain jit's own cache
    program_cache.enable(tmp_path / "p")
    try:
        k = 3.0
        closure = CachedJit(lambda v: v * k)                 # closes over k: not keyable
        np.testing.assert_array_equal(np.asarray(closure(x)), 3.0 * np.arange(4.0))
        assert not list((tmp_path / "p").glob("*.jaxprog"))
    finally:
        program_cache.disable()


def test_the_command_line_switches_it_on_and_no_cache_keeps_it_off(tmp_path, monkeypatch):
    from jaxrace.run_options import enable_compile_cache

    class Args:
        no_cache = True

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
            "jax_persistent_cache_min_entry_size_bytes")
    before = {k: getattr(jax.config, k) for k in keys}
    try:
        enable_compile_cache(Args())
        assert program_cache.folder() is None
        Args.no_cache = False
        enable_compile_cache(Args())
        assert program_cache.folder() == tmp_path / "jaxrace" / "programs"
    finally:
        program_cache.disable()
        for k, v in before.items():
            jax.config.update(k, v)


def test_the_raceline_objective_is_the_same_through_the_cache(folder):
    """A jaxrace program (the objective's terms on the builtin oval) through the cache equals
    the plain jit's, and loads in a fresh process without tracing."""
    from jaxrace.config import Config
    from jaxrace.problem import RacelineProblem, _terms_jit, terms
    from jaxrace.track import Track

    problem = RacelineProblem.create(Config(), Track.builtin("oval"))
    theta = np.asarray(problem.stds) * 0.0 + np.asarray(
        __import__("jaxrace.optimize", fromlist=["initial_theta"]).initial_theta(problem, problem.cmap))
    program_cache.disable()
    plain = terms(problem, theta)
    program_cache.enable(folder)
    cached = terms(problem, theta)
    assert len(_files(folder)) == 1
    _terms_jit._programs.clear()              # a new process
    loaded = terms(problem, theta)
    for out in (cached, loaded):
        for k in ("T", "cost", "phi_dist", "phi_curv"):
            assert out[k] == plain[k], k


def test_a_function_outside_the_package_is_keyed_on_its_file(folder, tmp_path, monkeypatch):
    """Editing the file of a user's function gives it a new key: the edited code runs, not
    the program traced from the old one."""
    import importlib
    import sys

    module = tmp_path / "user_fn.py"
    module.write_text("def f(x):\n    return x + 1.0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import user_fn
    x = jnp.arange(3.0)
    np.testing.assert_array_equal(np.asarray(cached_jit(user_fn.f)(x)), [1.0, 2.0, 3.0])
    module.write_text("def f(x):\n    return x * 10.0\n")
    sys.modules.pop("user_fn")
    user_fn = importlib.import_module("user_fn")
    np.testing.assert_array_equal(np.asarray(cached_jit(user_fn.f)(x)), [0.0, 10.0, 20.0])
    assert len(_files(folder)) == 2


def test_inside_another_trace_it_is_the_plain_jit(folder):
    """Called with tracers (inside jit, vmap or the sweep's shard_map over CPU devices) the
    call is inlined by plain jit; nothing is exported for it."""
    f = cached_jit(halved)
    x = jnp.arange(6.0).reshape(2, 3)
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda v: f(v) * 2.0)(x)), (0.5 * x + 1.0) * 2.0)
    np.testing.assert_array_equal(np.asarray(jax.vmap(f)(x)), 0.5 * x + 1.0)
    assert not _files(folder)


CALLS = []


def distances(points, centre, power=1.0):
    """numpy work for cached_arrays; every computation is counted in CALLS."""
    CALLS.append(power)
    d = np.linalg.norm(points - centre, axis=1)
    return d ** power, np.array([d.min()])


def test_cached_arrays_keeps_a_numpy_result_keyed_by_its_inputs(folder):
    """The second call with equal inputs reads the folder (nothing computed); other bytes,
    another parameter or a damaged file compute afresh; with the cache off it just computes."""
    rng = np.random.default_rng(0)
    points, centre = rng.normal(size=(50, 2)), np.zeros(2)
    CALLS.clear()
    first = program_cache.cached_arrays(distances, points, centre, power=2.0)
    again = program_cache.cached_arrays(distances, points.copy(), centre, power=2.0)
    assert CALLS == [2.0]
    for a, b, ref in zip(first, again, distances(points, centre, power=2.0)):
        np.testing.assert_array_equal(a, ref)
        np.testing.assert_array_equal(b, ref)
    CALLS.clear()
    program_cache.cached_arrays(distances, points, centre, power=1.0)
    moved = points.copy()
    moved[3, 0] += 1e-12
    program_cache.cached_arrays(distances, moved, centre, power=2.0)
    assert CALLS == [1.0, 2.0]
    for path in (folder / "arrays").glob("*.npz"):
        path.write_bytes(b"not an archive")
    CALLS.clear()
    again = program_cache.cached_arrays(distances, points, centre, power=2.0)
    np.testing.assert_array_equal(again[0], np.linalg.norm(points, axis=1) ** 2)
    assert CALLS == [2.0]
    program_cache.disable()
    program_cache.cached_arrays(distances, points, centre, power=2.0)
    assert CALLS == [2.0, 2.0]
