"""Executors of a sweep: ``run_local`` (this process) and ``run_ray`` (a Ray task per track).

Both run ``engine.track_events`` and hand every event to the driver
(``runner._Driver.handle``), which alone writes files; Ray is imported only here, when asked for.
"""
from __future__ import annotations

import contextlib
import queue
import threading

from jaxrace.sweep import engine
from jaxrace.sweep.spec import SweepError


def run_local(driver) -> None:
    """Run the driver's tracks one after the other in this process (oracles first)."""
    for t, plan in enumerate(driver.plans):
        if t in driver.done_tracks:
            continue
        driver.solve_oracles_here(t)
        if driver.stopping():
            driver.stopped = True
            return
        events = engine.track_events(plan, driver.laps, driver.payloads[t], None, driver.stopping)
        try:
            for event in events:
                if driver.handle(event):
                    driver.stopped = True
                    return
        finally:
            events.close()
        if t not in driver.done_tracks:  # the static phase was stopped
            driver.stopped = True
            return


def require_ray():
    """The ``ray`` module; SweepError saying how to install it if it is missing."""
    try:
        import ray
    except ImportError:
        raise SweepError("--executor ray needs Ray: pip install 'jaxrace[ray]' "
                         "(or pip install 'ray>=2.9')") from None
    return ray


def run_ray(driver, address: str | None, retries: int) -> None:
    """A Ray task per track (and per missing oracle); the driver writes what they stream.
    Without ``address`` and no initialised Ray, a local Ray is started (and shut down)."""
    ray = require_ray()
    started = False
    if not ray.is_initialized():
        ray.init(address=address) if address else ray.init()
        started = True
    try:
        _ray_loop(driver, ray, retries)
    finally:
        if started:
            ray.shutdown()


def _collect_oracles(driver, ray, oracles: dict) -> None:
    """Hand every finished oracle task to the driver (a lost one is reported, not fatal)."""
    ready, _ = ray.wait(list(oracles), num_returns=len(oracles), timeout=0)
    for ref in ready:
        t, s = oracles.pop(ref)
        try:
            result = ray.get(ref)
        except Exception as exc:  # noqa: BLE001 - a lost oracle is no lost sweep
            result = {"lap_time_s": None, "error": f"{type(exc).__name__}: {exc}"}
        driver.oracle_done(t, s, result)


def _track_failed(driver, t: int, error) -> None:
    """Record a track whose task raised (its last three lines of traceback)."""
    text = " | ".join(str(error).strip().splitlines()[-3:])
    driver.failures.append(f"track {driver.plans[t].name}: {type(error).__name__}: {text}")


def _ray_loop(driver, ray, retries: int) -> None:
    """Submit, stream events into a queue (a thread per task), handle them here; a lost
    worker (not an exception of the task) is resubmitted from the last finished lap."""
    track_task = ray.remote(num_cpus=1, max_retries=0)(engine.ray_track_task)
    oracle_task = ray.remote(num_cpus=1)(engine.oracle_task)
    options = engine.jax_options()
    events: queue.Queue = queue.Queue()
    running: dict = {}
    tries = {t: 0 for t in range(len(driver.plans))}

    def consume(t, gen):
        try:
            for ref in gen:
                events.put(("event", t, ray.get(ref)))
            events.put(("end", t, None))
        except BaseException as exc:  # noqa: BLE001 - reported to the driver's loop
            events.put(("error", t, exc))

    def submit(t):
        gen = track_task.remote(driver.plans[t], driver.laps, driver.payloads[t], options)
        running[t] = gen
        threading.Thread(target=consume, args=(t, gen), daemon=True).start()

    todo = [t for t in range(len(driver.plans)) if t not in driver.done_tracks]
    for t in todo:
        submit(t)
    oracles = {oracle_task.remote(*args): (t, s) for t in todo for s, args in driver.oracle_jobs(t)}
    try:
        while running or oracles:
            if oracles:
                _collect_oracles(driver, ray, oracles)
            try:
                kind, t, item = events.get(timeout=0.2)
            except queue.Empty:
                if driver.stopping():
                    driver.stopped = True
                    return
                continue
            if kind == "event":
                if driver.handle(item):
                    driver.stopped = True
                    return
            elif kind == "end":
                running.pop(t, None)
            else:
                running.pop(t, None)
                if t in driver.done_tracks:  # all its results are written: nothing is lost
                    continue
                if not isinstance(item, ray.exceptions.RayTaskError) and tries[t] < retries:
                    tries[t] += 1  # a lost worker: continue from the last finished lap
                    submit(t)
                else:
                    _track_failed(driver, t, item)
    finally:
        for gen in list(running.values()) + list(oracles):
            with contextlib.suppress(Exception):
                ray.cancel(gen, force=True)
