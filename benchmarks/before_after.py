"""The batched-solver figures before and after: read from two versions of ``benchmarks/RESULTS.md``.

    python benchmarks/before_after.py [--before 547b875]

Measures nothing itself: it takes the figures that ``benchmarks/solve.py``
and ``benchmarks/closed_loop.py`` wrote into ``benchmarks/RESULTS.md`` at the
commit ``--before`` (default: the run the batched-solver work started from)
and into the working tree's file now, and writes them side by side, with the
commit and date of each run, into the ``before_after`` section of
``docs/solver.md``.  ``solve.py --sections`` reruns some sections and
keeps the others, so each figure of the solver benchmark also names the
section run it comes from (the script's section run log: section, commit,
start).  Each run had its own machine state (this 2-core machine
varies by a factor of two or more between runs), so a ratio of single
figures is indicative only; like-for-like comparisons are in the scripts'
own interleaved tables.
"""

from __future__ import annotations

import argparse
import pathlib
import re
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

BEFORE = "547b875"
GAITS = ("trot", "bound", "rotary_gallop")


def tables(md: str) -> list[tuple[dict, list[str], list[list[str]]]]:
    """Every markdown table with the headings it sits under (``{level: text}``), its header and rows."""
    out, heads, lines = [], {}, md.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        m = re.match(r"(#+) (.*)", line)
        if m:
            level = len(m.group(1))
            heads = {k: v for k, v in heads.items() if k < level}
            heads[level] = m.group(2)
        elif line.startswith("| ") and i + 1 < len(lines) and lines[i + 1].startswith("| ---"):
            header = [c.strip() for c in line.strip().strip("|").split("|")]
            rows, i = [], i + 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append([c.strip() for c in lines[i].strip().strip("|").split("|")])
                i += 1
            out.append((dict(heads), header, rows))
            continue
        i += 1
    return out


def _find(tabs, under: dict, column: str, where) -> str:
    """The cell of ``column`` in the first row ``where(row_dict)`` of a table under headings matching ``under``."""
    for heads, header, rows in tabs:
        if all(any(re.search(pat, h) for lvl, h in heads.items() if lvl == level) for level, pat in under.items()):
            if column not in header:
                continue
            for r in rows:
                row = dict(zip(header, r))
                if where(row):
                    return row[column] or "–"
    return "–"


def figures(md: str) -> list[tuple[str, str, str | None]]:
    """``(quantity, value, section)`` of one RESULTS.md; ``section`` the solver benchmark's section (its run
    log's name) or ``None`` for another script's figure."""
    tabs = tables(md)
    out = []
    solver, loop = r"jaxmpc solver benchmark", r"jaxmpc closed-loop benchmark"
    for gait in GAITS:
        a = {1: solver, 2: r"^\(a\)", 4: rf"^{gait} N="}
        b = {1: solver, 2: r"^\(b\)", 4: rf"^{gait} N="}
        cold = lambda r: r.get("start", "").startswith("cold (case-D")  # noqa: E731
        out.append((f"{gait}: single cold solve, median ms", _find(tabs, a, "median ms", cold), f"latency:{gait}"))
        out.append((f"{gait}: single cold solve, mean iterations", _find(tabs, a, "mean iters", cold),
                    f"latency:{gait}"))
        for batch, mode, label in ((64, "lax.map, chunk 1", "`lax.map`"),
                                   (64, "vmap whole batch", "whole batch vmapped")):
            out.append((f"{gait}: batch {batch}, {label}, solves/s",
                        _find(tabs, b, "solves/s (median)", lambda r: r.get("batch") == str(batch)
                              and r.get("mode") == mode), f"throughput:{gait}"))
        out.append((f"{gait}: batch 1024, two pinned processes, solves/s",
                    _find(tabs, b, "solves/s (median)", lambda r: r.get("batch") == "1024"
                          and "2 processes" in r.get("mode", "") and "IPOPT" not in r.get("mode", "")),
                    f"throughput:{gait}"))
    e = {1: solver, 2: r"^\(e\)"}
    for gait in GAITS + ("pace", "pronk"):
        row = lambda r, g=gait: r.get("gait") == g  # noqa: E731
        out.append((f"{gait}: perturbed problems (e), converged", _find(tabs, e, "jaxmpc converged", row),
                    f"convergence:{gait}"))
        out.append((f"{gait}: perturbed problems (e), mean iterations", _find(tabs, e, "mean iters", row),
                    f"convergence:{gait}"))
    q = {1: r"^Batched solves", 4: r"^trot$"}
    for batch in (64, 1024):
        out.append((f"trot: batch {batch}, queued lock step ÷ `lax.map` (batched.py, same run)",
                    _find(tabs, q, "÷ `lax.map`", lambda r, b=batch: r.get("batch") == str(b)
                          and r.get("mode", "").startswith("queued")).split(" (")[0], None))
    out.append(("closed loop, batch 1024, two pinned processes, case-D seed, robot-s/s",
                _find(tabs, {1: loop, 2: "Robot-seconds"}, "robot-s/s",
                      lambda r: r.get("batch") == "1024" and "2 processes" in r.get("rollouts in lock step", "")),
                None))
    # The same sweep with the library's default seed (the variants table's "(the default)" row: case D before
    # the solution one gait cycle earlier became the default).
    out.append(("closed loop, batch 1024, two pinned processes, the default seed, robot-s/s",
                _find(tabs, {1: loop, 2: "Two processes: solver variants"}, "robot-s/s",
                      lambda r: r.get("solver", "").endswith("(the default)")), None))
    return out


def _section_runs(md: str) -> dict[str, str]:
    """``section → "section at commit, start"`` from the solver benchmark's section run log (empty without one)."""
    for heads, header, rows in tables(md):
        if heads.get(1) == "jaxmpc solver benchmark" and heads.get(2) == "Section run log" and "section" in header:
            runs = (dict(zip(header, r)) for r in rows)
            return {r["section"]: f"{r['section']} at {r.get('commit', '?')}, {r.get('run started', '?')}"
                    + (f", {r['CPU']}" if r.get("CPU") else "") for r in runs}
    return {}


def _provenance(md: str, title: str, commit: str) -> str:
    """``commit, date, CPU`` of the ``title`` benchmark's run in one RESULTS.md (``commit`` where it names none)."""
    block = md.split(f"# {title}\n", 1)[1].split("\n# ", 1)[0] if f"# {title}\n" in md else ""
    found = re.search(r"\| git_commit \| (\S+) \|", block)
    date = re.search(r"\| date \| ([^|]+) \|", block) or re.search(r"Written by `[^`]+` on ([^(.]+)", block)
    cpu = re.search(r"\| cpu_model \| ([^|]+) \|", block)
    flags = re.search(r"\| cpu_flags \| ([^|]+) \|", block)
    from benchmarks import _machine

    label = _machine.cpu_label({"cpu_model": cpu.group(1).strip() if cpu else "?",
                                "cpu_flags": flags.group(1) if flags else ""})
    return f"{found.group(1) if found else commit}, {date.group(1).strip() if date else '?'}, {label}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default=BEFORE, help=f"commit of the 'before' RESULTS.md (default {BEFORE})")
    args = ap.parse_args(argv)
    try:
        before = subprocess.run(["git", "show", f"{args.before}:benchmarks/RESULTS.md"], cwd=ROOT, check=True,
                                capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"error: --before {args.before}: cannot read benchmarks/RESULTS.md there ({exc})", file=sys.stderr)
        return 2
    after = (ROOT / "benchmarks" / "RESULTS.md").read_text(encoding="utf-8")
    from benchmarks import _machine

    fb, fa = figures(before), figures(after)
    b, a = args.before, "working tree"
    lines = ["Written by `benchmarks/before_after.py` from `benchmarks/RESULTS.md` at two points: before, the run "
             f"the batched-solver work started from (commit `{args.before}`), and now (the working tree's file). "
             "Do not edit by hand. Each figure is from one run of its benchmark on this 2-core machine, whose speed "
             "varies by a factor of two or more between runs, and the CPU model and its vector extension may "
             "differ between them (the provenance rows: the host changed between runs), so a ratio of two "
             "figures here is indicative only; \"–\" where that run did not "
             "measure it. The last column names the solver benchmark's section run that each of its figures "
             "comes from now, with its CPU where the section run log recorded it (the sections are rerun "
             "separately).", "",
             "| quantity | before | now | now from (section, commit, start) |", "| --- | --- | --- | --- |",
             f"| solver benchmark run (commit, date, CPU) | {_provenance(before, 'jaxmpc solver benchmark', b)} | "
             f"{_provenance(after, 'jaxmpc solver benchmark', a)} | the latest section run |",
             f"| closed-loop benchmark run (commit, date, CPU) | "
             f"{_provenance(before, 'jaxmpc closed-loop benchmark', b)} | "
             f"{_provenance(after, 'jaxmpc closed-loop benchmark', a)} | |"]
    before_values = {q: v for q, v, _ in fb}
    runs = _section_runs(after)  # "" for another script's figure, "–" where the log has no such row
    lines += [f"| {q} | {before_values.get(q, '–')} | {v} | {'' if sec is None else runs.get(sec, '–')} |"
              for q, v, sec in fa]
    text = "\n".join(lines)
    _machine.write_section(ROOT / "docs" / "solver.md", "before_after", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
