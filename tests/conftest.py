"""Test configuration: the whole suite runs in float64 (as diffrax does)."""
import os

# One BLAS thread: on 2 shared cores threaded OpenBLAS made a 120 x 120 eigh ~50x slower
# (CMA-ES benchmark); must be set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import pytest

jax.config.update("jax_enable_x64", True)

REPO = Path(__file__).resolve().parents[1]
SHARED_TRACKS = Path(os.environ.get("JAXRACE_SHARED_TRACKS", REPO.parent / "shared" / "tracks"))
SHARED_MAPS = ["f1_aut", "wall1", "Operngasse_9", "levine", "JFR_racingv5"]


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (pyproject's addopts): one pytest worker per core, at most 4. Most of the
    suite's time is XLA compiling, which runs on one core, so on CI's 2 cores two workers
    took the suite from 1094 s to 723 s; each worker holds its own JAX (about 1.5 GB)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(int(cores or 1), 4))


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after every test module. Each XLA:CPU executable holds about
    three memory mappings; one pytest process of ~600 tests compiles tens of thousands (every
    eager op is one), and near Linux's vm.max_map_count (65530) XLA's compiler crashed (a
    segfault, then an abort, in test_sweep late in the run)."""
    yield
    jax.clear_caches()


@pytest.fixture(autouse=True)
def _program_cache_off_after_each_test():
    """A command-line test switches jaxrace's program cache on (``enable_compile_cache``);
    off again after it, so no later test in the worker runs programs traced before it
    (one that monkeypatches a traced function would not see its patch)."""
    yield
    from jaxrace import program_cache
    program_cache.disable()


@pytest.fixture(scope="session")
def shared_tracks() -> Path:
    """Folder with the five real F1TENTH maps (../shared/tracks), never copied into the repo."""
    if not SHARED_TRACKS.is_dir():
        pytest.fail(f"shared maps not found at {SHARED_TRACKS}; set JAXRACE_SHARED_TRACKS")
    return SHARED_TRACKS
