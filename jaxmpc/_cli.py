"""Command-line interface: ``jaxmpc problem | solve | run | reproduce``.

The entry point (not the library) switches JAX to float64 unless
``--float32`` is given.
"""

from __future__ import annotations

import argparse
import sys


def _add_problem(sub) -> None:
    p = sub.add_parser("problem", help="build one PR-MPC problem and write it as .npz")
    p.add_argument("--gait", required=True, help="gait name, e.g. trot, bound, rotary_gallop")
    p.add_argument("--speed", type=float, default=0.0, help="commanded forward speed, m/s")
    p.add_argument("--yaw-rate", type=float, default=0.0, help="commanded yaw rate, rad/s")
    p.add_argument("--phase", type=int, default=0, help="gait phase that starts now")
    p.add_argument("--seed", type=int, default=None,
                   help="perturb roll, pitch (±0.3 rad), velocity (±0.5 m/s), height (±0.05 m)")
    p.add_argument("--horizon", type=int, default=None, help="phases N (default: the gait's)")
    p.add_argument("--divisions", type=int, default=4, help="divisions K per stance phase")
    p.add_argument("--out", required=True, help="output .npz file")


def _cmd_problem(args) -> int:
    import numpy as np

    from jaxmpc._exchange import save_problem
    from jaxmpc._gaits import get_gait
    from jaxmpc._params import Params
    from jaxmpc._scenarios import scenario_problem

    gait = get_gait(args.gait)
    params = Params()
    n_phases = gait.n_phases if args.horizon is None else args.horizon
    problem = scenario_problem(gait, args.speed, args.yaw_rate, args.phase, args.seed, params=params,
                               n_phases=n_phases, divisions=args.divisions)
    meta = {
        "gait_name": gait.name, "gait_period": gait.period, "gait_offsets": np.asarray(gait.offsets),
        "gait_stance": np.asarray(gait.stance), "phase_index": args.phase, "N": n_phases,
        "K": args.divisions, "z0": params.z0, "W": params.body_width, "L": params.body_length,
        "cmd": np.array([args.speed, 0.0, args.yaw_rate]), "seed": -1 if args.seed is None else args.seed,
    }
    save_problem(args.out, problem, meta=meta)
    T = problem.dt.shape[0]
    print(f"wrote {args.out}: gait {gait.name}, phase {args.phase}, N={n_phases}, K={args.divisions}, "
          f"T={T} stages ({int((np.asarray(problem.dt) > 0).sum())} active), "
          f"{(T + 1) * 12 + T * 24} variables")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the ``jaxmpc`` command line."""
    parser = argparse.ArgumentParser(prog="jaxmpc", description=__doc__.splitlines()[0])
    parser.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_problem(sub)
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    try:
        return {"problem": _cmd_problem}[args.command](args)
    except ValueError as err:
        print(f"jaxmpc {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
