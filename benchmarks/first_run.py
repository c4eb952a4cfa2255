"""The quick-start command's first run (empty compilation cache) and second run (warm cache), timed.

    python benchmarks/first_run.py

Runs README's ``jaxmpc run --gait trot --speed 1.0 --duration 5 --push
2.0:-23.1,8.25,0`` twice in fresh processes with a new, empty
``JAXMPC_CACHE_DIR``, timed from launch to exit (imports, compiling,
simulating, plots and the GIF) with stderr on a pseudo-terminal as in a
shell, three pairs.  Writes the ``first_run`` section of ``benchmarks/RESULTS.md`` and the
figures in README's quick start.
"""

from __future__ import annotations

import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
COMMAND = ["run", "--gait", "trot", "--speed", "1.0", "--duration", "5", "--push", "2.0:-23.1,8.25,0"]
PAIRS = 3


def _timed(cache: str, out: str) -> float:
    """Launch to exit, with stderr on a pseudo-terminal as in a shell (the command then shows its progress bar)."""
    import os
    import pty
    import threading

    leader, follower = pty.openpty()
    drain = threading.Thread(target=_drain, args=(leader,), daemon=True)
    drain.start()
    t0 = time.perf_counter()
    try:
        subprocess.run([sys.executable, "-m", "jaxmpc", *COMMAND, "--out", out], check=True,
                       stdout=subprocess.DEVNULL, stderr=follower, env={**os.environ, "JAXMPC_CACHE_DIR": cache})
        return time.perf_counter() - t0
    finally:
        os.close(follower)
        drain.join(timeout=5)
        os.close(leader)


def _drain(fd: int) -> None:
    import os

    try:
        while os.read(fd, 4096):
            pass
    except OSError:  # the terminal closed
        pass


def main() -> int:
    from benchmarks import _machine

    started = time.strftime("%Y-%m-%d %H:%M %Z")
    cold, warm = [], []
    for k in range(PAIRS):
        with tempfile.TemporaryDirectory() as tmp:
            cold.append(_timed(f"{tmp}/cache", f"{tmp}/out"))
            warm.append(_timed(f"{tmp}/cache", f"{tmp}/out"))
        print(f"pair {k + 1}: first {cold[-1]:.1f} s, second {warm[-1]:.1f} s", file=sys.stderr, flush=True)
    info = _machine.machine_info()
    c, w = float(np.median(cold)), float(np.median(warm))
    lines = ["# First run: the quick-start command, cold and warm", "",
             f"Written by `{info['script']}` on {started}, commit `{info['git_commit']}` (git describe --always "
             "--dirty). Do not edit by hand.", "", _machine.machine_table(info), "",
             f"`jaxmpc {' '.join(COMMAND)} --out OUT` in a fresh process, launch to exit, its stderr on a "
             f"pseudo-terminal as in a shell (so with its progress bar), {PAIRS} pairs; each pair "
             "with a new, empty `JAXMPC_CACHE_DIR` (first run: compiles; second: the cache the first filled).", "",
             "| run | median (s) | min–max (s) |", "| --- | --- | --- |",
             f"| first (empty cache) | {c:.1f} | {min(cold):.1f}–{max(cold):.1f} |",
             f"| second (warm cache) | {w:.1f} | {min(warm):.1f}–{max(warm):.1f} |", "",
             f"Second ÷ first = {w / c:.2f}."]
    _machine.write_section(ROOT / "benchmarks" / "RESULTS.md", "first_run", "\n".join(lines))
    readme = (f"On this project's 2-core test machine the first command's run takes {c:.0f} s the first time "
              f"(compiling) and {w:.0f} s the second (compiled programs come from the cache): "
              "`benchmarks/first_run.py`, `benchmarks/RESULTS.md`.")
    _machine.write_section(ROOT / "README.md", "first_run", readme)
    return 0


if __name__ == "__main__":
    sys.exit(main())
