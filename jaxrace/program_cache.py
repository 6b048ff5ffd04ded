"""Traced programs kept across processes, so a warm run neither traces nor lowers them.

JAX's persistent compilation cache (``run_options.enable_compile_cache``) skips XLA's
compile, but a new process still traces every program in Python and lowers it before it can
look the compiled one up: on a warm ``jaxrace optimize`` that is about a third of the run
(the polish alone: 0.5 s tracing, 0.2 s lowering). ``cached_jit`` keeps each lowered program
(``jax.export``, serialized StableHLO) in a folder; the next process deserializes it, and
its compile is then a hit in the compilation cache.

The key of a program is everything its trace depends on: the function (module, name, and an
explicit ``key`` for a closure), the pytree structure of the arguments with every static part
pickled (configs, specs, tracks: their contents, not their identity), each leaf's shape,
dtype and weak type, the static arguments, the source of the whole ``jaxrace`` package (and
the file of a function defined outside it), the versions of jax, jaxlib, optax and numpy,
and the JAX flags that change a trace. A call that cannot be keyed that way (an argument
that does not pickle, a closure without a key, an array spread over several devices) runs
through plain ``jax.jit``, as does every call while the cache is off: it is off unless
``enable`` is called (the command line does, beside the compilation cache; ``--no-cache``
keeps both off). Files are written atomically and never evicted (20-400 kB a program).
``cached_arrays`` keeps numpy results the same way (a track's signed distance).
"""
from __future__ import annotations

import functools
import hashlib
import io
import os
import pickle
import warnings
from pathlib import Path

import jax
import numpy as np

_FOLDER: Path | None = None
_SOURCE_DIGEST: str | None = None
#: JAX flags whose value changes what a trace produces.
_TRACE_FLAGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion",
                "jax_numpy_rank_promotion", "jax_default_prng_impl")


class _Uncacheable(Exception):
    """The call cannot be keyed; it runs through plain jit."""


def enable(folder) -> None:
    """Keep traced programs in ``folder`` (created if needed) from now on."""
    global _FOLDER
    path = Path(folder)
    path.mkdir(parents=True, exist_ok=True)
    _FOLDER = path


def disable() -> None:
    """Stop using the folder (already loaded programs stay in memory)."""
    global _FOLDER
    _FOLDER = None


def folder() -> Path | None:
    """The folder in use, or None when the cache is off."""
    return _FOLDER


def source_digest() -> str:
    """sha256 over the ``jaxrace`` package's Python files (their paths and contents): any
    edit of the code gives every program a new key."""
    global _SOURCE_DIGEST
    if _SOURCE_DIGEST is None:
        root = Path(__file__).resolve().parent
        h = hashlib.sha256()
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode())
            h.update(path.read_bytes())
        _SOURCE_DIGEST = h.hexdigest()
    return _SOURCE_DIGEST


def _file_digest(fun) -> str:
    """sha256 of the file that defines ``fun`` when it lies outside the ``jaxrace`` package
    (whose source ``source_digest`` covers); "" inside it or for a function without a file."""
    import inspect
    code = getattr(inspect.unwrap(fun), "__code__", None)
    if code is None:
        return ""
    path = Path(code.co_filename).resolve()
    if Path(__file__).resolve().parent in path.parents or not path.is_file():
        return ""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _versions() -> tuple:
    import jaxlib
    import optax
    return (jax.__version__, jaxlib.__version__, optax.__version__, np.__version__)


def _leaf_type(x) -> tuple:
    """(shape, dtype, weak type) of a leaf; an array on several devices cannot be keyed, nor
    a tracer (a call inside another trace: jit, vmap, shard_map; plain jit inlines it)."""
    if isinstance(x, jax.core.Tracer):
        raise _Uncacheable("called inside a trace")
    sharding = getattr(x, "sharding", None)
    if sharding is not None and len(sharding.device_set) > 1:
        raise _Uncacheable("an argument is spread over several devices")
    aval = jax.typeof(x)
    return (tuple(aval.shape), str(aval.dtype), bool(getattr(aval, "weak_type", False)))


class _Placeholder:
    """A leaf in the pickled structure (its type only)."""

    def __init__(self, leaf_type):
        self.leaf_type = leaf_type

    def __reduce__(self):
        return (_Placeholder, (self.leaf_type,))


def _structure_bytes(obj) -> bytes:
    buf = io.BytesIO()
    try:
        pickle.Pickler(buf, protocol=4).dump(obj)
    except Exception as exc:   # a closure, a lock, ...: not keyable
        raise _Uncacheable(f"an argument does not pickle: {exc}") from None
    return buf.getvalue()


class CachedJit:
    """``jax.jit(fun, static_argnums)`` whose lowered programs persist in the cache folder.

    Called with the cache off it is the plain jit; ``lower``, ``trace`` and ``eval_shape``
    are the plain jit's."""

    def __init__(self, fun, static_argnums=(), key=None, static_argnames=()):
        self._fun = fun
        self._static = tuple(sorted(static_argnums))
        self._static_names = tuple(static_argnames)
        self._jit = jax.jit(fun, static_argnums=self._static, static_argnames=self._static_names)
        closure = getattr(fun, "__closure__", None)
        if key is None and closure:
            self._name = None    # a closure must say what it closes over
        else:
            self._name = (getattr(fun, "__module__", ""), getattr(fun, "__qualname__", repr(fun)), key)
        self._programs = {}      # key -> (compiled call, out_tree)
        self._digests = {}       # (structure, statics, leaf types, environment) -> key
        functools.update_wrapper(self, fun)

    def __getattr__(self, name):
        return getattr(self._jit, name)

    def _cache_size(self) -> int:
        """Compiled programs held: the plain jit's and those of the cached calls."""
        return self._jit._cache_size() + sum(p[0]._cache_size() for p in self._programs.values() if p)

    def __call__(self, *args, **kwargs):
        if (_FOLDER is None or self._name is None
                or not set(kwargs) <= set(self._static_names)):   # only static keywords
            return self._jit(*args, **kwargs)
        try:
            digest, leaves, in_tree, statics = self._key(args, tuple(sorted(kwargs.items())))
            leaves = _committed(leaves)
        except _Uncacheable:
            return self._jit(*args, **kwargs)
        if digest not in self._programs:
            self._programs[digest] = self._program(digest, leaves, in_tree, statics)
        program = self._programs[digest]
        if program is None:                  # the export failed: plain jit
            return self._jit(*args, **kwargs)
        call, out_tree = program
        return jax.tree_util.tree_unflatten(out_tree, call(*leaves))

    # ------------------------------------------------------------------ internals
    def _key(self, args, keywords: tuple):
        statics = (tuple(args[i] for i in self._static), keywords)
        dynamic = tuple(a for i, a in enumerate(args) if i not in self._static)
        leaves, in_tree = jax.tree_util.tree_flatten(dynamic)
        types = tuple(_leaf_type(x) for x in leaves)
        flags = tuple((f, str(getattr(jax.config, f, None))) for f in _TRACE_FLAGS)
        env = (flags, jax.default_backend(), jax.device_count(), _file_digest(self._fun))
        # pickling the static parts (a Track's arrays, the config) takes ~10 ms a call: the
        # digest is remembered per structure (a Track compares by identity, its arrays are
        # read-only; configs and specs by value)
        try:
            memo = (in_tree, statics, types, env)
            digest = self._digests.get(memo)
        except TypeError:     # an unhashable static part: key it afresh every call
            memo = digest = None
        if digest is None:
            skeleton = jax.tree_util.tree_unflatten(in_tree, [_Placeholder(t) for t in types])
            h = hashlib.sha256()
            for part in (_structure_bytes((self._name, statics, skeleton)), source_digest().encode(),
                         env[-1].encode(), repr((_versions(), *env[:-1])).encode()):
                h.update(part)
            digest = h.hexdigest()[:32]
            if memo is not None:
                self._digests[memo] = digest
        return digest, leaves, in_tree, statics

    def _args(self, leaves, in_tree, statics) -> list:
        """The call's arguments from the flat leaves and the static arguments."""
        dynamic = list(jax.tree_util.tree_unflatten(in_tree, list(leaves)))
        d, s = iter(dynamic), iter(statics[0])
        return [next(s) if i in self._static else next(d)
                for i in range(len(dynamic) + len(statics[0]))]

    def _program(self, digest, leaves, in_tree, statics):
        """(compiled call of the flat leaves, output tree): from the folder, else exported
        now and written there; None if the export fails (the call then runs plain jit)."""
        from jax import export

        path = _FOLDER / f"{digest}.jaxprog"
        if path.is_file():
            try:
                with open(path, "rb") as fh:
                    blob, skeleton = pickle.load(fh)
                return (jax.jit(export.deserialize(bytearray(blob)).call),
                        jax.tree_util.tree_structure(skeleton))
            except Exception:   # a truncated or stale file: export it again
                pass
        out_tree = []

        def flat(*lv):
            out = self._fun(*self._args(lv, in_tree, statics), **dict(statics[1]))
            flat_out, tree = jax.tree_util.tree_flatten(out)
            out_tree.append(tree)
            return flat_out

        try:
            exported = export.export(jax.jit(flat))(*leaves)
            skeleton = jax.tree_util.tree_unflatten(out_tree[-1], [0] * out_tree[-1].num_leaves)
            _write(path, pickle.dumps((bytes(exported.serialize()), skeleton), protocol=4))
        except Exception as exc:
            warnings.warn(f"program cache: {self._name[1]} runs uncached "
                          f"({type(exc).__name__}: {exc})", stacklevel=3)
            return None
        return jax.jit(exported.call), out_tree[-1]


def _committed(leaves) -> list:
    """The leaves on one device, committed: an exported program's outputs are committed, and
    a call with committed arguments lowers to another module than one with uncommitted ones
    (a second full compile of the closed loop's step, on lap 2, before this)."""
    devices = {d for x in leaves if getattr(x, "committed", False) for d in x.sharding.device_set}
    if len(devices) > 1:   # plain jit reports the clash
        raise _Uncacheable("the arguments are committed to different devices")
    device = next(iter(devices)) if devices else jax.devices()[0]
    return [jax.device_put(x, device) for x in leaves]


def _write(path: Path, data: bytes) -> None:
    """Write atomically (a temporary file, then rename): a reader never sees half a file."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def cached_arrays(fun, *arrays, **params) -> tuple:
    """``fun(*arrays, **params)``, a tuple of numpy arrays, kept in the folder's ``arrays/``
    while the cache is on (else just computed): for numpy work that a warm run would
    otherwise repeat, such as a track's signed-distance grid (0.3 s of a 10 s run on kidney).

    The key is the function's module and name, each array's shape, dtype and bytes, the
    params' repr and the package's source (``source_digest``); a file that does not load is
    computed and written again."""
    if _FOLDER is None:
        return fun(*arrays, **params)
    h = hashlib.sha256(repr((fun.__module__, fun.__qualname__, sorted(params.items()))).encode())
    h.update(source_digest().encode())
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(repr((a.shape, a.dtype.str)).encode())
        h.update(a.tobytes())
    path = _FOLDER / "arrays" / f"{h.hexdigest()[:32]}.npz"
    try:
        with np.load(path, allow_pickle=False) as stored:
            return tuple(stored[f"out{i}"] for i in range(len(stored.files)))
    except Exception:   # missing, truncated or stale: compute it
        pass
    out = tuple(fun(*arrays, **params))
    try:
        buf = io.BytesIO()
        np.savez(buf, **{f"out{i}": np.asarray(a) for i, a in enumerate(out)})
        path.parent.mkdir(exist_ok=True)
        _write(path, buf.getvalue())
    except OSError:   # a read-only cache: the result is still right
        pass
    return out


def cached_jit(fun=None, *, static_argnums=(), static_argnames=(), key=None):
    """``jax.jit`` whose lowered programs persist across processes once ``enable`` is called.

    Args:
      fun: the function (a decorator without it); static_argnums, static_argnames: as
        jax.jit's (a keyword that is not static runs the call through plain jit);
      key: picklable data naming what ``fun`` closes over (required for a closure, whose
        calls otherwise run through plain jit).
    """
    if fun is None:
        return functools.partial(cached_jit, static_argnums=static_argnums,
                                 static_argnames=static_argnames, key=key)
    return CachedJit(fun, static_argnums, key, static_argnames)
