r"""``bilevel bench --core``: the cone-program core on random sparse programs.

Random feasible programs with a known primal-dual solution (the construction of
``tests/programs.py``, sparse): ``n`` variables, ``n // 10`` zero rows, ``n`` orthant rows
(30% active), ``n // 3`` SOC(3) blocks (a third each strictly inside, at the apex, on the
boundary), a sparse positive definite ``P`` and a sparse ``A`` (about 3 entries per row,
plus one entry per active row on distinct columns so that the active rows have full rank).
Per size, medians in ms of: Clarabel called directly on the CSC data (``clarabel_ms``),
:func:`bilevel.solve` (Clarabel, then refinement; ``solve_ms``, on a new program object
with the same arrays per call, so that conversions kept on a program are paid), one
derivative direction and one adjoint on the factorization (``derivative_ms``,
``adjoint_ms``: the factorization is counted once in ``factor_ms``, then each direction
costs a solve), the refined residual,
the error against the known solution, and which linear-algebra path was taken. Each median
is over at least ``repeats`` calls and at least ``MIN_MEASURE_S`` seconds of them (up to
``MAX_REPEATS``). The scaling exponents are least-squares slopes of log time against log n.

``bilevel bench --kernels`` times the lower level of the box task per call, compiled
kernels against the plain numpy reference and against Clarabel alone (:func:`run_kernels`).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from bilevel.cone_program import ConeProgram

DEFAULT_SIZES = (10, 30, 100, 300, 1000, 3000, 5000)


@dataclass
class SparseKnownProgram:
    program: ConeProgram
    x: np.ndarray
    s: np.ndarray
    z: np.ndarray


def random_sparse_program(n: int, seed: int = 0) -> SparseKnownProgram:
    """A sparse random program with known solution (see the module docstring)."""
    rng = np.random.default_rng(seed)
    n_zero, n_nonneg, n_soc = max(1, n // 10), n, max(1, n // 3)
    s_parts, z_parts, cones, active = [], [], [], []
    row = 0
    s_parts.append(np.zeros(n_zero))
    z_parts.append(rng.normal(size=n_zero))
    cones.append(("zero", n_zero))
    active += list(range(n_zero))
    row = n_zero
    on = rng.random(n_nonneg) < 0.3
    s = np.where(on, 0.0, rng.uniform(0.5, 2.0, n_nonneg))
    z = np.where(on, rng.uniform(0.5, 2.0, n_nonneg), 0.0)
    s_parts.append(s)
    z_parts.append(z)
    cones.append(("nonneg", n_nonneg))
    active += list(row + np.flatnonzero(on))
    row += n_nonneg
    for k in range(n_soc):
        u = rng.normal(size=2)
        u /= np.linalg.norm(u)
        kind = k % 3
        if kind == 0:  # s interior, z = 0
            sb, zb = np.concatenate([[2.0], 0.5 * u]), np.zeros(3)
        elif kind == 1:  # apex: s = 0, z interior
            sb, zb = np.zeros(3), np.concatenate([[2.0], 0.5 * u])
            active += [row, row + 1, row + 2]
        else:  # both on the boundary
            a, b = rng.uniform(0.5, 2.0, 2)
            sb, zb = a * np.concatenate([[1.0], u]), b * np.concatenate([[1.0], -u])
            active.append(row)
        s_parts.append(sb)
        z_parts.append(zb)
        cones.append(("soc", 3))
        row += 3
    m = row
    s, z = np.concatenate(s_parts), np.concatenate(z_parts)
    B = sp.random(n, n, density=min(1.0, 2.0 / n), random_state=rng, format="csc")
    P = (B @ B.T + 0.1 * sp.identity(n)).tocsc()
    A = sp.random(m, n, density=min(1.0, 3.0 / n), random_state=rng, format="lil")
    cols = rng.permutation(n)[: len(active)]
    for r, c in zip(active, cols):
        A[r, c] = 1.0 + abs(rng.normal())
    A = A.tocsc()
    x = rng.normal(size=n)
    b = A @ x + s
    q = -(P @ x) - A.T @ z
    return SparseKnownProgram(ConeProgram(P, q, A, b, cones), x, s, z)


#: Each timing repeats until it has run for at least this long (seconds), up to
#: ``MAX_REPEATS`` calls: three calls of a 0.1 ms solve measure the machine's noise.
MIN_MEASURE_S = 0.5
MAX_REPEATS = 1000


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm: the first call loads (or compiles) the kernels, reported separately
    t0 = time.perf_counter()
    fn()
    once = max(time.perf_counter() - t0, 1e-9)
    repeats = max(repeats, min(MAX_REPEATS, int(MIN_MEASURE_S / once)))
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(samples)


def _clarabel_direct(program: ConeProgram):
    import clarabel

    P = sp.triu(sp.csc_matrix(program.P), format="csc")
    A = sp.csc_matrix(program.A)
    cones = [clarabel.ZeroConeT(c.dim) if c.kind == "zero"
             else clarabel.NonnegativeConeT(c.dim) if c.kind == "nonneg"
             else clarabel.SecondOrderConeT(c.dim) for c in program.cones]
    settings = clarabel.DefaultSettings()
    settings.verbose = False

    def run():
        return clarabel.DefaultSolver(P, program.q, A, program.b, cones, settings).solve()

    return run


def _fresh(program: ConeProgram) -> ConeProgram:
    """The same data as a new program object, so that what a program keeps after its first
    solve (converted matrices) is paid on every timed call, as by a one-shot user."""
    return ConeProgram(program.P, program.q, program.A, program.b, program.cones,
                       structure=program.structure, validate=False)


def measure(n: int, seed: int = 0, repeats: int = 3) -> dict[str, Any]:
    """One row of the core bench: timings and accuracy at size ``n``."""
    import bilevel
    from bilevel import sensitivity

    kp = random_sparse_program(n, seed)
    program = kp.program
    clarabel_ms = _median_ms(_clarabel_direct(program), repeats)
    sol = bilevel.solve(program)
    solve_ms = _median_ms(lambda: bilevel.solve(_fresh(program)), repeats)
    rng = np.random.default_rng(seed)
    dq, db = rng.normal(size=(program.n, 1)), rng.normal(size=(program.m, 1))
    gx = rng.normal(size=program.n)
    system = sensitivity.KKTSystem(program, sol.x, sol.s, sol.z)
    factor_ms = _median_ms(
        lambda: sensitivity.KKTSystem(_fresh(program), sol.x, sol.s, sol.z), repeats)
    derivative_ms = _median_ms(lambda: system.jacobian(dq=dq, db=db), repeats)
    adjoint_ms = _median_ms(lambda: system.adjoint(gx=gx), repeats)
    return {
        "n": n, "m": program.m, "nnz_P": int(sp.csc_matrix(program.P).nnz),
        "nnz_A": int(sp.csc_matrix(program.A).nnz), "path": system.path,
        "status": sol.status.value, "kkt_residual": sol.kkt_residual,
        "error_vs_known": float(np.abs(sol.x - kp.x).max()),
        "refine_steps": sol.refine_steps, "degenerate": system.degenerate,
        "clarabel_ms": clarabel_ms, "solve_ms": solve_ms, "factor_ms": factor_ms,
        "derivative_ms": derivative_ms, "adjoint_ms": adjoint_ms,
        "solve_over_clarabel": solve_ms / clarabel_ms,
        "derivative_over_clarabel": (factor_ms + derivative_ms) / clarabel_ms,
    }


def run_core(sizes: tuple[int, ...] = DEFAULT_SIZES, repeats: int = 3,
             seed: int = 0) -> dict[str, Any]:
    """Time the core per size (see the module docstring)."""
    rows = [measure(n, seed, repeats if n <= 1000 else max(1, repeats // 3)) for n in sizes]
    exponents = {}
    ns = np.log([r["n"] for r in rows])
    for key in ("clarabel_ms", "solve_ms", "factor_ms", "derivative_ms", "adjoint_ms"):
        if len(rows) >= 2:
            exponents[key] = float(np.polyfit(ns, np.log([r[key] for r in rows]), 1)[0])
    return {"rows": rows, "scaling_exponents": exponents, "repeats": repeats, "seed": seed}


def format_core(result: dict[str, Any]) -> str:
    lines = [f"{'n':>6} {'m':>6} {'path':>8} {'Clarabel':>9} {'solve':>9} {'x':>5} "
             f"{'factor':>8} {'1 dir':>8} {'adjoint':>8} {'residual':>9} {'err':>8}  (ms)"]
    for r in result["rows"]:
        lines.append(
            f"{r['n']:6d} {r['m']:6d} {r['path']:>8} {r['clarabel_ms']:9.2f} {r['solve_ms']:9.2f}"
            f" {r['solve_over_clarabel']:5.2f} {r['factor_ms']:8.2f} {r['derivative_ms']:8.3f}"
            f" {r['adjoint_ms']:8.3f} {r['kkt_residual']:9.1e} {r['error_vs_known']:8.1e}")
    exps = ", ".join(f"{k} {v:.2f}" for k, v in result["scaling_exponents"].items())
    lines.append(f"scaling exponents (log t / log n): {exps}")
    return "\n".join(lines)


KERNEL_MODELS = (("point", None), ("fdlc", 2), ("fdlc", 8), ("fdlc", 32))
KERNEL_BACKENDS = ("proxsuite", "qpsolvers:osqp", "qpsolvers:daqp", "qpsolvers:proxqp")


def run_kernels(repeats: int = 300) -> dict[str, Any]:
    """Per-call medians in us on box step programs (a state 3 steps into a push).

    ``bare_clarabel_us``: a fresh ``clarabel.DefaultSolver`` from ready CSC matrices, solved;
    ``clarabel_update_solve_us``: ``update`` + ``solve`` on a kept solver; then for the
    compiled kernels and the plain numpy code: ``solve_with_us`` (the backend's solve,
    refinement, the Solution), ``refine_us`` (from Clarabel's point), ``central_point_us``
    (kappa = 1e-5), ``kkt_factor_us`` (KKTSystem at that point), ``kkt_solve_us`` (all
    ``p = nx + nu`` directions), ``step_us`` and ``step_jacobians_us`` (``dyn.step``, then
    ``dyn.jacobians`` at kappa = 1e-5; the task's assembly and data derivatives included);
    and ``solve_with`` for the other backends (compiled and plain refinement).
    """
    import clarabel

    import bilevel
    from bilevel import sensitivity
    from bilevel.solvers import make_backend, solve_with

    def med(fn, reps=repeats):
        fn()
        samples = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            samples.append(time.perf_counter() - t0)
        return 1e6 * statistics.median(samples)

    out: dict[str, Any] = {}
    for model, n_points in KERNEL_MODELS:
        cfg: dict[str, Any] = {"contact_model": {"name": model}}
        if n_points:
            cfg["contact_model"]["n_points"] = n_points
        dyn = bilevel.make_dynamics(cfg)
        u = np.tile([5.0, 1.0], dyn.n_points)
        x = dyn.x0
        for _ in range(3):
            x = dyn.step(x, u)
        prog = dyn.program(x, u)
        P, A = prog.dense()
        cones = [clarabel.NonnegativeConeT(c.dim) if c.kind == "nonneg"
                 else clarabel.ZeroConeT(c.dim) if c.kind == "zero"
                 else clarabel.SecondOrderConeT(c.dim) for c in prog.cones]
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        Pc, Ac = sp.csc_matrix(np.triu(P)), sp.csc_matrix(A)
        row: dict[str, Any] = {"n": prog.n, "m": prog.m, "p": dyn.nx + dyn.nu}
        row["bare_clarabel_us"] = med(lambda: clarabel.DefaultSolver(
            Pc, prog.q, Ac, prog.b, cones, settings).solve())  # noqa: B023
        settings.presolve_enable = False
        kept = clarabel.DefaultSolver(Pc, prog.q, Ac, prog.b, cones, settings)

        def update_solve(kept=kept, Pc=Pc, Ac=Ac, prog=prog):
            kept.update(P=Pc.data, q=prog.q, A=Ac.data, b=prog.b)
            kept.solve()

        row["clarabel_update_solve_us"] = med(update_solve)
        backend = make_backend("clarabel")
        raw = backend.solve_raw(prog)
        sol = solve_with(backend, prog, "clarabel")
        rng = np.random.default_rng(0)
        rx, rb = rng.normal(size=(prog.n, row["p"])), rng.normal(size=(prog.m, row["p"]))
        for mode in ("compiled", "plain"):
            with sensitivity.use_compiled(mode == "compiled"):
                point = sensitivity.central_point(prog, sol.x, sol.s, sol.z, 1e-5)[:3]
                system = sensitivity.KKTSystem(prog, *point)

                def step(dyn=dyn, x=x, u=u):
                    dyn.clear_cache()
                    dyn.step(x, u)

                def step_jacobians(dyn=dyn, x=x, u=u):
                    dyn.clear_cache()
                    dyn.step(x, u)
                    dyn.jacobians(x, u, kappa=1e-5)

                row[mode] = {
                    "solve_with_us": med(lambda: solve_with(backend, prog, "clarabel")),  # noqa: B023
                    "refine_us": med(lambda: sensitivity.refine(prog, raw.x, raw.s, raw.z)),  # noqa: B023
                    "central_point_us": med(lambda: sensitivity.central_point(  # noqa: B023
                        prog, sol.x, sol.s, sol.z, 1e-5)),  # noqa: B023
                    "kkt_factor_us": med(lambda: sensitivity.KKTSystem(prog, *point)),  # noqa: B023
                    "kkt_solve_us": med(lambda: system.solve_reduced(rx, rb)),  # noqa: B023
                    "step_us": med(step),
                    "step_jacobians_us": med(step_jacobians, max(20, repeats // 3)),
                }
        row["backends"] = {}
        for name in KERNEL_BACKENDS:
            try:
                other = make_backend(name)
            except Exception as exc:  # not installed: say so
                row["backends"][name] = {"error": str(exc)}
                continue
            entry = {}
            for mode in ("compiled", "plain"):
                with sensitivity.use_compiled(mode == "compiled"):
                    entry[f"solve_with_{mode}_us"] = med(
                        lambda other=other, name=name, prog=prog: solve_with(other, prog, name))
            row["backends"][name] = entry
        out[f"{model}{n_points or ''}"] = row
    return out


def format_kernels(result: dict[str, Any]) -> str:
    keys = ("solve_with_us", "refine_us", "central_point_us", "kkt_factor_us",
            "kkt_solve_us", "step_us", "step_jacobians_us")
    lines = [f"{'program':<8} {'n,m,p':>10} {'bare':>6} {'upd+sol':>7} {'path':>8} "
             + " ".join(f"{k[:-3]:>15}" for k in keys) + "  (us)"]
    for name, row in result.items():
        for mode in ("compiled", "plain"):
            lines.append(
                f"{name:<8} {row['n']:>3},{row['m']:>3},{row['p']:>3} "
                f"{row['bare_clarabel_us']:6.0f} {row['clarabel_update_solve_us']:7.0f} "
                f"{mode:>8} " + " ".join(f"{row[mode][k]:15.0f}" for k in keys))
    for name, row in result.items():
        for backend, entry in row.get("backends", {}).items():
            if "error" in entry:
                lines.append(f"{name:<8} {backend:<18} {entry['error']}")
            else:
                lines.append(f"{name:<8} {backend:<18} solve_with compiled "
                             f"{entry['solve_with_compiled_us']:7.0f}  plain "
                             f"{entry['solve_with_plain_us']:7.0f}")
    return "\n".join(lines)
