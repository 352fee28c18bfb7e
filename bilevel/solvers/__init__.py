"""Lower-level solver backends behind one call.

``solve(program, solver="clarabel", **settings)`` runs a backend, then refines its answer
with Newton steps on the KKT conditions (:func:`bilevel.sensitivity.refine`) so that every
backend returns a point accurate enough to differentiate, and reports the same statuses.

Backends are registered by name (one module each, imported lazily so that ``import
bilevel`` needs none of the optional solver packages). A name may carry a sub-solver after
a colon, e.g. ``"qpsolvers:osqp"`` or ``"cvxpy:CLARABEL"``.
"""

from __future__ import annotations

import importlib
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from bilevel.cone_program import ConeProgram
from bilevel.errors import InvalidInputError, SolverError, SolverNotFound
from bilevel.registry import Registry
from bilevel.sensitivity import (
    _equilibrated_refine,
    _refine,
    continued_refine,
    kkt_residual,
    uses_sparse_path,
)
from bilevel.solution import Solution, Status

__all__ = [
    "Backend",
    "BackendSpec",
    "RawSolution",
    "available_solvers",
    "backends",
    "make_backend",
    "solve",
    "solve_error",
    "solve_with",
    "warm_solve",
]

#: Relative KKT residual a refined point must reach to be reported as solved.
KKT_TOLERANCE = 1e-10


@dataclass
class RawSolution:
    """What a backend returns before refinement."""

    x: np.ndarray
    z: np.ndarray
    s: np.ndarray
    status: Status  # SOLVED here means "the backend says solved"; refinement decides
    iterations: int = 0
    backend_status: str = ""
    timings: dict[str, float] = field(default_factory=dict)


class Backend(Protocol):
    """A solver instance; it may cache work between calls on programs of one structure."""

    name: str

    def solve_raw(self, program: ConeProgram) -> RawSolution: ...


@dataclass(frozen=True)
class BackendSpec:
    """A registered backend: its module, the class in it, and the pip extra that installs it."""

    module: str
    cls: str
    requires: tuple[str, ...] = ()
    extra: str = ""
    description: str = ""

    def installed(self) -> bool:
        return all(importlib.util.find_spec(pkg) is not None for pkg in self.requires)

    def load(self) -> type:
        return getattr(importlib.import_module(self.module), self.cls)


def _not_found(name: str, available: list[str]) -> SolverNotFound:
    return SolverNotFound(name, available_solvers())


def _check_spec(obj: object) -> str | None:
    return None if isinstance(obj, BackendSpec) else (
        f"is not a bilevel.solvers.BackendSpec (got {obj!r})")


backends: Registry[BackendSpec] = Registry("solver", "bilevel.solvers", _not_found,
                                           check=_check_spec)
backends.register(
    "clarabel",
    BackendSpec("bilevel.solvers.clarabel_", "ClarabelBackend", ("clarabel",), "",
                "Clarabel interior point (native API, default)"),
)
backends.register(
    "proxsuite",
    BackendSpec("bilevel.solvers.proxsuite_", "ProxsuiteBackend", ("proxsuite",), "proxsuite",
                "ProxQP dense (native API, warm starts per key; polyhedral cones only)"),
)
backends.register(
    "qpsolvers",
    BackendSpec("bilevel.solvers.qpsolvers_", "QpsolversBackend", ("qpsolvers",), "qpsolvers",
                "any QP solver of qpsolvers, as qpsolvers:<name> (polyhedral cones only)"),
)
backends.register(
    "cvxpy",
    BackendSpec("bilevel.solvers.cvxpy_", "CvxpyBackend", ("cvxpy",), "cvxpy",
                "reference path through cvxpy, as cvxpy:<SOLVER> (slow; for checking)"),
)


def available_solvers() -> list[str]:
    """Names of registered backends whose packages are installed."""
    return [e.name for e in backends.entries() if e.obj.installed()]


def make_backend(name: str = "clarabel", **settings: Any) -> Backend:
    """Instantiate backend ``name`` (``"family"`` or ``"family:sub"``) with ``settings``.

    Raises
    ------
    SolverNotFound
        Unknown name, or a known one whose package is not installed (with the pip extra).
    """
    if not isinstance(name, str):
        raise SolverNotFound(repr(name), available_solvers())
    family, _, sub = name.partition(":")
    spec = backends.get(family)
    if not spec.installed():
        hint = f"Install it with: pip install 'bilevel[{spec.extra}]'" if spec.extra else ""
        missing = ", ".join(p for p in spec.requires if importlib.util.find_spec(p) is None)
        raise SolverNotFound(name, available_solvers(),
                             f"Missing package(s): {missing}. {hint}", not_installed=True)
    cls = spec.load()
    try:
        return cls(sub, **settings) if sub else cls(**settings)
    except TypeError as exc:  # a setting named like a constructor argument ("solver", ...)
        raise InvalidInputError("solver.settings", f"{name}: {exc}") from None


def _check_program(program: object) -> None:
    if not isinstance(program, ConeProgram):
        raise InvalidInputError(
            "program", f"must be a bilevel.ConeProgram, got {type(program).__name__}")


def solve_error(solution: Solution, context: str = "") -> SolverError:
    """The :class:`~bilevel.SolverError` for an unsolved ``solution``, keeping the backend's
    own reason (``solution.backend_status``, e.g. quadprog's "matrix G is not positive
    definite") in the message and on the exception."""
    reason = f", backend: {solution.backend_status}" if solution.backend_status else ""
    residual = (f", KKT residual {solution.kkt_residual:.1e}"
                if np.isfinite(solution.kkt_residual) else "")
    where = f" {context}" if context else ""
    return SolverError(
        solution.status.value,
        f"lower-level solve failed ({solution.solver}: {solution.status}{reason}{residual})"
        f"{where}",
        backend_status=solution.backend_status,
    )


def finish(
    program: ConeProgram,
    raw: RawSolution,
    solver: str,
    *,
    polish: bool = True,
    kkt_tolerance: float = KKT_TOLERANCE,
) -> Solution:
    """Refine a backend's answer and decide its status (shared by every backend)."""
    t0 = time.perf_counter()
    x, z, s = _finite(raw.x), _finite(raw.z), _finite(raw.s)
    status = raw.status
    residual = float("inf")
    steps = 0
    objective = None
    if status in _REFINED:
        x0, s0, z0 = x, s, z
        raw_residual = None
        if polish and not uses_sparse_path(program):
            x, s, z, residual, steps, objective = _refine(program, x, s, z)
        else:
            # large programs: polish (a sparse factorization per Newton step) only if needed
            residual = raw_residual = kkt_residual(program, x, s, z)
            if polish and residual > kkt_tolerance:
                x, s, z, residual, steps, objective = _refine(program, x, s, z)
        if polish and residual > kkt_tolerance:
            # badly scaled programs: the same polish at the rows' own scales
            trial = _equilibrated_refine(program, x0, s0, z0)
            if trial[3] < residual:
                x, s, z, residual, steps, objective = trial
        if polish and residual > kkt_tolerance:
            # never hand back a point worse than the backend's own
            if raw_residual is None:
                raw_residual = kkt_residual(program, x0, s0, z0)
            if raw_residual < residual:
                x, s, z, residual, steps, objective = x0, s0, z0, raw_residual, 0, None
        if residual <= kkt_tolerance:
            status = Status.SOLVED
        elif status is Status.SOLVED:
            status = Status.INACCURATE
    t1 = time.perf_counter()
    timings = raw.timings
    timings["refine"] = t1 - t0
    timings["total"] = timings.get("setup", 0.0) + timings.get("solve", 0.0) + (t1 - t0)
    if status is Status.SOLVED:
        if objective is None:
            objective = program.objective(x)
    elif status is Status.DUAL_INFEASIBLE:
        objective = -np.inf
    else:
        objective = np.inf
    return Solution(
        x=x, z=z, s=s, status=status, solver=solver, iterations=raw.iterations,
        objective=objective, kkt_residual=residual, refine_steps=steps, timings=timings,
        backend_status=raw.backend_status,
    )


_REFINED = (Status.SOLVED, Status.INACCURATE, Status.MAX_ITERATIONS)


def _finite(v: Any) -> np.ndarray:
    """``v`` as a float array with non-finite entries set to 0 (no copy when already fine)."""
    v = np.asarray(v, dtype=float)
    if math.isfinite(v @ v):  # one reduction; an overflow to inf only costs the check below
        return v
    return np.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0)


def warm_solve(program: ConeProgram, start: Solution, solver: str, *,
               kkt_tolerance: float = KKT_TOLERANCE, max_steps: int = 8) -> Solution | None:
    r"""``program`` solved by Newton steps from the solution of a nearby program, or None.

    The semismooth Newton refinement of :func:`bilevel.sensitivity.refine` started at
    ``start`` (a solved program of the same dimensions, e.g. the same step with the contact
    rows' ``b`` shifted, or the same time step at a nearby state). Its iterates have ``s``
    and ``z`` in their cones and exactly complementary, so a point that meets the dual and
    primal rows to ``kkt_tolerance`` is a solution as good as a refined backend answer;
    where an active set changes too much for ``max_steps`` steps, None says "call the
    backend". The result has ``iterations = 0`` and ``timings["warm"] = 1``.
    """
    if (start.x.shape != (program.n,) or start.s.shape != (program.m,)
            or not start.solved):
        return None
    t0 = time.perf_counter()
    x, s, z, residual, steps, objective = _refine(program, start.x, start.s, start.z,
                                                  max_steps=max_steps)
    if not residual <= kkt_tolerance:
        return None
    spent = time.perf_counter() - t0
    return Solution(x=x, z=z, s=s, status=Status.SOLVED, solver=solver, iterations=0,
                    objective=program.objective(x) if objective is None else objective,
                    kkt_residual=residual, refine_steps=steps,
                    timings={"refine": spent, "total": spent, "warm": 1.0})


def solve_with(
    backend: Backend,
    program: ConeProgram,
    solver: str,
    *,
    polish: bool = True,
    kkt_tolerance: float = KKT_TOLERANCE,
    key: Any = None,
) -> Solution:
    """Solve with an existing backend instance, refine, and retry once tighter if needed.

    When refinement cannot reach ``kkt_tolerance`` (seen at nearly degenerate points, where
    the backend's stopping point projects onto the wrong active set) and the backend offers
    ``tightened()`` (a copy with tight stopping tolerances), the program is solved again
    with it and the better refined answer is kept; ``timings["retry"]`` records that.
    Programs large enough for the sparse path (``n + m > DENSE_MAX``) go to the tightened
    copy first (Newton steps are then taken only if its point misses the tolerance) and to
    ``backend`` on a retry. Where both miss, the tightened interior point is followed along
    the central path before a last polish (:func:`bilevel.sensitivity.continued_refine`).
    No step returns a point worse than the backend's own.
    ``key`` is passed to backends whose ``solve_raw`` takes one (per-step warm starts).
    """
    _check_program(program)
    tightened = getattr(backend, "tightened", None)
    sparse_first = polish and tightened is not None and uses_sparse_path(program)
    if sparse_first:
        # a large program: the backend's own tight tolerances cost a few more interior-point
        # iterations, less than a Newton polish (a sparse LU of n + m rows per step). Measured
        # the other way round (defaults first, polish, tight re-solve where it misses): 1.0-1.4x
        # Clarabel on the core bench's random programs instead of 1.2-1.5x, but 14 of the
        # Maros-Meszaros programs then needed the re-solve (median 1.54x -> 2.0x per problem)
        first, key = tightened(), None
    else:
        first = backend
    raw = first.solve_raw(program, key=key) if key is not None else first.solve_raw(program)
    sol = finish(program, raw, solver, polish=polish, kkt_tolerance=kkt_tolerance)
    tight_raw = raw if sparse_first else None
    if polish and sol.status is Status.INACCURATE and tightened is not None:
        second = backend if sparse_first else tightened()  # made only when needed
        second_raw = second.solve_raw(program)
        retry = finish(program, second_raw, solver, polish=polish, kkt_tolerance=kkt_tolerance)
        if not sparse_first:
            tight_raw = second_raw
        if retry.kkt_residual < sol.kkt_residual:
            retry.timings["retry"] = 1.0
            sol = retry
    if polish and sol.status is Status.INACCURATE:
        start = tight_raw if tight_raw is not None else raw
        sol = _along_the_central_path(program, start, sol, kkt_tolerance)
    return sol


def _along_the_central_path(program: ConeProgram, raw: RawSolution, sol: Solution,
                            kkt_tolerance: float) -> Solution:
    """The last resort when neither polish nor a tightened re-solve met the tolerance: the
    backend's interior point (the tightened one where there was one) followed along the
    central path towards ``kappa = 0`` before polishing (:func:`continued_refine`; LP-like
    degenerate programs, whose interior point projects onto the wrong active set). Kept
    only where it improves on ``sol``; ``timings["central_path"]`` says when it was."""
    t0 = time.perf_counter()
    try:
        x, s, z, residual, steps = continued_refine(program, _finite(raw.x), _finite(raw.s),
                                                    _finite(raw.z))
    except (np.linalg.LinAlgError, RuntimeError, FloatingPointError, ValueError):
        residual = np.inf  # a last resort that breaks down leaves the answer as it was
    spent = time.perf_counter() - t0
    sol.timings["refine"] = sol.timings.get("refine", 0.0) + spent
    sol.timings["total"] = sol.timings.get("total", 0.0) + spent
    if not residual < sol.kkt_residual:
        return sol
    solved = residual <= kkt_tolerance
    timings = {**sol.timings, "central_path": 1.0}
    return replace(sol, x=x, s=s, z=z, kkt_residual=residual, refine_steps=steps,
                   status=Status.SOLVED if solved else Status.INACCURATE,
                   objective=program.objective(x) if solved else np.inf, timings=timings)


def solve(
    program: ConeProgram,
    solver: str = "clarabel",
    *,
    polish: bool = True,
    kkt_tolerance: float = KKT_TOLERANCE,
    **settings: Any,
) -> Solution:
    """Solve a :class:`~bilevel.ConeProgram`.

    Parameters
    ----------
    program : ConeProgram
    solver : str
        Backend name (see :func:`available_solvers`).
    polish : bool
        Refine the backend's point by Newton steps on the KKT system (default).
    kkt_tolerance : float
        Relative KKT residual below which the result is ``Status.SOLVED``.
    **settings
        Forwarded to the backend (for Clarabel: any ``clarabel.DefaultSettings`` field).

    Returns
    -------
    Solution
        Never raises on infeasible/unbounded/failed programs: the status says so.
    """
    _check_program(program)
    backend = make_backend(solver, **settings)
    return solve_with(backend, program, solver, polish=polish, kkt_tolerance=kkt_tolerance)
