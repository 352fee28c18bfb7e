r"""The planar-pushing task: a box that slides and turns freely on a table, pushed by N points.

Configuration ``q = [x, y, theta, p_1, ..., p_N]`` (box centre and yaw, pusher points;
``nq = 3 + 2N``), controls ``u = [u_1, ..., u_N]`` (a force on each point). This is the
planar-push example of Howell et al.'s optimization-based dynamics (``examples/
planar_push.jl`` of ``thowell/optimization_dynamics``: four corner friction cones) and the
pusher-slider of Hogan and Rodriguez (an ellipsoidal limit surface).

Step program
------------
Unknowns: the next velocity ``v = [v_x, v_y, omega, v_p]`` and the support-friction
epigraph variables ``t``;

.. math::

    \min_{v, t}\ \tfrac12 v^\top H v - v^\top (M v_{prev} + h B u + h f_c) + h\,c^\top t
    \quad\text{s.t.}\quad \text{support-friction cones},\quad
    (\phi_i/h + J_{n,i} v,\ \mu_p J_{t,i} v) \in \mathrm{SOC}(2)\ \forall i,

with ``H = M + H_c``, ``M = diag(m, m, I, m_1, m_1, ...)`` (``I = m a^2 / 6``, a uniform
square plate), ``B`` the pusher rows, ``(H_c, f_c)`` the contact model's coupling (FDLC
springs) and the contact model's cone rows at the points (the geometry of
:func:`bilevel.tasks.geometry.square_geometry` with ``translating=True``), placed last.
Rows are written ``A x + s = b, s in K`` (Clarabel's form): ``s = b - A x``.

Support friction (``[task] support_friction``)
----------------------------------------------
``corners`` (Howell et al.): the load ``N_j = m g / 4`` on each bottom corner ``c_j``
(box frame), whose velocity is ``v_cj = (v_x, v_y) + omega zhat x R(theta) c_j``; maximum
dissipation of the corner forces ``|f_j| <= mu_s N_j`` is
``min h sum_j mu_s N_j |v_cj|``: one epigraph ``t_j >= |v_cj|``, a block
``(t_j, v_cj) in SOC(3)``, per corner, cost ``h mu_s N_j t_j``. The duals of block ``j``
are ``h (mu_s N_j, f_j)``. At rest every block has ``s = 0`` and the four corner forces
are statically indeterminate (8 unknowns, 3 equations): the KKT matrix is singular there.
:class:`bilevel.KKTSystem` then reports ``degenerate`` and solves in the least-squares
sense (the minimum-norm derivative, the documented exact fallback); for ``kappa > 0`` the
central point has interior ``s, z`` and the derivative is unique and smooth (what iLQR
uses). ``tests/test_planar_push.py`` checks both.

``ellipsoid`` (Hogan and Rodriguez; Lee and Cutkosky's ellipsoidal approximation): the
friction wrench ``w = (f_x, f_y, m_z)`` lies in ``{w : w' L w <= 1}``,

.. math::

    L = \mathrm{diag}(f_{max}^{-2}, f_{max}^{-2}, m_{max}^{-2}),\quad
    f_{max} = \mu_s m g,\quad m_{max} = c\,f_{max},\quad
    c = \frac{1}{A}\int_A |r|\,dA = \frac{\sqrt 2 + \ln(1 + \sqrt 2)}{6}\,a
      \approx 0.3826\,a

(uniform pressure over the square of side ``a``; ``c`` is the mean distance from the
centre). Its maximum dissipation is ``h |L^{-1/2} v_o| = h f_max |(v_x, v_y, c omega)|``:
one epigraph ``t >= |(v_x, v_y, c omega)|``, a block in ``SOC(4)``, cost ``h f_max t``.
The duals ``(h f_max, z_1, z_2, z_3)`` give the friction impulse ``(z_1, z_2, c z_3)``,
unique also at stick (the block's four rows are independent). The limit surface is
isotropic in force, so the world frame may be used and the rows do not depend on ``q``.

Smoothed forward model (:meth:`PlanarPush.smoothed`, continuation): every friction cone
gets one more, constant entry, the smoothing speed ``eps`` [m/s]: ``t_j >= |(v_cj, eps)|``
(``SOC(4)`` per corner) or ``t >= |(v_x, v_y, c omega, eps)|`` (``SOC(5)``). The
dissipation becomes ``mu N sqrt(|v|^2 + eps^2)``, the friction force
``mu N v / sqrt(|v|^2 + eps^2)``: viscous below ``eps``, Coulomb above, smooth everywhere
and never degenerate. ``eps = 0`` is the exact model.

Parameters (defaults)
---------------------
The box is Hogan and Rodriguez's slider (arXiv:1611.08268, the values as transcribed in
MIT-REALM/neural_clbf ``pusher_slider_parameters.py``): a 9 cm square, 1.05 kg, table
friction ``mu_s = 0.35``. The pusher is the box-rotation study's (10 kg, 1 mm radius,
``mu_p = 0.5``), so that point and FDLC pushers are the same in both tasks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import Field

from bilevel.cone_program import Cone, ConeProgram, SecondOrderCone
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

__all__ = ["PlanarPush", "PlanarPushCost", "PlanarPushTable", "planar_push_cost",
           "uniform_pressure_radius"]

#: mean distance from the centre of a unit square, (sqrt 2 + ln(1 + sqrt 2)) / 6
_SQUARE_MEAN_RADIUS = (math.sqrt(2.0) + math.log(1.0 + math.sqrt(2.0))) / 6.0


def uniform_pressure_radius(side: float) -> float:
    """``c = (1/A) int |r| dA`` of a square of side ``side`` (``m_max / f_max``) [m]."""
    return _SQUARE_MEAN_RADIUS * side


class PlanarPushTable(TaskTable):
    """``[task]`` of the planar-pushing task (sources in the module docstring)."""

    name: str = "planar_push"
    horizon: int = Field(30, ge=1)  # 1.5 s at h = 0.05 s
    box_side: float = Field(0.09, gt=0)  # Hogan & Rodriguez's slider: 9 cm square
    box_mass: float = Field(1.05, gt=0)  # Hogan & Rodriguez: 1.05 kg
    mu_surface: float = Field(0.35, ge=0)  # Hogan & Rodriguez: slider-table 0.35
    support_friction: Literal["corners", "ellipsoid"] = "ellipsoid"


class PlanarPushCost(CostTable):
    """``[cost]`` of the planar-pushing task (see :func:`planar_push_cost`)."""

    state_position_weight: float = Field(10.0, ge=0)  # per m^2
    state_yaw_weight: float = Field(1.0, ge=0)  # per rad^2
    state_pusher_weight: float = Field(0.0, ge=0)
    state_velocity_weight: float = Field(0.0, ge=0)  # dynamic mode only
    terminal_position_weight: float = Field(1e5, ge=0)
    terminal_yaw_weight: float = Field(1e3, ge=0)
    terminal_pusher_weight: float = Field(0.0, ge=0)
    terminal_velocity_weight: float = Field(1.0, ge=0)  # dynamic mode only
    control_weight: float = Field(1e-4, ge=0)
    sdf_weight: float = Field(1e4, ge=0)


@dataclass
class _Pieces:
    geometry: PointGeometry
    rows: ConeRows
    coupling: Coupling


def point_columns(n_points: int) -> np.ndarray:
    """(N, 5) local coordinates ``[x, y, theta, p_x,i, p_y,i]`` of each point in ``q``."""
    i = np.arange(n_points)
    zeros = np.zeros(n_points, dtype=np.intp)
    return np.stack([zeros, zeros + 1, zeros + 2, 3 + 2 * i, 4 + 2 * i], axis=1)


class PlanarPush(Task):
    """The planar-pushing task (module docstring). Build it with :func:`bilevel.tasks.make_task`.

    Attributes beyond :class:`~bilevel.tasks.base.Task`'s: ``corners`` (4, 2) box-frame
    corner positions, ``corner_loads`` (4,) ``N_j`` [N], ``f_max`` [N], ``c`` (the
    limit surface's ``m_max / f_max``) [m], ``inertia`` [kg m^2], ``friction_rows``
    (slice), ``n_t`` (epigraph variables: 4 or 1) and ``block`` (rows per friction cone).
    Primal variables ``[v (nq), t (n_t)]``; rows ``[friction cones, contact rows]``.
    """

    name = "planar_push"
    Table = PlanarPushTable
    CostTable = PlanarPushCost
    goal_fields = ("goal_x_mm", "goal_y_mm", "goal_yaw_deg")
    metric_fields = ("final_position_error_mm", "final_yaw_error_deg", "control_effort",
                     "weighted_control_effort", "travel_distance", "goal_reached_step",
                     "zero_force_steps", "mode_switches", "artefact_impulse",
                     "artefact_impulse_fraction", "max_relaxation_gap")

    def __init__(self, table: PlanarPushTable, contact_model: ContactModel,
                 _geometry_cache: dict[bytes, PointGeometry] | None = None):
        self.table = table
        self.contact_model = contact_model
        self.h = table.time_step
        self.friction_smoothing = float(table.friction_smoothing)
        self.n_points = N = contact_model.n_points
        self.nq = 3 + 2 * N
        self.nu = 2 * N
        names = ("x", "y", "theta") + tuple(f"{c}_{i + 1}" for i in range(N) for c in "xy")
        self.layout = StateLayout(nq=self.nq, n_points=N, object=(0, 3), pusher=(3, self.nq),
                                  yaw=2, position=(0, 2), names=names)
        a, m = table.box_side, table.box_mass
        self.inertia = m * a**2 / 6.0
        half = a / 2
        self.corners = np.array([[half, half], [-half, half], [-half, -half], [half, -half]])
        self.corner_loads = np.full(4, m * table.gravity / 4.0)
        self.f_max = table.mu_surface * m * table.gravity
        self.c = uniform_pressure_radius(a)
        masses = table.pusher_mass * contact_model.mass_fractions()
        self.mass_matrix = np.diag(np.concatenate([[m, m, self.inertia], np.repeat(masses, 2)]))
        x_face = -half - table.pusher_radius
        points = np.column_stack([np.full(N, x_face), contact_model.offsets()])
        self.q0 = np.concatenate([[0.0, 0.0, 0.0], points.ravel()])
        self._cols = point_columns(N)
        self._geometry_cache = {} if _geometry_cache is None else _geometry_cache
        self._build_structure()

    # ------------------------------------------------------------------ program layout
    @property
    def corner_model(self) -> bool:
        return self.table.support_friction == "corners"

    def _build_structure(self) -> None:
        nq, smooth = self.nq, self.friction_smoothing > 0
        if self.corner_model:
            self.n_t = 4
            self.block = 4 if smooth else 3  # (t_j, v_cj, [eps])
        else:
            self.n_t = 1
            self.block = 5 if smooth else 4  # (t, v_x, v_y, c omega, [eps])
        self.n = nq + self.n_t
        n_fric = self.n_t * self.block
        self.friction_rows = slice(0, n_fric)
        rows = self.contact_model.contact_cones(self._geometry(self.q0, False), self.h,
                                                self.table.mu_pusher)
        self.m = n_fric + rows.n_rows
        self.contact_rows = slice(n_fric, self.m)
        self.cones = tuple(SecondOrderCone(self.block) for _ in range(self.n_t)) + tuple(
            Cone(kind, d) for kind, d in rows.cones)
        P_mask = np.zeros((self.n, self.n), bool)
        P_mask[:3, :3] = np.eye(3, dtype=bool)
        P_mask[3:nq, 3:nq] = True
        A_mask = np.zeros((self.m, self.n), bool)
        for j in range(self.n_t):
            r = j * self.block
            A_mask[r, nq + j] = True
            if self.corner_model:
                A_mask[r + 1, [0, 2]] = True
                A_mask[r + 2, [1, 2]] = True
            else:
                A_mask[r + 1, 0] = A_mask[r + 2, 1] = A_mask[r + 3, 2] = True
        A_mask[n_fric + np.arange(rows.n_rows)[:, None], rows.cols] = True
        self.structure = (P_mask, A_mask)
        # cost of the epigraph variables: h mu_s N_j per corner, or h f_max
        if self.corner_model:
            self._friction_cost = self.h * self.table.mu_surface * self.corner_loads
        else:
            self._friction_cost = np.array([self.h * self.f_max])
        # COO index of the data derivatives (fixed; the values change with the state)
        links = self.contact_model.coupling(self.q0[3:].reshape(self.n_points, 2), self.h,
                                            False).cols
        cc = 3 + links
        E, k = cc.shape
        shape = (E, k, k, k)
        self._dP_index = (np.broadcast_to(cc[:, :, None, None], shape).ravel(),
                          np.broadcast_to(cc[:, None, :, None], shape).ravel(),
                          np.broadcast_to(cc[:, None, None, :], shape).ravel())
        r_idx = n_fric + np.arange(rows.n_rows)
        R, kr = rows.cols.shape
        shape = (R, kr, kr)
        contact_index = (np.broadcast_to(r_idx[:, None, None], shape).ravel(),
                         np.broadcast_to(rows.cols[:, :, None], shape).ravel(),
                         np.broadcast_to(rows.cols[:, None, :], shape).ravel())
        if self.corner_model:
            # d A[row, omega] / d theta on the two velocity rows of each corner block
            fr = (np.arange(4)[:, None] * self.block + np.array([1, 2])[None, :]).ravel()
            corner_index = (fr, np.full(8, 2, np.intp), np.full(8, 2, np.intp))
            self._dA_index = tuple(np.concatenate([a, b]) for a, b in
                                   zip(corner_index, contact_index))
        else:
            self._dA_index = contact_index
        self._n_corner_dA = 8 if self.corner_model else 0
        self._kernel_args = _kernel_arguments(self)

    def _geometry(self, q: np.ndarray, derivatives: bool) -> PointGeometry:
        """Contact geometry at ``q``; the last few are cached (rollouts, then the cost's
        signed-distance term, ask for the same configurations)."""
        key = q.tobytes()
        hit = self._geometry_cache.get(key)
        if hit is not None and (hit.dJn is not None or not derivatives):
            return hit
        geometry = square_geometry(q[:2], q[2], q[3:].reshape(self.n_points, 2),
                                   self.table.box_side / 2, self.table.pusher_radius,
                                   self._cols, translating=True, derivatives=derivatives)
        if len(self._geometry_cache) >= 128:
            self._geometry_cache.pop(next(iter(self._geometry_cache)))
        self._geometry_cache[key] = geometry
        return geometry

    def _pieces(self, q: np.ndarray, derivatives: bool) -> _Pieces:
        geometry = self._geometry(q, derivatives)
        rows = self.contact_model.contact_cones(geometry, self.h, self.table.mu_pusher)
        coupling = self.contact_model.coupling(q[3:].reshape(self.n_points, 2), self.h,
                                               derivatives)
        return _Pieces(geometry, rows, coupling)

    def world_corners(self, theta: float) -> np.ndarray:
        """(4, 2) corner offsets ``R(theta) c_j`` from the centre, world frame."""
        c, s = math.cos(theta), math.sin(theta)
        return self.corners @ np.array([[c, s], [-s, c]])

    # ------------------------------------------------------------------ calc
    def program(self, q, v_prev, u):
        if self._kernel_args is not None and compiled_enabled():
            return self._program_compiled(q, v_prev, u)
        nq, h, n_fric = self.nq, self.h, self.friction_rows.stop
        pieces = self._pieces(q, derivatives=False)
        rows, coupling = pieces.rows, pieces.coupling
        H_c, f_c = coupling.dense(nq - 3)
        P = np.zeros((self.n, self.n))
        P[:nq, :nq] = self.mass_matrix
        P[3:nq, 3:nq] += H_c
        qvec = np.zeros(self.n)
        qvec[:nq] = -(self.mass_matrix @ v_prev)
        qvec[3:nq] -= h * (u + f_c)
        qvec[nq:] = self._friction_cost
        A = np.zeros((self.m, self.n))
        b = np.zeros(self.m)
        eps = self.friction_smoothing
        if self.corner_model:
            arm = self.world_corners(q[2])  # v_cj = v + omega (-arm_y, arm_x)
            for j in range(4):
                r = j * self.block
                A[r, nq + j] = -1.0
                A[r + 1, 0], A[r + 1, 2] = -1.0, arm[j, 1]
                A[r + 2, 1], A[r + 2, 2] = -1.0, -arm[j, 0]
                if eps > 0:
                    b[r + 3] = eps
        else:
            A[0, nq] = -1.0
            A[1, 0], A[2, 1], A[3, 2] = -1.0, -1.0, -self.c
            if eps > 0:
                b[4] = eps
        A[n_fric:, :nq] = -rows.dense(nq)
        b[n_fric:] = rows.g
        program = ConeProgram(P, qvec, A, b, self.cones, structure=self.structure,
                              validate=False)
        return program, StepData(q, v_prev, u, pieces)

    def _program_compiled(self, q, v_prev, u):
        a = self._kernel_args
        ok, P, qvec, A, b, phi, Jn, Jt = kernels.planar_push_program(
            q, v_prev, u, a["masses"], self.h, a["friction_cost"], a["corners"],
            a["corner_model"], a["c"], self.friction_smoothing, self.block, a["half"],
            a["radius"], a["mu"], a["n_links"], a["stiffness"], a["damping"],
            a["rest_length"], self.n, self.m)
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

        ``theta`` enters the pusher block of ``P`` (springs), ``q`` (springs,
        ``-M v_prev``, ``-h u``), the contact rows of ``A, b`` (geometry) and, with corner
        friction, the ``omega`` column of the corner rows (``d(R c_j)/d theta = zhat x R
        c_j``). The ellipsoid's rows are constant.
        """
        nq, nu, h = self.nq, self.nu, self.h
        p = (2 * nq if velocity else nq) + nu
        if self._kernel_args is not None and compiled_enabled():
            a = self._kernel_args
            dP_vals, dq, dA_vals, db = kernels.planar_push_derivatives(
                data.q, h, a["masses"], a["corners"], a["corner_model"], self.block,
                a["half"], a["radius"], a["mu"], a["n_links"], a["stiffness"], a["damping"],
                a["rest_length"], self.n, self.m, velocity, nu)
            return SparseDirections(p, dP=(*self._dP_index, dP_vals), dq=dq,
                                    dA=(*self._dA_index, dA_vals), db=db)
        pieces = data.pieces
        if pieces is None or pieces.rows.dG is None or pieces.coupling.dH is None:
            pieces = data.pieces = self._pieces(data.q, derivatives=True)
        corner = None
        if self.corner_model:  # the omega column of the corner rows: d(R c_j)/dtheta
            arm = self.world_corners(data.q[2])
            corner = np.column_stack([arm[:, 0], arm[:, 1]]).ravel()  # rows (1, 2) per corner
        return self.pusher_data_directions(pieces, velocity, corner)

    # ------------------------------------------------------------------ parameters
    #: ``box_side`` is not declared: it moves the contact geometry (``phi`` and the
    #: ``omega`` column of ``J_t`` at every point), whose derivative the contact model's
    #: interface gives only along ``phi`` (``cone_gap_derivative``); it is measured, not
    #: fitted. ``gravity`` enters only as the support load ``m g`` next to ``mu_s``, so
    #: only ``mu_s g`` would be determined.
    differentiable = (
        Parameter("mu_surface", "task", 0.0, math.inf, "",
                  "box-table friction (support friction limit mu_s m g)"),
        PUSHER_PARAMETERS["mu_pusher"],
        Parameter("box_mass", "task", 1e-9, math.inf, "kg",
                  "box mass (M = diag(m, m, m a^2 / 6) and the support load m g)"),
        PUSHER_PARAMETERS["pusher_mass"],
        PUSHER_PARAMETERS["pusher_radius"],
    )

    def task_parameter_derivatives(self, data: StepData, names) -> SparseDirections:
        r"""Derivatives of the step's program with respect to the task's parameters.

        Both support-friction models are linear in ``mu_s`` and ``m`` through the cost of
        their epigraph variables ``t`` (``h mu_s m g / 4`` per corner, or ``h f_max = h
        mu_s m g``); their rows do not depend on either (the smoothing entry ``eps`` is a
        constant of ``b``). With ``M = diag(m, m, m a^2/6, ...)``:

        - ``mu_surface``: ``dq_t = h m g / 4`` per corner, or ``h m g``;
        - ``box_mass``: ``dP = diag(1, 1, a^2/6)`` on ``(v_x, v_y, omega)``,
          ``dq = -diag(1, 1, a^2/6) v_prev`` there, ``dq_t = h mu_s g / 4`` per corner,
          or ``h mu_s g``;
        - ``pusher_mass``, ``pusher_radius``, ``mu_pusher``: shared by every pusher task
          (:meth:`~bilevel.tasks.base.Task.pusher_parameter_derivative`).
        """
        nq, h, n, m = self.nq, self.h, self.n, self.m
        g, a = self.table.gravity, self.table.box_side
        share = 0.25 if self.corner_model else 1.0  # of the load m g per epigraph variable
        parts = []
        for name in names:
            if name in ("pusher_mass", "pusher_radius", "mu_pusher"):
                parts.append(self.pusher_parameter_derivative(data, name))
                continue
            dq = np.zeros((n, 1))
            dP = None
            if name == "mu_surface":
                dq[nq:, 0] = h * share * self.table.box_mass * g
            elif name == "box_mass":
                dq[nq:, 0] = h * share * self.table.mu_surface * g
                d_mass = np.array([1.0, 1.0, a * a / 6.0])
                dq[:3, 0] = -d_mass * np.asarray(data.v_prev)[:3]
                j = np.arange(3)
                dP = (j, j, np.zeros(3, np.intp), d_mass)
            else:
                raise InvalidInputError("params", f"{name!r} is not a differentiable parameter "
                                        f"of {self.name!r}; declared: "
                                        f"{', '.join(p.name for p in self.differentiable)}")
            parts.append(SparseDirections(1, dP=dP, dq=dq, db=np.zeros((m, 1))))
        return concatenate_directions(parts, n, m)

    # ------------------------------------------------------------------ readouts
    def support_wrench(self, q: np.ndarray, z: np.ndarray) -> np.ndarray:
        """(3,) friction wrench of the table on the box during the step ``[f_x, f_y, m_z]``
        (world frame, about the centre) [N, N, N m]."""
        zf = z[self.friction_rows].reshape(self.n_t, self.block)
        if self.corner_model:
            arm = self.world_corners(q[2])
            f = zf[:, 1:3]
            torque = arm[:, 0] * f[:, 1] - arm[:, 1] * f[:, 0]
            return np.array([f[:, 0].sum(), f[:, 1].sum(), torque.sum()]) / self.h
        return np.array([zf[0, 1], zf[0, 2], self.c * zf[0, 3]]) / self.h

    def corner_forces(self, z: np.ndarray) -> np.ndarray:
        """(4, 2) friction force at each corner [N], world frame (``corners`` model)."""
        if not self.corner_model:
            raise InvalidInputError("support_friction", "corner forces exist only for "
                                    "support_friction = 'corners'")
        return z[self.friction_rows].reshape(4, self.block)[:, 1:3] / self.h

    def readouts(self, data, x, z):
        return {**super().readouts(data, x, z),
                "support_wrench": self.support_wrench(data.q, z)}

    def contact_geometry(self, q, derivatives=False):
        q = np.asarray(q, dtype=float)
        if not compiled_enabled():
            return self._geometry(q, derivatives)
        phi, Jn, Jt, dphi, dJn, dJt = kernels.square_geometry(
            q[0], q[1], q[2], q[3:].reshape(self.n_points, 2), self.table.box_side / 2,
            self.table.pusher_radius, True, derivatives)
        if not derivatives:
            return PointGeometry(phi, self._cols, Jn, Jt, None, None, None)
        return PointGeometry(phi, self._cols, Jn, Jt, dphi, dJn, dJt)

    def signed_distance(self, q, derivatives=False):
        q = np.asarray(q, dtype=float)
        if self._kernel_args is not None and compiled_enabled():
            phi, dphi = kernels.planar_signed_distance(q, self.table.box_side / 2,
                                                       self.table.pusher_radius, derivatives)
            return phi, (dphi if derivatives else None)
        geometry = self._geometry(q, derivatives)
        return geometry.phi, (geometry.dense_dphi(self.nq) if derivatives else None)

    def smoothed(self, friction_smoothing: float) -> PlanarPush:
        r"""A copy whose support friction is smoothed: each friction cone gets the constant
        entry ``eps`` [m/s], ``t >= |(v, eps)|`` (module docstring). ``0`` is the exact
        model."""
        eps = float(friction_smoothing)
        if not (math.isfinite(eps) and eps >= 0):
            raise InvalidInputError("friction_smoothing", f"must be finite and >= 0, got {eps}")
        table = self.table.model_copy(update={"friction_smoothing": eps})
        return PlanarPush(table, self.contact_model, self._geometry_cache)

    # ------------------------------------------------------------------ the study
    #: translate 10 cm along x; translate and turn to (10 cm, 5 cm, 45 deg); turn 90 deg
    default_goals = ((0.1, 0.0, 0.0), (0.1, 0.05, 45.0), (0.0, 0.0, 90.0))
    #: a goal counts as reached within these (bilevel.metrics.POSE_TOLERANCE_MM, _DEG)
    position_tolerance_mm = 2.0
    yaw_tolerance_deg = 1.0

    @classmethod
    def parse_goals(cls, raw: Any, field: str) -> list[list[float]]:
        """Goal poses ``[x m, y m, yaw deg]``: finite, ``|x|, |y| <= 10 m``, yaw in (-180, 180)."""
        goals = []
        for i, g in enumerate(check_sequence(raw, field)):
            where = f"{field}[{i}]"
            if isinstance(g, (str, bytes)) or not hasattr(g, "__len__") or len(g) != 3:
                raise InvalidInputError(where, f"a planar-push goal is [x m, y m, yaw deg], "
                                               f"got {g!r}")
            values = []
            for v in g:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise InvalidInputError(where, f"must hold three finite numbers, got {g!r}")
                values.append(float(v))
            if max(abs(values[0]), abs(values[1])) > 10.0:
                raise InvalidInputError(where, f"goal position {values[:2]} m is beyond 10 m")
            if not -180.0 < values[2] < 180.0:
                raise InvalidInputError(where, f"goal yaw {values[2]} deg is outside (-180, 180)")
            goals.append(values)
        if not goals:
            raise InvalidInputError(field, "needs at least one goal")
        return goals

    @classmethod
    def goal_id(cls, goal: Any) -> str:
        """``x100_y50_yaw45``: position in mm, yaw in degrees."""
        x, y, yaw = goal
        return f"x{_short(x * 1e3)}_y{_short(y * 1e3)}_yaw{_short(yaw)}"

    @classmethod
    def goal_row(cls, goal: Any) -> dict[str, Any]:
        x, y, yaw = goal
        return {"goal_x_mm": float(x) * 1e3, "goal_y_mm": float(y) * 1e3,
                "goal_yaw_deg": float(yaw)}

    def goal_pose(self, goal: Any) -> np.ndarray:
        """``[x, y, yaw]`` of a goal in m, m, rad."""
        x, y, yaw = goal
        return np.array([float(x), float(y), math.radians(float(yaw))])

    def goal_configuration(self, goal: Any) -> np.ndarray:
        """``q`` at the goal: the box at the goal pose, the points where they started
        relative to the box (carried along rigidly)."""
        pose = self.goal_pose(goal)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        rel = self.q0[3:].reshape(self.n_points, 2) - self.q0[:2]
        points = pose[:2] + rel @ np.array([[c, s], [-s, c]])
        return np.concatenate([pose, points.ravel()])

    def make_cost(self, dynamics, goal, cost, horizon):
        return planar_push_cost(dynamics, self.goal_configuration(goal), **cost.model_dump())

    def metrics(self, states, controls, readouts, goal, layout, cost):
        from bilevel.metrics import pose_metrics, relaxation_artefact

        forces = readouts["contact_forces"]
        return {**pose_metrics(states, controls, forces, goal_pose=self.goal_pose(goal),
                               layout=layout, mu_pusher=self.table.mu_pusher,
                               control_weight=cost.control_weight,
                               position_tolerance=self.position_tolerance_mm * 1e-3,
                               yaw_tolerance=math.radians(self.yaw_tolerance_deg)),
                **relaxation_artefact(forces, readouts["normal_velocity"], readouts["gap"],
                                      self.h)}

    def goal_met(self, final_state, goal, layout):
        """Final position within ``position_tolerance_mm`` and yaw within
        ``yaw_tolerance_deg`` of the goal pose."""
        pose = self.goal_pose(goal)
        position = 1e3 * np.linalg.norm(layout.position_of(final_state) - pose[:2])
        yaw = abs(math.degrees(float(layout.yaw_of(final_state)) - pose[2]))
        return bool(position <= self.position_tolerance_mm and yaw <= self.yaw_tolerance_deg)

    def meta(self) -> dict[str, Any]:
        return {**super().meta(), "time_step": self.h, "box_side": self.table.box_side,
                "pusher_radius": self.table.pusher_radius, "mu_pusher": self.table.mu_pusher,
                "support_friction": self.table.support_friction}


def _short(value: float) -> str:
    """A number for a file name: ``100``, ``12.5``, ``-50``."""
    return f"{round(float(value), 6):g}"


def planar_push_cost(
    dynamics,
    q_goal: np.ndarray,
    *,
    state_position_weight: float = 10.0,
    state_yaw_weight: float = 1.0,
    state_pusher_weight: float = 0.0,
    state_velocity_weight: float = 0.0,
    terminal_position_weight: float = 1e5,
    terminal_yaw_weight: float = 1e3,
    terminal_pusher_weight: float = 0.0,
    terminal_velocity_weight: float = 1.0,
    control_weight: float = 1e-4,
    sdf_weight: float = 1e4,
):
    r"""The planar-push cost: quadratic pose tracking plus the SDF penalty (eq. (6)'s form).

    With ``x_g = [q_goal, 0]`` (zero velocity in ``dynamic`` mode) and the paper's
    convention (no 1/2 on the quadratic terms)::

        Q   = diag(w_p, w_p, w_yaw, w_pusher, ..., [w_v, ...])           stage
        Q_T = diag(W_p, W_p, W_yaw, W_pusher, ..., [W_v, ...])           terminal
        R   = control_weight * I,   SDF: 1/2 sdf_weight sum_i phi_i^2    stage

    Defaults: ``w_p = 10 /m^2``, ``w_yaw = 1 /rad^2`` (a running pull towards the goal),
    ``W_p = 1e5 /m^2`` (1 mm costs 0.1), ``W_yaw = 1e3 /rad^2`` (1 degree costs 0.3),
    ``R = 1e-4 I`` (20 N for 30 steps costs 1.2), ``w = 1e4 /m^2``; the pusher points are
    free (weight 0) and only the SDF term keeps them at the box.
    """
    from bilevel.costs import QuadraticCost, SignedDistancePenalty, SumCost

    nx, nu, nq = int(dynamics.nx), int(dynamics.nu), int(dynamics.nq)
    q_goal = np.asarray(q_goal, dtype=float)
    if q_goal.shape != (nq,):
        raise InvalidInputError("q_goal", f"must have shape ({nq},), got {q_goal.shape}")
    weights = {"state_position_weight": state_position_weight,
               "state_yaw_weight": state_yaw_weight,
               "state_pusher_weight": state_pusher_weight,
               "state_velocity_weight": state_velocity_weight,
               "terminal_position_weight": terminal_position_weight,
               "terminal_yaw_weight": terminal_yaw_weight,
               "terminal_pusher_weight": terminal_pusher_weight,
               "terminal_velocity_weight": terminal_velocity_weight,
               "control_weight": control_weight, "sdf_weight": sdf_weight}
    for name, value in weights.items():
        if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) \
                or not math.isfinite(value) or value < 0:
            raise InvalidInputError(name, f"must be a finite number >= 0, got {value!r}")

    def diagonal(position, yaw, pusher, velocity):
        d = np.full(nx, float(velocity))
        d[:nq] = float(pusher)
        d[:2] = float(position)
        d[2] = float(yaw)
        return np.diag(d)

    x_goal = np.zeros(nx)
    x_goal[:nq] = q_goal
    quad = QuadraticCost(
        Q=diagonal(state_position_weight, state_yaw_weight, state_pusher_weight,
                   state_velocity_weight),
        R=float(control_weight) * np.eye(nu),
        Q_T=diagonal(terminal_position_weight, terminal_yaw_weight, terminal_pusher_weight,
                     terminal_velocity_weight),
        x_goal=x_goal,
    )
    sdf = SignedDistancePenalty(dynamics.signed_distance, dynamics.signed_distance_jacobian,
                                float(sdf_weight))
    return SumCost(quad, sdf)


def _kernel_arguments(task: PlanarPush) -> dict[str, Any] | None:
    """The compiled kernels' parameters, or None for a contact model they do not cover.

    The kernels implement the built-in models exactly (Anitescu rows; FDLC's chain of
    springs); a subclass may override any piece, so only these very classes qualify.
    """
    model = task.contact_model
    if type(model) not in (PointContact, FDLC):
        return None
    fdlc = type(model) is FDLC
    return {
        "masses": np.ascontiguousarray(np.diag(task.mass_matrix)),
        "friction_cost": np.ascontiguousarray(task._friction_cost, dtype=float),
        "corners": np.ascontiguousarray(task.corners),
        "corner_model": task.corner_model,
        "c": task.c,
        "half": task.table.box_side / 2, "radius": task.table.pusher_radius,
        "mu": task.table.mu_pusher,
        "n_links": task.n_points - 1 if fdlc else 0,
        "stiffness": model.stiffness if fdlc else 0.0,
        "damping": model.damping if fdlc else 0.0,
        "rest_length": model.rest_length if fdlc else 0.0,
    }
