"""Options of a run that the command line and the app read the same way: ``--start``,
``--n-control auto`` and JAX's persistent compilation cache (``--no-cache``)."""
from __future__ import annotations

from jaxrace.track import TrackError


def parse_start(text: str | None):
    """``--start`` value: None, an integer index, or ``x,y`` in metres."""
    if text is None:
        return None
    parts = text.replace(";", ",").split(",")
    try:
        if len(parts) == 1:
            return int(parts[0])
        if len(parts) == 2:
            return (float(parts[0]), float(parts[1]))
    except ValueError:
        pass
    raise TrackError(f"--start: expected an index or 'x,y' in metres, got {text!r}")


def resolve_auto(config, args, track):
    """Apply ``--n-control auto`` once the track is known."""
    if getattr(args, "n_control", None) == "auto":
        from jaxrace.problem import with_resolution

        return with_resolution(config, track)
    return config


def enable_compile_cache(args) -> None:
    """JAX's persistent compilation cache and jaxrace's program cache in the user cache folder
    (unless ``--no-cache`` or ``JAXRACE_NO_CACHE=1``): a second run of the same layout skips
    most compilation (``jaxrace/jax``) and the tracing of its largest programs
    (``jaxrace/programs``, ``jaxrace.program_cache``; ``JAXRACE_NO_PROGRAM_CACHE=1`` keeps
    that one off)."""
    import os
    from pathlib import Path

    if getattr(args, "no_cache", False) or os.environ.get("JAXRACE_NO_CACHE") == "1":
        return
    import jax

    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "jaxrace" / "jax"
    try:
        base.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # a read-only home: run without the cache
    jax.config.update("jax_compilation_cache_dir", str(base))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    from jaxrace import program_cache
    if os.environ.get("JAXRACE_NO_PROGRAM_CACHE") == "1":   # the compilation cache alone
        return
    try:
        program_cache.enable(base.parent / "programs")
    except OSError:
        pass


def preload_plotting(args) -> None:
    """Import matplotlib's pyplot in a background thread (unless ``--no-plots``): its ~1 s of
    imports then overlaps the optimiser, which waits on XLA without holding the GIL, instead
    of coming after it when the figures are drawn."""
    if getattr(args, "no_plots", False):
        return
    import threading

    def load():
        try:
            import matplotlib.collections  # noqa: F401
            import matplotlib.pyplot  # noqa: F401
        except Exception:   # the figures' own import reports it
            pass

    threading.Thread(target=load, name="jaxrace-preload-pyplot", daemon=True).start()
