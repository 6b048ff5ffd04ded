"""Every CPU core for one batch: XLA's host devices, and batched programs split across them.

Why: XLA:CPU runs one vmapped program on about one core (the batched MPC step of 64 laps
spends 4.2 ms on one core and 4.2 ms on two). Split into ``n`` CPU devices with the batch
axis sharded across them, the same program runs as ``n`` partitions at once: 64 ST laps
went from 36.8 to 69.6 laps/s on 2 cores (``benchmarks/bench_sim.py``, 2026-12-22). Every
lane of a batch is independent (laps, sweep cells), so the partitions never talk to each other.

The device count is a process-wide setting that JAX reads once, when it first runs
anything; ``request_cpu_devices`` is therefore called by the program's edge (``jaxrace
sweep``, the benchmark scripts), never on import. ``per_device`` runs a batched program as
one partition per device (``jax.shard_map``, no collective); on one device it is the
program itself.
"""
from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

#: Environment variable: the CPU device count to request (1: the old single device).
ENV = "JAXRACE_CPU_DEVICES"


def default_count() -> int:
    """The CPU devices to ask for: ``$JAXRACE_CPU_DEVICES`` if set, else the cores this
    process may run on (``os.sched_getaffinity``), at most 8."""
    text = os.environ.get(ENV, "").strip()
    if text:
        try:
            count = int(text)
        except ValueError:
            raise ValueError(f"{ENV}: expected a whole number of CPU devices, got {text!r}") from None
        if count < 1:
            raise ValueError(f"{ENV}: expected at least 1 CPU device, got {count}")
        return count
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, min(cores, 8))


def request_cpu_devices(count: int | None = None) -> int:
    """Ask XLA for ``count`` CPU devices (default ``default_count()``) before JAX starts.

    Call it at the start of a program, before any JAX operation; once JAX has run
    something the device count is fixed and this changes nothing. Returns the number of
    devices of the default backend in effect (a GPU backend keeps its own devices).
    """
    count = default_count() if count is None else int(count)
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:
        pass                      # JAX already started: keep what it has
    return len(jax.devices())


def batch_mesh(batch: int) -> Mesh | None:
    """A one-axis mesh ("batch") over the most devices that divide ``batch`` evenly, or None
    where that is one device (nothing to shard)."""
    devices = jax.devices()
    n = max(d for d in range(1, len(devices) + 1) if batch % d == 0)
    return Mesh(np.array(devices[:n]), ("batch",)) if n > 1 else None


def per_device(batched_fn, batch_argnums: tuple[int, ...]):
    """``batched_fn`` (a program over a leading batch axis of the arguments ``batch_argnums``,
    e.g. a ``jax.vmap``) run as one independent partition per CPU device.

    Each device gets ``batch / n`` lanes of the batched arguments and a copy of the others
    (``jax.shard_map``, no collective: a partition's while-loops end when *its* lanes are
    done, not the slowest lane's). Every output must carry the batch axis first; it comes
    back sharded along it (``np.asarray`` gathers it). One compile per mesh size. On one
    device, or a batch no device count > 1 divides, this calls ``batched_fn`` as it is.
    Keyword arguments are not split; bind them with ``functools.partial`` beforehand.

    A batched LAPACK call inside ``batched_fn`` (a vmapped ``eigh``, ``solve``) can hang the
    partitions: the kernel splits its batch over XLA's intra-op pool and waits on it, and all
    the pool's threads may be partitions waiting so. Decompose one matrix at a time instead
    (``jaxrace.cmaes.state.symmetric_eigh``) or solve small systems in closed form.
    """
    compiled = {}

    def call(*args):
        batch = int(np.shape(jax.tree_util.tree_leaves(args[batch_argnums[0]])[0])[0])
        mesh = batch_mesh(batch)
        if mesh is None:
            return batched_fn(*args)
        specs = tuple(PartitionSpec("batch") if i in batch_argnums else PartitionSpec()
                      for i in range(len(args)))
        key = mesh.devices.size
        if key not in compiled:
            compiled[key] = jax.jit(jax.shard_map(batched_fn, mesh=mesh, in_specs=specs,
                                                  out_specs=PartitionSpec("batch"),
                                                  check_vma=False))
        # placed explicitly, so that a call on fresh arrays and one on the (sharded) outputs
        # of the last call see the same input layout and reuse one compiled program
        placed = [jax.device_put(a, NamedSharding(mesh, spec)) for a, spec in zip(args, specs)]
        return compiled[key](*placed)

    call.__doc__ = batched_fn.__doc__
    call.__wrapped__ = batched_fn
    return call
