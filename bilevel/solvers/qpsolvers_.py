"""Any QP solver installed for qpsolvers, as ``qpsolvers:<name>`` (e.g. ``qpsolvers:osqp``).

Polyhedral programs only (zero cones, orthants, SOC(1), SOC(2); see
:mod:`bilevel.solvers.polyhedral`): the program becomes a ``qpsolvers.Problem`` with
equalities ``A x = b`` (the zero-cone rows) and inequalities ``G x <= h``, solved by
``qpsolvers.solve_problem``; the cone dual is mapped back from the ``Solution``'s ``y``
(equalities) and ``z`` (inequalities). Sparse-only solvers get CSC matrices, the others
dense arrays; ProxQP gets its sparse solver (``backend = "sparse"``, reproducible, unlike its
dense one: see ``_DEFAULTS``).

Statuses come from the sub-solver's own status where qpsolvers passes it on (``extras``:
OSQP, ProxQP, PIQP, Clarabel, SCS, ECOS). qpsolvers drops DAQP's exit flag, so a failed DAQP
solve is run once more through ``daqp.solve`` to read it (infeasible, unbounded, iteration
limit, ...). Where no status exists, a failed solve is reported as ``NUMERICAL_ERROR`` with
the reason in ``backend_status`` -- HiGHS, whose infeasible and unbounded programs are thus
only "not solved" -- except quadprog, whose only non-raising failure is "constraints are
inconsistent" (``PRIMAL_INFEASIBLE``). quadprog and
ECOS need ``P`` positive definite and raise otherwise, reported as ``NUMERICAL_ERROR``. A
solver that stops at its iteration limit while its iterate runs off along a ray of
unboundedness (ProxQP on unbounded programs) is reported ``DUAL_INFEASIBLE``.

Settings are forwarded to the sub-solver (``solve_problem(..., **settings)``); a few
defaults make the iterative ones accurate enough for refinement (see ``_DEFAULTS``). Given
settings are checked once, on a tiny problem, when the backend is made.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Hashable
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as sp

from bilevel.cone_program import ConeProgram
from bilevel.errors import InvalidInputError, SolverNotFound
from bilevel.solution import Status

from . import RawSolution
from .polyhedral import (
    QPData,
    brief_error,
    dual_infeasibility_direction,
    polyhedral_form,
    probe_settings,
    to_qp,
)

#: Settings added for each sub-solver (user settings override them).
_DEFAULTS: dict[str, dict[str, Any]] = {
    # ADMM: tight tolerances so refinement starts close; no polishing (it prints to stdout)
    "osqp": {"eps_abs": 1e-8, "eps_rel": 0.0, "max_iter": 100_000, "raise_error": False},
    "scs": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 100_000},
    # ProxQP's sparse solver: its dense one (Automatic -> PrimalDualLDLT; proxqp.dense.solve
    # takes no dense_backend) gives answers that depend on the allocator's addresses
    # (experiments/proxsuite_determinism.py); bilevel's own "proxsuite" backend is the fast one
    "proxqp": {"eps_abs": 1e-9, "eps_rel": 0.0, "backend": "sparse"},
    "highs": {"output_flag": False},
    # interior point on an SOCP reformulation: its defaults (1e-8) leave x off by ~5e-5
    "ecos": {"abstol": 1e-10, "reltol": 1e-10, "feastol": 1e-10},
}

_ECOS_FLAGS = {
    0: "optimal", 1: "primal infeasible", 2: "dual infeasible", 10: "optimal inaccurate",
    11: "primal infeasible inaccurate", 12: "dual infeasible inaccurate",
    -1: "max iterations", -2: "numerics", -3: "outside cone", -4: "interrupted", -7: "fatal",
}


#: DAQP's exit flags (daqp/include/constants.h).
_DAQP_FLAGS = {
    2: "soft optimal", 1: "optimal", -1: "primal infeasible", -2: "cycling",
    -3: "unbounded", -4: "iteration limit", -5: "nonconvex", -6: "overdetermined initial "
    "active set",
}


def _daqp_status(qp: QPData, settings: dict[str, Any]) -> str:
    """DAQP's exit flag for a QP it did not solve: qpsolvers drops it, so the QP is given to
    ``daqp.solve`` once more, assembled as qpsolvers does (inequalities then equalities)."""
    from ctypes import c_int

    import daqp

    n = qp.q.shape[0]
    rows = [M for M in (qp.G, qp.A_eq) if M is not None]
    A = np.vstack(rows) if rows else np.zeros((0, n))
    upper = np.concatenate([v for v in (qp.h, qp.b_eq) if v is not None] or [np.zeros(0)])
    sense = np.zeros(A.shape[0], dtype=c_int)
    n_in = 0 if qp.G is None else qp.G.shape[0]
    sense[n_in:] = 5  # equality rows
    try:
        _, _, flag, _ = daqp.solve(np.asarray(qp.P, float), qp.q, A, upper,
                                   np.full(A.shape[0], -1e30), sense, **settings)
    except Exception as exc:  # noqa: BLE001 - report, do not mask the original failure
        return f"not solved (daqp: {brief_error(exc)})"
    return _DAQP_FLAGS.get(int(flag), f"exit flag {int(flag)}")


def _classify(text: str) -> Status:
    """A sub-solver's status text (any spelling) to a :class:`Status`."""
    t = text.lower().replace("_", " ")
    if "unsolved" in t or "not run" in t:
        return Status.NUMERICAL_ERROR
    if "infeas" in t:
        return Status.DUAL_INFEASIBLE if "dual" in t else Status.PRIMAL_INFEASIBLE
    if "unbounded" in t:
        return Status.DUAL_INFEASIBLE
    if "iter" in t:
        return Status.MAX_ITERATIONS
    if "time" in t:
        return Status.MAX_TIME
    if "inaccurate" in t or "almost" in t or "insufficient" in t:
        return Status.INACCURATE
    if "solved" in t or "optimal" in t:
        return Status.INACCURATE  # "solved" yet not found: let refinement decide
    return Status.NUMERICAL_ERROR


def _status_text(extras: Any) -> str:
    """The status the sub-solver reported, as qpsolvers keeps it in ``extras`` ('' if none)."""
    if not isinstance(extras, dict):
        return ""
    info = extras.get("info")
    if info is not None and not isinstance(info, dict) and hasattr(info, "status"):
        return str(info.status).split(".")[-1]  # OSQP, ProxQP, PIQP
    if "status" in extras:
        return str(extras["status"]).split(".")[-1]  # Clarabel, SCS
    if "exitFlag" in extras:  # ECOS
        return _ECOS_FLAGS.get(int(extras["exitFlag"]), f"exit flag {extras['exitFlag']}")
    return ""


def _iterations(extras: Any) -> int:
    if not isinstance(extras, dict):
        return 0
    info = extras.get("info")
    for source in (info, extras):
        if source is None:
            continue
        for name in ("iter", "iterations"):
            value = source.get(name) if isinstance(source, dict) else getattr(source, name, None)
            if isinstance(value, (int, np.integer)):
                return int(value)
    return 0


def _silent_unknown(solver: str, settings: dict[str, Any]) -> list[str]:
    """Settings a solver would ignore without complaint (HiGHS, PIQP): check them here."""
    if solver == "highs":
        import highspy

        probe = highspy.Highs()
        probe.setOptionValue("output_flag", False)
        return [k for k in settings
                if probe.setOptionValue(k, settings[k]) != highspy.HighsStatus.kOk]
    if solver == "piqp":
        import piqp

        fields = set(dir(piqp.DenseSolver().settings))
        return [k for k in settings if k not in fields]
    return []


class QpsolversBackend:
    """``qpsolvers.solve_problem`` with sub-solver ``solver``; polyhedral cones only."""

    def __init__(self, solver: str | None = None, **settings: Any):
        installed = list(qpsolvers.available_solvers)
        choices = [f"qpsolvers:{s}" for s in installed]
        if not solver:
            raise SolverNotFound("qpsolvers", choices, "name a sub-solver, e.g. qpsolvers:osqp")
        if solver not in installed:
            raise SolverNotFound(
                f"qpsolvers:{solver}", choices,
                f"qpsolvers has these solvers installed: {', '.join(installed) or '(none)'}",
            )
        self.solver = solver
        self.name = f"qpsolvers:{solver}"
        self._settings = {**_DEFAULTS.get(solver, {}), **settings}
        self._sparse = (solver not in qpsolvers.dense_solvers
                        or (solver == "proxqp" and self._settings.get("backend") == "sparse"))
        if settings:
            self._check_settings(settings)

    def _check_settings(self, given: dict[str, Any]) -> None:
        for key in _silent_unknown(self.solver, given):
            raise InvalidInputError(
                f"solver.settings.{key}", f"not a setting of {self.name} (or a bad value)"
            )
        probe = QPData(P=np.eye(1), q=np.zeros(1), A_eq=None, b_eq=None,
                       G=np.ones((1, 1)), h=np.ones(1))
        probe_settings(lambda s: self._call(probe, s), self._settings, given,
                       _DEFAULTS.get(self.solver, {}), self.name)

    def _call(self, qp: QPData, settings: dict[str, Any]) -> Any:
        P, A_eq, G = qp.P, qp.A_eq, qp.G
        if self._sparse:  # qpsolvers wants scipy's csc_matrix (not csc_array)
            P, A_eq, G = (None if M is None else sp.csc_matrix(M) for M in (P, A_eq, G))
        problem = qpsolvers.Problem(P, qp.q, G, qp.h, A_eq, qp.b_eq)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # statuses are read from the solution
            return qpsolvers.solve_problem(problem, self.solver, **settings)

    def solve_raw(self, program: ConeProgram, key: Hashable | None = None) -> RawSolution:
        """Solve ``program`` (``key`` is accepted for a uniform API; no warm starts here)."""
        t0 = time.perf_counter()
        form = polyhedral_form(program.cones, self.name)
        qp = to_qp(program, form, sparse=self._sparse)
        t1 = time.perf_counter()
        n, m = program.n, program.m
        try:
            sol = self._call(qp, self._settings)
        except qpsolvers.ParamError as exc:
            raise InvalidInputError("solver.settings", f"{self.name}: {exc}") from None
        except (qpsolvers.QPError, ValueError, ArithmeticError, RuntimeError) as exc:
            return RawSolution(
                x=np.zeros(n), z=np.zeros(m), s=np.zeros(m), status=Status.NUMERICAL_ERROR,
                backend_status=brief_error(exc),
                timings={"setup": t1 - t0, "solve": time.perf_counter() - t1},
            )
        t2 = time.perf_counter()
        text = _status_text(sol.extras)
        if sol.found:
            status = Status.SOLVED
        elif text:
            status = _classify(text)
        elif self.solver == "quadprog":
            status, text = Status.PRIMAL_INFEASIBLE, "constraints are inconsistent"
        elif self.solver == "daqp":
            text = _daqp_status(qp, self._settings)
            status = _classify(text)
        else:
            status = Status.NUMERICAL_ERROR
            text = f"not solved ({self.solver} gives qpsolvers no status)"
        x = None if sol.x is None else np.asarray(sol.x, dtype=float)
        usable = (x is not None and x.shape == (n,) and bool(np.all(np.isfinite(x))))
        if status is Status.MAX_ITERATIONS and usable and dual_infeasibility_direction(program, x):
            status = Status.DUAL_INFEASIBLE
            text += " (iterate diverges along a ray of unboundedness)"
        if usable and status in (Status.SOLVED, Status.INACCURATE, Status.MAX_ITERATIONS):
            z = form.cone_dual(_vec(sol.y, form.n_eq), _vec(sol.z, form.n_in))
            s = np.asarray(program.b, float) - program.A @ x
        else:
            x, z, s = np.zeros(n), np.zeros(m), np.zeros(m)
        return RawSolution(
            x=x, z=z, s=s, status=status, iterations=_iterations(sol.extras),
            backend_status=text or ("solved" if sol.found else ""),
            timings={"setup": t1 - t0, "solve": t2 - t1},
        )


def _vec(value: Any, size: int) -> np.ndarray | None:
    if value is None or size == 0:
        return None
    arr = np.asarray(value, dtype=float).reshape(-1)
    return arr if arr.shape == (size,) else None
