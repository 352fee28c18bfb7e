r"""Optimization-based dynamics of the box-rotation task: one cone program per time step.

Configuration ``q = [theta, p_1, ..., p_N]`` (box yaw, pusher points), controls
``u = [u_1, ..., u_N]`` (a force on each point). Unknowns of the step's program: the next
generalized velocity ``v`` and the friction epigraph ``sigma``; ``q+ = q + h v``.

.. math::

    \min_{v,\sigma}\ \tfrac12 v^\top H v - v^\top (M v_{prev} + h B u + h f_c)
        + h\,\tau_{max}\,\sigma
    \quad\text{s.t.}\quad \sigma \ge |\omega|,\quad
    (\phi_i/h + J_{n,i} v,\ \mu_p J_{t,i} v) \in \mathrm{SOC}(2)\ \ \forall i,

with ``H = M + H_c``, ``M = diag(I_box, m_1, m_1, ...)``, ``(H_c, f_c)`` the contact model's
coupling (FDLC springs), ``tau_max`` the corner-friction torque limit (see
:mod:`bilevel.tasks.box_rotation`) and ``v_prev = 0`` in ``quasi_dynamic`` mode (state
``x = q``) or the previous velocity in ``dynamic`` mode (state ``x = [q, qdot]``). The duals
of the pusher cones are the contact impulses: normal ``z_0``, tangential ``mu_p z_1``.

Both planar cones are polyhedral in exact arithmetic (``SOC(2)`` is two linear rows), and
the program is emitted that way: ``sigma +- omega >= 0`` and
``phi_i/h + J_n v +- mu_p J_t v >= 0``. Every backend, QP solvers included, then solves the
task, and the cone algebra is elementwise. The smoothed friction of continuation stages
(:meth:`BoxRotationDynamics.smoothed`) adds a quadratic term and stays a QP. Note that
``kappa`` is the complementarity of each orthant row.

Jacobians ``A = dx+/dx``, ``B = dx+/du`` come from the KKT derivative of that program
(:mod:`bilevel.sensitivity`) with analytic data derivatives ``dP, dq, dA, db``.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from bilevel.cone_program import ConeProgram, NonnegativeCone
from bilevel.config import Config, resolve
from bilevel.errors import InvalidInputError, SolverError
from bilevel.sensitivity import KKTSystem, central_point
from bilevel.solution import Solution
from bilevel.solvers import make_backend, solve_with
from bilevel.tasks.box_rotation import BoxParameters, initial_points, point_geometry
from contact_models import ContactModel, make_contact_model

__all__ = ["BoxRotationDynamics", "make_dynamics"]


@dataclass
class _Step:
    """What one solve left behind, for Jacobians and forces on the same (x, u)."""

    program: ConeProgram
    solution: Solution
    geometry: Any
    coupling: Any
    rows: Any


class BoxRotationDynamics:
    """The box-rotation task's time step as a cone program (see the module docstring).

    Build it with :func:`make_dynamics`. Attributes: ``nx``, ``nu``, ``x0`` (yaw 0, points on
    the left face at its centre), ``n_points``, ``mode``, ``params``, ``contact_model``,
    ``solve_count`` (lower-level solves so far).
    """

    def __init__(self, config: Config):
        self.config = config
        task = config.task
        self.params = BoxParameters(
            box_side=task.box_side, box_mass=task.box_mass, mu_surface=task.mu_surface,
            mu_pusher=task.mu_pusher, time_step=task.time_step, gravity=task.gravity,
            pusher_mass=task.pusher_mass, pusher_radius=task.pusher_radius,
        )
        self.contact_model: ContactModel = make_contact_model(
            config.contact_model.name, config.contact_model.model_dump()
        )
        self.mode = task.mode
        self.h = task.time_step
        self.friction_smoothing = task.friction_smoothing
        self.n_points = N = self.contact_model.n_points
        self.nq = 1 + 2 * N
        self.nx = self.nq if self.mode == "quasi_dynamic" else 2 * self.nq
        self.nu = 2 * N
        masses = task.pusher_mass * self.contact_model.mass_fractions()
        self.mass_matrix = np.diag(np.concatenate([[self.params.inertia], np.repeat(masses, 2)]))
        points = initial_points(self.contact_model.offsets(), self.params)
        q0 = np.concatenate([[0.0], points.ravel()])
        self.x0 = q0 if self.mode == "quasi_dynamic" else np.concatenate([q0, np.zeros(self.nq)])
        self.kappa = config.gradient.kappa
        self.gradient_method = config.gradient.method
        self.fd_step = config.gradient.fd_step
        self.solver_name = config.solver.name
        self.kkt_tolerance = config.solver.kkt_tolerance
        self._backend = make_backend(config.solver.name, **config.solver.settings)
        # backends that keep per-key state (ProxQP warm starts) get the time index as key
        self._keyed_backend = "key" in inspect.signature(self._backend.solve_raw).parameters
        self.solve_count = 0
        # recent solves by (x, u): iLQR linearizes the trajectory its line search just
        # rolled out, so the last horizon's worth of steps are asked for again
        self._solves: dict[bytes, _Step] = {}
        self.cache_size = 4 * (config.task.horizon + 1)
        self._geometry_cache: dict[bytes, Any] = {}
        self._build_layout()

    # ------------------------------------------------------------------ program layout
    def _build_layout(self) -> None:
        nq, N = self.nq, self.n_points
        self.sigma = nq  # friction epigraph variable
        # smoothed friction: a viscous part a of omega, |omega - a| <= sigma (Huber)
        self.viscous = nq + 1 if self.friction_smoothing > 0 else None
        self.n = nq + (2 if self.viscous is not None else 1)
        self.m = 2 + 2 * N
        self.cones = (NonnegativeCone(2), NonnegativeCone(2 * N))
        P_mask = np.zeros((self.n, self.n), bool)
        P_mask[0, 0] = True
        P_mask[1:nq, 1:nq] = True
        A_mask = np.zeros((self.m, self.n), bool)
        A_mask[:2, self.sigma] = True
        A_mask[:2, 0] = True
        if self.viscous is not None:
            P_mask[self.viscous, self.viscous] = True
            A_mask[:2, self.viscous] = True
        rows = 2
        for i in range(N):
            cols = [0, 1 + 2 * i, 2 + 2 * i]
            A_mask[rows + 2 * i, cols] = True
            A_mask[rows + 2 * i + 1, cols] = True
        self._structure = (P_mask, A_mask)
        self.pusher_rows = slice(2, self.m)

    def _check(self, x: Any, u: Any) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.shape != (self.nx,):
            raise InvalidInputError("x", f"must have shape ({self.nx},), got {x.shape}")
        if u.shape != (self.nu,):
            raise InvalidInputError("u", f"must have shape ({self.nu},), got {u.shape}")
        if not np.all(np.isfinite(x)):
            raise InvalidInputError("x", "contains non-finite values")
        if not np.all(np.isfinite(u)):
            raise InvalidInputError("u", "contains non-finite values")
        return x, u

    def _geometry(self, x: np.ndarray, derivatives: bool):
        """Contact geometry at ``x``; the last few are cached (rollouts, then the cost's
        signed-distance term, ask for the same states)."""
        q = x[: self.nq]
        key = q.tobytes()
        hit = self._geometry_cache.get(key)
        if hit is not None and (hit.dJn is not None or not derivatives):
            return hit
        geometry = point_geometry(q[0], q[1:].reshape(self.n_points, 2), self.params,
                                  derivatives)
        if len(self._geometry_cache) >= 128:
            self._geometry_cache.pop(next(iter(self._geometry_cache)))
        self._geometry_cache[key] = geometry
        return geometry

    def _pieces(self, x: np.ndarray, derivatives: bool):
        """Geometry, cone rows and coupling at ``x`` (with data derivatives if asked)."""
        points = x[1 : self.nq].reshape(self.n_points, 2)
        geometry = self._geometry(x, derivatives)
        rows = self.contact_model.contact_cones(geometry, self.h, self.params.mu_pusher)
        coupling = self.contact_model.coupling(points, self.h, derivatives)
        return geometry, rows, coupling

    def _assemble(self, x: np.ndarray, u: np.ndarray, derivatives: bool = False):
        nq, h = self.nq, self.h
        v_prev = x[nq:] if self.mode == "dynamic" else np.zeros(nq)
        geometry, rows, coupling = self._pieces(x, derivatives)
        P = np.zeros((self.n, self.n))
        P[:nq, :nq] = self.mass_matrix
        P[1:nq, 1:nq] += coupling.H
        qvec = np.zeros(self.n)
        qvec[:nq] = -(self.mass_matrix @ v_prev)
        qvec[1:nq] -= h * (u + coupling.f)
        tau_h = h * self.params.friction_torque_limit
        qvec[self.sigma] = tau_h
        A = np.zeros((self.m, self.n))
        b = np.zeros(self.m)
        # sigma + (omega - a) >= 0, sigma - (omega - a) >= 0  (a = 0 in the exact model)
        A[:2, self.sigma] = -1.0
        A[0, 0], A[1, 0] = -1.0, 1.0
        if self.viscous is not None:
            eps_omega = self.friction_smoothing / self.params.corner_radius
            P[self.viscous, self.viscous] = tau_h / eps_omega  # cost tau_h a^2 / (2 eps)
            A[0, self.viscous], A[1, self.viscous] = 1.0, -1.0
        A[self.pusher_rows, :nq] = -rows.G
        b[self.pusher_rows] = rows.g
        program = ConeProgram(P, qvec, A, b, self.cones, structure=self._structure,
                              validate=False)
        return program, geometry, coupling, rows

    # ------------------------------------------------------------------ public API
    def program(self, x: Any, u: Any) -> ConeProgram:
        """The step's :class:`~bilevel.ConeProgram` at ``(x, u)``."""
        x, u = self._check(x, u)
        return self._assemble(x, u)[0]

    def _solve(self, x: np.ndarray, u: np.ndarray, t: int | None = None) -> _Step:
        key = x.tobytes() + u.tobytes()
        hit = self._solves.get(key)
        if hit is not None:
            return hit
        program, geometry, coupling, rows = self._assemble(x, u)
        solution = solve_with(self._backend, program, self.solver_name,
                              kkt_tolerance=self.kkt_tolerance,
                              key=t if self._keyed_backend else None)
        self.solve_count += 1
        if not solution.solved:
            raise SolverError(
                solution.status.value,
                f"lower-level solve failed ({solution.status}, KKT residual "
                f"{solution.kkt_residual:.1e}) at x={x.tolist()}, u={u.tolist()}",
            )
        step = _Step(program, solution, geometry, coupling, rows)
        if len(self._solves) >= self.cache_size:
            self._solves.pop(next(iter(self._solves)))  # oldest first
        self._solves[key] = step
        return step

    def clear_cache(self) -> None:
        """Forget cached solves and geometry (benchmarks time fresh solves)."""
        self._solves.clear()
        self._geometry_cache.clear()

    def solve(self, x: Any, u: Any) -> Solution:
        """The step's refined :class:`~bilevel.Solution` (raises SolverError if unsolved)."""
        x, u = self._check(x, u)
        return self._solve(x, u).solution

    def _next_state(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        q_next = x[: self.nq] + self.h * v
        return q_next if self.mode == "quasi_dynamic" else np.concatenate([q_next, v])

    def step(self, x: Any, u: Any, t: int | None = None) -> np.ndarray:
        """``x_{t+1}`` from ``(x_t, u_t)``; ``t`` (optional) is the time index, which
        backends with per-step state use (ProxQP warm-starts from the last solve of step t).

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

    def contact_forces(self, x: Any, u: Any) -> np.ndarray:
        """(n_points, 2): normal and tangential contact force on each point [N] during the step."""
        x, u = self._check(x, u)
        z = self._solve(x, u).solution.z[self.pusher_rows]
        return self.contact_model.forces_from_duals(z, self.h, self.params.mu_pusher)

    def friction_torque(self, x: Any, u: Any) -> float:
        """Corner friction torque on the box during the step [N m]."""
        x, u = self._check(x, u)
        z = self._solve(x, u).solution.z
        return float((z[0] - z[1]) / self.h)

    def jacobians(
        self, x: Any, u: Any, t: int | None = None, kappa: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)``: ``A = dx+/dx`` (nx, nx), ``B = dx+/du`` (nx, nu); ``t`` is the time
        index (the optimizers pass it; unused here).

        ``kappa=None`` uses the configured ``gradient.kappa``; ``0.0`` is the exact
        derivative; ``kappa > 0`` differentiates at the central-path point
        ``s o z = kappa e`` (smooth through stiction and contact changes). A preceding
        ``step`` on the same ``(x, u)`` is reused.
        """
        x, u = self._check(x, u)
        kappa = self.kappa if kappa is None else float(kappa)
        if not (np.isfinite(kappa) and kappa >= 0):
            raise InvalidInputError("kappa", f"must be finite and >= 0, got {kappa}")
        if self.gradient_method == "finite_difference":
            return self._fd_jacobians(x, u)
        step = self._solve(x, u)
        dv_dx, dv_du = self._velocity_derivative(x, step, kappa)
        h = self.h
        if self.mode == "quasi_dynamic":
            return np.eye(self.nx) + h * dv_dx, h * dv_du
        A = np.zeros((self.nx, self.nx))
        A[: self.nq, : self.nq] = np.eye(self.nq)
        A[: self.nq] += h * dv_dx
        A[self.nq :] = dv_dx
        return A, np.vstack([h * dv_du, dv_du])

    def _velocity_derivative(self, x: np.ndarray, step: _Step, kappa: float):
        program, sol = step.program, step.solution
        nq, nx, nu, n, m = self.nq, self.nx, self.nu, self.n, self.m
        if step.rows.dG is None or step.coupling.dH is None:  # calc_diff: data derivatives
            step.geometry, step.rows, step.coupling = self._pieces(x, derivatives=True)
        y, s, z = sol.x, sol.s, sol.z
        if kappa > 0:
            y, s, z, _ = central_point(program, y, s, z, kappa)
        system = KKTSystem(program, y, s, z)
        p = nx + nu
        # data derivatives w.r.t. (x, u), contracted with the point:
        # rhs_x = -dP y - dq - dA' z,  rhs_b = db - dA y
        rhs_x = np.zeros((n, p))
        rhs_b = np.zeros((m, p))
        coupling, rows = step.coupling, step.rows
        v_p = y[1:nq]
        # dP: only the pusher block depends on the pusher positions (q indices 1..nq-1)
        rhs_x[1:nq, 1:nq] -= np.einsum("ijk,j->ik", coupling.dH, v_p)
        # dq: springs (positions), previous velocity (dynamic), controls
        rhs_x[1:nq, 1:nq] += self.h * coupling.df
        if self.mode == "dynamic":
            rhs_x[:nq, nq:nx] += self.mass_matrix
        rhs_x[1:nq, nx:] += self.h * np.eye(nu)
        # dA = -dG on the pusher rows (over v, w.r.t. q), db = dg
        z_p = z[self.pusher_rows]
        rhs_x[:nq, :nq] += np.einsum("rvk,r->vk", rows.dG, z_p)
        rhs_b[self.pusher_rows, :nq] += rows.dg + np.einsum("rvk,v->rk", rows.dG, y[:nq])
        dy, _, _ = system.solve_reduced(rhs_x, rhs_b)
        dv = dy[:nq]
        return dv[:, :nx], dv[:, nx:]

    def _fd_jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Central finite differences of ``step`` (the checked fallback)."""
        eps = self.fd_step
        A = np.empty((self.nx, self.nx))
        B = np.empty((self.nx, self.nu))
        for j in range(self.nx):
            dx = np.zeros(self.nx)
            dx[j] = eps
            A[:, j] = (self.step(x + dx, u) - self.step(x - dx, u)) / (2 * eps)
        for j in range(self.nu):
            du = np.zeros(self.nu)
            du[j] = eps
            B[:, j] = (self.step(x, u + du) - self.step(x, u - du)) / (2 * eps)
        return A, B

    # ------------------------------------------------------------------ helpers for costs
    def points(self, x: Any) -> np.ndarray:
        """(n_points, 2) pusher point positions."""
        return np.asarray(x, dtype=float)[1 : self.nq].reshape(self.n_points, 2)

    def signed_distance(self, x: Any) -> np.ndarray:
        """(n_points,) signed distance of each point's surface from the box [m]."""
        return self._geometry(np.asarray(x, dtype=float), derivatives=False).phi

    def signed_distance_jacobian(self, x: Any) -> np.ndarray:
        """(n_points, nx) derivative of :meth:`signed_distance`."""
        geometry = self._geometry(np.asarray(x, dtype=float), derivatives=True)
        out = np.zeros((self.n_points, self.nx))
        out[:, : self.nq] = geometry.dphi
        return out

    def smoothed(self, friction_smoothing: float) -> BoxRotationDynamics:
        r"""A copy whose corner friction is smoothed (Huber): viscous below the corner
        speed ``eps`` [m/s], Coulomb above it.

        The friction term ``h tau_max |omega|`` becomes
        :math:`h\,\tau_{max} \min_a (|\omega - a| + a^2 / (2 \epsilon_\omega))`,
        :math:`\epsilon_\omega = \epsilon / r_c`, i.e. a friction torque
        :math:`\tau_{max}\,\mathrm{clip}(\omega / \epsilon_\omega, -1, 1)`: an extra
        variable ``a`` with a quadratic cost, so the program stays a QP that every backend
        solves. ``friction_smoothing = 0`` is the exact model.
        """
        data = self.config.to_dict()
        data["task"]["friction_smoothing"] = float(friction_smoothing)
        copy = BoxRotationDynamics(resolve(data))
        # the geometry does not depend on the friction: share it with the exact model, whose
        # signed distances the cost evaluates at the smoothed model's states
        copy._geometry_cache = self._geometry_cache
        return copy

    def __repr__(self) -> str:
        return (f"BoxRotationDynamics({self.contact_model!r}, mode={self.mode!r}, "
                f"solver={self.solver_name!r})")


def make_dynamics(config: Mapping[str, Any] | Config | None = None) -> BoxRotationDynamics:
    """Build the box-rotation dynamics from a nested config mapping (every key optional).

    Example: ``make_dynamics({"contact_model": {"name": "fdlc", "n_points": 4}})``.
    Tables read: ``task``, ``contact_model``, ``solver``, ``gradient``.

    Raises
    ------
    ConfigError
        Unknown key, wrong type or out-of-range value (negative mass, friction, width, time
        step; fdlc with fewer than 2 points; unknown contact model or solver).
    """
    return BoxRotationDynamics(resolve(config))
