"""Independent peer solvers of the PR-MPC problem, written from SPEC §3, §6, §7.

Nothing here calls ``jaxmpc`` (neither its solver nor its problem functions):
the model (9)–(10), the cost (11) and the constraints (22)–(25) are
re-transcribed from the SPEC, so that agreement with ``jaxmpc._solver`` checks
the library against a second reading of the same equations.  A
``jaxmpc.Problem`` (or any object with the same fields, holding numpy or JAX
arrays) is only read as data.

Decision variables are the paper's: ``X`` (T+1, 12) = (p, Θ, ṗ, ω) and ``U``
(T, 24) = (r_1, f_1, …, r_4, f_4), legs FR, FL, HR, HL.

* cost (11): ``Σ_i a_i (x̃_iᵀQx̃_i + ũ_iᵀRũ_i) + x̃_TᵀQ_T x̃_T``, ``a_i = [Δt_i > 0]``;
* dynamics (9)–(10): ``x_{i+1} = (p + Δt v + Δt²/2 a, v + Δt a)`` with
  ``a = (Σf/m + g, Ī⁻¹ R_z(ψ_i)ᵀ Σ r_j × f_j)``;
* stance (i, j): ground ``p_z,i + r_z,ij = 0`` (22), friction pyramid (24),
  reach (23) in the squared form ``(‖r − R_z(ψ_d,i) p_h,j‖² − l²)/(2l) ≤ 0``;
* continuity (25) where ``link[i, j]``; kept foothold ``p_0 + r_0j = p_j`` for
  feet already down; ``x̂_0`` fixed at the measurement;
* swing (i, j): ``f_ij = 0`` and ``r_ij = r_ref`` (it acts on nothing, so its
  optimum), imposed by fixing the variables.

Three peers:

* :func:`solve_ipopt` — CasADi/IPOPT, exact Hessian.  The symbolic NLP is built
  once per problem *structure* (contact, link and kept-foothold masks, T) and
  reused: all numbers (x̂_0, x_d, u_ref, weights, Δt, ψ_d, hips, footholds,
  mass, inertia, g, μ, l_max) are NLP parameters, fixed variables are bounds.
  All rows of SPEC §7 are kept (IPOPT copes with the redundant ones).
* :func:`solve_slsqp` — SciPy SLSQP (stand-in for the paper's fmincon) on the
  free variables only, with the redundant equality rows removed (the z-row of
  (25), and (22) at stage 0 for feet already down), JAX-jitted functions and
  forward-mode Jacobians of the kept rows in the free columns only, compiled
  once per problem structure and evaluated once per SciPy call.
* :func:`solve_trust_constr` — SciPy ``trust-constr`` with the same reduced
  rows, sparse Jacobians and exact Hessians from ``jax.hessian``, finished by a
  Newton polish on the KKT system of the active set (``success`` means a
  verified KKT point): a check that needs no CasADi.

The problem is nonconvex (the bilinear ``r × f`` of (5)): different solvers,
or one solver from different seeds, can end in different local minima (seen:
about 2 % of perturbed problems differ by 1e-4 to 3e-2 in objective between
IPOPT and ``trust-constr``).  IPOPT relaxes inequality bounds by its default
``bound_relax_factor`` 1e-8, so its objective can sit ~1e-8 (relative) below
the exact KKT point's.

Forces are scaled by ``f_s = m‖g‖/4`` inside the SciPy peers (variables of
order one); results are always returned unscaled, in SI units.
"""

from __future__ import annotations

import functools
import time
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "PeerResult",
    "ipopt_solver",
    "ipopt_worker",
    "ipopt_worker_repeats",
    "max_violation",
    "objective",
    "problem_arrays",
    "seed",
    "solve_ipopt",
    "solve_slsqp",
    "solve_trust_constr",
]


class PeerResult(NamedTuple):
    """Result of a peer solve, in the paper's variables.

    Attributes:
        X: (T+1, 12) states.
        U: (T, 24) inputs.
        objective: cost (11) at (X, U), recomputed here from the SPEC.
        iterations: the solver's iteration count.
        success: the solver reported convergence.
        time_s: wall time of the solver call itself, s (no symbolic/JIT build).
        message: the solver's status text.
        solver_time_s: the solver's own wall-time figure (IPOPT ``t_wall_total``),
            or ``None``.
        violation: max constraint violation (SI units) at (X, U), recomputed here.
    """

    X: np.ndarray
    U: np.ndarray
    objective: float
    iterations: int
    success: bool
    time_s: float
    message: str
    solver_time_s: float | None = None
    violation: float = float("nan")


# ---------------------------------------------------------------------------
# Problem data (numpy) and the SPEC's functions in numpy
# ---------------------------------------------------------------------------

_FLOAT_FIELDS = ("x0", "xd", "uref", "Q", "R", "QT", "dt", "psi_d", "hips", "footholds", "mass",
                 "inertia", "gravity", "mu", "lmax")


def problem_arrays(problem) -> dict[str, np.ndarray]:
    """The numbers of a problem as float64/bool numpy arrays (the only way peers read it)."""
    if isinstance(problem, dict):
        get = problem.__getitem__
    else:
        get = functools.partial(getattr, problem)
    out = {k: np.asarray(get(k), dtype=np.float64) for k in _FLOAT_FIELDS}
    for k in ("contact", "link", "fixed"):
        out[k] = np.asarray(get(k)).astype(bool)
    try:
        lag = get("arm_lag")
    except (KeyError, AttributeError):
        lag = None
    if lag is not None and float(np.asarray(lag)) != 0.0:
        # The peers implement eq. (9) as printed (SPEC §3), not the midpoint-arm option.
        raise ValueError(f"peers solve the paper's lever arm only; this problem has arm_lag = {float(lag)}")
    T = out["dt"].shape[0]
    if out["x0"].shape != (12,) or out["uref"].shape != (T, 24) or out["contact"].shape != (T, 4):
        raise ValueError("peers solve one unbatched problem at a time; got x0 shape "
                         f"{out['x0'].shape}, uref {out['uref'].shape}")
    return out


def _rot_z_np(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _step_np(x, u, dt, d):
    r = u.reshape(4, 2, 3)[:, 0]
    f = u.reshape(4, 2, 3)[:, 1]
    tau = _rot_z_np(x[5]).T @ np.cross(r, f).sum(axis=0)
    acc = np.concatenate([f.sum(axis=0) / d["mass"] + d["gravity"], tau / d["inertia"]])
    return np.concatenate([x[:6] + dt * x[6:] + 0.5 * dt**2 * acc, x[6:] + dt * acc])


def objective(problem, X, U) -> float:
    """Cost (11) with the stage mask ``Δt > 0`` (numpy, from SPEC §6)."""
    d = problem_arrays(problem)
    X, U = np.asarray(X, np.float64), np.asarray(U, np.float64)
    xt, ut = d["xd"] - X, d["uref"] - U
    active = (d["dt"] > 0).astype(np.float64)
    stage = (xt[:-1] ** 2 * d["Q"]).sum(-1) + (ut**2 * d["R"]).sum(-1)
    return float((active * stage).sum() + (xt[-1] ** 2 * d["QT"]).sum())


def max_violation(problem, X, U) -> float:
    """Largest violation of SPEC §7 (numpy), SI units: equalities |h|, inequalities max(g, 0).

    Reach (23) is measured in its root form ``‖r − R_z p_h‖ − l_max`` (m).
    """
    d = problem_arrays(problem)
    X, U = np.asarray(X, np.float64), np.asarray(U, np.float64)
    T = d["dt"].shape[0]
    u = U.reshape(T, 4, 2, 3)
    r, f = u[:, :, 0], u[:, :, 1]
    world = X[:-1, None, :3] + r
    c = d["contact"]
    viol = [np.abs(X[0] - d["x0"]).max()]
    viol.append(max(np.abs(X[i + 1] - _step_np(X[i], U[i], d["dt"][i], d)).max() for i in range(T)))
    viol.append(np.abs(np.where(c, world[..., 2], 0.0)).max())
    viol.append(np.abs(np.where(d["link"][..., None], world[1:] - world[:-1], 0.0)).max())
    viol.append(np.abs(np.where(d["fixed"][:, None], world[0] - d["footholds"], 0.0)).max())
    viol.append(np.abs(np.where(c[..., None], 0.0, f)).max())
    mu_fz = d["mu"] * f[..., 2]
    fric = np.stack([f[..., 0] - mu_fz, -f[..., 0] - mu_fz, f[..., 1] - mu_fz, -f[..., 1] - mu_fz], -1)
    viol.append(np.maximum(np.where(c[..., None], fric, 0.0), 0.0).max())
    hips_w = np.stack([(_rot_z_np(a) @ d["hips"].T).T for a in d["psi_d"]])
    reach = np.linalg.norm(r - hips_w, axis=-1) - d["lmax"]
    viol.append(np.maximum(np.where(c, reach, 0.0), 0.0).max())
    return float(max(viol))


def seed(problem, *, forces: bool = True, footholds: bool = True):
    """Table III seed (SPEC §7): states at ``x_d`` with ``x̂_0`` measured; inputs 0,
    ``f_ref`` or ``f_ref`` and ``r_ref``; swing forces 0 (swing r at ``r_ref``).

    Returns:
        ``(X, U)`` numpy arrays.
    """
    d = problem_arrays(problem)
    X = d["xd"].copy()
    X[0] = d["x0"]
    T = d["dt"].shape[0]
    u = d["uref"].reshape(T, 4, 2, 3).copy()
    c = d["contact"][..., None]
    if not footholds:
        u[:, :, 0] = np.where(c, 0.0, u[:, :, 0])
    u[:, :, 1] = np.where(c, u[:, :, 1], 0.0) if forces else 0.0
    return X, u.reshape(T, 24)


def _guess(d, problem, guess):
    if guess is None:
        return seed(problem)
    X, U = guess
    T = d["dt"].shape[0]
    return np.asarray(X, np.float64).reshape(T + 1, 12), np.asarray(U, np.float64).reshape(T, 24)


def _structure_key(d) -> tuple:
    return (d["dt"].shape[0], d["contact"].tobytes(), d["link"].tobytes(), d["fixed"].tobytes())


def _result(d, problem, X, U, iterations, success, time_s, message, solver_time_s=None) -> PeerResult:
    return PeerResult(X=X, U=U, objective=objective(problem, X, U), iterations=int(iterations),
                      success=bool(success), time_s=float(time_s), message=str(message),
                      solver_time_s=solver_time_s, violation=max_violation(d, X, U))


# ---------------------------------------------------------------------------
# IPOPT through CasADi
# ---------------------------------------------------------------------------

# Parameter vector layout of the CasADi NLP (sizes for T stages).
def _param_sizes(T: int) -> list[tuple[str, int]]:
    return [("xd", (T + 1) * 12), ("uref", T * 24), ("Q", 12), ("R", 24), ("QT", 12), ("active", T),
            ("dt", T), ("psi_d", T), ("hips", 12), ("footholds", 12), ("mass", 1), ("inertia", 3),
            ("gravity", 3), ("mu", 1), ("lmax", 1)]


def _param_vector(d) -> np.ndarray:
    T = d["dt"].shape[0]
    vals = dict(d, active=(d["dt"] > 0).astype(np.float64))
    return np.concatenate([np.ravel(vals[k]) for k, _ in _param_sizes(T)])


class _IpoptNLP(NamedTuple):
    solver: Any
    n_eq: int
    n_in: int
    T: int


_IPOPT_CACHE: dict[tuple, _IpoptNLP] = {}


def _build_ipopt(d, tol: float, print_level: int, options: dict | None) -> _IpoptNLP:
    import casadi as ca

    T = d["dt"].shape[0]
    contact, link, fixed = d["contact"], d["link"], d["fixed"]
    nx, nu = (T + 1) * 12, T * 24
    w = ca.SX.sym("w", nx + nu)
    P = ca.SX.sym("p", sum(n for _, n in _param_sizes(T)))
    prm, k = {}, 0
    for name, n in _param_sizes(T):
        prm[name] = P[k:k + n]
        k += n
    X = [w[12 * i:12 * (i + 1)] for i in range(T + 1)]
    U = [w[nx + 24 * i:nx + 24 * (i + 1)] for i in range(T)]
    r = [[U[i][6 * j:6 * j + 3] for j in range(4)] for i in range(T)]
    f = [[U[i][6 * j + 3:6 * j + 6] for j in range(4)] for i in range(T)]
    m, inertia, grav = prm["mass"], prm["inertia"], prm["gravity"]
    mu, lmax = prm["mu"], prm["lmax"]

    cost = 0
    for i in range(T):
        xt = prm["xd"][12 * i:12 * (i + 1)] - X[i]
        ut = prm["uref"][24 * i:24 * (i + 1)] - U[i]
        cost += prm["active"][i] * (ca.dot(prm["Q"] * xt, xt) + ca.dot(prm["R"] * ut, ut))
    xt = prm["xd"][12 * T:] - X[T]
    cost += ca.dot(prm["QT"] * xt, xt)

    eq, ineq = [], []
    for i in range(T):  # dynamics (9)-(10)
        x, dt = X[i], prm["dt"][i]
        fsum = f[i][0] + f[i][1] + f[i][2] + f[i][3]
        tau_w = sum((ca.cross(r[i][j], f[i][j]) for j in range(4)), ca.SX.zeros(3))
        c, s = ca.cos(x[5]), ca.sin(x[5])
        tau_b = ca.vertcat(c * tau_w[0] + s * tau_w[1], -s * tau_w[0] + c * tau_w[1], tau_w[2])
        acc = ca.vertcat(fsum / m + grav, tau_b / inertia)
        nxt = ca.vertcat(x[:6] + dt * x[6:] + 0.5 * dt**2 * acc, x[6:] + dt * acc)
        eq.append(X[i + 1] - nxt)
    for i in range(T):  # ground (22)
        for j in range(4):
            if contact[i, j]:
                eq.append(X[i][2] + r[i][j][2])
    for i in range(T - 1):  # continuity (25), all three rows
        for j in range(4):
            if link[i, j]:
                eq.append(X[i + 1][:3] + r[i + 1][j] - X[i][:3] - r[i][j])
    for j in range(4):  # kept footholds
        if fixed[j]:
            eq.append(X[0][:3] + r[0][j] - prm["footholds"][3 * j:3 * j + 3])
    for i in range(T):
        c, s = ca.cos(prm["psi_d"][i]), ca.sin(prm["psi_d"][i])
        for j in range(4):
            if not contact[i, j]:
                continue
            fx, fy, fz = f[i][j][0], f[i][j][1], f[i][j][2]
            ineq += [fx - mu * fz, -fx - mu * fz, fy - mu * fz, -fy - mu * fz]  # (24)
            h = prm["hips"][3 * j:3 * j + 3]
            hip = ca.vertcat(c * h[0] - s * h[1], s * h[0] + c * h[1], h[2])
            dv = r[i][j] - hip
            ineq.append((ca.dot(dv, dv) - lmax**2) / (2 * lmax))  # (23), squared form
    g_eq = ca.vertcat(*eq)
    g_in = ca.vertcat(*ineq) if ineq else ca.SX.zeros(0)
    opts = {"ipopt.tol": tol, "ipopt.print_level": print_level, "print_time": False, "record_time": True,
            "ipopt.sb": "yes", "ipopt.hessian_approximation": "exact", "ipopt.max_iter": 500}
    opts.update(options or {})
    solver = ca.nlpsol("pr_mpc", "ipopt", {"x": w, "p": P, "f": cost, "g": ca.vertcat(g_eq, g_in)}, opts)
    return _IpoptNLP(solver=solver, n_eq=int(g_eq.shape[0]), n_in=int(g_in.shape[0]), T=T)


def ipopt_solver(problem, *, tol: float = 1e-6, print_level: int = 0, options: dict | None = None) -> _IpoptNLP:
    """The cached CasADi NLP for this problem's structure (built on first use)."""
    d = problem_arrays(problem)
    key = _structure_key(d) + (tol, print_level, tuple(sorted((options or {}).items())))
    if key not in _IPOPT_CACHE:
        _IPOPT_CACHE[key] = _build_ipopt(d, tol, print_level, options)
    return _IPOPT_CACHE[key]


def solve_ipopt(problem, guess=None, *, tol: float = 1e-6, print_level: int = 0,
                options: dict | None = None) -> PeerResult:
    """Solve with IPOPT (CasADi, exact Hessian), reusing the NLP of this structure.

    Args:
        problem: a ``jaxmpc.Problem`` (or a dict of its fields), unbatched.
        guess: ``(X, U)`` initial guess; default the case-D seed (``f_ref``, ``r_ref``).
        tol: IPOPT ``tol``.
        print_level: IPOPT ``print_level``.
        options: extra CasADi/IPOPT options (part of the cache key).

    Returns:
        :class:`PeerResult`; ``time_s`` is the wall time of the solver call,
        ``solver_time_s`` IPOPT's ``t_wall_total``.
    """
    d = problem_arrays(problem)
    nlp = ipopt_solver(d, tol=tol, print_level=print_level, options=options)
    X0, U0 = _guess(d, problem, guess)
    T = nlp.T
    lbx = np.full((T + 1) * 12 + T * 24, -np.inf)
    ubx = np.full_like(lbx, np.inf)
    lbx[:12] = ubx[:12] = d["x0"]
    u_lo = lbx[(T + 1) * 12:].reshape(T, 4, 2, 3)  # views
    u_hi = ubx[(T + 1) * 12:].reshape(T, 4, 2, 3)
    rref = d["uref"].reshape(T, 4, 2, 3)[:, :, 0]
    swing = ~d["contact"]
    u_lo[swing, 0] = u_hi[swing, 0] = rref[swing]
    u_lo[swing, 1] = u_hi[swing, 1] = 0.0
    w0 = np.clip(np.concatenate([X0.ravel(), U0.ravel()]), lbx, ubx)
    lbg = np.concatenate([np.zeros(nlp.n_eq), np.full(nlp.n_in, -np.inf)])
    ubg = np.zeros(nlp.n_eq + nlp.n_in)
    t0 = time.perf_counter()
    sol = nlp.solver(x0=w0, p=_param_vector(d), lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    elapsed = time.perf_counter() - t0
    stats = nlp.solver.stats()
    w = np.asarray(sol["x"]).ravel()
    X = w[:(T + 1) * 12].reshape(T + 1, 12)
    U = w[(T + 1) * 12:].reshape(T, 24)
    return _result(d, problem, X, U, stats.get("iter_count", -1), stats.get("success", False), elapsed,
                   stats.get("return_status", "?"), stats.get("t_wall_total"))


# ---------------------------------------------------------------------------
# SciPy peers (JAX functions on the free variables)
# ---------------------------------------------------------------------------


@functools.cache
def _jax_functions():
    """Jitted SPEC functions of the full vector ``w = (X.ravel(), U.ravel())`` and the data.

    They see every entry of X and U and every row of SPEC §7, so they compile
    once per horizon length T (and dtype) and serve every gait, phase and
    structure; :class:`_ScipyNLP` selects free columns and kept rows in numpy.
    """
    import jax
    import jax.numpy as jnp

    def unpack(w, data):
        T = data["dt"].shape[0]
        return w[:(T + 1) * 12].reshape(T + 1, 12), w[(T + 1) * 12:].reshape(T, 24)

    def rot_z(a):
        c, s = jnp.cos(a), jnp.sin(a)
        zero, one = jnp.zeros_like(a), jnp.ones_like(a)
        return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]), jnp.stack([zero, zero, one])])

    def step(x, u, dt, data):  # (9)-(10)
        uu = u.reshape(4, 2, 3)
        r, f = uu[:, 0], uu[:, 1]
        tau = rot_z(x[5]).T @ jnp.sum(jnp.cross(r, f), axis=0)
        acc = jnp.concatenate([jnp.sum(f, axis=0) / data["mass"] + data["gravity"], tau / data["inertia"]])
        return jnp.concatenate([x[:6] + dt * x[6:] + 0.5 * dt**2 * acc, x[6:] + dt * acc])

    def cost(w, data):  # (11)
        X, U = unpack(w, data)
        xt, ut = data["xd"] - X, data["uref"] - U
        stage = jnp.sum(xt[:-1] ** 2 * data["Q"][None], -1) + jnp.sum(ut**2 * data["R"][None], -1)
        return jnp.sum(data["active"] * stage) + jnp.sum(xt[-1] ** 2 * data["QT"])

    def eq(w, data):  # dynamics (T,12), ground (T,4), continuity (T-1,4,3), kept foothold (4,3)
        X, U = unpack(w, data)
        T = U.shape[0]
        world = X[:-1, None, :3] + U.reshape(T, 4, 2, 3)[:, :, 0]
        dyn = X[1:] - jax.vmap(step, in_axes=(0, 0, 0, None))(X[:-1], U, data["dt"], data)
        return jnp.concatenate([dyn.ravel(), world[..., 2].ravel(), (world[1:] - world[:-1]).ravel(),
                                (world[0] - data["footholds"]).ravel()])

    def ineq(w, data):  # g ≤ 0: friction (T,4,4) in units of f_s, reach (T,4) ≈ m
        X, U = unpack(w, data)
        T = U.shape[0]
        u = U.reshape(T, 4, 2, 3)
        r, f = u[:, :, 0], u[:, :, 1]
        mu_fz = data["mu"] * f[..., 2]
        fric = jnp.stack([f[..., 0] - mu_fz, -f[..., 0] - mu_fz, f[..., 1] - mu_fz, -f[..., 1] - mu_fz], -1)
        hips_w = jnp.einsum("tab,jb->tja", jax.vmap(rot_z)(data["psi_d"]), data["hips"])
        lmax = data["lmax"]
        reach = (jnp.sum((r - hips_w) ** 2, -1) - lmax**2) / (2 * lmax)
        return jnp.concatenate([fric.ravel() / data["force_scale"], reach.ravel()])

    def hess_c(fn):
        return lambda w, v, data: jax.hessian(lambda ww: jnp.dot(v, fn(ww, data)))(w)

    jit = jax.jit
    return {
        "cost": jit(cost), "grad": jit(jax.grad(cost)), "hess": jit(jax.hessian(cost)),
        "eq": jit(eq), "eq_jac": jit(jax.jacfwd(eq)), "eq_hess": jit(hess_c(eq)),
        "ineq": jit(ineq), "ineq_jac": jit(jax.jacfwd(ineq)), "ineq_hess": jit(hess_c(ineq)),
    }


@functools.lru_cache(maxsize=128)
def _free_functions(T: int, free_b: bytes, eq_b: bytes, in_b: bytes):
    """Jitted functions of the free variables ``z`` of one problem structure (compiled once per structure).

    The Jacobians are forward-mode in the free columns only and of the kept
    rows only, each computed once per SciPy call (no full-vector Jacobian
    sliced afterwards).
    """
    import jax

    free = np.frombuffer(free_b, dtype=np.int64)
    eq_rows = np.frombuffer(eq_b, dtype=np.int64)
    in_rows = np.frombuffer(in_b, dtype=np.int64)
    fns = _jax_functions()

    def w_of(z, base, scale):
        return base.at[free].set(z * scale)

    def cost(z, base, scale, data):
        return fns["cost"](w_of(z, base, scale), data)

    def eq(z, base, scale, data):
        return fns["eq"](w_of(z, base, scale), data)[eq_rows]

    def ineq(z, base, scale, data):
        return fns["ineq"](w_of(z, base, scale), data)[in_rows]

    jit = jax.jit
    return {"cost": jit(cost), "grad": jit(jax.grad(cost)), "eq": jit(eq), "eq_jac": jit(jax.jacfwd(eq)),
            "ineq": jit(ineq), "ineq_jac": jit(jax.jacfwd(ineq))}


class _ScipyNLP:
    """The problem on its free variables ``z`` for SciPy (numpy in, numpy out).

    Free: everything except ``x̂_0`` and swing ``(r, f)`` (fixed at the
    measurement, ``r_ref`` and 0).  Forces enter ``z`` divided by
    ``f_s = m‖g‖/4``; the objective is divided by ``max(1, f(seed))`` so that
    absolute tolerances act as relative ones.  Kept rows: all of SPEC §7 except
    the z-row of (25) and (22) at stage 0 for feet already down (redundant);
    inequalities of stance feet only.  Must be used with x64 enabled.
    """

    def __init__(self, problem, guess):
        import jax.numpy as jnp

        d = problem_arrays(problem)
        self.d = d
        T = d["dt"].shape[0]
        self.T = T
        nx = (T + 1) * 12
        self.nx = nx
        contact, link, fixed = d["contact"], d["link"], d["fixed"]
        free_w = np.ones(nx + T * 24, bool)
        base = np.zeros(nx + T * 24)
        free_w[:12] = False
        base[:12] = d["x0"]
        free_w[nx:].reshape(T, 4, 2, 3)[~contact] = False
        base[nx:].reshape(T, 4, 2, 3)[~contact, 0] = d["uref"].reshape(T, 4, 2, 3)[~contact, 0]
        self.free = np.nonzero(free_w)[0]
        self.base = base
        self.fs = float(d["mass"] * np.linalg.norm(d["gravity"]) / 4)
        is_force = np.zeros(nx + T * 24, bool)
        is_force[nx:].reshape(T, 4, 2, 3)[:, :, 1] = True
        self.scale = np.where(is_force[self.free], self.fs, 1.0)
        ground = contact.copy()
        ground[0] &= ~fixed  # (22) at stage 0 repeats the kept foothold's z-row
        cont = np.repeat(link[..., None], 3, axis=-1)
        cont[..., 2] = False  # the z-row of (25) repeats (22) at both stages
        hold = np.repeat(fixed[:, None], 3, axis=-1)
        self.eq_rows = np.nonzero(np.concatenate([np.ones(T * 12, bool), ground.ravel(), cont.ravel(),
                                                  hold.ravel()]))[0]
        self.in_rows = np.nonzero(np.concatenate([np.repeat(contact[..., None], 4, -1).ravel(),
                                                  contact.ravel()]))[0]
        self.n_eq, self.n_in = self.eq_rows.size, self.in_rows.size
        self.data = {k: jnp.asarray(d[k]) for k in ("xd", "uref", "Q", "R", "QT", "dt", "psi_d", "hips",
                                                    "footholds", "mass", "inertia", "gravity", "mu", "lmax")}
        self.data.update(active=jnp.asarray((d["dt"] > 0).astype(np.float64)), force_scale=jnp.asarray(self.fs))
        self.fns = _jax_functions()
        self.zfns = _free_functions(T, self.free.astype(np.int64).tobytes(), self.eq_rows.astype(np.int64).tobytes(),
                                    self.in_rows.astype(np.int64).tobytes())
        self._zargs = (jnp.asarray(base), jnp.asarray(self.scale))
        X0, U0 = _guess(d, problem, guess)
        self.z0 = np.concatenate([X0.ravel(), U0.ravel()])[self.free] / self.scale
        self.cost_scale = 1.0
        self.cost_scale = 1.0 / max(1.0, abs(self.f(self.z0)))

    def w(self, z):
        w = self.base.copy()
        w[self.free] = np.asarray(z) * self.scale
        return w

    def XU(self, z):
        w = self.w(z)
        return w[:self.nx].reshape(self.T + 1, 12).copy(), w[self.nx:].reshape(self.T, 24).copy()

    def _call(self, name, z, *extra):
        return np.asarray(self.fns[name](self.w(z), *extra, self.data))

    def _zcall(self, name, z):
        return np.asarray(self.zfns[name](np.asarray(z, np.float64), *self._zargs, self.data))

    def f(self, z):
        return float(self._zcall("cost", z)) * self.cost_scale

    def grad(self, z):
        return self._zcall("grad", z) * self.cost_scale

    def hess(self, z):
        H = self._call("hess", z)[np.ix_(self.free, self.free)]
        return H * np.outer(self.scale, self.scale) * self.cost_scale

    def eq(self, z):
        return self._zcall("eq", z)

    def eq_jac(self, z):
        return self._zcall("eq_jac", z)

    def eq_hess(self, z, v):
        vf = np.zeros(self.T * 16 + (self.T - 1) * 12 + 12)
        vf[self.eq_rows] = v
        return self._call("eq_hess", z, vf)[np.ix_(self.free, self.free)] * np.outer(self.scale, self.scale)

    def ineq(self, z):
        return self._zcall("ineq", z)

    def ineq_jac(self, z):
        return self._zcall("ineq_jac", z)

    def ineq_hess(self, z, v):
        vf = np.zeros(self.T * 20)
        vf[self.in_rows] = v
        return self._call("ineq_hess", z, vf)[np.ix_(self.free, self.free)] * np.outer(self.scale, self.scale)

    def warm_up(self):
        """Compile (first use per T) before any clock starts."""
        z = self.z0
        for fn in (self.f, self.grad, self.hess, self.eq, self.eq_jac, self.ineq, self.ineq_jac):
            fn(z)
        self.eq_hess(z, np.zeros(self.n_eq))
        self.ineq_hess(z, np.zeros(self.n_in))


def solve_slsqp(problem, guess=None, *, tol: float = 1e-6, maxiter: int = 500) -> PeerResult:
    """Solve with SciPy SLSQP (the paper's fmincon stand-in), redundant rows removed.

    Args:
        problem: a ``jaxmpc.Problem`` (or a dict of its fields), unbatched.
        guess: ``(X, U)``; default the case-D seed.
        tol: SLSQP ``ftol`` on the objective scaled to O(1) at the seed.
        maxiter: iteration cap.

    Returns:
        :class:`PeerResult` (``time_s`` excludes JIT compilation).
    """
    import jax
    from scipy.optimize import minimize

    with jax.enable_x64(True):
        nlp = _ScipyNLP(problem, guess)
        nlp.warm_up()
        cons = [{"type": "eq", "fun": nlp.eq, "jac": nlp.eq_jac}]
        if nlp.n_in:  # SciPy wants c(z) ≥ 0
            cons.append({"type": "ineq", "fun": lambda z: -nlp.ineq(z), "jac": lambda z: -nlp.ineq_jac(z)})
        t0 = time.perf_counter()
        res = minimize(nlp.f, nlp.z0, jac=nlp.grad, method="SLSQP", constraints=cons,
                       options={"ftol": tol, "maxiter": maxiter})
        elapsed = time.perf_counter() - t0
        X, U = nlp.XU(res.x)
    return _result(nlp.d, problem, X, U, res.nit, res.success, elapsed, res.message)


def _kkt_polish(nlp: _ScipyNLP, z, *, tol: float, max_newton: int = 20, max_rounds: int = 8):
    """Newton on the KKT system of the active set, refined until the set is consistent.

    Interior points stop a barrier-width away from the active inequalities;
    this takes the (scaled) problem from such a point to its KKT point to
    round-off.  The active set starts as ``g > −√tol`` and is corrected
    (negative multipliers leave, violated rows join) for a few rounds.

    Returns:
        ``(z, kkt, ok)``: the point, its scaled KKT residual and whether it is
        a KKT point (feasible, multipliers ≥ −tol, residual ≤ tol).
    """
    n_in = nlp.n_in
    g = nlp.ineq(z) if n_in else np.zeros(0)
    active = g > -np.sqrt(tol)
    best = (z, np.inf, False)
    for _ in range(max_rounds):
        zz, lam, kkt = z.copy(), None, np.inf
        for _ in range(max_newton):
            c_eq, J_eq = nlp.eq(zz), nlp.eq_jac(zz)
            if n_in:
                c = np.concatenate([c_eq, nlp.ineq(zz)[active]])
                J = np.concatenate([J_eq, nlp.ineq_jac(zz)[active]])
            else:
                c, J = c_eq, J_eq
            grad = nlp.grad(zz)
            if lam is None:  # least-squares multipliers at the start point
                lam = np.linalg.lstsq(J.T, -grad, rcond=None)[0]
            H = nlp.hess(zz) + nlp.eq_hess(zz, lam[:nlp.n_eq])
            if n_in:
                v_in = np.zeros(n_in)
                v_in[active] = lam[nlp.n_eq:]
                H = H + nlp.ineq_hess(zz, v_in)
            r_dual = grad + J.T @ lam
            kkt = max(np.abs(r_dual).max(initial=0.0), np.abs(c).max(initial=0.0))
            if kkt <= 1e-13 or not np.isfinite(kkt):
                break
            K = np.block([[H, J.T], [J, np.zeros((J.shape[0], J.shape[0]))]])
            step = np.linalg.lstsq(K, -np.concatenate([r_dual, c]), rcond=None)[0]
            zz = zz + step[:zz.size]
            lam = lam + step[zz.size:]
        if not np.isfinite(kkt):
            break
        g_all = nlp.ineq(zz) if n_in else np.zeros(0)
        idx = np.nonzero(active)[0]
        negative = idx[lam[nlp.n_eq:] < -tol]
        violated = np.nonzero(~active & (g_all > tol))[0]
        ok = bool(kkt <= tol and negative.size == 0 and violated.size == 0)
        if ok or kkt < best[1]:
            best = (zz, kkt, ok)
        if ok:
            break
        active = active.copy()
        if negative.size:  # one change per round, the worst first (classical active set)
            active[idx[np.argmin(lam[nlp.n_eq:])]] = False
        if violated.size:
            active[violated[np.argmax(g_all[violated])]] = True
    return best


def solve_trust_constr(problem, guess=None, *, tol: float = 1e-8, maxiter: int = 1000,
                       initial_barrier: float = 1e-3, polish: bool = True, inner_tol: float = 1e-6) -> PeerResult:
    """Solve with SciPy ``trust-constr`` (interior point), exact JAX Hessians, then a KKT polish.

    The NLP is the one of :func:`solve_slsqp` (free variables, redundant rows
    removed), with sparse constraint Jacobians (SciPy's augmented-system
    projections).  ``trust-constr`` alone is slow to finish on these problems
    (on some its barrier steps stall near optimality 1e-7 for thousands of
    iterations), so it runs to ``inner_tol`` and a Newton polish on the KKT
    system of the active set (:func:`_kkt_polish`) takes the point to round-off.

    Args:
        problem: a ``jaxmpc.Problem`` (or a dict of its fields), unbatched.
        guess: ``(X, U)``; default the case-D seed.  An interior point does not
            profit from a start on the boundary (e.g. another solver's solution).
        tol: KKT tolerance of the result (objective scaled to O(1) at the seed,
            friction rows in units of f_s, reach in ≈ m).
        maxiter: iteration cap of ``trust-constr``.
        initial_barrier: its ``initial_barrier_parameter``; 1e-3 converged on
            every perturbed problem tried, SciPy's default 0.1 often did not.
        polish: run the KKT polish (``success`` then means it verified a KKT point).
        inner_tol: ``gtol``/``xtol``/``barrier_tol`` of ``trust-constr`` before the
            polish (1e-4 leaves some points too far for the active set to be read).

    Returns:
        :class:`PeerResult` (``time_s`` excludes JIT compilation and includes
        the polish).
    """
    import jax
    import scipy.sparse as sps
    from scipy.optimize import NonlinearConstraint, minimize

    with jax.enable_x64(True):
        nlp = _ScipyNLP(problem, guess)
        nlp.warm_up()
        cons = [NonlinearConstraint(nlp.eq, 0.0, 0.0, jac=lambda z: sps.csr_matrix(nlp.eq_jac(z)),
                                    hess=nlp.eq_hess)]
        if nlp.n_in:
            cons.append(NonlinearConstraint(nlp.ineq, -np.inf, 0.0, jac=lambda z: sps.csr_matrix(nlp.ineq_jac(z)),
                                            hess=nlp.ineq_hess))
        inner = max(tol, inner_tol) if polish else tol
        t0 = time.perf_counter()
        res = minimize(nlp.f, nlp.z0, jac=nlp.grad, hess=nlp.hess, method="trust-constr", constraints=cons,
                       options={"gtol": inner, "xtol": inner, "barrier_tol": inner, "maxiter": maxiter,
                                "initial_barrier_parameter": initial_barrier, "verbose": 0})
        z, message, success = res.x, str(res.message), bool(res.success)
        if polish:
            zp, kkt, ok = _kkt_polish(nlp, res.x, tol=tol)
            success = ok
            if ok:
                z = zp
                message = f"{message}; KKT polish to {kkt:.1e}"
            else:
                message = f"{message}; KKT polish failed (best residual {kkt:.1e})"
        elapsed = time.perf_counter() - t0
        X, U = nlp.XU(z)
    return _result(nlp.d, problem, X, U, res.nit, success, elapsed, message)


# ---------------------------------------------------------------------------
# Worker for multi-process IPOPT timings (used by benchmarks/solve.py)
# ---------------------------------------------------------------------------


def ipopt_worker(core: int | None, problems: list[dict], conn, tol: float = 1e-6, repeats: int = 1) -> None:
    """Solve ``problems`` (dicts of numpy fields) with IPOPT in this process, pinned to ``core``.

    Builds (and warms) the NLPs first, waits for ``"go"`` on ``conn``, solves
    the list ``repeats`` times, then sends ``(wall_s of all passes,
    [(objective, iterations, success, time_s, X, U), ...])`` (rows of the last pass).
    """
    import os

    if core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    for p in problems:  # build every structure before the clock starts
        ipopt_solver(p, tol=tol)
    solve_ipopt(problems[0], tol=tol)
    conn.send("ready")
    conn.recv()
    t0 = time.perf_counter()
    for _ in range(max(1, repeats)):
        rows = []
        for p in problems:
            r = solve_ipopt(p, tol=tol)
            rows.append((r.objective, r.iterations, r.success, r.time_s, r.X, r.U))
    conn.send((time.perf_counter() - t0, rows))
    conn.close()


def ipopt_worker_repeats(core: int | None, problems: list[dict], repeats: int, conn) -> None:
    """:func:`ipopt_worker` with ``repeats`` passes (argument order of ``benchmarks.solve.run_pinned``)."""
    ipopt_worker(core, problems, conn, repeats=repeats)
