r"""Optimization-based dynamics: one cone program per time step, for any task.

A task (:mod:`bilevel.tasks`) gives the step's program for ``(q, v_prev, u)`` and its data
derivatives; this module does everything that is not physics. The program's first ``nq``
primal variables are the next generalized velocity ``v``, and

- ``quasi_dynamic`` mode (the paper's): state ``x = q``, ``v_prev = 0``, ``x+ = q + h v``;
- ``dynamic`` mode: state ``x = [q, v_prev]`` (momentum carried), ``x+ = [q + h v, v]``.

Jacobians. With ``dv/dtheta`` from the KKT derivative of the step's program
(:meth:`bilevel.KKTSystem.jacobian` on the task's :class:`bilevel.SparseDirections`,
``theta = [q, v_prev, u]``) at the solution (``kappa = 0``) or at its central-path point
``s o z = kappa e`` (``kappa > 0``, smooth through stiction and contact changes):

.. math::

    \text{quasi-dynamic:}\quad A = I + h\,\frac{\partial v}{\partial q},\quad
    B = h\,\frac{\partial v}{\partial u};\qquad
    \text{dynamic:}\quad A = \begin{bmatrix} I + h\,v_q & h\,v_{v} \\ v_q & v_{v}
    \end{bmatrix},\quad B = \begin{bmatrix} h\,v_u \\ v_u \end{bmatrix}.

``gradient.method = "finite_difference"`` replaces them by central differences of ``step``
(the checked fallback). The last few solves are cached by ``(x, u)``: iLQR linearizes the
trajectory its line search just rolled out, and the study reads contact forces on the
replayed one, so those ask for solves that were just made.

Warm starts (``solver.warm_start``, on by default). A rollout asks for the same time step
at a state and control close to the last ones, and Coulomb's fixed point for programs that
differ only in ``b``: such a program is first solved by Newton steps on its KKT conditions
from the nearby solution (:func:`bilevel.solvers.warm_solve`), and the backend is called
only where they miss ``kkt_tolerance``. On the box study's plans that leaves about one
program in twenty to Clarabel. Every answer meets the same tolerance, but which nearby
solution a step starts from depends on what was solved before, so two models that have
seen different programs agree to the tolerance's order (about 1e-12 relative on ``v``),
not bit for bit; ``warm_start = false`` takes every program to the backend.
"""

from __future__ import annotations

import inspect
import math
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from bilevel._checks import all_finite
from bilevel.cone_program import ConeProgram
from bilevel.config import Config, resolve
from bilevel.errors import InvalidInputError, SolverError
from bilevel.sensitivity import (
    CoulombRows,
    KKTSystem,
    SparseDirections,
    central_derivative,
    central_point,
    compiled_enabled,
    coulomb_fixed_point,
    coulomb_shift_derivatives,
)
from bilevel.solution import Solution, Status
from bilevel.solvers import make_backend, solve_error, solve_with, warm_solve
from bilevel.tasks import StateLayout, StepData, Task, make_task
from contact_models import make_contact_model
from contact_models.base import STICK_SPEED, ContactModel

__all__ = ["DynamicsOptions", "FixedPointChain", "OptimizationDynamics", "SolvedStep",
           "make_dynamics"]


@dataclass(frozen=True)
class DynamicsOptions:
    """Everything the generic dynamics needs that is not physics.

    Attributes
    ----------
    mode : ``"quasi_dynamic"`` (state ``q``) or ``"dynamic"`` (state ``[q, v]``).
    kappa : complementarity of the Jacobians when ``jacobians`` is not given one.
    gradient_method : ``"implicit"`` (KKT derivative) or ``"finite_difference"``.
    fd_step : step of the central differences.
    solver : backend name (see :func:`bilevel.available_solvers`).
    solver_settings : forwarded to the backend.
    kkt_tolerance : relative KKT residual a refined solution must reach.
    cache_size : number of recent solves kept.
    contact_friction : ``"anitescu"``: one program per step, the pusher rows as the task
        emits them (Anitescu's relaxed cone); ``"coulomb"``: the fixed point of programs
        whose pusher rows are shifted by the contact model's Coulomb correction (module
        docstring).
    coulomb_iterations, coulomb_tolerance : at most that many programs per step, until the
        shift changes by at most the tolerance [m/s].
    warm_start, warm_steps : solve a program first by at most ``warm_steps`` Newton steps
        from a nearby solution (:func:`bilevel.solvers.warm_solve`): the Coulomb fixed
        point's previous program, else the last program solved at the same time index
        ``t``; the backend only where they miss ``kkt_tolerance``.
    """

    mode: str = "quasi_dynamic"
    kappa: float = 1e-4
    gradient_method: str = "implicit"
    fd_step: float = 1e-7
    solver: str = "clarabel"
    solver_settings: Mapping[str, Any] = field(default_factory=dict)
    kkt_tolerance: float = 1e-10
    cache_size: int = 108
    contact_friction: str = "coulomb"
    coulomb_iterations: int = 25
    coulomb_tolerance: float = 1e-13
    warm_start: bool = True
    warm_steps: int = 8

    @classmethod
    def from_config(cls, config: Config) -> DynamicsOptions:
        return cls(mode=config.task.mode, kappa=config.gradient.kappa,
                   gradient_method=config.gradient.method, fd_step=config.gradient.fd_step,
                   solver=config.solver.name, solver_settings=dict(config.solver.settings),
                   kkt_tolerance=config.solver.kkt_tolerance,
                   cache_size=4 * (config.task.horizon + 1),
                   contact_friction=config.task.contact_friction,
                   coulomb_iterations=config.task.coulomb_iterations,
                   warm_start=config.solver.warm_start, warm_steps=config.solver.warm_steps)


@dataclass
class FixedPointChain:
    r"""The chain rule through the Coulomb fixed point ``v = S(theta, c)``, ``c = c(theta, v)``.

    With ``S_c = dv/dc`` (the KKT derivative along the shifted rows, ``dv_shift`` (nq, r)),
    ``c_v`` (``shift.d_velocity`` (r, nq)) and ``c_theta`` the shift's explicit derivative
    along some data directions (r, p):

    .. math:: (I - S_c c_v)\, \frac{dv}{d\theta} = S_\theta + S_c c_\theta .

    :meth:`forward` gives ``dv/dtheta`` (nq, p); :meth:`adjoint` the gradient of
    ``g' v`` through the fixed point (the adjoint of the program taken at ``M^{-T} g``).
    """

    shift: Any  # bilevel.tasks.base.RowShift
    dv_shift: np.ndarray  # (nq, r)
    lhs: np.ndarray  # (nq, nq): I - S_c c_v

    def forward(self, system: KKTSystem, directions: SparseDirections,
                c_theta: np.ndarray | None) -> np.ndarray:
        """``dv/dtheta`` (nq, p) along ``directions`` (whose shift derivative is
        ``c_theta`` (r, p), or None if the shift does not depend on them)."""
        nq = self.lhs.shape[0]
        rhs = system.jacobian(directions)[0][:nq]
        if c_theta is not None:
            rhs = rhs + self.dv_shift @ c_theta
        return np.linalg.solve(self.lhs, rhs)

    def adjoint_weights(self, g: np.ndarray) -> np.ndarray:
        """``b = M^{-T} g`` (nq,): the weights on ``v`` of the program's own adjoint, so that
        ``g' dv/dtheta = b' S_theta + (b' S_c) c_theta``."""
        return np.linalg.solve(self.lhs.T, g)


@dataclass
class SolvedStep:
    """What one step's solve left behind, for Jacobians and readouts on the same (x, u):
    the program it solved (with ``coulomb``, the fixed point's shifted program), the task's
    data of the program and the refined solution."""

    program: ConeProgram
    data: StepData
    solution: Solution
    coulomb: bool = False  # the program is the Coulomb fixed point's
    coulomb_iterations: int = 0


class OptimizationDynamics:
    """The time step of a task as a cone program (module docstring).

    Build it with :func:`make_dynamics` (from a config) or directly from a task and
    :class:`DynamicsOptions`. Attributes: ``task``, ``nx``, ``nu``, ``nq``, ``x0``,
    ``layout`` (:class:`~bilevel.tasks.StateLayout` of the state), ``n_points``, ``mode``,
    ``h``, ``contact_model``, ``options``, ``solve_count`` (lower-level programs solved so
    far), ``warm_count`` (how many of them by warm-started Newton steps, not the backend).
    """

    def __init__(self, task: Task, options: DynamicsOptions | None = None):
        self.task = task
        self.options = options = options or DynamicsOptions()
        if options.mode not in ("quasi_dynamic", "dynamic"):
            raise InvalidInputError("mode", f"must be 'quasi_dynamic' or 'dynamic', got "
                                            f"{options.mode!r}")
        if options.contact_friction not in ("anitescu", "coulomb"):
            raise InvalidInputError("task.contact_friction", "must be 'anitescu' or 'coulomb', "
                                    f"got {options.contact_friction!r}")
        if options.gradient_method not in ("implicit", "finite_difference"):
            raise InvalidInputError("gradient.method", "must be 'implicit' or "
                                    f"'finite_difference', got {options.gradient_method!r}")
        self.mode = options.mode
        self.velocity = options.mode == "dynamic"
        self.h = task.h
        self.nq = task.nq
        self.nu = task.nu
        self.nx = 2 * task.nq if self.velocity else task.nq
        self.n_points = task.n_points
        self.contact_model = task.contact_model
        self.layout: StateLayout = task.layout.with_velocity(self.velocity)
        q0 = np.asarray(task.q0, dtype=float)
        self.x0 = np.concatenate([q0, np.zeros(self.nq)]) if self.velocity else q0.copy()
        self.kappa = options.kappa
        self.solver_name = options.solver
        self._backend = make_backend(options.solver, **dict(options.solver_settings))
        # backends with per-key state (ProxQP warm starts) take the time index as key
        self._keyed_backend = "key" in inspect.signature(self._backend.solve_raw).parameters
        self.solve_count = 0
        self.warm_count = 0
        self._solves: OrderedDict[bytes, SolvedStep] = OrderedDict()
        self._coulomb_warm: dict[int, np.ndarray] = {}  # last fixed point's shift per step
        self._last_solution: dict[int, Solution] = {}  # last program solved per step
        # the fixed point in one compiled call: the default correction of polyhedral rows
        self._compiled_coulomb = (
            options.contact_friction == "coulomb" and options.warm_start
            and type(task).coulomb_shift is Task.coulomb_shift
            and type(task.contact_model).coulomb_shift is ContactModel.coulomb_shift
            and getattr(task.contact_model, "cone_form", None) == "polyhedral")
        self._zero_velocity = np.zeros(self.nq)

    # ------------------------------------------------------------------ helpers
    def _check(self, x: Any, u: Any) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.shape != (self.nx,):
            raise InvalidInputError("x", f"must have shape ({self.nx},), got {x.shape}")
        if u.shape != (self.nu,):
            raise InvalidInputError("u", f"must have shape ({self.nu},), got {u.shape}")
        if not all_finite(x):
            raise InvalidInputError("x", "contains non-finite values")
        if not all_finite(u):
            raise InvalidInputError("u", "contains non-finite values")
        return x, u

    def _split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nq = self.nq
        return (x[:nq], x[nq:]) if self.velocity else (x, self._zero_velocity)

    def _solve(self, x: np.ndarray, u: np.ndarray, t: int | None = None) -> SolvedStep:
        key = x.tobytes() + u.tobytes()
        hit = self._solves.get(key)
        if hit is not None:
            return hit
        q, v_prev = self._split(x)
        program, data = self.task.program(q, v_prev, u)
        if self.options.contact_friction == "coulomb":
            step = self._coulomb_fixed_point(program, data, x, u, t)
        else:
            step = SolvedStep(program, data, self._solve_program(
                program, x, u, t, self._last_solution.get(t) if t is not None else None))
        if t is not None:
            self._last_solution[t] = step.solution
        if len(self._solves) >= self.options.cache_size:
            self._solves.popitem(last=False)  # oldest first
        self._solves[key] = step
        return step

    def _solve_program(self, program: ConeProgram, x: np.ndarray, u: np.ndarray,
                       t: int | None, start: Solution | None = None) -> Solution:
        """``program`` solved: from ``start`` by Newton steps if warm starts are on and they
        meet the tolerance, else by the backend (raises SolverError if unsolved)."""
        if start is not None and self.options.warm_start:
            solution = warm_solve(program, start, self.solver_name,
                                  kkt_tolerance=self.options.kkt_tolerance,
                                  max_steps=self.options.warm_steps)
            if solution is not None:
                self.solve_count += 1
                self.warm_count += 1
                return solution
        solution = solve_with(self._backend, program, self.solver_name,
                              kkt_tolerance=self.options.kkt_tolerance,
                              key=t if self._keyed_backend else None)
        self.solve_count += 1
        if not solution.solved:
            raise solve_error(solution, f"at x={x.tolist()}, u={u.tolist()}")
        return solution

    def _coulomb_fixed_point(self, base: ConeProgram, data: StepData, x: np.ndarray,
                             u: np.ndarray, t: int | None) -> SolvedStep:
        r"""Programs with the contact rows' ``b`` shifted by ``c`` until ``c = c(v(c))``.

        ``v(c)`` is the solution of the program shifted by ``c`` and ``c(v)`` the contact
        model's correction; ``c_0 = 0`` is Anitescu's program. Plain iteration
        ``c <- c(v(c))`` converges linearly (a dozen programs for a sliding point), so the
        fixed point is found by Newton steps on ``F(c) = c(v(c)) - c`` from the first
        program on, with ``dF/dc = c_v v_c - I`` from the KKT derivative of the shifted
        program along the shifted rows; after a step that did not lower ``|F|`` the plain
        update is taken.
        Stops when ``|F(c)|_inf <= coulomb_tolerance``; each program counts as a solve.
        With the time index ``t`` the iteration starts from the shift the last fixed point
        of step ``t`` ended at (rollouts revisit nearby states at the same step): one or
        two programs instead of two or three. With warm starts, the first program is started
        from the last solution of step ``t`` and every later one from the program before it
        (only ``b`` moved), so most of them need no backend call.
        """
        r = self.task.contact_rows.stop - self.task.contact_rows.start
        warm = self._coulomb_warm.get(t) if t is not None else None
        if warm is not None and warm.shape != (r,):
            warm = None
        shift: np.ndarray | float = 0.0 if warm is None else warm
        last = self._last_solution.get(t) if t is not None else None
        program = first = None  # first: the first program's solution, if the backend made it
        if self._compiled_coulomb and compiled_enabled():
            if last is None or not self._fits(base, last):
                program = self._shifted(base, warm)
                first = self._solve_program(program, x, u, t)
            fast = self._compiled_fixed_point(
                base, data, last if first is None else first,
                np.zeros(r) if warm is None else warm, t, first_counted=first is not None)
            if fast is not None:
                return fast
        if program is None:
            program = self._shifted(base, warm)
        if first is None:
            first = self._solve_program(program, x, u, t, last)
        step = SolvedStep(program, data, first)
        best = np.inf
        for k in range(1, self.options.coulomb_iterations + 1):
            new = self.task.coulomb_shift(data, step.solution.x[: self.nq], True, config=False)
            residual = new.shift - shift
            size = float(np.max(np.abs(residual), initial=0.0))
            if size <= self.options.coulomb_tolerance:
                if t is not None:
                    self._coulomb_warm[t] = (np.full(new.shift.shape, shift)
                                             if np.isscalar(shift) else shift.copy())
                return SolvedStep(step.program, data, step.solution, True, k - 1)
            if size >= best:
                update = residual  # Newton did not help: the plain fixed-point update
            else:
                sol = step.solution
                r = new.rows.size
                db = np.zeros((step.program.m, r))
                db[new.rows, np.arange(r)] = 1.0
                dv_dc = KKTSystem(step.program, sol.x, sol.s, sol.z).jacobian(db=db)[0]
                jac = new.d_velocity @ dv_dc[: self.nq] - np.eye(r)
                try:
                    update = -np.linalg.solve(jac, residual)
                except np.linalg.LinAlgError:
                    update = -np.linalg.lstsq(jac, residual, rcond=None)[0]
            best = min(best, size)
            shift = np.maximum(shift + update, 0.0)
            program = self._shifted(base, shift)
            step = SolvedStep(program, data,
                              self._solve_program(program, x, u, t, step.solution))
        raise SolverError("coulomb_not_converged",
                          f"the Coulomb fixed point did not converge in "
                          f"{self.options.coulomb_iterations} programs at x={x.tolist()}, "
                          f"u={u.tolist()}")

    @staticmethod
    def _fits(program: ConeProgram, solution: Solution) -> bool:
        return solution.x.shape == (program.n,) and solution.s.shape == (program.m,)

    def _shifted(self, base: ConeProgram, shift: np.ndarray | None) -> ConeProgram:
        """``base`` with its contact rows' ``b`` shifted by ``shift`` (``base`` for None)."""
        if shift is None:
            return base
        b = base.b.copy()
        b[self.task.contact_rows] += shift
        return ConeProgram(base.P, base.q, base.A, b, base.cones, structure=base.structure,
                           validate=False)

    def _compiled_fixed_point(self, base: ConeProgram, data: StepData, start: Solution,
                              shift: np.ndarray, t: int | None,
                              first_counted: bool = False) -> SolvedStep | None:
        """:meth:`_coulomb_fixed_point` in one compiled call, every program warm-started
        (:func:`bilevel.sensitivity.coulomb_fixed_point`) from ``start`` (``first_counted``:
        ``start`` already solves ``base`` shifted by ``shift``, and was counted), for the
        default Coulomb correction of polyhedral contact rows on the dense compiled path;
        None where that call does not finish (a polish misses the tolerance, a singular
        Newton system on the shift), and the general loop then solves the step (its backend
        calls included)."""
        if not self._fits(base, start):
            return None
        geometry = data.geometry
        if geometry is None:
            geometry = data.geometry = self.task.contact_geometry(data.q, False)
        rows = self.task.contact_rows
        if rows.stop - rows.start != 2 * geometry.n_points:
            return None
        opts = self.options
        found = coulomb_fixed_point(
            base, rows.start, self.nq, geometry.Jt, geometry.cols, self.task.table.mu_pusher,
            (start.x, start.s, start.z), shift, stick_speed=STICK_SPEED,
            max_programs=opts.coulomb_iterations, tolerance=opts.coulomb_tolerance,
            max_steps=opts.warm_steps, kkt_tolerance=opts.kkt_tolerance)
        if found is None:
            return None
        x, s, z, residual, shift, programs, objective = found
        program = self._shifted(base, shift)
        solution = Solution(x=x, z=z, s=s, status=Status.SOLVED, solver=self.solver_name,
                            objective=objective, kkt_residual=residual,
                            timings={"compiled_fixed_point": 1.0,
                                     "warm": float(programs > 1 or not first_counted)})
        warm_programs = programs - (1 if first_counted else 0)  # the rest are new
        self.solve_count += warm_programs
        self.warm_count += warm_programs
        if t is not None:
            self._coulomb_warm[t] = shift.copy()
        return SolvedStep(program, data, solution, True, programs - 1)

    def _next_state(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        q_next = x[: self.nq] + self.h * v
        return np.concatenate([q_next, v]) if self.velocity else q_next

    # ------------------------------------------------------------------ public API
    def program(self, x: Any, u: Any) -> ConeProgram:
        """The step's :class:`~bilevel.ConeProgram` at ``(x, u)``: the task's program, or
        with ``contact_friction = "coulomb"`` the fixed point's (found by solving)."""
        x, u = self._check(x, u)
        if self.options.contact_friction == "coulomb":
            return self._solve(x, u).program
        return self.task.program(*self._split(x), u)[0]

    def solve(self, x: Any, u: Any, t: int | None = None) -> Solution:
        """The step's refined :class:`~bilevel.Solution` (raises SolverError if unsolved)."""
        x, u = self._check(x, u)
        return self._solve(x, u, t).solution

    def step(self, x: Any, u: Any, t: int | None = None) -> np.ndarray:
        """``x_{t+1}`` from ``(x_t, u_t)``; ``t`` is the time index, which backends with
        per-step state use (ProxQP warm-starts from the last solve of step t).

        Raises
        ------
        SolverError
            The lower-level program was not solved to the KKT tolerance.
        InvalidInputError
            Wrong length or non-finite ``x`` or ``u``.
        """
        x, u = self._check(x, u)
        v = self._solve(x, u, t).solution.x[: self.nq]
        return self._next_state(x, v)

    def jacobians(
        self, x: Any, u: Any, t: int | None = None, kappa: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)``: ``A = dx+/dx`` (nx, nx), ``B = dx+/du`` (nx, nu); ``t`` is the time
        index (the optimizers pass it; unused here).

        ``kappa=None`` uses ``options.kappa``; ``0.0`` is the exact derivative; ``kappa >
        0`` differentiates at the central-path point ``s o z = kappa e``. A preceding
        ``step`` on the same ``(x, u)`` is reused.
        """
        x, u = self._check(x, u)
        kappa = self.kappa if kappa is None else float(kappa)
        if not (math.isfinite(kappa) and kappa >= 0):
            raise InvalidInputError("kappa", f"must be finite and >= 0, got {kappa}")
        if self.options.gradient_method == "finite_difference":
            return self._fd_jacobians(x, u, t)
        dv = self._velocity_derivative(x, u, t, kappa)
        nq, h = self.nq, self.h
        dv_dq, dv_du = dv[:, :nq], dv[:, -self.nu :]
        if not self.velocity:
            A = dv_dq * h  # a new C-contiguous array: its flat view steps along the diagonal
            A.ravel()[:: nq + 1] += 1.0
            return A, dv_du * h
        dv_dv = dv[:, nq : 2 * nq]
        A = np.empty((self.nx, self.nx))
        A[:nq, :nq] = h * dv_dq
        A[:nq, :nq][np.diag_indices(nq)] += 1.0
        A[:nq, nq:] = h * dv_dv
        A[nq:, :nq] = dv_dq
        A[nq:, nq:] = dv_dv
        return A, np.vstack([h * dv_du, dv_du])

    def velocity_derivative(self, x: Any, u: Any, t: int | None = None,
                            kappa: float | None = None) -> np.ndarray:
        """``dv/dtheta`` (nq, p) of the next velocity, ``theta = [q, v_prev (dynamic), u]``."""
        x, u = self._check(x, u)
        return self._velocity_derivative(x, u, t, self.kappa if kappa is None else float(kappa))

    def _velocity_derivative(self, x: np.ndarray, u: np.ndarray, t: int | None,
                             kappa: float) -> np.ndarray:
        step = self._solve(x, u, t)
        if compiled_enabled() and (not step.coulomb or self._compiled_coulomb):
            dv = self._fused_derivative(step, kappa)
            if dv is not None:
                return dv
        system = self.kkt_system(step, kappa)
        directions = self.task.data_derivatives(step.data, self.velocity)
        if step.coulomb and self._compiled_coulomb and system.path == "compiled":
            return self._compiled_chain(step, system, directions)
        if step.coulomb:
            chain = self.fixed_point_chain(step, system)
            if chain is not None:
                return chain.forward(system, directions, chain.shift.d_theta)
        return system.jacobian(directions)[0][: self.nq]

    def _fused_derivative(self, step: SolvedStep, kappa: float) -> np.ndarray | None:
        """``dv/dtheta`` by :func:`bilevel.sensitivity.central_derivative`: what
        :meth:`kkt_system` with ``system.jacobian`` (or :meth:`_compiled_chain` for a
        Coulomb step) compute, in one compiled call; None where it does not apply."""
        nq, sol = self.nq, step.solution
        coulomb = None
        if step.coulomb:
            rows = self.task.contact_rows
            geometry = self.task.contact_geometry(step.data.q, True)
            if rows.stop - rows.start != 2 * geometry.n_points:
                return None
            coulomb = CoulombRows(rows.start, geometry.Jt, geometry.dJt, geometry.cols,
                                  sol.x[:nq], self.task.table.mu_pusher, STICK_SPEED)
        return central_derivative(step.program, sol.x, sol.s, sol.z, kappa,
                                  self.task.data_derivatives(step.data, self.velocity), nq,
                                  coulomb)

    def _compiled_chain(self, step: SolvedStep, system: KKTSystem,
                        directions: SparseDirections) -> np.ndarray:
        """:meth:`FixedPointChain.forward` for the default Coulomb correction of polyhedral
        rows: the data directions and the shifted rows' unit directions in one reduced
        solve, the shift's derivatives by a compiled kernel, the chain rule by numpy (where
        :meth:`_fused_derivative` found its small system exactly singular)."""
        program, nq = step.program, self.nq
        n, m = program.n, program.m
        rhs_x, rhs_b = directions.contract(system.x, system.z, n, m)
        p = rhs_x.shape[1]
        rows = self.task.contact_rows
        r = rows.stop - rows.start
        geometry = self.task.contact_geometry(step.data.q, True)
        d_velocity, d_config = coulomb_shift_derivatives(
            geometry.Jt, geometry.dJt, geometry.cols, step.solution.x[:nq],
            self.task.table.mu_pusher, nq, STICK_SPEED)
        if not (d_velocity.any() or d_config.any()):
            return system.solve_reduced(rhs_x, rhs_b)[0][:nq]
        both_x = np.zeros((n, p + r))
        both_x[:, :p] = rhs_x
        both_b = np.zeros((m, p + r))
        both_b[:, :p] = rhs_b
        both_b[rows.start + np.arange(r), p + np.arange(r)] = 1.0
        dv = system.solve_reduced(both_x, both_b)[0][:nq]
        dv_theta, dv_shift = dv[:, :p], dv[:, p:]
        lhs = -(dv_shift @ d_velocity)
        lhs[np.diag_indices(nq)] += 1.0
        rhs = dv_theta.copy()
        rhs[:, :nq] += dv_shift @ d_config  # the shift depends on theta through q only
        return np.linalg.solve(lhs, rhs)

    def solved_step(self, x: Any, u: Any, t: int | None = None) -> SolvedStep:
        """The step's :class:`SolvedStep`: the program the step solved (the Coulomb fixed
        point's, if so), the task's data for it and the refined solution (cached)."""
        x, u = self._check(x, u)
        return self._solve(x, u, t)

    def kkt_system(self, step: SolvedStep, kappa: float) -> KKTSystem:
        """The factored KKT system of a solved step at the solution (``kappa = 0``) or at its
        central-path point ``s o z = kappa e``."""
        sol = step.solution
        y, s, z = sol.x, sol.s, sol.z
        if kappa > 0:
            y, s, z, _ = central_point(step.program, y, s, z, kappa)
        return KKTSystem(step.program, y, s, z)

    def fixed_point_chain(self, step: SolvedStep, system: KKTSystem) -> FixedPointChain | None:
        """The Coulomb fixed point's chain rule at a solved step (see :class:`FixedPointChain`);
        None when every point sticks or is apart (the shift is 0 with zero derivatives, so
        the program's own derivative is the fixed point's)."""
        shift = self.task.coulomb_shift(step.data, step.solution.x[: self.nq], True,
                                        self.velocity)
        if not (shift.d_velocity.any() or shift.d_theta.any()):
            return None
        r, m = shift.rows.size, step.program.m
        db = np.zeros((m, r))
        db[shift.rows, np.arange(r)] = 1.0
        dv_shift = system.jacobian(db=db)[0][: self.nq]
        return FixedPointChain(shift, dv_shift,
                               np.eye(self.nq) - dv_shift @ shift.d_velocity)

    def _fd_jacobians(self, x: np.ndarray, u: np.ndarray, t: int | None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Central finite differences of ``step`` (the checked fallback)."""
        eps = self.options.fd_step
        A = np.empty((self.nx, self.nx))
        B = np.empty((self.nx, self.nu))
        for j in range(self.nx):
            dx = np.zeros(self.nx)
            dx[j] = eps
            A[:, j] = (self.step(x + dx, u, t) - self.step(x - dx, u, t)) / (2 * eps)
        for j in range(self.nu):
            du = np.zeros(self.nu)
            du[j] = eps
            B[:, j] = (self.step(x, u + du, t) - self.step(x, u - du, t)) / (2 * eps)
        return A, B

    # ------------------------------------------------------------------ readouts
    def contact_forces(self, x: Any, u: Any, t: int | None = None) -> np.ndarray:
        """(n_points, 2): normal and tangential contact force on each point [N]."""
        x, u = self._check(x, u)
        step = self._solve(x, u, t)
        return self.task.contact_forces(step.data, step.solution.z)

    def readouts(self, x: Any, u: Any, t: int | None = None) -> dict[str, Any]:
        """The task's readouts of the step (contact forces and task-specific ones)."""
        x, u = self._check(x, u)
        step = self._solve(x, u, t)
        return self.task.readouts(step.data, step.solution.x, step.solution.z)

    def clear_cache(self) -> None:
        """Forget cached solves and warm starts (benchmarks time fresh solves)."""
        self._solves.clear()
        self._coulomb_warm.clear()
        self._last_solution.clear()
        cache = getattr(self.task, "_geometry_cache", None)
        if cache is not None:
            cache.clear()

    # ------------------------------------------------------------------ for costs
    def points(self, x: Any) -> np.ndarray:
        """(n_points, 2) pusher point positions."""
        return self.layout.points_of(np.asarray(x, dtype=float))

    def signed_distance(self, x: Any) -> np.ndarray:
        """(n_points,) signed distance of each point's surface from the object [m]."""
        if type(x) is not np.ndarray or x.dtype != np.float64:
            x = np.asarray(x, dtype=float)
        return self.task.signed_distance(x[: self.nq])[0]

    def signed_distance_jacobian(self, x: Any) -> np.ndarray:
        """(n_points, nx) derivative of :meth:`signed_distance`."""
        _, dphi = self.task.signed_distance(np.asarray(x, dtype=float)[: self.nq], True)
        out = np.zeros((self.n_points, self.nx))
        out[:, : self.nq] = dphi
        return out

    def smoothed(self, friction_smoothing: float) -> OptimizationDynamics:
        """The same dynamics on the task's smoothed forward model (continuation)."""
        return OptimizationDynamics(self.task.smoothed(friction_smoothing), self.options)

    def relaxed(self) -> OptimizationDynamics:
        """The same dynamics with Anitescu's relaxed pusher cone (one program per step):
        a smoothing of Coulomb's law for the early stages of a continuation."""
        if self.options.contact_friction == "anitescu":
            return self
        return OptimizationDynamics(self.task, replace(self.options,
                                                       contact_friction="anitescu"))

    # ------------------------------------------------------------------ task passthrough
    @property
    def params(self) -> Any:
        """The task's physical parameters (``task.params``)."""
        return self.task.params

    @property
    def contact_rows(self) -> slice:
        """Rows of the step's program that are the contact model's cones."""
        return self.task.contact_rows

    pusher_rows = contact_rows

    def __repr__(self) -> str:
        return (f"OptimizationDynamics({self.task!r}, mode={self.mode!r}, "
                f"solver={self.solver_name!r})")


def make_dynamics(config: Mapping[str, Any] | Config | None = None) -> OptimizationDynamics:
    """Build the dynamics of the configured task from a nested config (every key optional).

    Example: ``make_dynamics({"contact_model": {"name": "fdlc", "n_points": 4}})``.
    Tables read: ``task``, ``contact_model``, ``solver``, ``gradient``.

    Raises
    ------
    ConfigError
        Unknown key, wrong type or out-of-range value (negative mass, friction, width, time
        step; fdlc with fewer than 2 points; unknown task, contact model or solver).
    """
    cfg = resolve(config)
    contact_model = make_contact_model(cfg.contact_model.name, cfg.contact_model.model_dump())
    task = make_task(cfg.task, contact_model)
    return OptimizationDynamics(task, DynamicsOptions.from_config(cfg))


#: The former name of the box-rotation dynamics (now any task's).
BoxRotationDynamics = OptimizationDynamics
