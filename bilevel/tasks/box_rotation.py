r"""The box-rotation task (the paper's Sec. IV): a square box that only yaws, pushed by N points.

Configuration ``q = [theta, p_1, ..., p_N]`` (box yaw, pusher points; ``nq = 1 + 2N``),
controls ``u = [u_1, ..., u_N]`` (a force on each point). Unknowns of the step's program:
the next generalized velocity ``v`` and the friction epigraph ``sigma``;

.. math::

    \min_{v,\sigma}\ \tfrac12 v^\top H v - v^\top (M v_{prev} + h B u + h f_c)
        + h\,\tau_{max}\,\sigma
    \quad\text{s.t.}\quad \sigma \ge |\omega|,\quad
    (\phi_i/h + J_{n,i} v,\ \mu_p J_{t,i} v) \in \mathrm{SOC}(2)\ \ \forall i,

with ``H = M + H_c``, ``M = diag(I_box, m_1, m_1, ...)``, ``(H_c, f_c)`` the contact
model's coupling (FDLC springs) and the contact model's cone rows at the points
(:mod:`bilevel.tasks.geometry` gives their geometry).

Corner friction: each corner ``j`` carries the load ``N_j = m g / 4`` and slides at
``omega * zhat x c_j``; maximum dissipation of the four corner forces ``|f_j| <= mu_s N_j``
gives, because all corners share ``omega``, exactly the torque friction
``|tau_f| <= tau_max = sum_j mu_s N_j |c_j| = mu_s m g a / sqrt(2)`` (0.1387 N m for the
paper's box). The program therefore uses one epigraph variable ``sigma >= |omega|`` with
cost ``h tau_max sigma`` instead of four SOC(3) blocks: the four-corner form has a
structurally zero row in each SOC(3) and non-unique corner duals whenever the box sticks,
which makes the KKT matrix singular exactly where iLQR starts. ``SOC(2)`` is two linear
rows, so the friction rows are ``sigma +- omega >= 0`` and the whole program is a QP that
every backend solves; ``kappa`` is the complementarity of each orthant row.

The smoothed forward model of continuation stages (:meth:`BoxRotation.smoothed`) replaces
``h tau_max |omega|`` by its Huber version (viscous below the corner speed ``eps``), which
adds one variable ``a`` with a quadratic cost and stays a QP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import Field

from bilevel.cone_program import Cone, ConeProgram, NonnegativeCone
from bilevel.errors import ConfigError, InvalidInputError
from bilevel.parameters import Parameter, concatenate_directions
from bilevel.sensitivity import SparseDirections, compiled_enabled
from bilevel.tasks import kernels
from bilevel.tasks.base import (
    PUSHER_PARAMETERS,
    CostTable,
    StateLayout,
    StepData,
    Task,
    TaskTable,
    check_sequence,
)
from bilevel.tasks.geometry import square_geometry
from contact_models.base import ConeRows, ContactModel, Coupling, PointGeometry
from contact_models.fdlc import FDLC
from contact_models.point import PointContact

__all__ = ["BoxParameters", "BoxRotation", "BoxRotationCost", "BoxRotationTable",
           "initial_points", "point_geometry"]


class BoxRotationTable(TaskTable):
    """``[task]`` of the box-rotation task."""

    name: str = Field("box_rotation", description="the task plugin (`bilevel list`); its own "
                      "keys follow")
    box_side: float = Field(0.02, ge=1e-3, le=1.0,
                            description="box side a [m], paper Table I; tabletop scale")
    box_mass: float = Field(1.0, ge=1e-3, le=1e4, description="box mass m [kg], paper Table I; "
                            "solves fail at 1e-6 kg")
    mu_surface: float = Field(1.0, ge=0.0, le=10.0,
                              description="object-surface friction mu_s at the corners, paper "
                              "Table I")


class BoxRotationCost(CostTable):
    """``[cost]`` of the box-rotation task (see :func:`bilevel.costs.box_rotation_cost`)."""

    state_yaw_weight: float = Field(1.0, ge=0.0, le=1e10,
                                    description="running yaw weight, paper Q = diag(1, 0.1, ...)")
    state_pusher_weight: float = Field(0.1, ge=0.0, le=1e10,
                                       description="running pusher-position weight, paper Q")
    terminal_yaw_weight: float = Field(1e4, ge=0.0, le=1e10,
                                       description="terminal yaw weight; not in the paper")
    terminal_pusher_weight: float = Field(1.0, ge=0.0, le=1e10,
                                          description="terminal pusher-position weight")
    control_weight: float = Field(1e-4, ge=0.0, le=1e10,
                                  description="control weight R = r I; the paper's printed R "
                                  "does not match the size of u")
    sdf_weight: float = Field(1e5, ge=0.0, le=1e10,
                              description="w of 1/2 w phi^2, keeps the pusher on the face; not "
                              "in the paper")
    yaw_reference: bool = Field(False, description="track a ramp to the goal over the horizon "
                                "instead of the goal at every step")


@dataclass(frozen=True)
class BoxParameters:
    """Physical parameters of the task (config table ``[task]``)."""

    box_side: float = 0.02
    box_mass: float = 1.0
    mu_surface: float = 1.0
    mu_pusher: float = 0.5
    time_step: float = 0.05
    gravity: float = 9.81
    pusher_mass: float = 10.0
    pusher_radius: float = 0.001

    @property
    def inertia(self) -> float:
        """Yaw inertia of a uniform square plate, ``m a^2 / 6``."""
        return self.box_mass * self.box_side**2 / 6.0

    @property
    def corners(self) -> np.ndarray:
        """(4, 2) corner positions in the box frame."""
        h = self.box_side / 2
        return np.array([[h, h], [-h, h], [-h, -h], [h, -h]])

    @property
    def friction_torque_limit(self) -> float:
        """``sum_j mu_s (m g / 4) |c_j| = mu_s m g a / sqrt(2)``."""
        load = self.box_mass * self.gravity / 4.0
        return float(np.sum(self.mu_surface * load * np.linalg.norm(self.corners, axis=1)))

    @property
    def corner_radius(self) -> float:
        return self.box_side / np.sqrt(2.0)


def point_columns(n_points: int) -> np.ndarray:
    """(N, 3) local coordinates ``[theta, x_i, y_i]`` of each point in ``q``."""
    i = np.arange(n_points)
    return np.stack([np.zeros(n_points, dtype=np.intp), 1 + 2 * i, 2 + 2 * i], axis=1)


def point_geometry(theta: float, points: np.ndarray, params: BoxParameters,
                   derivatives: bool = True) -> PointGeometry:
    """Contact geometry of the pusher points against the box (yaw about the origin)."""
    return square_geometry(np.zeros(2), theta, points, params.box_side / 2,
                           params.pusher_radius, point_columns(points.shape[0]),
                           translating=False, derivatives=derivatives)


def initial_points(offsets: np.ndarray, params: BoxParameters) -> np.ndarray:
    """(N, 2) points touching the left face at its centre, spread along it by ``offsets``."""
    x = -params.box_side / 2 - params.pusher_radius
    return np.column_stack([np.full(offsets.shape, x), offsets])


@dataclass
class _Pieces:
    geometry: PointGeometry
    rows: ConeRows
    coupling: Coupling


class BoxRotation(Task):
    """The box-rotation task (module docstring). Build it with :func:`bilevel.tasks.make_task`."""

    name = "box_rotation"
    Table = BoxRotationTable
    CostTable = BoxRotationCost
    goal_fields = ("goal_deg",)
    metric_fields = ("final_error_deg", "control_effort", "weighted_control_effort",
                     "travel_distance", "goal_reached_step", "zero_force_steps",
                     "mode_switches", "artefact_impulse", "artefact_impulse_fraction",
                     "max_relaxation_gap")

    def __init__(self, table: BoxRotationTable, contact_model: ContactModel,
                 _geometry_cache: dict[bytes, PointGeometry] | None = None):
        self.table = table
        self.contact_model = contact_model
        self.params = BoxParameters(
            box_side=table.box_side, box_mass=table.box_mass, mu_surface=table.mu_surface,
            mu_pusher=table.mu_pusher, time_step=table.time_step, gravity=table.gravity,
            pusher_mass=table.pusher_mass, pusher_radius=table.pusher_radius,
        )
        self.h = table.time_step
        self.friction_smoothing = table.friction_smoothing
        self.n_points = N = contact_model.n_points
        self.nq = 1 + 2 * N
        self.nu = 2 * N
        names = ("theta",) + tuple(f"{c}_{i + 1}" for i in range(N) for c in "xy")
        self.layout = StateLayout(nq=self.nq, n_points=N, object=(0, 1), pusher=(1, self.nq),
                                  yaw=0, position=None, names=names)
        masses = table.pusher_mass * contact_model.mass_fractions()
        self.mass_matrix = np.diag(np.concatenate([[self.params.inertia], np.repeat(masses, 2)]))
        points = initial_points(contact_model.offsets(), self.params)
        self.q0 = np.concatenate([[0.0], points.ravel()])
        self._cols = point_columns(N)
        # the geometry does not depend on the friction model: smoothed copies share it
        self._geometry_cache = {} if _geometry_cache is None else _geometry_cache
        self._build_structure()

    # ------------------------------------------------------------------ program layout
    def _build_structure(self) -> None:
        nq = self.nq
        self.sigma = nq  # friction epigraph variable
        # smoothed friction: a viscous part a of omega, |omega - a| <= sigma (Huber)
        self.viscous = nq + 1 if self.friction_smoothing > 0 else None
        self.n = nq + (2 if self.viscous is not None else 1)
        rows = self.contact_model.contact_cones(self._geometry(self.q0, False), self.h,
                                                self.table.mu_pusher)
        self.m = 2 + rows.n_rows
        self.cones = (NonnegativeCone(2),) + tuple(Cone(kind, d) for kind, d in rows.cones)
        P_mask = np.zeros((self.n, self.n), bool)
        P_mask[0, 0] = True
        P_mask[1:nq, 1:nq] = True
        A_mask = np.zeros((self.m, self.n), bool)
        A_mask[:2, self.sigma] = True
        A_mask[:2, 0] = True
        if self.viscous is not None:
            P_mask[self.viscous, self.viscous] = True
            A_mask[:2, self.viscous] = True
        A_mask[2 + np.arange(rows.n_rows)[:, None], rows.cols] = True
        self.structure = (P_mask, A_mask)
        self.contact_rows = slice(2, self.m)
        # COO index of the data derivatives (fixed; the values change with the state)
        links = self.contact_model.coupling(self.q0[1:].reshape(self.n_points, 2), self.h,
                                            False).cols
        c = 1 + links
        E, k = c.shape
        shape = (E, k, k, k)
        self._dP_index = (np.broadcast_to(c[:, :, None, None], shape).ravel(),
                          np.broadcast_to(c[:, None, :, None], shape).ravel(),
                          np.broadcast_to(c[:, None, None, :], shape).ravel())
        r_idx = 2 + np.arange(rows.n_rows)
        R, kr = rows.cols.shape
        shape = (R, kr, kr)
        self._dA_index = (np.broadcast_to(r_idx[:, None, None], shape).ravel(),
                          np.broadcast_to(rows.cols[:, :, None], shape).ravel(),
                          np.broadcast_to(rows.cols[:, None, :], shape).ravel())
        self._kernel_args = _kernel_arguments(self)

    def _geometry(self, q: np.ndarray, derivatives: bool) -> PointGeometry:
        """Contact geometry at ``q``; the last few are cached (rollouts, then the cost's
        signed-distance term, ask for the same configurations)."""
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

    def _pieces(self, q: np.ndarray, derivatives: bool) -> _Pieces:
        geometry = self._geometry(q, derivatives)
        rows = self.contact_model.contact_cones(geometry, self.h, self.table.mu_pusher)
        coupling = self.contact_model.coupling(q[1:].reshape(self.n_points, 2), self.h,
                                               derivatives)
        return _Pieces(geometry, rows, coupling)

    # ------------------------------------------------------------------ calc
    def program(self, q, v_prev, u):
        if self._kernel_args is not None and compiled_enabled():
            return self._program_compiled(q, v_prev, u)
        nq, h = self.nq, self.h
        pieces = self._pieces(q, derivatives=False)
        rows, coupling = pieces.rows, pieces.coupling
        H_c, f_c = coupling.dense(nq - 1)
        P = np.zeros((self.n, self.n))
        P[:nq, :nq] = self.mass_matrix
        P[1:nq, 1:nq] += H_c
        qvec = np.zeros(self.n)
        qvec[:nq] = -(self.mass_matrix @ v_prev)
        qvec[1:nq] -= h * (u + f_c)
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
        A[self.contact_rows, :nq] = -rows.dense(nq)
        b[self.contact_rows] = rows.g
        program = ConeProgram(P, qvec, A, b, self.cones, structure=self.structure,
                              validate=False)
        return program, StepData(q, v_prev, u, pieces)

    def _program_compiled(self, q, v_prev, u):
        a = self._kernel_args
        ok, P, qvec, A, b, phi, Jn, Jt = kernels.box_rotation_program(
            q, v_prev, u, a["inertia"], a["point_mass"], self.h, a["tau_limit"],
            a["viscous_coef"], a["half"], a["radius"], a["mu"], a["n_links"], a["stiffness"],
            a["damping"], a["rest_length"], self.n, self.m, self.sigma, a["viscous"])
        if not ok:
            raise ConfigError("state", "FDLC points coincide")
        program = ConeProgram(P, qvec, A, b, self.cones, structure=self.structure,
                              validate=False)
        # the geometry the program was built from: what contact_geometry(q) would give
        geometry = PointGeometry(phi, self._cols, Jn, Jt, None, None, None)
        return program, StepData(q, v_prev, u, None, geometry)

    # ------------------------------------------------------------------ calc_diff
    def data_derivatives(self, data: StepData, velocity: bool) -> SparseDirections:
        r"""Derivatives with respect to ``theta = [q, v_prev, u]`` (``v_prev`` if ``velocity``).

        Only the pusher block of ``P`` (springs), the pusher rows of ``A, b`` (geometry)
        and ``q`` (springs, ``-M v_prev``, ``-h u``) depend on ``theta``.
        """
        nq, nu, h = self.nq, self.nu, self.h
        p = (2 * nq if velocity else nq) + nu
        if self._kernel_args is not None and compiled_enabled():
            a = self._kernel_args
            dP_vals, dq, dA_vals, db = kernels.box_rotation_derivatives(
                data.q, h, a["mu"], a["half"], a["radius"], a["n_links"], a["stiffness"],
                a["damping"], a["rest_length"], a["point_mass"], a["inertia"], self.n, self.m,
                velocity, nu)
            return SparseDirections(p, dP=(*self._dP_index, dP_vals), dq=dq,
                                    dA=(*self._dA_index, dA_vals), db=db)
        pieces = data.pieces
        if pieces is None or pieces.rows.dG is None or pieces.coupling.dH is None:
            pieces = data.pieces = self._pieces(data.q, derivatives=True)
        return self.pusher_data_directions(pieces, velocity)

    # ------------------------------------------------------------------ parameters
    differentiable = (
        Parameter("mu_surface", "task", 0.0, math.inf, "",
                  "box-surface friction at the corners (torque limit mu_s m g a / sqrt 2)"),
        PUSHER_PARAMETERS["mu_pusher"],
        Parameter("box_mass", "task", 1e-9, math.inf, "kg",
                  "box mass (yaw inertia m a^2 / 6 and corner loads m g / 4)"),
        PUSHER_PARAMETERS["pusher_mass"],
        PUSHER_PARAMETERS["pusher_radius"],
    )

    def task_parameter_derivatives(self, data: StepData, names) -> SparseDirections:
        r"""Derivatives of the step's program with respect to the task's parameters.

        With ``tau_max = mu_s m g a / sqrt 2``, ``I = m a^2 / 6``, point masses ``M w_i``
        (``w`` the contact model's mass fractions) and the smoothed friction's
        ``P_aa = h tau_max / eps_omega``:

        - ``mu_surface``: ``dq_sigma = h tau_max / mu_s`` (and ``dP_aa``);
        - ``box_mass``: ``dP_00 = a^2/6``, ``dq_0 = -(a^2/6) omega_prev``,
          ``dq_sigma = h tau_max / m`` (and ``dP_aa``);
        - ``pusher_mass``, ``pusher_radius``, ``mu_pusher``: shared by every pusher task
          (:meth:`~bilevel.tasks.base.Task.pusher_parameter_derivative`).
        """
        h, n, m = self.h, self.n, self.m
        par = self.params
        unit_mu = BoxParameters(box_side=par.box_side, box_mass=par.box_mass, mu_surface=1.0,
                                gravity=par.gravity).friction_torque_limit  # tau_max / mu_s
        unit_m = BoxParameters(box_side=par.box_side, box_mass=1.0, mu_surface=par.mu_surface,
                               gravity=par.gravity).friction_torque_limit  # tau_max / m
        eps_omega = (self.friction_smoothing / par.corner_radius if self.viscous is not None
                     else None)
        parts = []
        for name in names:
            dq = np.zeros((n, 1))
            db = np.zeros((m, 1))
            dP: list[tuple[int, int, float]] = []
            if name in ("mu_surface", "box_mass"):
                per = unit_mu if name == "mu_surface" else unit_m
                dq[self.sigma, 0] = h * per
                if eps_omega is not None:
                    dP.append((self.viscous, self.viscous, h * per / eps_omega))
                if name == "box_mass":
                    d_inertia = par.box_side**2 / 6.0
                    dP.append((0, 0, d_inertia))
                    dq[0, 0] = -d_inertia * data.v_prev[0]
            elif name in ("pusher_mass", "pusher_radius", "mu_pusher"):
                parts.append(self.pusher_parameter_derivative(data, name))
                continue
            else:
                raise InvalidInputError("params", f"{name!r} is not a differentiable parameter "
                                        f"of {self.name!r}")
            coo = None
            if dP:
                r, c, v = (np.array(x) for x in zip(*dP))
                coo = (r.astype(np.intp), c.astype(np.intp), np.zeros(len(v), np.intp),
                       v.astype(float))
            parts.append(SparseDirections(1, dP=coo, dq=dq, db=db))
        return concatenate_directions(parts, n, m)

    # ------------------------------------------------------------------ readouts
    def friction_torque(self, z: np.ndarray) -> float:
        """Corner friction torque on the box during the step [N m]."""
        return float((z[0] - z[1]) / self.h)

    def readouts(self, data, x, z):
        return {**super().readouts(data, x, z), "friction_torque": self.friction_torque(z)}

    def contact_geometry(self, q, derivatives=False):
        q = np.asarray(q, dtype=float)
        if not compiled_enabled():
            return self._geometry(q, derivatives)
        phi, Jn, Jt, dphi, dJn, dJt = kernels.square_geometry(
            0.0, 0.0, q[0], q[1:].reshape(self.n_points, 2), self.params.box_side / 2,
            self.params.pusher_radius, False, derivatives)
        if not derivatives:
            return PointGeometry(phi, self._cols, Jn, Jt, None, None, None)
        return PointGeometry(phi, self._cols, Jn, Jt, dphi, dJn, dJt)

    def signed_distance(self, q, derivatives=False):
        q = np.asarray(q, dtype=float)
        if self._kernel_args is not None and compiled_enabled():
            phi, dphi = kernels.box_signed_distance(q, self.params.box_side / 2,
                                                    self.params.pusher_radius, derivatives)
            return phi, (dphi if derivatives else None)
        geometry = self._geometry(q, derivatives)
        return geometry.phi, (geometry.dense_dphi(self.nq) if derivatives else None)

    def smoothed(self, friction_smoothing: float) -> BoxRotation:
        r"""A copy whose corner friction is smoothed (Huber): viscous below the corner
        speed ``eps`` [m/s], Coulomb above it.

        The friction term ``h tau_max |omega|`` becomes
        :math:`h\,\tau_{max} \min_a (|\omega - a| + a^2 / (2 \epsilon_\omega))`,
        :math:`\epsilon_\omega = \epsilon / r_c`, i.e. a friction torque
        :math:`\tau_{max}\,\mathrm{clip}(\omega / \epsilon_\omega, -1, 1)`: an extra
        variable ``a`` with a quadratic cost, so the program stays a QP that every backend
        solves. ``friction_smoothing = 0`` is the exact model.
        """
        table = self.table.model_copy(update={"friction_smoothing": float(friction_smoothing)})
        return BoxRotation(table, self.contact_model, self._geometry_cache)

    # ------------------------------------------------------------------ the study
    default_goals = (10.0, 20.0, 30.0, 40.0)  # the paper's

    @classmethod
    def parse_goals(cls, raw: Any, field: str) -> list[float]:
        """Goal yaws in degrees, each in (-180, 180)."""
        goals = []
        for g in check_sequence(raw, field):
            if isinstance(g, bool) or not isinstance(g, (int, float)) or not math.isfinite(g):
                raise InvalidInputError(field, f"a box-rotation goal is a yaw in degrees, "
                                               f"got {g!r}")
            if not -180.0 < g < 180.0:
                raise InvalidInputError(field, f"goal {g} deg is outside (-180, 180)")
            if float(g) in goals:
                raise InvalidInputError(field, f"goal {g!r} is listed twice; each run needs "
                                               "its own id")
            goals.append(float(g))
        if not goals:
            raise InvalidInputError(field, "needs at least one goal")
        return goals

    @classmethod
    def goal_id(cls, goal: float) -> str:
        """``goal<yaw>`` with the yaw exact (the shortest text that reads back as the same
        float) and without a trailing ``.0``: 5 -> ``goal5``, 5.0000001 -> ``goal5.0000001``."""
        text = repr(float(goal))
        return "goal" + (text[:-2] if text.endswith(".0") else text)

    @classmethod
    def goal_row(cls, goal: float) -> dict[str, Any]:
        return {"goal_deg": goal}

    def make_cost(self, dynamics, goal, cost, horizon):
        from bilevel.costs import box_rotation_cost

        return box_rotation_cost(dynamics, math.radians(goal), horizon=horizon,
                                 **cost.model_dump())

    def metrics(self, states, controls, readouts, goal, layout, cost):
        from bilevel.metrics import run_metrics

        return run_metrics(states, controls, readouts["contact_forces"], goal=math.radians(goal),
                           layout=layout, mu_pusher=self.table.mu_pusher,
                           control_weight=cost.control_weight,
                           normal_velocity=readouts["normal_velocity"], gap=readouts["gap"],
                           time_step=self.h)

    def goal_met(self, final_state, goal, layout):
        """Final yaw within ``GOAL_TOLERANCE_DEG`` (0.5 deg) of the goal."""
        from bilevel.metrics import GOAL_TOLERANCE_DEG

        return abs(math.degrees(float(layout.yaw_of(final_state))) - goal) < GOAL_TOLERANCE_DEG

    def meta(self) -> dict[str, Any]:
        return {**super().meta(), "time_step": self.h, "box_side": self.params.box_side,
                "pusher_radius": self.params.pusher_radius, "mu_pusher": self.table.mu_pusher}


def _kernel_arguments(task: BoxRotation) -> dict[str, Any] | None:
    """The compiled kernels' parameters, or None for a contact model they do not cover.

    The kernels implement the built-in models exactly (Anitescu rows; FDLC's chain of
    springs); a subclass may override any piece, so only these very classes qualify.
    """
    model = task.contact_model
    if type(model) not in (PointContact, FDLC):
        return None
    fdlc = type(model) is FDLC
    p = task.params
    tau_h = task.h * p.friction_torque_limit
    eps_omega = task.friction_smoothing / p.corner_radius if task.viscous is not None else 1.0
    return {
        "inertia": p.inertia,
        "point_mass": np.ascontiguousarray(task.table.pusher_mass * model.mass_fractions()),
        "tau_limit": p.friction_torque_limit,
        "viscous_coef": tau_h / eps_omega if task.viscous is not None else 0.0,
        "viscous": -1 if task.viscous is None else task.viscous,
        "half": p.box_side / 2, "radius": p.pusher_radius, "mu": task.table.mu_pusher,
        "n_links": task.n_points - 1 if fdlc else 0,
        "stiffness": model.stiffness if fdlc else 0.0,
        "damping": model.damping if fdlc else 0.0,
        "rest_length": model.rest_length if fdlc else 0.0,
    }
