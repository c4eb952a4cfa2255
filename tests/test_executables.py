"""Executables kept between processes (jaxmpc._executables): the same program, keyed by what it depends on."""

import pathlib
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmpc import _executables


def _program(a, b, scale):
    factor = jnp.linalg.cholesky(a @ a.T + scale * jnp.eye(a.shape[0], dtype=a.dtype))
    return {"factor": factor, "x": jax.scipy.linalg.cho_solve((factor, True), b)}


program = jax.jit(_program, static_argnames=("scale",))
A = np.arange(16.0).reshape(4, 4) / 7.0
B = np.linspace(-1.0, 1.0, 4)


@pytest.fixture
def compiles(monkeypatch):
    """The keys of the programs compiled (and stored) so far."""
    keys, store = [], _executables._store
    monkeypatch.setattr(_executables, "_store", lambda key, compiled: (keys.append(key), store(key, compiled)))
    return keys


def _kept(folder):
    return sorted(p.name for p in pathlib.Path(folder).glob("*.jaxexe"))


def _fresh_call(*args, **static):
    """``call`` with this process's loaded programs forgotten: it must come from the folder."""
    _executables._loaded.clear()
    return _executables.call(*args, **static)


def _same(x, y):
    for a, b in zip(jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_kept_executable_is_the_same_program_and_is_not_compiled_again(tmp_path, compiles):
    direct = program(A, B, scale=2.0)
    np.testing.assert_allclose(np.asarray(direct["factor"] @ direct["factor"].T), A @ A.T + 2.0 * np.eye(4),
                               rtol=1e-12)
    _executables.call(program, A, B, scale=2.0)  # no folder: only calls
    assert not list(tmp_path.iterdir()) and not compiles
    with _executables.kept_in(tmp_path):
        first = _executables.call(program, A, B, scale=2.0)
        assert len(_kept(tmp_path)) == 1 and len(compiles) == 1
        again = _fresh_call(program, A, B, scale=2.0)
        assert len(compiles) == 1  # loaded from the file
    assert not _executables._loaded  # forgotten when the block ends
    _same(first, direct)
    _same(again, direct)


def test_the_key_follows_static_arguments_dtypes_and_the_source(tmp_path, monkeypatch, compiles):
    with _executables.kept_in(tmp_path):
        _executables.call(program, A, B, scale=2.0)
        _executables.call(program, A, B, scale=3.0)
        assert len(_kept(tmp_path)) == 2
        out = _executables.call(program, A.astype(np.float32), B.astype(np.float32), scale=2.0)
        assert out["x"].dtype == np.float32 and len(_kept(tmp_path)) == 3
        _fresh_call(program, A, B, scale=2.0)
        assert len(compiles) == 3
        monkeypatch.setattr(_executables, "_source_digest", lambda: "an edited package")
        _fresh_call(program, A, B, scale=2.0)
        assert len(compiles) == 4 and len(_kept(tmp_path)) == 4


def _apply(a, fn):
    return fn(a)


def _double(a):
    return 2.0 * a


apply = jax.jit(_apply, static_argnames=("fn",))


def test_a_function_as_static_argument_is_not_kept(tmp_path, compiles):
    """A function's repr names its address, not its value: such a program is only called."""
    with _executables.kept_in(tmp_path):
        out = _executables.call(apply, A, fn=_double)
        assert not compiles and not _kept(tmp_path)
    np.testing.assert_array_equal(np.asarray(out), 2.0 * A)


def test_a_damaged_file_is_compiled_again_and_replaced(tmp_path, compiles):
    with _executables.kept_in(tmp_path):
        _executables.call(program, A, B, scale=5.0)
        (path,) = tmp_path.glob("*.jaxexe")
        size = path.stat().st_size
        path.write_bytes(b"not an executable")
        out = _fresh_call(program, A, B, scale=5.0)
        # replaced by the program again (the two compiles' serialised metadata can differ by a few bytes)
        assert len(compiles) == 2 and abs(path.stat().st_size - size) <= 0.01 * size
        _fresh_call(program, A, B, scale=5.0)
        assert len(compiles) == 2
    _same(out, program(A, B, scale=5.0))


def test_the_folder_keeps_the_newest_programs(tmp_path, monkeypatch):
    monkeypatch.setattr(_executables, "KEEP", 2)
    with _executables.kept_in(tmp_path):
        _executables.call(program, A, B, scale=6.0)
        (oldest,) = _kept(tmp_path)
        for scale in (7.0, 8.0):
            _executables.call(program, A, B, scale=scale)
        kept = _kept(tmp_path)
    assert len(kept) == 2 and oldest not in kept


@pytest.mark.parametrize("keep", ["keep", "run-then-keep"])
def test_a_fresh_process_runs_a_loaded_program(tmp_path, keep):
    """Three processes with JAX's persistent cache on, as the command line has it: the first fills that
    cache, the second compiles and keeps the program (``run-then-keep``: after running it as a plain jit,
    its executable from that cache), the third loads it and lowers nothing itself.

    Two ways the third would fail: XLA's LAPACK kernels unbound (they are bound when a linear-algebra
    operation is first lowered: the process crashes), and a program kept from an executable that JAX's
    cache gave, directly or through the process's own caches after a plain run (it serialises without
    its kernels: "Function ... not found" when it runs; both cases checked to fail so)."""
    script = tmp_path / "kept.py"
    script.write_text(textwrap.dedent(f"""
        import sys
        import jax
        jax.config.update("jax_enable_x64", True)
        jax.config.update("jax_compilation_cache_dir", {str(tmp_path / "xla")!r})
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        import jax.numpy as jnp
        import numpy as np
        from jaxmpc import _executables
        traces = []
        def f(a):
            traces.append(1)
            return jnp.linalg.cholesky(a @ a.T + jnp.eye(3)) * jnp.sum(a[1:], axis=0)
        a = np.arange(9.0).reshape(3, 3)
        if sys.argv[1] == "fill":
            out = jax.jit(f)(a)
        else:
            if sys.argv[1] == "run-then-keep":
                jax.jit(f)(a)
            with _executables.kept_in({str(tmp_path / "kept")!r}):
                out = _executables.call(jax.jit(f), a)
        print(len(traces), repr(np.asarray(out).tobytes()))
    """))
    runs = [subprocess.run([sys.executable, str(script), arg], capture_output=True, text=True, timeout=300)
            for arg in ("fill", keep, "load")]
    for run in runs:
        assert run.returncode == 0, run.stderr[-2000:]
    (_, filled), (traced, first), (again, second) = (r.stdout.split(" ", 1) for r in runs)
    # run-then-keep traces twice: the plain run, then the kept compile (a new function, see _compile)
    assert (traced, again) == ("1" if keep == "keep" else "2", "0") and filled == first == second


def test_simulate_runs_its_kept_programs(tmp_path, compiles):
    """The loop in pieces (the command line's path with a progress bar): the sizing program and the two programs
    of the loop are kept; a second simulate compiles nothing and gives the same rollout bit for bit."""
    from jaxmpc import LoopConfig, get_gait, simulate, standing_start

    gait = get_gait("trot")
    scenario = standing_start(gait, 0.5)
    config = LoopConfig(n_phases=gait.n_phases, divisions=2, duration=0.6)
    with _executables.kept_in(tmp_path):
        kept = simulate(scenario, config, progress=True)
        assert len(_kept(tmp_path)) == len(compiles) == 3
        _executables._loaded.clear()
        loaded = simulate(scenario, config, progress=True)
        assert len(compiles) == 3
    assert float(kept.stats.time) >= 0.6 and not bool(kept.stats.fallen)
    _same(loaded, kept)
