"""``bilevel bench``: lower-level step and Jacobian timings, and iLQR solve times, per backend.

All numbers are medians over repetitions, in one process, on the same box-task step
programs: the states and controls along a solved 20 degree trajectory of each contact
model. Reported per contact model:

- ``bare_clarabel_us``: assembling the step's program, converting it to Clarabel's CSC
  input and solving it with a fresh Clarabel solver (no refinement, no derivative);
- per backend ``step_us`` (``dynamics.step``: assembly, solve, refinement) and
  ``step_jacobians_us`` (step plus ``A, B`` at ``kappa = 1e-5``, the central-path point
  included) and ``step_jacobians_exact_us`` (``kappa = 0``);
- ``reference_step_jacobians_us``: the same step and its derivative along every state and
  control direction through diffcp (dense mode, Clarabel inside; what cvxpylayers runs
  underneath). diffcp's dense mode takes no quadratic term, so the program goes in as its
  epigraph SOCP and the ``dP`` directions (FDLC springs) are left out: a lower bound on
  that path's cost.

and per backend ``ilqr_s`` and ``lower_level_solves`` for the fdlc 20 degree solve.
"""

from __future__ import annotations

import argparse
import statistics
import time
from datetime import date
from typing import Any

import numpy as np

from bilevel import io as bio

DEFAULT_BACKENDS = ("clarabel", "proxsuite", "qpsolvers:osqp", "qpsolvers:daqp",
                    "qpsolvers:proxqp", "cvxpy:CLARABEL")
SLOW_BACKENDS = ("cvxpy",)  # no iLQR solve: thousands of cvxpy solves take minutes


def _median_us(fn, repeats: int) -> float:
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(samples)


def _trajectory(model: str, quick: bool) -> tuple[Any, list[tuple[np.ndarray, np.ndarray]]]:
    from bilevel.study import plan_runs, run_one

    cfg = {"study": {"goals_deg": [20.0], "contact_models": [model]}}
    if quick:
        cfg["optimizer"] = {"max_iterations": 5}
    spec = plan_runs(cfg)[0]
    _, arrays, _ = run_one(spec)
    states, controls = arrays["states"], arrays["controls"]
    picks = np.linspace(0, len(controls) - 1, 3 if quick else 8).round().astype(int)
    return spec, [(states[t], controls[t]) for t in picks]


def _bare_clarabel(program) -> None:
    import clarabel
    import scipy.sparse as sp

    P, A = program.dense()
    cones = [clarabel.NonnegativeConeT(c.dim) if c.kind == "nonneg"
             else clarabel.SecondOrderConeT(c.dim) if c.kind == "soc"
             else clarabel.ZeroConeT(c.dim) for c in program.cones]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    solver = clarabel.DefaultSolver(sp.csc_matrix(np.triu(P)), program.q, sp.csc_matrix(A),
                                    program.b, cones, settings)
    solver.solve()


def _reference(dynamics, x, u):
    """Step + derivative along all (x, u) directions through diffcp; returns a callable."""
    import diffcp
    import scipy.sparse as sp

    program = dynamics.program(x, u)
    P, A = program.dense()
    n, m = program.n, program.m
    evals, evecs = np.linalg.eigh(P)
    F = (evecs * np.sqrt(np.clip(evals, 0, None))).T  # P = F'F
    A_ep = np.zeros((m + n + 2, n + 1))
    b_ep = np.zeros(m + n + 2)
    A_ep[:m, :n], b_ep[:m] = A, program.b
    A_ep[m, n], b_ep[m] = -0.5, 0.5
    A_ep[m + 1 : m + 1 + n, :n] = -F / np.sqrt(2)
    A_ep[m + 1 + n, n], b_ep[m + 1 + n] = -0.5, -0.5
    c = np.concatenate([program.q, [1.0]])
    layout = program.layout
    cones = {"z": len(layout.zero), "l": len(layout.nonneg),
             "q": [idx.shape[1] for idx in layout.soc.values() for _ in idx] + [n + 2]}
    # data directions of q, A, b (analytic, from the dynamics), one per state/control entry
    eps = 1e-7
    directions = []
    for j in range(dynamics.nx + dynamics.nu):
        d = np.zeros(dynamics.nx + dynamics.nu)
        d[j] = eps
        plus = dynamics.program(x + d[: dynamics.nx], u + d[dynamics.nx :])
        pa, pb = plus.dense()[1], plus.b
        dA = np.zeros_like(A_ep)
        dA[:m, :n] = (pa - A) / eps
        db = np.zeros_like(b_ep)
        db[:m] = (pb - program.b) / eps
        dc = np.concatenate([(plus.q - program.q) / eps, [0.0]])
        directions.append((sp.csc_matrix(dA), db, dc))

    def run():
        _, _, _, derivative, _ = diffcp.solve_and_derivative(
            sp.csc_matrix(A_ep), b_ep, c, cones, solve_method="Clarabel", mode="dense")
        for dA, db, dc in directions:
            derivative(dA, db, dc)

    return run


def _step_table(model: str, backends: list[str], quick: bool) -> dict[str, Any]:
    from bilevel.dynamics import make_dynamics

    spec, points = _trajectory(model, quick)
    repeats = 20 if quick else 200
    out: dict[str, Any] = {"states": len(points), "repeats": repeats}
    base = make_dynamics(spec.config)

    def bare(x, u):
        base.clear_cache()
        _bare_clarabel(base.program(x, u))

    out["bare_clarabel_us"] = statistics.median(
        _median_us(lambda x=x, u=u: bare(x, u), repeats) for x, u in points)
    per_backend: dict[str, Any] = {}
    for name in backends:
        data = spec.config.to_dict()
        data["solver"]["name"] = name
        try:
            dyn = make_dynamics(data)
        except Exception as exc:  # not installed or unknown: say so in the output
            per_backend[name] = {"error": str(exc)}
            continue

        def fresh_step(x, u, dyn=dyn):
            dyn.clear_cache()
            dyn.step(x, u)

        def fresh_jac(x, u, kappa, dyn=dyn):
            dyn.clear_cache()
            dyn.step(x, u)
            dyn.jacobians(x, u, kappa=kappa)

        reps = max(5, repeats // 10) if name.startswith(SLOW_BACKENDS) else repeats
        per_backend[name] = {
            "step_us": statistics.median(
                _median_us(lambda x=x, u=u: fresh_step(x, u), reps) for x, u in points),
            "step_jacobians_us": statistics.median(
                _median_us(lambda x=x, u=u: fresh_jac(x, u, 1e-5), reps) for x, u in points),
            "step_jacobians_exact_us": statistics.median(
                _median_us(lambda x=x, u=u: fresh_jac(x, u, 0.0), reps) for x, u in points),
        }
    out["backends"] = per_backend
    try:
        ref_reps = max(5, repeats // 20)
        out["reference_step_jacobians_us"] = statistics.median(
            _median_us(_reference(base, x, u), ref_reps) for x, u in points)
        out["reference"] = "diffcp dense mode (Clarabel), epigraph SOCP, no dP directions"
    except ImportError:
        out["reference_step_jacobians_us"] = None
        out["reference"] = "diffcp not installed"
    return out


def _ilqr_table(backends: list[str], quick: bool) -> dict[str, Any]:
    from bilevel.study import plan_runs, run_one

    out: dict[str, Any] = {"run": "fdlc2_goal20"}
    for name in backends:
        if name.startswith(SLOW_BACKENDS):
            out[name] = {"skipped": "reference backend, too slow for an iLQR solve"}
            continue
        cfg: dict[str, Any] = {"study": {"goals_deg": [20.0], "contact_models": ["fdlc"]},
                               "solver": {"name": name}}
        if quick:
            cfg["optimizer"] = {"max_iterations": 5}
        try:
            spec = plan_runs(cfg)[0]
            row, _, _ = run_one(spec)
        except Exception as exc:
            out[name] = {"error": str(exc)}
            continue
        out[name] = {"ilqr_s": row["wall_time_s"], "lower_level_solves": row["lower_level_solves"],
                     "final_error_deg": row["final_error_deg"], "iterations": row["iterations"]}
    return out


def run_bench(backends: list[str], quick: bool = False, ilqr: bool = True) -> dict[str, Any]:
    from bilevel.solvers import available_solvers
    from bilevel.study import environment

    installed = set(available_solvers())
    chosen = [b for b in backends if b.partition(":")[0] in installed]
    versions, machine = environment()
    for pkg in ("proxsuite", "qpsolvers", "osqp", "daqp", "cvxpy", "diffcp"):
        try:
            from importlib import metadata

            versions[pkg] = metadata.version(pkg)
        except Exception:
            continue
    result: dict[str, Any] = {
        "date": date.today().isoformat(),
        "quick": quick,
        "step": {model: _step_table(model, chosen, quick) for model in ("point", "fdlc")},
        "ilqr": _ilqr_table(chosen, quick) if ilqr else {},
        "versions": versions,
        "machine": machine,
    }
    return result


def format_table(result: dict[str, Any]) -> str:
    lines = []
    for model, table in result["step"].items():
        bare = table["bare_clarabel_us"]
        ref = table.get("reference_step_jacobians_us")
        lines.append(f"{model}: bare Clarabel {bare:.0f} us; reference (diffcp) step+jacobians "
                     + (f"{ref:.0f} us" if ref else "n/a"))
        lines.append(f"  {'backend':<18} {'step us':>9} {'step+jac us':>12} {'exact us':>9}"
                     f" {'x bare':>7} {'ref / ours':>10}")
        for name, row in table["backends"].items():
            if "error" in row:
                lines.append(f"  {name:<18} {row['error']}")
                continue
            ratio = row["step_jacobians_us"] / bare
            speedup = (ref / row["step_jacobians_us"]) if ref else float("nan")
            lines.append(f"  {name:<18} {row['step_us']:9.0f} {row['step_jacobians_us']:12.0f}"
                         f" {row['step_jacobians_exact_us']:9.0f} {ratio:7.1f} {speedup:10.1f}")
    if result["ilqr"]:
        lines.append("iLQR fdlc 20 deg:")
        for name, row in result["ilqr"].items():
            if name == "run":
                continue
            if "ilqr_s" in row:
                lines.append(f"  {name:<18} {row['ilqr_s']:7.2f} s  {row['lower_level_solves']:6d}"
                             f" solves  error {row['final_error_deg']:+.4f} deg")
            else:
                lines.append(f"  {name:<18} {row.get('skipped') or row.get('error')}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    parser.add_argument("--core", action="store_true",
                        help="the cone-program core on random sparse programs instead "
                             "(bilevel.core_bench), with --sizes")
    parser.add_argument("--sizes", default="10,30,100,300,1000,3000,5000",
                        help="comma-separated n for --core (default: %(default)s)")
    parser.add_argument("--kernels", action="store_true",
                        help="per-call lower-level timings on box programs instead: "
                             "compiled kernels, plain numpy, Clarabel alone")
    parser.add_argument("--test-set", metavar="DIR",
                        help="run the core on the Maros-Meszaros .mat files in DIR instead")
    parser.add_argument("--max-nnz", type=int, default=200_000,
                        help="--test-set: skip problems with more nonzeros (default: %(default)s)")
    parser.add_argument("--time-limit", type=int, default=300,
                        help="--test-set: seconds per problem (default: %(default)s)")
    parser.add_argument("--quick", action="store_true", help="few states and repetitions")
    parser.add_argument("--backends", default=None,
                        help="comma-separated solver names, each must be installed (default: "
                        f"those of {','.join(DEFAULT_BACKENDS)} that are installed)")
    parser.add_argument("--no-ilqr", action="store_true", help="skip the iLQR solves")


def _chosen_backends(text: str | None) -> list[str]:
    """The backends to time: every name given must be installed (checked by making it)."""
    from bilevel.errors import InvalidInputError
    from bilevel.solvers import make_backend

    if text is None:
        return list(DEFAULT_BACKENDS)  # run_bench leaves out the ones not installed
    names = [b.strip() for b in text.split(",") if b.strip()]
    if not names:
        raise InvalidInputError("--backends", "give at least one solver name")
    for name in names:
        make_backend(name)  # SolverNotFound names the installed ones
    return names


def _run_other(args: argparse.Namespace) -> dict[str, Any] | None:
    """``--core``, ``--kernels`` or ``--test-set``: run it, print its table, return it."""
    from bilevel import core_bench

    if args.core:
        try:
            sizes = tuple(int(s) for s in args.sizes.split(",") if s.strip())
        except ValueError:
            from bilevel.errors import InvalidInputError

            raise InvalidInputError("--sizes", f"must be comma-separated integers, "
                                    f"got {args.sizes!r}") from None
        result = core_bench.run_core(sizes, repeats=1 if args.quick else 3)
        print(core_bench.format_core(result))
        return result
    if args.kernels:
        result = core_bench.run_kernels(repeats=30 if args.quick else 300)
        print(core_bench.format_kernels(result))
        return result
    if args.test_set:
        from bilevel import testset

        result = testset.run_test_set(args.test_set, max_nnz=args.max_nnz,
                                      time_limit=args.time_limit)
        for key, value in result["summary"].items():
            print(f"{key}: {value}")
        return result
    return None


def run(args: argparse.Namespace) -> int:
    other = _run_other(args)
    if other is not None:
        other.update({"date": date.today().isoformat(), "quick": args.quick})
        if args.json:
            bio.write_json(args.json, other)
            print(f"wrote {args.json}")
        return 0
    backends = _chosen_backends(args.backends)
    result = run_bench(backends, quick=args.quick, ilqr=not args.no_ilqr)
    print(format_table(result))
    if args.json:
        bio.write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0

