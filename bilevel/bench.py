"""``bilevel bench``: lower-level step and Jacobian timings, and plan times, per backend.

All numbers are medians over repetitions, in one process, on the box-task step programs at
states and controls along a solved 20 degree trajectory of each contact model. Compiled
kernels are warmed up before anything is timed (their one-time compilation is reported
separately, ``first_call``). Per contact model (point, FDLC N = 2):

- ``bare_clarabel_us``: Clarabel alone: a ``clarabel.DefaultSolver`` built from the step's
  already-assembled CSC matrices and solved (no assembly of ours, no refinement);
- ``clarabel_update_solve_us``: ``update`` + ``solve`` on a kept Clarabel solver;
- ``assembly_bare_clarabel_us``: our assembly of the program, its CSC conversion and a
  fresh Clarabel solve (what this bench called "bare Clarabel" before);
- per backend and per pusher contact law (``anitescu``: one program per step; ``coulomb``,
  the default: the fixed point of 1-4 programs), ``step_us`` (``dynamics.step`` on a state
  not seen before, caches cleared: assembly, solves, refinement), ``rollout_step_us``
  (a state not seen before whose control is 0.1% from the one solved last at the same time
  index, as in a line-search rollout: warm starts apply), ``programs_per_step`` and
  ``backend_calls_per_step`` (programs the backend solved; the rest took warm-started
  Newton steps), the same two for the rollout step, ``step_jacobians_us`` (step plus ``A, B``
  at ``kappa = 1e-5``, the central-path point included), ``step_jacobians_exact_us``
  (``kappa = 0``), and their ratios to ``bare_clarabel_us``;
- ``reference_step_jacobians_us``: the step and its derivative along every state and
  control direction through diffcp (dense mode, Clarabel inside; what cvxpylayers runs
  underneath), on the epigraph SOCP without the ``dP`` directions: a lower bound on that
  path's cost.

Then: ``ilqr``, per backend, the FDLC 20-degree plan's wall time (``ilqr_s``) and
``lower_level_solves`` with the default (Coulomb) contact and, for Clarabel, with
Anitescu's cone throughout, and ``ilqr.profile``, where the Clarabel plan's time goes
(:func:`plan_profile`); ``point_count``, step + ``A, B`` for FDLC with N = 2, 4, 8, 16,
32 points; ``horizon``, the FDLC 20-degree plan for T = 26, 52, 104 (time, solves,
iterations, time per iteration and step).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import functools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import date
from typing import Any

import numpy as np

from bilevel import io as bio

DEFAULT_BACKENDS = ("clarabel", "proxsuite", "qpsolvers:osqp", "qpsolvers:daqp",
                    "qpsolvers:proxqp", "cvxpy:CLARABEL")
SLOW_BACKENDS = ("cvxpy",)  # no plan: thousands of cvxpy solves take minutes
CONTACT_LAWS = ("coulomb", "anitescu")
POINT_COUNTS = (2, 4, 8, 16, 32)
HORIZONS = (26, 52, 104)


def _median_us(fn, repeats: int) -> float:
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(samples)


def _trajectory(model: str, quick: bool, n_points: int | None = None
                ) -> tuple[Any, list[tuple[np.ndarray, np.ndarray]]]:
    from bilevel.study import plan_runs, run_one

    cfg: dict[str, Any] = {"study": {"goals_deg": [20.0], "contact_models": [model]}}
    if n_points is not None:
        cfg["contact_model"] = {"n_points": n_points}
    if quick:
        cfg["optimizer"] = {"max_iterations": 5, "goal_retries": 0}
    spec = plan_runs(cfg)[0]
    _, arrays, _ = run_one(spec)
    states, controls = arrays["states"], arrays["controls"]
    picks = np.linspace(0, len(controls) - 1, 3 if quick else 8).round().astype(int)
    return spec, [(states[t], controls[t]) for t in picks]


def _clarabel_data(program) -> tuple[Any, ...]:
    """Clarabel's input for a program, assembled once (upper-triangular CSC P, CSC A)."""
    import clarabel
    import scipy.sparse as sp

    P, A = program.dense()
    cones = [clarabel.NonnegativeConeT(c.dim) if c.kind == "nonneg"
             else clarabel.SecondOrderConeT(c.dim) if c.kind == "soc"
             else clarabel.ZeroConeT(c.dim) for c in program.cones]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False
    settings.input_sparse_dropzeros = False
    return (sp.csc_matrix(np.triu(P)), np.array(program.q), sp.csc_matrix(A),
            np.array(program.b), cones, settings)


def _clarabel_alone(program, repeats: int) -> tuple[float, float]:
    """``(fresh, update_solve)`` [us]: a solver built from ready CSC data and solved, and
    ``update`` + ``solve`` of a kept one."""
    import clarabel

    P, q, A, b, cones, settings = _clarabel_data(program)
    fresh = _median_us(lambda: clarabel.DefaultSolver(P, q, A, b, cones, settings).solve(),
                       repeats)
    kept = clarabel.DefaultSolver(P, q, A, b, cones, settings)
    update = _median_us(lambda: (kept.update(P=P.data, q=q, A=A.data, b=b), kept.solve()),
                        repeats)
    return fresh, update


def _assembly_and_clarabel(dynamics, x, u) -> None:
    dynamics.clear_cache()
    import clarabel

    clarabel.DefaultSolver(*_clarabel_data(dynamics.task.program(*dynamics._split(x), u)[0])
                           ).solve()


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
    # data directions of q, A, b (from the dynamics), one per state/control entry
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


#: relative size of the control perturbations of ``rollout_step_us``
ROLLOUT_PERTURBATION = 1e-3


def _step_timings(dyn, points, repeats: int) -> dict[str, float]:
    def fresh_step(x, u):
        dyn.clear_cache()
        dyn.step(x, u)

    rng = np.random.default_rng(0)
    rollout_steps = 0

    def rollout_step(x, u):
        # a state not seen before, next to the one solved last at the same time index:
        # what a line-search rollout asks for (warm starts from the last solve of step t)
        nonlocal rollout_steps
        du = ROLLOUT_PERTURBATION * (np.abs(u) + 1e-3) * rng.standard_normal(u.shape)
        dyn.step(x, u + du, 0)
        rollout_steps += 1

    def fresh_jac(x, u, kappa):
        dyn.clear_cache()
        dyn.step(x, u)
        dyn.jacobians(x, u, kappa=kappa)

    def med(fn):
        return statistics.median(_median_us(lambda x=x, u=u: fn(x, u), repeats)
                                 for x, u in points)

    before, warm_before = dyn.solve_count, dyn.warm_count
    for x, u in points:
        fresh_step(x, u)
    programs = (dyn.solve_count - before) / len(points)
    backend = programs - (dyn.warm_count - warm_before) / len(points)
    before, warm_before = dyn.solve_count, dyn.warm_count
    rollout_us = med(rollout_step)
    rollout_programs = (dyn.solve_count - before) / rollout_steps
    rollout_backend = rollout_programs - (dyn.warm_count - warm_before) / rollout_steps
    return {"step_us": med(fresh_step),
            "rollout_step_us": rollout_us,
            "rollout_programs_per_step": rollout_programs,
            "rollout_backend_calls_per_step": rollout_backend,
            "backend_calls_per_step": backend,
            "step_jacobians_us": med(lambda x, u: fresh_jac(x, u, 1e-5)),
            "step_jacobians_exact_us": med(lambda x, u: fresh_jac(x, u, 0.0)),
            "programs_per_step": programs}


def _step_table(model: str, backends: list[str], quick: bool) -> dict[str, Any]:
    from bilevel.dynamics import make_dynamics

    spec, points = _trajectory(model, quick)
    repeats = 20 if quick else 200
    out: dict[str, Any] = {"states": len(points), "repeats": repeats}
    base = make_dynamics(spec.config)
    alone = [_clarabel_alone(base.program(x, u), repeats) for x, u in points]
    bare = out["bare_clarabel_us"] = statistics.median(a[0] for a in alone)
    out["clarabel_update_solve_us"] = statistics.median(a[1] for a in alone)
    out["assembly_bare_clarabel_us"] = statistics.median(
        _median_us(lambda x=x, u=u: _assembly_and_clarabel(base, x, u), repeats)
        for x, u in points)
    per_backend: dict[str, Any] = {}
    for name in backends:
        per_backend[name] = {}
        for law in CONTACT_LAWS:
            data = spec.config.to_dict()
            data["solver"]["name"] = name
            data["task"]["contact_friction"] = law
            try:
                dyn = make_dynamics(data)
            except Exception as exc:  # not installed or unknown: say so in the output
                per_backend[name] = {"error": str(exc)}
                break
            reps = max(5, repeats // 10) if name.startswith(SLOW_BACKENDS) else repeats
            row = _step_timings(dyn, points, reps)
            row["step_over_bare"] = row["step_us"] / bare
            row["rollout_step_over_bare"] = row["rollout_step_us"] / bare
            row["step_jacobians_over_bare"] = row["step_jacobians_us"] / bare
            per_backend[name][law] = row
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


def _plan(cfg: dict[str, Any]) -> dict[str, Any]:
    from bilevel.study import plan_runs, run_one

    spec = plan_runs(cfg)[0]
    t0 = time.perf_counter()
    row, _, _ = run_one(spec)
    wall = time.perf_counter() - t0
    return {"ilqr_s": wall, "lower_level_solves": row["lower_level_solves"],
            "iterations": row["iterations"], "s_per_iteration": wall / max(1, row["iterations"]),
            "attempts": row["attempts"],
            "final_error_deg": row["final_error_deg"], "converged": row["converged"],
            "horizon": spec.config.task.horizon}


@contextlib.contextmanager
def _replaced(cls: Any, name: str, make: Any):
    """``cls.name`` replaced by ``make(original)`` while the block runs, then restored."""
    original = cls.__dict__[name]
    setattr(cls, name, make(original))
    try:
        yield
    finally:
        setattr(cls, name, original)


def _timed(bucket: str, totals: dict[str, float], calls: dict[str, int]) -> Any:
    """A wrapper factory: the call timed into ``totals[bucket]`` and counted in ``calls``."""
    def make(function):
        @functools.wraps(function)
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                totals[bucket] += time.perf_counter() - t0
                calls[bucket] += 1
        return wrapper
    return make


def plan_profile(cfg: dict[str, Any]) -> dict[str, Any]:
    """Where one plan's wall time goes: ``dynamics.step`` (every rollout step, its backend
    calls included), ``jacobians``, the cost terms (``SumCost``'s values and derivatives),
    the LQR backward passes, and ``other_s`` for the rest (the line search's own work, the
    upper level's bookkeeping). The backend calls (programs the backend solved, wherever)
    are split into ``first`` (no earlier solution of that time step in that model: a
    stage's first rollout) and ``missed`` (the warm-started Newton steps from an earlier
    solution missed the tolerance). Timers add about a microsecond per call."""
    from bilevel.costs import SumCost
    from bilevel.dynamics import OptimizationDynamics
    from bilevel.optimizers.ilqr.solver import StageSolver
    from bilevel.study import plan_runs, run_one

    totals: dict[str, float] = collections.defaultdict(float)
    calls: dict[str, int] = collections.defaultdict(int)

    def counted_backend_calls(solve_program):
        def wrapper(self, program, x, u, t, start=None):
            before = self.solve_count - self.warm_count
            t0 = time.perf_counter()
            try:
                return solve_program(self, program, x, u, t, start)
            finally:
                if self.solve_count - self.warm_count > before:
                    bucket = "backend_first" if start is None else "backend_missed"
                    totals[bucket] += time.perf_counter() - t0
                    calls[bucket] += 1
        return wrapper

    replacements = [(OptimizationDynamics, "_solve_program", counted_backend_calls)]
    replacements += [(cls, name, _timed(bucket, totals, calls)) for cls, name, bucket in (
        (OptimizationDynamics, "step", "step"), (OptimizationDynamics, "jacobians", "jacobians"),
        (StageSolver, "backward_pass", "backward_pass"), (SumCost, "stage", "cost"),
        (SumCost, "terminal", "cost"), (SumCost, "stage_derivatives_batch", "cost"),
        (SumCost, "terminal_derivatives", "cost"))]
    spec = plan_runs(cfg)[0]
    with contextlib.ExitStack() as stack:
        for cls, name, make in replacements:
            stack.enter_context(_replaced(cls, name, make))
        t0 = time.perf_counter()
        row, _, _ = run_one(spec)
        wall = time.perf_counter() - t0
    out: dict[str, Any] = {"wall_s": wall, "lower_level_solves": row["lower_level_solves"]}
    for bucket in ("step", "jacobians", "cost", "backward_pass", "backend_first",
                   "backend_missed"):
        out[f"{bucket}_s"] = totals[bucket]
        out[f"{bucket}_calls"] = calls[bucket]
    out["other_s"] = wall - sum(totals[b] for b in ("step", "jacobians", "cost",
                                                     "backward_pass"))
    return out


#: Anitescu's cone throughout: one program per step, the study as the issue's targets state it
ANITESCU = {"task": {"contact_friction": "anitescu"},
            "optimizer": {"kappa_schedule": [1e-3, 1e-5, 1e-7],
                          "friction_smoothing_schedule": [1e-3, 1e-4, 0.0]}}


def _ilqr_table(backends: list[str], quick: bool) -> dict[str, Any]:
    out: dict[str, Any] = {"run": "fdlc2_goal20"}
    base: dict[str, Any] = {"study": {"goals_deg": [20.0], "contact_models": ["fdlc"]}}
    if quick:
        base["optimizer"] = {"max_iterations": 5, "goal_retries": 0}
    for name in backends:
        if name.startswith(SLOW_BACKENDS):
            out[name] = {"skipped": "reference backend, too slow for a plan"}
            continue
        try:
            out[name] = _plan({**base, "solver": {"name": name}})
            if name == "clarabel":
                opt = {**ANITESCU["optimizer"], **base.get("optimizer", {})}
                out["clarabel (anitescu)"] = _plan({**base, **ANITESCU, "optimizer": opt})
        except Exception as exc:
            out[name] = {"error": str(exc)}
    if "clarabel" in backends:
        out["profile"] = plan_profile(base)
    return out


def _point_count_table(quick: bool) -> dict[str, Any]:
    from bilevel.dynamics import make_dynamics

    out: dict[str, Any] = {}
    repeats = 10 if quick else 100
    for n in POINT_COUNTS[:2] if quick else POINT_COUNTS:
        cfg = {"contact_model": {"name": "fdlc", "n_points": n}}
        dyn = make_dynamics(cfg)
        # states: the paper's initial guess pushed for a few steps (no plan per N)
        u = np.tile([10.0 / n, 0.3], n)
        u[0::2] *= np.linspace(0.5, 1.5, n)
        x, points = dyn.x0, []
        for t in range(4):
            points.append((x, u))
            x = dyn.step(x, u, t)
        out[str(n)] = {k: v for k, v in _step_timings(dyn, points, repeats).items()}
    base = out["2"]["step_jacobians_us"]
    for row in out.values():
        row["over_n2"] = row["step_jacobians_us"] / base
    return out


def _horizon_table(quick: bool) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for T in HORIZONS[:1] if quick else HORIZONS:
        cfg: dict[str, Any] = {"study": {"goals_deg": [20.0], "contact_models": ["fdlc"]},
                               "task": {"horizon": T}}
        if quick:
            cfg["optimizer"] = {"max_iterations": 5, "goal_retries": 0}
        row = _plan(cfg)
        row["s_per_iteration_and_step"] = row["ilqr_s"] / max(1, row["iterations"]) / T
        out[str(T)] = row
    return out


_FIRST_CALL = """
import time, json
t0 = time.perf_counter()
import numpy as np, bilevel
dyn = bilevel.make_dynamics({"contact_model": {"name": "fdlc"}})
u = np.tile([5.0, 0.3], 2)
dyn.step(dyn.x0, u)
dyn.jacobians(dyn.x0, u, kappa=1e-5)
print(json.dumps({"seconds": time.perf_counter() - t0}))
"""


def _first_call() -> dict[str, Any]:
    """Import, build, one step and its Jacobians in a new process: with an empty numba cache
    (what a new user pays once) and again with the cache it left (every later process)."""
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        for label in ("cold_cache_s", "warm_cache_s"):
            run = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env,
                                 capture_output=True, text=True, check=True)
            out[label] = json.loads(run.stdout.strip().splitlines()[-1])["seconds"]
    return out


def run_bench(backends: list[str], quick: bool = False, ilqr: bool = True) -> dict[str, Any]:
    from bilevel.solvers import available_solvers
    from bilevel.study import environment

    installed = set(available_solvers())
    chosen = [b for b in backends if b.partition(":")[0] in installed]
    versions, machine = environment()
    for pkg in ("proxsuite", "qpsolvers", "osqp", "daqp", "cvxpy", "diffcp", "numba"):
        try:
            from importlib import metadata

            versions[pkg] = metadata.version(pkg)
        except Exception:
            continue
    result: dict[str, Any] = {
        "date": date.today().isoformat(),
        "quick": quick,
        "first_call": None if quick else _first_call(),
        "step": {model: _step_table(model, chosen, quick) for model in ("point", "fdlc")},
        "point_count": _point_count_table(quick),
        "ilqr": _ilqr_table(chosen, quick) if ilqr else {},
        "horizon": _horizon_table(quick) if ilqr else {},
        "versions": versions,
        "machine": machine,
    }
    return result


def format_table(result: dict[str, Any]) -> str:
    first = result["first_call"]
    lines = [] if first is None else [
        f"first call (import, build, step, A, B): {first['cold_cache_s']:.1f} s with an empty "
        f"numba cache, {first['warm_cache_s']:.1f} s after"]
    for model, table in result["step"].items():
        bare = table["bare_clarabel_us"]
        ref = table.get("reference_step_jacobians_us")
        lines.append(f"{model}: Clarabel alone {bare:.0f} us, update+solve "
                     f"{table['clarabel_update_solve_us']:.0f} us, our assembly + fresh "
                     f"Clarabel {table['assembly_bare_clarabel_us']:.0f} us; diffcp step+A,B "
                     + (f"{ref:.0f} us" if ref else "n/a"))
        lines.append(f"  {'backend':<18} {'law':<9} {'step us':>8} {'x bare':>7} "
                     f"{'rollout us':>10} {'x bare':>7} "
                     f"{'step+A,B us':>12} {'x bare':>7} {'exact us':>9} {'programs':>9} "
                     f"{'backend':>8}")
        for name, laws in table["backends"].items():
            if "error" in laws:
                lines.append(f"  {name:<18} {laws['error']}")
                continue
            for law, row in laws.items():
                lines.append(f"  {name:<18} {law:<9} {row['step_us']:8.0f} "
                             f"{row['step_over_bare']:7.2f} {row['rollout_step_us']:10.0f} "
                             f"{row['rollout_step_over_bare']:7.2f} "
                             f"{row['step_jacobians_us']:12.0f} "
                             f"{row['step_jacobians_over_bare']:7.2f} "
                             f"{row['step_jacobians_exact_us']:9.0f} "
                             f"{row['programs_per_step']:9.2f} "
                             f"{row['backend_calls_per_step']:8.2f}")
    lines.append("FDLC point count: step+A,B us (x N=2)")
    for n, row in result["point_count"].items():
        lines.append(f"  N={n:<3} {row['step_jacobians_us']:9.0f} ({row['over_n2']:.1f}x)")
    if result["ilqr"]:
        lines.append("plan fdlc 20 deg:")
        for name, row in result["ilqr"].items():
            if name in ("run", "profile"):
                continue
            if "ilqr_s" in row:
                lines.append(f"  {name:<22} {row['ilqr_s']:7.2f} s {row['lower_level_solves']:7d}"
                             f" solves {row['iterations']:4d} it "
                             f"{1e3 * row['s_per_iteration']:5.1f} ms/it  error "
                             f"{row['final_error_deg']:+.4f} deg")
            else:
                lines.append(f"  {name:<22} {row.get('skipped') or row.get('error')}")
    profile = result["ilqr"].get("profile") if result["ilqr"] else None
    if profile:
        wall = profile["wall_s"]
        lines.append(f"  where the clarabel plan's {wall:.2f} s go (timed once more):")
        for bucket in ("step", "backend_first", "backend_missed", "jacobians", "cost",
                       "backward_pass"):
            seconds, n = profile[f"{bucket}_s"], profile[f"{bucket}_calls"]
            lines.append(f"    {bucket:<15} {seconds:6.3f} s {100 * seconds / wall:5.1f}% "
                         f"{n:7d} calls {1e6 * seconds / max(1, n):7.1f} us each")
        lines.append(f"    {'other':<15} {profile['other_s']:6.3f} s "
                     f"{100 * profile['other_s'] / wall:5.1f}%  (backend calls are inside "
                     "step and jacobians)")
    if result["horizon"]:
        lines.append("horizon (fdlc 20 deg, clarabel):")
        for T, row in result["horizon"].items():
            lines.append(f"  T={T:<4} {row['ilqr_s']:7.2f} s {row['lower_level_solves']:7d} "
                         f"solves {row['iterations']:4d} it  "
                         f"{1e6 * row['s_per_iteration_and_step']:.0f} us per iteration-step")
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

