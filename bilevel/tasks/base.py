r"""What a task is: the physics of one pushing system, as a cone program per step.

A task owns everything physical about a system: its generalized coordinates ``q`` and
their layout, the initial configuration, the step's cone program for
``(q, v_prev, u)`` (crocoddyl's *calc*), its data derivatives (*calc_diff*), readouts of a
solved step (contact forces, friction), its default cost, goals and initial controls, and
the metrics it reports. It never solves: :class:`bilevel.dynamics.OptimizationDynamics`
does that for every task, and owns the solve cache, the Jacobians, the time-stepping modes
and solve counting.

Conventions every task follows:

- the program's first ``nq`` primal variables are the next generalized velocity ``v``
  (same layout as ``q``); the dynamics sets ``q+ = q + h v``;
- the data derivatives are with respect to ``theta = [q, v_prev, u]`` (``v_prev`` only when
  asked for, in ``dynamic`` mode), as :class:`bilevel.SparseDirections`;
- the contact model's rows come last among a task's rows, at ``contact_rows``, so that
  ``contact_model.forces_from_duals(z[contact_rows])`` reads the contact forces.

Register a task like a contact model: built-ins here, third parties through the
entry-point group ``bilevel.tasks`` (see :mod:`bilevel.tasks`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from bilevel.cone_program import Cone, ConeProgram
from bilevel.errors import ConfigError, InvalidInputError
from bilevel.parameters import Parameter, PieceDerivatives, concatenate_directions
from bilevel.sensitivity import SparseDirections
from contact_models.base import ContactModel

__all__ = ["CostTable", "RowShift", "StateLayout", "StepData", "Task", "TaskTable"]


#: Longest horizon accepted (iLQR keeps per-step Jacobians and gains in memory).
MAX_HORIZON = 1000


class TaskTable(BaseModel):
    """Keys of ``[task]`` that every task reads; a task's own table subclasses it.

    Each ``Field``'s description is the comment written next to the key in the annotated
    default study (:func:`bilevel.config.annotated_defaults_toml`), with the range from its
    bounds. The physical ranges were probed with one step and its Jacobians against finite
    differences at the paper's values: outside them, solves fail (KKT residual not reached)
    or the derivatives lose several digits. inf and nan are never valid.
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)
    name: str = Field("box_rotation", description="the task plugin (`bilevel list`); its own "
                      "keys follow")
    mode: Literal["quasi_dynamic", "dynamic"] = Field(
        "quasi_dynamic", description="time stepping: quasi_dynamic (state = configuration, "
        "the paper's) or dynamic (state = configuration and velocity)")
    time_step: float = Field(0.05, ge=1e-4, le=1.0,
                             description="time step h [s], paper; solves fail at 1e-6 s")
    horizon: int = Field(26, ge=1, le=MAX_HORIZON,
                         description="planning steps T, paper; the bound keeps iLQR's per-step "
                         "Jacobians and gains in memory")
    gravity: float = Field(9.81, ge=0.1, le=100.0,
                           description="gravity g [m/s^2]; sets the support friction; solves "
                           "fail at 1e-3")
    mu_pusher: float = Field(0.5, ge=0.0, le=10.0,
                             description="pusher-object friction mu_p, paper Table I")
    pusher_mass: float = Field(10.0, ge=1e-3, le=1e4,
                               description="total pusher mass [kg], split over the points; not "
                               "in the paper; solves fail at 1e-9 and 1e6 kg, derivatives lose "
                               "digits at 1e-6 kg")
    pusher_radius: float = Field(0.001, ge=0.0, le=0.1,
                                 description="radius of each pusher point [m]; not in the paper")
    friction_smoothing: float = Field(
        0.0, ge=0.0, le=1.0, description="support speed [m/s] below which the support friction "
        "is viscous (Huber); 0 = exact Coulomb. The optimizer's stages set their own")
    contact_friction: Literal["anitescu", "coulomb"] = Field(
        "coulomb", description="pusher contact: coulomb = Coulomb's law, the fixed point of "
        "cone programs whose contact rows are shifted by mu |v_t| (Tasora-Anitescu); "
        "anitescu = the relaxed cone, one program per step, which lets a sliding point push "
        "while it separates (README: the contact-relaxation artefact)")
    coulomb_iterations: int = Field(25, ge=1, le=1000, description="at most this many "
                                    "programs per step for the Coulomb fixed point")


class CostTable(BaseModel):
    """Base of a task's ``[cost]`` table."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


#: The pusher's differentiable parameters, the same for every pusher task (their program
#: derivatives: :meth:`Task.pusher_parameter_derivative`).
PUSHER_PARAMETERS = {
    "mu_pusher": Parameter("mu_pusher", "task", 0.0, float("inf"), "", "pusher-box friction"),
    "pusher_mass": Parameter("pusher_mass", "task", 1e-9, float("inf"), "kg",
                             "total pusher mass, split over the points"),
    "pusher_radius": Parameter("pusher_radius", "task", 0.0, float("inf"), "m",
                               "pusher radius: the contact's stand-off, phi = sd - r"),
}


@dataclass(frozen=True)
class StateLayout:
    """Where things are in a task's configuration ``q`` and state ``x``.

    ``x = q`` in ``quasi_dynamic`` mode and ``x = [q, v]`` in ``dynamic`` mode (``v`` with
    the layout of ``q``). Ranges are ``(start, stop)`` pairs so that the layout can be
    stored as JSON in run files.
    """

    nq: int
    n_points: int
    object: tuple[int, int]  # the object's configuration
    pusher: tuple[int, int]  # the 2N pusher coordinates, point after point
    yaw: int  # the object's yaw
    position: tuple[int, int] | None  # the object's (x, y), None if it does not translate
    velocity: bool = False  # x carries the velocity (dynamic mode)
    names: tuple[str, ...] = ()

    @property
    def nx(self) -> int:
        return 2 * self.nq if self.velocity else self.nq

    def with_velocity(self, velocity: bool) -> StateLayout:
        return StateLayout(self.nq, self.n_points, self.object, self.pusher, self.yaw,
                           self.position, bool(velocity), self.names)

    def yaw_of(self, states: np.ndarray) -> np.ndarray:
        """Object yaw of one state (nx,) or of states (K, nx)."""
        return np.asarray(states)[..., self.yaw]

    def points_of(self, states: np.ndarray) -> np.ndarray:
        """Pusher points (..., N, 2) of one state or of states."""
        s = np.asarray(states)
        a, b = self.pusher
        return s[..., a:b].reshape(s.shape[:-1] + (self.n_points, 2))

    def position_of(self, states: np.ndarray) -> np.ndarray:
        """Object position (..., 2); zeros for an object that does not translate."""
        s = np.asarray(states)
        if self.position is None:
            return np.zeros(s.shape[:-1] + (2,))
        a, b = self.position
        return s[..., a:b]

    def to_dict(self) -> dict[str, Any]:
        return {"nq": self.nq, "n_points": self.n_points, "object": list(self.object),
                "pusher": list(self.pusher), "yaw": self.yaw,
                "position": None if self.position is None else list(self.position),
                "velocity": self.velocity, "names": list(self.names)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StateLayout:
        pos = d.get("position")
        return cls(int(d["nq"]), int(d["n_points"]), tuple(d["object"]), tuple(d["pusher"]),
                   int(d["yaw"]), None if pos is None else tuple(pos), bool(d["velocity"]),
                   tuple(d.get("names", ())))


@dataclass
class RowShift:
    """A shift of program rows' ``b`` that depends on the solution's velocity ``v``."""

    rows: np.ndarray  # (r,) program rows
    shift: np.ndarray  # (r,)
    d_velocity: np.ndarray | None  # (r, nq)
    d_theta: np.ndarray | None  # (r, p)


@dataclass
class StepData:
    """What a task computed for one program, kept for its derivatives and readouts."""

    q: np.ndarray
    v_prev: np.ndarray
    u: np.ndarray
    pieces: Any  # task-specific (geometry, cone rows, coupling)
    geometry: Any = None  # the contact geometry at q (no derivatives), once asked for


class Task:
    """Base class of tasks (see the module docstring for the conventions).

    Subclasses set ``name``, ``Table`` (their ``[task]`` schema, a :class:`TaskTable`),
    ``CostTable`` (their ``[cost]`` schema) and ``metric_fields``, and implement the
    methods that raise ``NotImplementedError`` here.

    Attributes set by subclasses: ``nq``, ``nu``, ``n_points``, ``h`` (time step),
    ``layout`` (:class:`StateLayout`, configuration only), ``q0``, ``n``, ``m``,
    ``cones``, ``structure`` (``(P_mask, A_mask)``, fixed), ``contact_rows`` (slice),
    ``contact_model``, ``table``.

    **Differentiable parameters** (used by :mod:`bilevel.identify`). A task lists the
    ``[task]`` keys its step depends on smoothly in ``differentiable`` (a tuple of
    :class:`bilevel.parameters.Parameter`: name, table ``"task"``, bounds, unit) and
    implements :meth:`task_parameter_derivatives` (``dP, dq, dA, db`` of the program with
    respect to them, one :class:`~bilevel.SparseDirections` direction per name) and
    :meth:`contact_geometry`. The contact model declares its own (``[contact_model]``
    keys) the same way and returns the derivatives of its pieces; the base class scatters
    them into the program (:meth:`piece_directions`) by the conventions below, so a task
    whose program uses the pieces that way gets the contact model's parameters for free:

    - coupling ``(H_c, f_c)`` on the pusher velocities (``layout.pusher``): ``P += H_c``,
      ``q -= h f_c`` there;
    - cone rows ``s = g + G v`` at ``contact_rows``: ``A = -G``, ``b = g`` there.

    :meth:`parameters` lists both (by plain name; dotted ``table.name`` when the two
    declare the same name), :meth:`parameter_values` reads them, :meth:`with_parameters`
    rebuilds the task at other values (validated by the config schemas) and
    :meth:`parameter_derivatives` gives the derivatives of any mix, in the order asked.
    The tests check every declared parameter against finite differences of the program
    data, on the compiled and the numpy paths.
    """

    name: ClassVar[str] = ""
    Table: ClassVar[type[TaskTable]] = TaskTable
    CostTable: ClassVar[type[BaseModel]] = CostTable
    #: summary columns describing a run's goal, then its metrics
    goal_fields: ClassVar[tuple[str, ...]] = ()
    metric_fields: ClassVar[tuple[str, ...]] = ()

    nq: int
    nu: int
    n_points: int
    h: float
    layout: StateLayout
    q0: np.ndarray
    n: int
    m: int
    cones: tuple[Cone, ...]
    structure: tuple[np.ndarray, np.ndarray]
    contact_rows: slice
    contact_model: ContactModel
    table: TaskTable

    # ------------------------------------------------------------------ calc / calc_diff
    def program(self, q: np.ndarray, v_prev: np.ndarray, u: np.ndarray
                ) -> tuple[ConeProgram, StepData]:
        """The step's program at ``(q, v_prev, u)`` and the data its derivatives need."""
        raise NotImplementedError

    def data_derivatives(self, data: StepData, velocity: bool) -> SparseDirections:
        """``dP, dq, dA, db`` with respect to ``[q, v_prev (if velocity), u]``."""
        raise NotImplementedError

    def pusher_data_directions(self, pieces: Any, velocity: bool,
                               dA_head: np.ndarray | None = None) -> SparseDirections:
        r"""The plain-numpy ``dP, dq, dA, db`` of a pusher task, by the conventions (pusher
        coordinates at ``layout.pusher``, contact rows last at ``contact_rows``, every other
        row constant): ``dP`` the springs' ``dH`` on the pusher block (``_dP_index``),
        ``dq = -h df`` (springs) ``- M`` (``v_prev``) ``- h I`` (``u`` on the pusher),
        ``dA = -dG`` on the contact rows (after ``dA_head``, the values of the task's own
        configuration-dependent entries in ``_dA_index`` order) and ``db = dg`` there.
        ``pieces`` carries the contact ``rows`` and spring ``coupling`` with derivatives.
        """
        nq, nu, h = self.nq, self.nu, self.h
        p = (2 * nq if velocity else nq) + nu
        rows, coupling = pieces.rows, pieces.coupling
        a = self.layout.pusher[0]
        dP = (*self._dP_index, coupling.dH.ravel())
        dq = np.zeros((self.n, p))
        cols = a + coupling.cols
        for e in range(cols.shape[0]):
            dq[np.ix_(cols[e], cols[e])] -= h * coupling.df[e]
        if velocity:
            dq[:nq, nq : 2 * nq] = -self.mass_matrix
        dq[a:nq, p - nu:] = -h * np.eye(nu)
        dA_vals = -rows.dG.ravel()
        if dA_head is not None:
            dA_vals = np.concatenate([dA_head, dA_vals])
        db = np.zeros((self.m, p))
        r_idx = self.contact_rows.start + np.arange(rows.n_rows)
        np.add.at(db, (np.broadcast_to(r_idx[:, None], rows.cols.shape), rows.cols), rows.dg)
        return SparseDirections(p, dP=dP, dq=dq, dA=(*self._dA_index, dA_vals), db=db)

    # ------------------------------------------------------------------ readouts
    def contact_forces(self, data: StepData, z: np.ndarray) -> np.ndarray:
        """(n_points, 2) normal and tangential contact force on each point [N]."""
        return self.contact_model.forces_from_duals(z[self.contact_rows], self.h,
                                                    self.table.mu_pusher)

    def readouts(self, data: StepData, x: np.ndarray, z: np.ndarray) -> dict[str, Any]:
        """Quantities of a solved step (``x, z`` its primal and dual): ``contact_forces``
        (N, 2) [N], and the contact kinematics of every point: ``gap`` (N,) the signed
        distance at the start of the step [m], ``normal_velocity`` and
        ``tangential_velocity`` (N,) of the point relative to the object over the step
        [m/s] (``J_n v``, ``J_t v``). Tasks add their own."""
        geometry = self.contact_geometry(data.q)
        v = x[: self.nq]
        w_n = np.einsum("ik,ik->i", geometry.Jn, v[geometry.cols])
        w_t = np.einsum("ik,ik->i", geometry.Jt, v[geometry.cols])
        return {"contact_forces": self.contact_forces(data, z), "gap": geometry.phi.copy(),
                "normal_velocity": w_n, "tangential_velocity": w_t}

    def contact_geometry(self, q: np.ndarray, derivatives: bool = False) -> Any:
        """The :class:`~contact_models.base.PointGeometry` of the points at ``q``."""
        raise NotImplementedError

    def coulomb_shift(self, data: StepData, v: np.ndarray, derivatives: bool = False,
                      velocity: bool = False, config: bool = True) -> RowShift:
        """The contact model's Coulomb correction of the contact rows at velocity ``v``
        (see :meth:`contact_models.base.ContactModel.coulomb_shift`), in program rows and
        with derivatives over ``v`` (r, nq) and, with ``config``, ``theta = [q, v_prev?, u]``
        (r, p; only ``q`` enters, through the geometry)."""
        if derivatives and config:
            geometry = self.contact_geometry(data.q, True)
        else:  # the same at every program of a step's fixed point: computed once
            geometry = data.geometry
            if geometry is None:
                geometry = data.geometry = self.contact_geometry(data.q, False)
        local = self.contact_model.coulomb_shift(geometry, v, self.table.mu_pusher, derivatives)
        r = local.shift.shape[0]
        rows = self.contact_rows.start + np.arange(r)
        if not derivatives:
            return RowShift(rows, local.shift, None, None)
        index = (np.arange(r)[:, None], local.cols)  # a row's columns are distinct
        d_velocity = np.zeros((r, self.nq))
        d_velocity[index] = local.d_velocity
        d_theta = None
        if config:
            d_theta = np.zeros((r, (2 * self.nq if velocity else self.nq) + self.nu))
            d_theta[index] = local.d_config
        return RowShift(rows, local.shift, d_velocity, d_theta)

    def signed_distance(self, q: np.ndarray, derivatives: bool = False
                        ) -> tuple[np.ndarray, np.ndarray | None]:
        """``(phi, dphi/dq)``: (N,) signed distances of the points' surfaces and (N, nq)."""
        raise NotImplementedError

    def smoothed(self, friction_smoothing: float) -> Task:
        """A copy whose support friction is smoothed (continuation); 0 is this model."""
        raise InvalidInputError(
            "friction_smoothing", f"task {self.name!r} has no smoothed forward model")

    # ------------------------------------------------------------------ the study
    #: goals of a study that names none
    default_goals: ClassVar[tuple[Any, ...]] = ()

    @classmethod
    def parse_goals(cls, raw: Any, field: str) -> list[Any]:
        """A study's goals in this task's form, validated (``field`` names them in errors)."""
        raise NotImplementedError

    @classmethod
    def goal_id(cls, goal: Any) -> str:
        """A short, file-name-safe label of a goal (part of the run id)."""
        raise NotImplementedError

    @classmethod
    def goal_row(cls, goal: Any) -> dict[str, Any]:
        """The summary columns ``goal_fields`` of a goal."""
        raise NotImplementedError

    def make_cost(self, dynamics: Any, goal: Any, cost: BaseModel, horizon: int):
        """The default upper-level cost for ``goal`` (a :class:`bilevel.optimizers.Cost`)."""
        raise NotImplementedError

    def initial_controls(self, horizon: int, initial_force: float) -> np.ndarray:
        """(T, nu): the paper's initial guess, an equal force along +x on every point."""
        per_point = np.tile([initial_force / self.n_points, 0.0], self.n_points)
        return np.tile(per_point, (horizon, 1))

    def metrics(self, states: np.ndarray, controls: np.ndarray,
                readouts: Mapping[str, np.ndarray], goal: Any, layout: StateLayout,
                cost: BaseModel) -> dict[str, Any]:
        """The ``metric_fields`` of one run: replayed states (T+1, nx), controls (T, nu) and
        the per-step readouts stacked over time (``contact_forces`` (T, N, 2),
        ``normal_velocity`` (T, N), ...; see :meth:`readouts`)."""
        raise NotImplementedError

    def goal_met(self, final_state: np.ndarray, goal: Any, layout: StateLayout) -> bool:
        """Whether a plan's final state is within the task's goal tolerance (the study
        re-plans a plan that is not, see ``optimizer.goal_retries``). Default: always."""
        return True

    def meta(self) -> dict[str, Any]:
        """Task facts stored in every run file (for plots and validation)."""
        return {"task": self.table.model_dump(), "layout": self.layout.to_dict()}

    # ------------------------------------------------------------------ parameters
    #: the task's physical parameters the step depends on smoothly (keys of ``[task]``);
    #: a task declaring one supplies its derivative in :meth:`task_parameter_derivatives`
    differentiable: ClassVar[tuple[Parameter, ...]] = ()

    def parameters(self) -> dict[str, Parameter]:
        """Every differentiable parameter by name: the task's, then its contact model's.

        A name both declare is listed under its dotted keys only (``task.x``,
        ``contact_model.x``).
        """
        declared = list(self.differentiable) + list(self.contact_model.differentiable)
        counts: dict[str, int] = {}
        for par in declared:
            counts[par.name] = counts.get(par.name, 0) + 1
        return {(par.name if counts[par.name] == 1 else par.key): par for par in declared}

    def parameter(self, name: str) -> tuple[str, Parameter]:
        """``(name, Parameter)`` for a plain or dotted name (``"contact_model.stiffness"``)."""
        table = self.parameters()
        if name in table:
            return name, table[name]
        for key, par in table.items():
            if par.key == name:
                return key, par
        raise InvalidInputError("params", f"unknown parameter {name!r} of task {self.name!r} "
                                f"with contact model {self.contact_model.name!r}; "
                                f"differentiable: {', '.join(table) or 'none'}")

    def parameter_values(self, names: Sequence[str] | None = None) -> dict[str, float]:
        """Current values of the named parameters (default: all of :meth:`parameters`)."""
        names = list(self.parameters()) if names is None else list(names)
        model = self.contact_model.parameter_values()
        out = {}
        for name in names:
            key, par = self.parameter(name)
            out[key] = (float(getattr(self.table, par.name)) if par.table == "task"
                        else model[par.name])
        return out

    def with_parameters(self, values: Mapping[str, float]) -> Task:
        """This task rebuilt with the given parameters changed (the contact model too).

        Values are validated by the ``[task]`` schema and the contact model's
        ``from_config``; a bad one raises :class:`bilevel.ConfigError` naming its key.
        """
        task_values: dict[str, float] = {}
        model_values: dict[str, float] = {}
        for name, value in values.items():
            _, par = self.parameter(name)
            (task_values if par.table == "task" else model_values)[par.name] = float(value)
        model = (self.contact_model.with_parameters(model_values) if model_values
                 else self.contact_model)
        table = self.table
        if task_values:
            try:
                table = type(self.table).model_validate({**self.table.model_dump(),
                                                         **task_values})
            except ValidationError as exc:
                err = exc.errors()[0]
                loc = ".".join(str(x) for x in err["loc"])
                raise ConfigError(f"task.{loc}", f"{err['msg']} (got {err.get('input')!r})"
                                  ) from None
        return type(self)(table, model)

    def parameter_derivatives(self, data: StepData, names: Sequence[str]) -> SparseDirections:
        r"""``dP, dq, dA, db`` of the step's program with respect to the named parameters.

        One direction per name, in order (plain or dotted names, see :meth:`parameters`).
        The task's own parameters come from :meth:`task_parameter_derivatives`, the contact
        model's from its :meth:`~contact_models.ContactModel.piece_derivatives`, scattered
        by :meth:`contact_parameter_derivatives`.
        """
        parts = []
        for name in names:
            key, par = self.parameter(name)
            if par.table == "task":
                parts.append(self.task_parameter_derivatives(data, [par.name]))
            else:
                parts.append(self.contact_parameter_derivatives(data, [par.name]))
        return concatenate_directions(parts, self.n, self.m)

    def task_parameter_derivatives(self, data: StepData, names: Sequence[str]
                                   ) -> SparseDirections:
        """The program's derivatives with respect to the task's own ``differentiable``."""
        raise InvalidInputError("params", f"task {self.name!r} declares no differentiable "
                                f"parameters of its own, asked for {list(names)}")

    def pusher_parameter_derivative(self, data: StepData, name: str) -> SparseDirections:
        r"""The one direction of a pusher parameter every pusher task shares.

        By the conventions (pusher coordinates at ``layout.pusher``, point ``i`` of mass
        ``M w_i``, ``w`` the contact model's mass fractions, contact rows at
        ``contact_rows``, ``phi = sd - r``):

        - ``pusher_mass``: ``dP_jj = w_i``, ``dq_j = -w_i v_prev,j`` on point i's
          coordinates;
        - ``pusher_radius``: ``db = -dg/dphi`` on the contact rows (the rows' ``G`` do not
          depend on it: ``J_n, J_t`` use the point's centre);
        - ``mu_pusher``: the contact model's ``dG/dmu, dg/dmu`` on the contact rows.
        """
        n, m, h, mu = self.n, self.m, self.h, self.table.mu_pusher
        if name == "pusher_mass":
            a, b = self.layout.pusher
            j = np.arange(a, b)
            w = np.repeat(self.contact_model.mass_fractions(), 2)
            dq = np.zeros((n, 1))
            dq[j, 0] = -w * np.asarray(data.v_prev)[a:b]
            dP = (j, j, np.zeros(j.size, np.intp), w.astype(float))
            return SparseDirections(1, dP=dP, dq=dq, db=np.zeros((m, 1)))
        geometry = self.contact_geometry(data.q)
        if name == "pusher_radius":
            db = np.zeros((m, 1))
            db[self.contact_rows, 0] = -self.contact_model.cone_gap_derivative(geometry, h, mu)
            return SparseDirections(1, dq=np.zeros((n, 1)), db=db)
        if name == "mu_pusher":
            dG, dg = self.contact_model.cone_mu_derivative(geometry, h, mu)
            cols = self.contact_model.contact_cones(geometry, h, mu).cols
            return self.piece_directions(PieceDerivatives(
                1, np.zeros((0, 4), dtype=np.intp), None, None, cols, dG[..., None],
                dg[:, None]))
        raise InvalidInputError("params", f"{name!r} is not a pusher parameter; allowed: "
                                "mu_pusher, pusher_mass, pusher_radius")

    def contact_parameter_derivatives(self, data: StepData, names: Sequence[str]
                                      ) -> SparseDirections:
        """The contact model's parameters, scattered by the task conventions (class doc)."""
        geometry = self.contact_geometry(data.q)
        points = self.layout.points_of(data.q)
        pieces = self.contact_model.piece_derivatives(geometry, points, self.h,
                                                      self.table.mu_pusher, names)
        return self.piece_directions(pieces)

    def piece_directions(self, pieces: PieceDerivatives) -> SparseDirections:
        r"""Contact-model piece derivatives as program data derivatives.

        By the conventions: the coupling acts on the pusher velocities, ``P`` gains
        ``H_c`` and ``q`` gains ``-h f_c`` there (pusher coordinates start at
        ``layout.pusher[0]``); the cone rows ``s = g + G v`` sit at ``contact_rows``, i.e.
        ``A = -G`` and ``b = g`` there.
        """
        p, n, m = pieces.p, self.n, self.m
        dq = np.zeros((n, p))
        db = np.zeros((m, p))
        dP = dA = None
        if pieces.dH is not None or pieces.df is not None:
            c = self.layout.pusher[0] + np.asarray(pieces.coupling_cols)
            E, k = c.shape
            if pieces.dH is not None:
                shape = (E, k, k, p)
                dP = (np.broadcast_to(c[:, :, None, None], shape).ravel(),
                      np.broadcast_to(c[:, None, :, None], shape).ravel(),
                      np.broadcast_to(np.arange(p)[None, None, None, :], shape).ravel(),
                      np.asarray(pieces.dH, dtype=float).ravel())
            if pieces.df is not None:
                np.add.at(dq, (np.broadcast_to(c[:, :, None], (E, k, p)),
                               np.broadcast_to(np.arange(p), (E, k, p))),
                          -self.h * np.asarray(pieces.df, dtype=float))
        rows = self.contact_rows.start + np.arange(np.asarray(pieces.rows_cols).shape[0])
        if pieces.dG is not None:
            cols = np.asarray(pieces.rows_cols)
            R, k = cols.shape
            shape = (R, k, p)
            dA = (np.broadcast_to(rows[:, None, None], shape).ravel(),
                  np.broadcast_to(cols[:, :, None], shape).ravel(),
                  np.broadcast_to(np.arange(p)[None, None, :], shape).ravel(),
                  -np.asarray(pieces.dG, dtype=float).ravel())
        if pieces.dg is not None:
            db[rows] += pieces.dg
        return SparseDirections(p, dP=dP, dq=dq, dA=dA, db=db)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.contact_model!r})"


def check_sequence(value: Any, field: str) -> Sequence[Any]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise InvalidInputError(field, f"must be a list, got {value!r}")
    return value
