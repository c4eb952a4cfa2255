"""Running a sweep: fixed-size chunks of rollouts, each appended to disk at once, resumable, on many processes.

Layout of a sweep folder ``DIR`` (format ``jaxmpc-sweep-1``, docs/sweeps.md):

* ``sweep.toml`` — the :class:`~jaxmpc.SweepConfig`;
* ``meta.json`` — format, package version and commit, samples, chunk size;
* ``chunks/chunk_NNNNNN.npz`` — one per finished chunk: the columns of
  :data:`RESULT_COLUMNS` and the drawn disturbances, one entry per rollout of
  indices ``[N·chunk, (N+1)·chunk)``.  Written to a temporary name and
  renamed, so a killed sweep never leaves half a chunk.

Processes claim chunks one at a time (an atomic file create); every chunk is one call of one
compiled program (a short last chunk is padded and the padding dropped), and
rollout ``i``'s draws depend on ``(seed, i)`` alone, so the results do not
depend on the chunk size, the number of processes or where a sweep was
resumed.  Several processes (one per core, or across hosts) are coordinated
by ``jax.distributed``: each runs its own chunks, then all meet at a barrier
before process 0 writes the report.
"""

from __future__ import annotations

import glob
import json
import os
import re
import subprocess
import time

import jax
import numpy as np

from jaxmpc._experiments import batch_programs, simulate_batch
from jaxmpc._files import atomic_write, check_run_folder, package_version, source_commit
from jaxmpc._sweep_config import SweepConfig, load_sweep_config, sweep_config_to_toml
from jaxmpc._sweep_draws import draw_disturbances, load_weights, loop_config, scenarios

__all__ = ["FORMAT", "RESULT_COLUMNS", "chunk_indices", "load_sweep", "run_sweep", "sweep_meta"]

FORMAT = "jaxmpc-sweep-1"
#: Per-rollout result columns (besides the drawn disturbances, prefixed ``push.``, ``mismatch.``, ``noise.``).
RESULT_COLUMNS = {
    "index": "rollout index i (its draws depend on (seed, i) only)",
    "survived": "bool: did not fall within the duration",
    "fall_time": "s, inf if it did not fall",
    "peak_roll": "rad, max |roll| over the division ends",
    "peak_pitch": "rad, max |pitch| over the division ends",
    "push_applied_time": "s, phase start at which the push was applied (nan: never, e.g. zero impulse)",
    "recover_time": "s from the push until |speed error| stays below recover_speed (inf: never; nan: no push)",
    "solves": "int: solves while running",
    "failures": "int: failed solves (reference policy ran)",
    "iterations_mean": "mean solver iterations per solve",
    "iterations_max": "int: max solver iterations",
    "mean_speed_error": "m/s, mean |speed error| after the first second (nan if it fell before)",
}
_CHUNK_RE = re.compile(r"chunk_(\d{6})\.npz$")


def chunk_indices(config: SweepConfig, chunk: int) -> np.ndarray:
    """Rollout indices of chunk ``chunk`` (the last one may be short)."""
    start = chunk * config.chunk
    return np.arange(start, min(start + config.chunk, config.samples), dtype=np.int64)


def _n_chunks(config: SweepConfig) -> int:
    return -(-config.samples // config.chunk)


def sweep_meta(config: SweepConfig) -> dict:
    return {"format": FORMAT, "jaxmpc_version": package_version(), "commit": source_commit(),
            "jax_version": jax.__version__, "samples": config.samples, "chunk": config.chunk,
            "n_chunks": _n_chunks(config), "seed": config.seed, "created": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            "columns": RESULT_COLUMNS}


def prepare_folder(config: SweepConfig, out: str, *, resume: bool) -> None:
    """Create ``out`` for a new sweep (refusing one that holds another), or check it for a resume."""
    if check_run_folder(out, config, "sweep.toml", load_sweep_config, resume=resume):
        atomic_write(os.path.join(out, "sweep.toml"), lambda fh: fh.write(sweep_config_to_toml(config).encode()))
        atomic_write(os.path.join(out, "meta.json"),
                     lambda fh: fh.write(json.dumps(sweep_meta(config), indent=2).encode()))
    os.makedirs(os.path.join(out, "chunks"), exist_ok=True)
    chunks = os.path.join(out, "chunks")
    for stale in glob.glob(os.path.join(chunks, ".tmp-*")) + glob.glob(os.path.join(chunks, ".claim-*")):
        os.unlink(stale)  # a chunk killed while being written, or claimed and not finished: it runs again


def done_chunks(out: str) -> set[int]:
    return {int(m.group(1)) for f in os.listdir(os.path.join(out, "chunks")) if (m := _CHUNK_RE.search(f))}


def _recover_times(saved, threshold: float):
    """Per rollout: push application time and time to recover (see :data:`RESULT_COLUMNS`)."""
    t = np.asarray(saved["time"])  # (B, n)
    running = np.asarray(saved["running"])
    err = np.asarray(saved["speed_error"])
    pushed = np.asarray(saved["pushed"]) & running
    fallen = np.asarray(saved["fallen"])
    B, n = t.shape
    applied = np.full(B, np.nan)
    recover = np.full(B, np.nan)
    for b in range(B):
        k = np.flatnonzero(pushed[b])
        if not k.size:
            continue
        k0 = int(k[0])
        applied[b] = t[b, k0]
        ok = (err[b] < threshold) & running[b] & ~fallen[b]
        later = running[b].copy()
        later[:k0] = False
        # first phase n ≥ k0 from which every running phase is under the threshold
        bad = later & ~ok
        last_bad = np.flatnonzero(bad)
        first = k0 if not last_bad.size else int(last_bad[-1]) + 1
        runs = np.flatnonzero(running[b])
        recover[b] = (t[b, first] - applied[b]) if (first <= runs[-1] and not fallen[b].any()) else np.inf
    return applied, recover


def _columns(rollout, index: np.ndarray, draws: dict, config: SweepConfig) -> dict[str, np.ndarray]:
    s = jax.tree_util.tree_map(np.asarray, rollout.stats)
    solves = s.solves.astype(np.int64)
    applied, recover = _recover_times(jax.tree_util.tree_map(np.asarray, rollout.saved), config.recover_speed)
    cols = {
        "index": index.astype(np.int64), "survived": ~s.fallen.astype(bool),
        "fall_time": s.fall_time.astype(np.float64), "peak_roll": s.max_abs_roll.astype(np.float64),
        "peak_pitch": s.max_abs_pitch.astype(np.float64), "push_applied_time": applied, "recover_time": recover,
        "solves": solves, "failures": s.failures.astype(np.int64),
        "iterations_mean": s.iterations / np.maximum(solves, 1), "iterations_max": s.max_iterations.astype(np.int64),
        "mean_speed_error": np.where(s.samples > 0, s.speed_error / np.maximum(s.samples, 1), np.nan),
    }
    return {**cols, **{k: np.asarray(v, np.float64) for k, v in draws.items()}}


def run_chunk(config: SweepConfig, chunk: int, loop, weights) -> dict[str, np.ndarray]:
    """Run one chunk (padded to ``config.chunk`` rollouts: one program for all) and return its columns.

    The chunk runs on every device of this process (``simulate_batch(..., devices="local")``):
    one device on a CPU host, the mesh of all accelerators on a host that has several.
    """
    index = chunk_indices(config, chunk)
    padded = np.concatenate([index, np.full(config.chunk - index.size, index[-1], np.int64)])
    # Several local devices (accelerators): the chunk is split over them (a mesh of this process's devices).
    rollout = simulate_batch(scenarios(config, padded, weights), loop, devices="local")
    keep = slice(0, index.size)
    rollout = jax.tree_util.tree_map(lambda a: np.asarray(a)[keep], rollout)
    return _columns(rollout, index, draw_disturbances(config, index), config)


def _write_chunk(out: str, chunk: int, cols: dict) -> None:
    path = os.path.join(out, "chunks", f"chunk_{chunk:06d}.npz")
    atomic_write(path, lambda fh: np.savez(fh, **cols))


def _claim(out: str, chunk: int) -> bool:
    """Claim a chunk for this process (atomic create): with several processes each chunk runs once."""
    try:
        fd = os.open(os.path.join(out, "chunks", f".claim-{chunk:06d}"), os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return False
    os.close(fd)
    return True


def _rollouts_done(config: SweepConfig, out: str) -> int:
    return sum(chunk_indices(config, c).size for c in done_chunks(out))


def run_sweep(config: SweepConfig, out: str, *, resume: bool = False, process_id: int = 0, num_processes: int = 1,
              progress: bool = True) -> dict:
    """Run (or resume) a sweep into the folder ``out``; returns this process's figures.

    With ``num_processes > 1`` ``jax.distributed`` must be initialised (see
    ``jaxmpc sweep``): only process 0 prepares the folder (the others wait for
    it at a barrier), every process then claims chunks one at a time until none
    is left (so a slower core or host takes fewer), and all meet at a barrier
    at the end.  Which process ran a chunk does not change its results.

    Returns:
        ``{"rollouts", "chunks", "wall_s", "first_chunk_s", "compiles", "devices"}``
        of this process (``compiles``: new compilations of the batched loop, 1
        at most; ``devices``: its local devices, over which each chunk is split).
    """
    if process_id == 0:
        prepare_folder(config, out, resume=resume)
    if num_processes > 1:
        _barrier("jaxmpc-sweep-prepared")
    weights = load_weights(config.weights)
    loop = loop_config(config)
    n_chunks = _n_chunks(config)
    bar = None
    if progress and process_id == 0:
        from tqdm import tqdm

        bar = tqdm(total=config.samples, initial=_rollouts_done(config, out), unit="rollout", desc="sweep",
                   dynamic_ncols=True, smoothing=0.1)
    survived = n_done = chunks = 0
    first_chunk_s = None
    start = time.perf_counter()
    sizes_before = batch_programs()
    done = done_chunks(out)  # before this run; chunks other processes finish meanwhile hold claims
    for c in range(n_chunks):
        if c in done or not _claim(out, c):
            continue
        t0 = time.perf_counter()
        cols = run_chunk(config, c, loop, weights)
        _write_chunk(out, c, cols)
        first_chunk_s = time.perf_counter() - t0 if first_chunk_s is None else first_chunk_s
        chunks += 1
        n_done += cols["index"].size
        survived += int(cols["survived"].sum())
        if bar is not None:
            bar.n = _rollouts_done(config, out)  # every process's chunks
            rate = (bar.n - bar.initial) * config.duration / (time.perf_counter() - start)
            bar.set_postfix_str(f"survived {survived / n_done:.1%} (this process), {rate:.0f} robot-s/s")
    if bar is not None:
        bar.n = _rollouts_done(config, out)
        bar.close()
    wall = time.perf_counter() - start
    compiles = batch_programs() - sizes_before
    if num_processes > 1:
        _barrier("jaxmpc-sweep-done")
    return {"rollouts": n_done, "chunks": chunks, "wall_s": wall, "first_chunk_s": first_chunk_s or 0.0,
            "compiles": compiles, "devices": jax.local_device_count()}


def _barrier(name: str) -> None:
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices(name)


def load_sweep(out: str | os.PathLike) -> dict[str, np.ndarray]:
    """The results of a sweep folder (finished or not): column name → array, one entry per rollout, by index."""
    out = os.fspath(out)
    meta_path = os.path.join(out, "meta.json")
    try:
        with open(meta_path) as fh:
            meta = json.load(fh)
    except OSError:
        raise ValueError(f"{out}: not a sweep folder (no meta.json)") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{meta_path}: not valid JSON ({err})") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{out}: sweep format {meta.get('format')!r}, this jaxmpc reads {FORMAT!r}")
    files = sorted(f for f in os.listdir(os.path.join(out, "chunks")) if _CHUNK_RE.search(f))
    parts = []
    for f in files:
        with np.load(os.path.join(out, "chunks", f), allow_pickle=False) as d:
            parts.append({k: d[k] for k in d.files})
    if not parts:
        return {k: np.zeros(0) for k in RESULT_COLUMNS}
    keys = parts[0].keys()
    cols = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    order = np.argsort(cols["index"], kind="stable")
    return {k: v[order] for k, v in cols.items()}


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch_local(out: str, processes: int, *, float32: bool = False, progress: bool = True) -> int:
    """Run a prepared sweep folder on ``processes`` local worker processes, one pinned per core.

    Each worker is ``jaxmpc sweep --resume OUT`` with its ``jax.distributed``
    coordinates (coordinator on 127.0.0.1); returns the first non-zero exit
    status, or 0.  Ctrl-C stops every worker (finished chunks stay on disk).
    """
    import sys

    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(processes))
    address = f"127.0.0.1:{_free_port()}"
    workers = []
    for i in range(processes):
        cmd = [sys.executable, "-m", "jaxmpc"] + (["--float32"] if float32 else []) + [
            "sweep", "--resume", out, "--coordinator", address, "--num-processes", str(processes),
            "--process-id", str(i), "--no-report"] + ([] if progress and i == 0 else ["--no-progress"])
        core = cores[i % len(cores)]
        pin = (lambda c=core: os.sched_setaffinity(0, {c})) if hasattr(os, "sched_setaffinity") else None
        workers.append(subprocess.Popen(cmd, preexec_fn=pin))
    try:
        while any(w.poll() is None for w in workers):
            # A worker that failed would leave the others waiting at the final barrier.
            if any(w.poll() not in (None, 0) for w in workers):
                break
            time.sleep(0.2)
    except KeyboardInterrupt:
        _stop(workers)
        raise
    _stop(workers)
    return next((w.returncode for w in workers if w.returncode != 0), 0)


def _stop(workers) -> None:
    for w in workers:
        if w.poll() is None:
            w.terminate()
    for w in workers:
        w.wait()
