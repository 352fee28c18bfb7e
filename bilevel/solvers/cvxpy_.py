"""Reference backend through cvxpy, as ``cvxpy:<SOLVER>`` (e.g. ``cvxpy:CLARABEL``).

Slow (the problem is rebuilt and compiled by cvxpy on every call); it exists to check the
other backends against an independent modelling path. The program is stated with
``r = b - A x`` as

- zero-cone rows: ``A_z x == b_z``;
- orthant rows and SOC(1): ``A_n x <= b_n``;
- SOC(d) blocks, d >= 2: ``cp.SOC(r_head, r_tail)``, all blocks of one dimension in one
  constraint (``axis=1``);

and with cvxpy's sign conventions each constraint's ``dual_value`` is the cone dual ``z``
of its rows as it stands (``Px + q + A'z = 0`` with ``z`` in ``K*``); the tests check this
against Clarabel. A solver that cvxpy can only use for QPs (OSQP, PIQP, PROXQP, DAQP,
HIGHS) gets the exact polyhedral form instead (:mod:`bilevel.solvers.polyhedral`), so it
takes SOC(1)/SOC(2) and rejects larger SOCs. ``cvxpy`` without a solver lets cvxpy choose.

Settings are forwarded to ``Problem.solve`` (cvxpy passes unknown ones to the solver);
given settings are checked once, on a tiny problem, when the backend is made.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Hashable
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from bilevel.cone_program import ConeProgram
from bilevel.errors import InvalidInputError, SolverNotFound
from bilevel.solution import Status

from . import RawSolution
from .polyhedral import (
    brief_error,
    dual_infeasibility_direction,
    polyhedral_form,
    probe_settings,
    to_qp,
)

_STATUS = {
    cp.OPTIMAL: Status.SOLVED,
    cp.OPTIMAL_INACCURATE: Status.INACCURATE,
    cp.INFEASIBLE: Status.PRIMAL_INFEASIBLE,
    cp.INFEASIBLE_INACCURATE: Status.PRIMAL_INFEASIBLE,
    cp.UNBOUNDED: Status.DUAL_INFEASIBLE,
    cp.UNBOUNDED_INACCURATE: Status.DUAL_INFEASIBLE,
    cp.USER_LIMIT: Status.MAX_ITERATIONS,
    cp.SOLVER_ERROR: Status.NUMERICAL_ERROR,
}

#: Settings added for each solver (user settings override them).
_DEFAULTS: dict[str, dict[str, Any]] = {
    "SCS": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 100_000},
    "OSQP": {"eps_abs": 1e-8, "eps_rel": 0.0, "max_iter": 100_000},
    "PROXQP": {"eps_abs": 1e-9, "eps_rel": 0.0},
    # the objective becomes an SOC: the defaults (1e-8) leave x off by ~5e-5
    "ECOS": {"abstol": 1e-10, "reltol": 1e-10, "feastol": 1e-10},
}


def _supports_soc(solver: str | None) -> bool:
    if solver is None:
        return True
    from cvxpy.reductions.solvers.defines import SOLVER_MAP_CONIC

    impl = SOLVER_MAP_CONIC.get(solver)
    return impl is not None and cp.SOC in getattr(impl, "SUPPORTED_CONSTRAINTS", ())


class CvxpyBackend:
    """cvxpy with conic solver ``solver`` (any installed; ``None``: cvxpy's choice)."""

    def __init__(self, solver: str | None = None, **settings: Any):
        installed = list(cp.installed_solvers())
        if solver:
            upper = solver.upper()
            if upper not in installed:
                raise SolverNotFound(
                    f"cvxpy:{solver}", [f"cvxpy:{s}" for s in installed],
                    f"cvxpy has these solvers installed: {', '.join(installed)}",
                )
            solver = upper
        self.solver = solver or None
        self.name = f"cvxpy:{solver}" if solver else "cvxpy"
        self.conic = _supports_soc(self.solver)
        self._settings = {**_DEFAULTS.get(self.solver or "", {}), **settings}
        if settings:
            self._check_settings(settings)

    def _check_settings(self, given: dict[str, Any]) -> None:
        x = cp.Variable(1)
        probe = cp.Problem(cp.Minimize(cp.sum_squares(x)), [x <= 1])
        probe_settings(lambda s: self._run(probe, s), self._settings, given,
                       _DEFAULTS.get(self.solver or "", {}), self.name)

    def _run(self, problem: cp.Problem, settings: dict[str, Any]) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "solution may be inaccurate": the status says so
            problem.solve(solver=self.solver, **settings)

    def solve_raw(self, program: ConeProgram, key: Hashable | None = None) -> RawSolution:
        """Solve ``program`` (``key`` is accepted for a uniform API and ignored)."""
        t0 = time.perf_counter()
        n, m = program.n, program.m
        x = cp.Variable(n)
        P = program.P
        nonzero_P = (P.count_nonzero() if sp.issparse(P) else np.count_nonzero(P)) > 0
        objective = program.q @ x
        if nonzero_P:
            objective = 0.5 * cp.quad_form(x, cp.psd_wrap(P)) + objective
        if self.conic:
            constraints, read_dual = self._conic_constraints(program, x)
        else:
            constraints, read_dual = self._polyhedral_constraints(program, x)
        problem = cp.Problem(cp.Minimize(objective), constraints)
        t1 = time.perf_counter()
        try:
            self._run(problem, self._settings)
        except (cp.error.SolverError, ValueError, ArithmeticError) as exc:
            # solvers that raise on data they cannot take (SCS: "m must be a positive
            # integer" for a program without constraint rows) are reported, with the reason
            if isinstance(exc, cp.error.SolverError) and "cannot solve" in str(exc):
                raise InvalidInputError("solver", f"{self.name}: {exc}") from None
            return RawSolution(
                x=np.zeros(n), z=np.zeros(m), s=np.zeros(m), status=Status.NUMERICAL_ERROR,
                backend_status=brief_error(exc),
                timings={"setup": t1 - t0, "solve": time.perf_counter() - t1},
            )
        t2 = time.perf_counter()
        status = _STATUS.get(problem.status, Status.NUMERICAL_ERROR)
        backend_status = str(problem.status)
        xv = None if x.value is None else np.asarray(x.value, dtype=float).reshape(n)
        if (status is Status.MAX_ITERATIONS and xv is not None
                and dual_infeasibility_direction(program, xv)):
            status = Status.DUAL_INFEASIBLE
            backend_status += " (iterate diverges along a ray of unboundedness)"
        stats = problem.solver_stats
        iterations = int(stats.num_iters) if stats is not None and stats.num_iters else 0
        if status in (Status.SOLVED, Status.INACCURATE, Status.MAX_ITERATIONS) and xv is not None:
            z = read_dual()
            s = np.asarray(program.b, float) - program.A @ xv
        else:
            xv, z, s = np.zeros(n), np.zeros(m), np.zeros(m)
        return RawSolution(
            x=xv, z=z, s=s, status=status, iterations=iterations,
            backend_status=backend_status, timings={"setup": t1 - t0, "solve": t2 - t1},
        )

    @staticmethod
    def _conic_constraints(program: ConeProgram, x: cp.Variable):
        layout = program.layout
        A = sp.csr_array(program.A) if program.is_sparse else program.dense()[1]
        b = np.asarray(program.b, dtype=float)
        linear: list[tuple[Any, np.ndarray]] = []  # (constraint, its rows)
        socs: list[tuple[Any, np.ndarray, np.ndarray]] = []  # (constraint, heads, tails)
        if layout.zero.size:
            linear.append((A[layout.zero] @ x == b[layout.zero], layout.zero))
        if layout.nonneg.size:
            linear.append((A[layout.nonneg] @ x <= b[layout.nonneg], layout.nonneg))
        for dim, idx in layout.soc.items():
            heads, tails = idx[:, 0], idx[:, 1:]
            t = b[heads] - A[heads] @ x
            tail = b[tails.ravel()] - A[tails.ravel()] @ x
            c = cp.SOC(t, cp.reshape(tail, (idx.shape[0], dim - 1), order="C"), axis=1)
            socs.append((c, heads, tails))

        def read_dual() -> np.ndarray:
            z = np.zeros(program.m)
            for c, rows in linear:
                if c.dual_value is not None:
                    z[rows] = np.asarray(c.dual_value, dtype=float).reshape(rows.shape)
            for c, heads, tails in socs:
                if c.dual_value is not None:
                    dual_t, dual_tail = c.dual_value
                    z[heads] = np.asarray(dual_t, dtype=float).reshape(heads.shape)
                    z[tails] = np.asarray(dual_tail, dtype=float).reshape(tails.shape)
            return z

        return [c for c, _ in linear] + [c for c, _, _ in socs], read_dual

    def _polyhedral_constraints(self, program: ConeProgram, x: cp.Variable):
        form = polyhedral_form(program.cones, self.name)
        qp = to_qp(program, form, sparse=program.is_sparse)
        eq = qp.A_eq @ x == qp.b_eq if qp.A_eq is not None else None
        ineq = qp.G @ x <= qp.h if qp.G is not None else None

        def value(c: Any) -> np.ndarray | None:
            return None if c is None or c.dual_value is None else np.asarray(c.dual_value, float)

        def read_dual() -> np.ndarray:
            return form.cone_dual(value(eq), value(ineq))

        return [c for c in (eq, ineq) if c is not None], read_dual
