"""Test configuration: float64 everywhere, strict promotion, warnings are errors.

float64 is switched on here, by the tests, never by the library on import.
"""

import os

# The suite checks results, not speed, and most of its time is XLA compiling for
# the CPU. Without LLVM's optimisation and XLA's new CPU fusion emitters the
# programs compile in far less time and run slower, which the suite barely sees;
# the arithmetic is the same IEEE float64 (round-off aside), and the tests'
# tolerances hold with XLA's defaults too (``JAXMPC_TEST_XLA_DEFAULTS=1`` runs the
# suite that way). Set before JAX starts its CPU client, and inherited by the
# processes the tests start (command line, notebooks, sweeps). The benchmarks
# keep XLA's defaults. The environment's own XLA_FLAGS come after, so they win.
# A pytest-xdist worker inherits them already prefixed from the controller.
FAST_COMPILE_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
_flags = os.environ.get("XLA_FLAGS", "")
if os.environ.get("JAXMPC_TEST_XLA_DEFAULTS") != "1" and not _flags.startswith(FAST_COMPILE_XLA_FLAGS):
    os.environ["XLA_FLAGS"] = f"{FAST_COMPILE_XLA_FLAGS} {_flags}".strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import gc  # noqa: E402
import pathlib  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

# Three problems built and solved (IPOPT, tol 1e-6) by an independent
# implementation of the SPEC; see data/reference/README.md for their keys.
REFERENCE_DIR = pathlib.Path(__file__).resolve().parent / "data" / "reference"


_MAX_WORKERS = 4


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (pyproject's addopts): one worker process per usable core, at most four.

    The suite's time is mostly XLA compiling, which a process does on about one
    core; past four workers a laptop's memory (each worker holds its module's
    compiled programs, a few GB) matters more than its cores.
    """
    del config
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, _MAX_WORKERS))


@pytest.fixture(scope="session")
def reference():
    """Load a reference problem (independent implementation of SPEC) by stem."""
    if not REFERENCE_DIR.is_dir():
        pytest.fail(f"reference problems not found at {REFERENCE_DIR}")

    def load(stem):
        with np.load(REFERENCE_DIR / f"{stem}.npz", allow_pickle=False) as d:
            return {k: d[k] for k in d.files}

    return load


@pytest.fixture(scope="session", autouse=True)
def _compilation_cache_of_the_session(tmp_path_factory):
    """The command line's persistent compilation cache (on by default, in the user's cache folder)
    goes to a folder of this test session, unless ``JAXMPC_CACHE_DIR`` is set: the tests never
    write into the default one."""
    if "JAXMPC_CACHE_DIR" not in os.environ:
        os.environ["JAXMPC_CACHE_DIR"] = str(tmp_path_factory.mktemp("jaxmpc_cache"))
    yield


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Drop every compiled program when a test module ends, and the persistent cache a
    command-line test switched on (``main`` turns it on for the process).

    Each program XLA compiles for the CPU keeps its machine code in memory
    mappings of its own until it is freed; one process running the whole suite
    would otherwise hold every program of every module and reach the kernel's
    limit on mappings per process (``vm.max_map_count``, 65,530 by default),
    where the next compile aborts the process.  Programs are shared within a
    module (module-scoped fixtures), not across modules.
    """
    cache = jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs
    yield
    jax.config.update("jax_compilation_cache_dir", cache[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", cache[1])
    jax.clear_caches()
    gc.collect()
