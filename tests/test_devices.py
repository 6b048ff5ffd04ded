"""jaxrace.devices: a batch sharded over several CPU devices gives what one device gives.

The device count is fixed when JAX starts, and this test process has already started it
on one device, so the sharded runs go in a subprocess with ``JAXRACE_CPU_DEVICES=2``.
"""
import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from jaxrace import devices

SHARDED = textwrap.dedent("""
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    from jaxrace import devices
    n = devices.request_cpu_devices()
    import jax.numpy as jnp, numpy as np
    from jaxrace.grid import Grid
    from jaxrace.reference import reference_from_path
    from jaxrace.scenarios import friction_field, parse_scenario
    from jaxrace.sim import SimSettings, simulate_batch, start_state
    from jaxrace.track import DEFAULT_TRACK, Track

    track = Track.builtin(DEFAULT_TRACK)
    ref = reference_from_path(track.xy, 6.0, 6.0, 20.0, n_samples=400)
    sdf = Grid(jnp.asarray(track.sdf), jnp.asarray(track.sdf_origin),
               jnp.asarray(track.sdf_resolution))
    field = friction_field(parse_scenario({"mu": 0.8, "resolution": 0.25, "patch": [
        {"shape": "corner", "rank": 1, "radius": 1.5, "factor": 0.5}]}), track)
    b = 6
    rep = lambda t: jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + jnp.shape(a)), t)
    offsets = np.zeros((b, 5)); offsets[:, 1] = np.linspace(-0.1, 0.1, b)
    x0 = start_state(ref)[None] + jnp.asarray(offsets)
    cfg = SimSettings(n_steps=60, plant=sys.argv[1], delay=1)
    refs, fields = rep(ref), rep(field)
    whole = simulate_batch(refs, fields, sdf, x0, config=cfg)
    lap = lambda r, f, x: simulate_batch(r, f, sdf, x, config=cfg)
    split = devices.per_device(lap, batch_argnums=(0, 1, 2))(refs, fields, x0)
    diff = lambda a, b: max(float(np.max(np.abs(np.asarray(u, float) - np.asarray(v, float))))
                            for u, v in zip(a, b))
    print(json.dumps(dict(
        devices=n, result=len(split.states.sharding.device_set),
        diff=diff(whole, split),
        e_hat=float(np.max(np.asarray(split.e_hat)[np.asarray(split.valid)])))))
""")


# vmapped CMA-ES runs (a batched eigen-decomposition every generation) split over 2 devices:
# the batched LAPACK kernel once deadlocked XLA's intra-op pool this way (cmaes.state)
CMAES = textwrap.dedent("""
    import json
    import jax
    jax.config.update("jax_enable_x64", True)
    from jaxrace import devices
    n = devices.request_cpu_devices()
    import jax.numpy as jnp, numpy as np
    from jaxrace import cmaes as C

    dim, lam, b = 96, 17, 4     # at this size the batched kernel splits its batch
    params = C.default_params(dim, lam)
    stop = C.default_stop(dim, lam, 1.0, max_generations=None, max_evaluations=None)
    scales = jnp.linspace(1.0, 100.0, dim)
    objective = lambda X: jnp.sum(scales * (X - 0.5) ** 2, axis=-1)
    states = jax.vmap(lambda x0: C.init(x0, 0.3, params))(jnp.linspace(-1.0, 1.0, b * dim).reshape(b, dim))
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(b))
    runs = jax.jit(jax.vmap(lambda s, k: C.run_generations(objective, s, params, stop, k,
                                                          length=40)[0]))
    # the reference: the same program on each half (a partition's batch) in turn; against the
    # whole batch of 4 the runs drift apart (vmapped products sum in another order, and C near
    # the identity has near-equal eigenvalues, whose eigenvectors those ulps rotate freely)
    halves = [runs(jax.tree.map(lambda a: a[h], states), keys[h]) for h in (slice(0, 2), slice(2, 4))]
    whole = jax.tree.map(lambda *a: jnp.concatenate(a), *halves)
    split = devices.per_device(runs, batch_argnums=(0, 1))(states, keys)
    start = objective(states.mean)
    print(json.dumps(dict(devices=n, best=np.asarray(split.best_f).tolist(),
                          start=np.asarray(start).tolist(),
                          diff=max(float(np.max(np.abs(np.asarray(u) - np.asarray(v))))
                                   for f, u, v in zip(whole._fields, whole, split) if f != "f0"))))
""")


def _run(code, *args, env_devices="2", timeout=300):
    env = dict(os.environ, **{devices.ENV: env_devices})
    proc = subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("plant", ["kinematic", "st"])
def test_a_batch_sharded_over_two_cpu_devices_equals_it_on_one(plant):
    out = _run(SHARDED, plant)
    assert out["devices"] == 2 and out["result"] == 2
    assert out["e_hat"] > 1e-3          # the laps did something worth comparing
    assert out["diff"] < 1e-9


def test_vmapped_cmaes_runs_over_two_cpu_devices_equal_each_half_run_alone():
    out = _run(CMAES, timeout=180)           # the deadlock hung here until the timeout
    assert out["devices"] == 2 and out["diff"] < 1e-12
    assert all(b < s for b, s in zip(out["best"], out["start"]))   # every run improved


def test_default_count_reads_the_environment(monkeypatch):
    monkeypatch.setenv(devices.ENV, "3")
    assert devices.default_count() == 3
    for bad in ("two", "0", "-1"):
        monkeypatch.setenv(devices.ENV, bad)
        with pytest.raises(ValueError, match=devices.ENV):
            devices.default_count()
    monkeypatch.delenv(devices.ENV)
    assert 1 <= devices.default_count() <= 8


def test_on_one_device_per_device_is_the_program_itself():
    assert len(jax.devices()) == 1          # this process: JAX started on one CPU device
    assert devices.batch_mesh(4) is None
    calls = []

    def batched(a, b):
        calls.append(np.shape(a))
        return 2.0 * a + b

    out = devices.per_device(batched, (0,))(np.arange(4.0), 1.0)
    assert calls == [(4,)] and np.array_equal(out, 2.0 * np.arange(4.0) + 1.0)
    # JAX has started: the request keeps the device count it has
    assert devices.request_cpu_devices(2) == 1
