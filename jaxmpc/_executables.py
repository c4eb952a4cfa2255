"""Compiled programs kept on disk between processes: the executable itself, not only XLA's compile.

JAX's persistent compilation cache (the command line switches it on) skips
XLA's compile in a second run, but that run still traces and lowers every
program to find its cache key, and the closed loop is a large program.  Here
the compiled executable is kept (:mod:`jax.experimental.serialize_executable`)
under a key made of everything the program depends on: the source of this
package, the jax and jaxlib versions, the processor, the backend and its
devices, the JAX settings that change programs, ``XLA_FLAGS``, the function's
name, its static arguments (their ``repr``: the configs are frozen
dataclasses) and the tree, shapes, dtypes and weak types of its arguments.  A
file that cannot be loaded is compiled again and replaced; the folder keeps
the newest :data:`KEEP` programs.

Only the command line turns it on (:func:`kept_in`), for programs that close
over no arrays (every argument is an argument).  Loading an executable runs
code from the file, so the folder is the user's own cache, as JAX's is.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import pathlib
import pickle

import jax
import jax.numpy as jnp

__all__ = ["KEEP", "call", "kept_in"]

KEEP = 32  # executables kept in the folder (the newest by use); each a few MB
_SUFFIX = ".jaxexe"
_folder: pathlib.Path | None = None
_loaded: dict[str, object] = {}  # key -> Compiled, this process
_SETTINGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion", "jax_default_prng_impl",
             "jax_threefry_partitionable", "jax_enable_checks", "jax_debug_nans", "jax_debug_infs")


@contextlib.contextmanager
def kept_in(folder: str | os.PathLike | None):
    """Within the block, :func:`call` keeps and reuses executables in ``folder`` (``None``: it only calls)."""
    global _folder
    before = _folder
    _folder = None if folder is None else pathlib.Path(folder)
    try:
        yield
    finally:
        _folder = before
        if before is None:
            _loaded.clear()  # loaded programs live as long as the outermost block


def call(jitted, *args, **static):
    """``jitted(*args, **static)``, from a kept executable when :func:`kept_in` names a folder.

    ``jitted`` is a module-level ``jax.jit`` of a module-level function (its
    module and name identify it) with no jit options but ``static_argnames``
    (the kept compile jits the function anew with those alone); ``static``
    are its static arguments (by name), ``args`` its array arguments.  Bit for bit the same result as
    ``jitted`` (the same program).  Kept only in one process with one device.
    """
    leaves, tree = jax.tree_util.tree_flatten(args)
    static_text = repr(sorted(static.items()))
    if (_folder is None or jax.config.jax_disable_jit or any(isinstance(x, jax.core.Tracer) for x in leaves)
            or " at 0x" in static_text or jax.process_count() > 1 or jax.local_device_count() > 1):
        # Not kept: a static argument whose repr is not its value (a function) would make a key
        # that names nothing; with several processes or devices a loaded program would be placed
        # on all of them, not on the one device it was compiled for.
        return jitted(*args, **static)
    key = _key(jitted, leaves, tree, static_text)
    compiled = _loaded.get(key)
    if compiled is None:
        compiled = _load(key)
        if compiled is None:
            compiled = _compile(jitted, args, static)
            _store(key, compiled)
        _loaded[key] = compiled
    return compiled(*args)


def _compile(jitted, args, static):
    """Compiled here and now, never taken from a cache.

    An executable that JAX's persistent cache gave serialises without its kernels, and the program
    loaded from such a file fails when it runs ("Function ... not found").  It can come from that cache
    directly, or through this process's own caches when the same program already ran here (its first
    compile a hit).  So the compile is of a new function that calls the same one (nothing of it in this
    process's caches yet), with the persistent cache switched off; whether that cache is used is
    decided once per process, so its state is reset around the switch
    (``jax.experimental.compilation_cache``; the next compile elsewhere starts it again).
    """
    from jax.experimental.compilation_cache import compilation_cache

    fun = jitted.__wrapped__
    # A new function object: JAX's caches of traces, lowerings and executables key on the function.
    fresh = jax.jit(functools.wraps(fun)(lambda *a, **k: fun(*a, **k)), static_argnames=tuple(static))
    before = jax.config.jax_enable_compilation_cache
    try:
        jax.config.update("jax_enable_compilation_cache", False)
        compilation_cache.reset_cache()
        return fresh.trace(*args, **static).lower().compile()
    finally:
        jax.config.update("jax_enable_compilation_cache", before)
        compilation_cache.reset_cache()


def _key(jitted, leaves, tree, static_text: str) -> str:
    device = jax.devices()[0]
    parts = [_source_digest(), _host(), jax.__version__, _jaxlib_version(), jax.default_backend(), device.device_kind,
             device.client.platform_version, str(jax.device_count()), os.environ.get("XLA_FLAGS", ""),
             repr([(name, getattr(jax.config, name)) for name in _SETTINGS]),
             f"{jitted.__module__}.{jitted.__qualname__}", static_text, str(tree),
             repr([str(jax.typeof(x)) for x in leaves])]
    return hashlib.sha256("\x00".join(parts).encode()).hexdigest()[:32]


@functools.cache
def _source_digest() -> str:
    """Digest of every module of this package: an edited source makes every kept program stale."""
    h = hashlib.sha256()
    for path in sorted(pathlib.Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode() + b"\x00" + path.read_bytes() + b"\x00")
    return h.hexdigest()


@functools.cache
def _host() -> str:
    """The processor's model and instruction sets: XLA:CPU compiles for the host's (a shared home folder may
    be read by another machine)."""
    import platform

    try:
        with open("/proc/cpuinfo") as fh:
            lines = [line for line in fh if line.startswith(("model name", "flags"))][:2]
    except OSError:
        lines = []
    return platform.machine() + "".join(lines)


def _jaxlib_version() -> str:
    import jaxlib

    return jaxlib.__version__


def _load(key: str):
    from jax.experimental import serialize_executable

    path = _folder / (key + _SUFFIX)
    try:
        with open(path, "rb") as fh:
            blob, in_tree, out_tree = pickle.load(fh)
        _bind_lapack()
        compiled = serialize_executable.deserialize_and_load(blob, in_tree, out_tree)
        os.utime(path)  # newest by use, for the pruning in _store
        return compiled
    except Exception:  # missing, damaged, truncated or written by another build: compile (again)
        return None


@functools.cache
def _bind_lapack() -> None:
    """Bind XLA:CPU's LAPACK kernels before the first loaded executable runs.

    jaxlib binds them to BLAS/LAPACK when a linear-algebra operation is first
    lowered; a process that only loads executables lowers none, and a Cholesky
    in a loaded program would then call an unbound kernel and crash the
    process.  Lowering one small Cholesky (not compiling it) binds them.
    """
    jax.jit(jnp.linalg.cholesky).lower(jax.ShapeDtypeStruct((2, 2), jnp.float32))


def _store(key: str, compiled) -> None:
    from jax.experimental import serialize_executable

    from jaxmpc._files import atomic_write

    try:
        blob = pickle.dumps(serialize_executable.serialize(compiled))
        _folder.mkdir(parents=True, exist_ok=True)
        atomic_write(str(_folder / (key + _SUFFIX)), lambda fh: fh.write(blob))
        kept = sorted(_folder.glob("*" + _SUFFIX), key=lambda p: p.stat().st_mtime, reverse=True)
        for old in kept[KEEP:]:
            old.unlink(missing_ok=True)
    except (OSError, ValueError, NotImplementedError, pickle.PicklingError):
        pass  # not kept (an unwritable folder, a program that cannot be serialised): it only costs time
