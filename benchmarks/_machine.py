"""Machine and library description, and a matmul estimate of floating-point peak.

Every benchmark prints these (SPEC §11): the git commit of the tree that ran
(``git describe --always --dirty``) and the date and time of the run, CPU model
and cores, thread settings, library versions, JAX backend and whether float64
is enabled.
"""

from __future__ import annotations

import os
import pathlib
import platform
import subprocess
import sys
import time

__all__ = ["git_commit", "machine_info", "machine_table", "peak_gflops", "pin_to_one_core", "write_section"]


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _cpu_flags() -> list[str]:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return sorted(f for f in flags if f.startswith(("avx", "fma", "amx")))
    except OSError:
        pass
    return []


def cpu_label(info: dict) -> str:
    """``"model (widest vector extension)"`` from :func:`machine_info`'s ``cpu_model`` and ``cpu_flags``.

    Hosts of one model name can differ in their vector units, and in their
    speed, so a figure carries both.
    """
    flags = set(str(info.get("cpu_flags") or "").split())
    # No flags at all: not read (no /proc/cpuinfo, or a results table without the row), not "no AVX2".
    width = ("AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2" if flags
             else "vector extension unknown")
    return f"{info.get('cpu_model') or '?'} ({width})"


def _mem_total_gib() -> float | None:
    try:
        with open("/proc/meminfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def pin_to_one_core() -> None:
    """Pin this process to the first core it may use (where the OS supports affinity): one-core timings."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})


def git_commit() -> str:
    """``git describe --always --dirty`` of the repository holding this file (``unknown`` if git fails)."""
    root = pathlib.Path(__file__).resolve().parents[1]
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=root, capture_output=True, text=True,
                             timeout=30, check=True)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _version(module: str) -> str | None:
    try:
        mod = __import__(module)
    except Exception:  # noqa: BLE001  (an optional library may fail in any way)
        return None
    return getattr(mod, "__version__", "?")


def machine_info() -> dict:
    """Describe the machine, the thread settings and the library versions.

    Returns:
        A flat dict of strings/numbers: ``git_commit`` (``git describe --always
        --dirty``), ``date`` (local date and time of the call), ``script`` (the
        command run), ``cpu_model``, ``cpu_flags``, ``cores``
        (logical CPUs), ``cores_usable`` (this process's affinity), ``mem_gib``,
        ``load_avg``, ``python``, ``platform``, versions of ``jax``, ``jaxlib``,
        ``numpy``, ``scipy``, ``casadi`` (``None`` if missing), ``jax_backend``,
        ``jax_devices``, ``x64`` and the thread-related environment variables.
    """
    import jax

    info = {
        "git_commit": git_commit(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "script": " ".join([os.path.relpath(sys.argv[0]) if sys.argv and sys.argv[0] else "?"] + sys.argv[1:]),
        "cpu_model": _cpu_model(),
        "cpu_flags": " ".join(_cpu_flags()),
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "mem_gib": _mem_total_gib(),
        "load_avg": " ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
    }
    for mod in ("jax", "jaxlib", "numpy", "scipy", "casadi"):
        info[mod] = _version(mod)
    try:
        import jaxmpc

        info["jaxmpc"] = jaxmpc.__version__
    except Exception:  # noqa: BLE001
        info["jaxmpc"] = None
    info["jax_backend"] = jax.default_backend()
    info["jax_devices"] = ", ".join(str(d) for d in jax.devices())
    info["x64"] = bool(jax.config.jax_enable_x64)
    try:
        info["jax_compilation_cache_dir"] = jax.config.jax_compilation_cache_dir or None
    except AttributeError:
        info["jax_compilation_cache_dir"] = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    for var in ("XLA_FLAGS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        info[var] = os.environ.get(var)
    return info


def peak_gflops(dtype, n: int = 2048, repeats: int = 5) -> float:
    """Estimate floating-point peak from a large jitted matmul (best of ``repeats``).

    Args:
        dtype: e.g. ``jnp.float64`` or ``"float32"`` (float64 is measured with
            x64 switched on for the call, whatever the global setting).
        n: matrix size (``2 n³`` flops per product).
        repeats: timed products after one warm-up.

    Returns:
        GFLOP/s of the fastest product.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    dtype = np.dtype(dtype)
    with jax.enable_x64(dtype.itemsize == 8 or bool(jax.config.jax_enable_x64)):
        rng = np.random.default_rng(0)
        a = jnp.asarray(rng.standard_normal((n, n)), dtype)
        b = jnp.asarray(rng.standard_normal((n, n)), dtype)
        if a.dtype != dtype:
            raise RuntimeError(f"could not create {dtype} arrays (got {a.dtype})")
        mm = jax.jit(jnp.matmul)
        mm(a, b).block_until_ready()
        times = []
        for _ in range(max(1, repeats)):
            t0 = time.perf_counter()
            mm(a, b).block_until_ready()
            times.append(time.perf_counter() - t0)
    best = min(times)
    return 2.0 * n**3 / best / 1e9


def machine_table(info: dict) -> str:
    """``machine_info()`` as a two-column Markdown table."""
    rows = "".join(f"| {k} | {'–' if v is None else v} |\n" for k, v in info.items())
    return "| item | value |\n| --- | --- |\n" + rows


def write_section(path, name: str, text: str) -> None:
    """Put ``text`` into ``path`` between ``<!-- begin NAME -->`` and ``<!-- end NAME -->``.

    Each benchmark script owns one section of ``benchmarks/RESULTS.md``: a run
    replaces its own section and leaves the others as they were (a new section
    is appended).
    """
    import pathlib

    path = pathlib.Path(path)
    begin, end = f"<!-- begin {name} -->", f"<!-- end {name} -->"
    block = f"{begin}\n{text.rstrip()}\n{end}\n"
    old = path.read_text(encoding="utf-8") if path.exists() else ""
    if begin in old and end in old:
        head, rest = old.split(begin, 1)
        tail = rest.split(end, 1)[1].lstrip("\n")
        new = head + block + ("\n" + tail if tail else "")
    else:
        new = (old.rstrip() + "\n\n" if old.strip() else "") + block
    path.write_text(new, encoding="utf-8")
