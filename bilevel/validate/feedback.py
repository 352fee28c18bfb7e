r"""Closed-loop execution: model-predictive control (:class:`bilevel.mpc.MPC`) in MuJoCo.

:class:`MPCController` plugs into the execution loop of
:func:`bilevel.validate.execute.execute_plan` (``policy=``). At the first physics step of
every planner step ``t`` (every ``h`` = 50 ms) it

1. **measures** the planner's state :math:`\hat x_t` from the scene
   (:func:`measured_state`): the box's pose (and velocity), the pusher points;
2. **replans** the remaining problem from :math:`\hat x_t` with :class:`bilevel.mpc.MPC` on
   the planner's own model and cost (rebuilt from the plan's ``meta.config``), warm-started
   from the previous solution shifted by one step, with a bounded iteration budget;
3. **applies** the first control :math:`u_t` through the same interface as open-loop
   execution: the commands of the one-step plan ``(x_t, x_{t+1}^{pred}, u_t)`` computed
   exactly as :func:`bilevel.validate.execute._commands` computes them for a whole plan
   (admittance: force reference :math:`\sum_i u_i` and, with an actuated pad yaw, the
   moment :math:`\sum_i (p_i - \bar p)\times u_i`; position: the predicted pusher path from
   :math:`x_t` to :math:`x_{t+1}^{pred}`, shifted by the touch-off, with the force
   feed-forward of the predicted contact force), held or interpolated over the step.

Measurement (:func:`measured_state`)
------------------------------------
The planner's state is ``q = [box pose, p_1, ..., p_N]`` (and ``v`` in dynamic mode).
The box's yaw and position are read from MuJoCo as they are. The pusher is one rigid body;
its points are put where the planner's points sit on it.

- *Touch-off.* The executed box may be larger or smaller than the planned one (the
  ``box_size`` perturbation); open loop shifts the planned path so that the pusher starts
  on the real face. The measurement maps the pusher into the plan's frame the same way,
  along the normal of the face it is at, at the measured yaw (:func:`touch_off_shift`;
  the open loop's constant world-x shift read a 0.5 mm box error as a growing gap once the
  box had turned, and the MPC then pushed a box it thought it was not touching).
- *Points on the pad.* The body's point :math:`b` and the pad's line through it, direction
  :math:`a = (-\sin\psi, \cos\psi)` at the measured pad yaw :math:`\psi`. FDLC's ``N``
  points lie on it at the planned spacing (``contact_model.width``; the controller does not
  know a perturbed pad width): :math:`p_i = b + y_i\,a`,
  :math:`y_i \in \mathrm{linspace}(-w/2, w/2, N)`, with velocities
  :math:`\dot b + y_i \dot\psi\,(-\cos\psi, -\sin\psi)`. A point plan's single point on a
  flat pad is the pad's contact point: the pressure centre of the pad's samples pressed
  into the box (weights: their depth), or the sample nearest to the box when none touches
  (on a pad that is not parallel to the face only an end touches, and the body's centre
  would read as a gap). Position commands keep the body's offset from the points'
  centroid.
- *Rigid contact.* A point that the compliant pad has pressed into the box (signed distance
  :math:`\phi_i < 0`, about ``f_n / K`` = 0.2 mm at 10 N) is moved back onto the surface
  along the outward normal :math:`\partial\phi_i/\partial p_i`: the planner's contact is
  rigid, and a penetrating state would make its next step push the point out with a
  spurious impulse.

The controller's model (:class:`MPCSettings`)
---------------------------------------------
The plan's own model and cost (``meta.config``, optionally changed by ``model_set``), with
the changes that the measurements on the box task asked for
(``bilevel validate --controller mpc``, README "Closed loop"; every one is on by default,
:meth:`MPCSettings.plain` turns all but the first two off and the window back to shrinking):

- *Friction estimate* (``estimate_friction``, :class:`FrictionEstimator`): the box's
  support friction is re-identified after every step from the measured motion, and the
  replans use the model with the estimate. Without it a replan from a box that a push did
  not turn repeats the push that its model says is enough: MPC has no integral action
  against a friction error. Through the admittance interface only: under position commands
  the servo applies whatever force the path needs, the motion does not identify friction
  (the estimate drifted to the bound in a nominal planar push). With it, a 30 % friction
  error is identified to a few percent in one step (tests/test_validate_mpc.py).
- *Smoothed support friction* (``friction_smoothing`` = 1e-3 m/s, the study's first
  continuation stage): in the exact model a box below the friction limit does not move and
  the exact Jacobians vanish; a replan from a sticking box then stalls short of the goal.
  With viscous friction below 1 mm/s of corner speed, pushing harder always helps in the
  model, and the shortfall of the predicted creep is made up in the following replans.

- *Face margin* (``face_margin``, :class:`FaceMarginCost`): the planner's point may push
  anywhere on the face, and a replan that is short of the goal drives it towards the face's
  end, where the moment arm is largest. The executed flat pad is wider than the point and
  then hangs over the corner, slides off and the box stops turning (most failed MPC trials
  of the point plans on the box task did this). A penalty on the pad's reach past the face's
  end keeps it on the face; with ``keep_face`` measured along the face the plan's point is
  at, so that going around a corner onto another face is penalized too (the point plans'
  trials in which the pusher changed face succeeded in 24 of 53, the others in 134 of 147).
  The default weight, 1e8 /m^2 (1 per stage for 0.1 mm past the end), makes going around
  the box cost more than the goal's last degrees: 89.75 -> 92.5% of the box trials against
  1e6 (90% with 1e7).
- *Extra steps* (``extra_steps``, :class:`HoldGoalCost`): the controller keeps running for
  that many planner steps after the plan's last one, on the cost built for the longer
  horizon with the terminal term added to every added stage. Without them the shrinking
  window leaves any correction to the last step (the terminal weight is what asks for the
  goal), whose outcome then decides the trial; with them the goal is asked for at every
  added step, and reached and held where the pusher can. The default, 35 steps, lands
  94.5% of the box trials against 92.5% with 25.
- *Gentle pulses* (``control_weight_scale`` = 100, 25 for a box-task point): the replan's
  prediction of a pulse is off by 0.3-1.8x (10th-90th percentile) at the box's breakaway,
  so a large pulse overshoots or stalls; with the effort weighted 100 times the plan's,
  each pulse is small and the next replans add what it left (with 15 extra steps: 45 ->
  74% of the box trials). With every other default in place, a point plan's replans on the
  box task do best at 25 (98 -> 99.5% of its trials, mean errors 0.51-0.53 -> 0.32-0.46
  deg; seed 1: 96 -> 98%), FDLC's at 100 (25: 98.5 -> 90.5%), and the planar-push point
  plans' at 100 too (25: their turn in place 52 -> 28%): :data:`TASK_MODEL_DEFAULTS`.
- *Relaxed-cone predictions* (``contact_friction`` = ``"anitescu"``): one program per step
  instead of Coulomb's fixed point, 1.6x faster replans and no fewer successes (74 ->
  78.5%). The plans keep their own law.
- *Receding window* (``horizon`` = 20 planner steps, with ``extra_steps`` = 25): every
  replan asks for the goal at most 20 steps ahead (the window's end takes the terminal
  term), so the controller corrects early instead of leaving the goal to the last steps
  of a long window, and each replan solves a shorter problem (84.5 -> 89% of the box
  trials against the shrinking window with the same 25 steps, 35% fewer solves).
- *Smoothed first stage for a point* (``stages``, :data:`MODEL_DEFAULTS`): a point plan's
  replan splits its 4 iterations over two stages, as the planner's continuation:
  Jacobians at ``kappa`` = 1e-2, then at 1e-5. A point's exact Jacobians vanish in
  stiction (a replan from a sticking box sees no control that helps); the smoothed stage
  sees through the friction limit: 92.5 -> 98% of the point trials (91 -> 96% on
  other seeds). FDLC replans keep one stage at 1e-5 (a first stage at 1e-3 changed
  nothing, at 1e-2 it let the two points drift along the face: 87%).
- *Six iterations for FDLC* (``iterations``, :data:`MODEL_DEFAULTS`): an FDLC plan's
  replan runs 6 iLQR iterations instead of 4, 96.5 -> 98.5% of its trials (96.5 -> 98% on
  other seeds), its mean errors 0.42-1.15 -> 0.31-0.46 deg; the point plans' do not gain
  (98 -> 97%). Affordable since the cost's derivatives are batched (a replan of 4
  iterations 42-54 -> 30-36 ms, timed interleaved with the code before).

Every stage tries 10 step lengths (the study's): with 4 (the phase-1 default) a replan
from a sticking box finds no acceptable step, while the study's shortest steps accept a
fraction of the huge Newton step that crosses the friction limit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bilevel.errors import InvalidInputError, SolverError
from bilevel.mpc import MPC, timing_summary
from bilevel.validate.controllers import ControlInput, ExecutionContext
from bilevel.validate.execute import _commands, _pad_width
from bilevel.validate.plans import Plan
from bilevel.validate.scenes import BoxState

__all__ = ["GENERAL_DEFAULTS", "MODEL_DEFAULTS", "TASK_MODEL_DEFAULTS", "FaceMarginCost",
           "FrictionEstimator", "HoldGoalCost", "MPCController", "MPCSettings", "Measurement",
           "check_plan", "extended_plan", "face_margin_cost", "plan_config", "plan_faces",
           "measured_state", "planner_model", "touch_off_shift", "tracking_cost"]


#: The controller's settings per contact model: every :class:`MPCSettings` field named here
#: that is None is resolved by :meth:`MPCSettings.for_model` from the plan's model's entry,
#: else from :data:`GENERAL_DEFAULTS` (FDLC's missing fields, third-party models). Each entry
#: was chosen on the default study's trials (seed 0, 200 per model) and confirmed on 200
#: others (seed 1); README, "Closed loop":
#:
#: - point ``stages``: a smoothed stage at kappa 1e-2 first, then 1e-5, as the planner
#:   continues (a point's exact Jacobians vanish in stiction, so a replan from a sticking box
#:   sees no control that helps): 92.5 -> 98% (seed 1: 91 -> 96%). FDLC gains nothing from
#:   a first stage at 1e-3 and loses with 1e-2 (87%: its two points drift along the face).
#: - FDLC ``iterations``: 6 instead of 4, 96.5 -> 98.5% (seed 1: 96.5 -> 98%), mean errors
#:   0.42-1.15 -> 0.31-0.46 deg; the point plans do not gain (98 -> 97%).
MODEL_DEFAULTS: dict[str, dict[str, Any]] = {
    "point": {"stages": ((1e-2, 0.0, False), (1e-5, 0.0, False))},
    "fdlc": {"iterations": 6},
}
#: Entries for one task and contact model, over :data:`MODEL_DEFAULTS`:
#:
#: - box rotation, point ``control_weight_scale``: 25 instead of 100, 98 -> 99.5% (seed 1:
#:   96 -> 98%), mean errors 0.51-0.53 -> 0.32-0.46 deg (50: 97%); FDLC loses with 25
#:   (90.5%), and so do the planar-push point plans (their turn in place 52 -> 28%).
TASK_MODEL_DEFAULTS: dict[tuple[str, str], dict[str, Any]] = {
    ("box_rotation", "point"): {"control_weight_scale": 25.0},
}
#: The resolved value of a None field for a model :data:`MODEL_DEFAULTS` does not set.
GENERAL_DEFAULTS: dict[str, Any] = {"iterations": 4, "stages": (),
                                    "control_weight_scale": 100.0}


@dataclass(frozen=True)
class MPCSettings:
    """Settings of the closed-loop controller (``bilevel validate --mpc-*``).

    Attributes
    ----------
    iterations : int or None
        iLQR iterations per replan (``MPC.max_iterations``), >= 1. None (the default): the
        plan's contact model's (:data:`MODEL_DEFAULTS`: 6 for FDLC, else 4),
        :meth:`for_model`.
    horizon : int or None
        Receding window of this many planner steps (default 20); None: shrinking window to
        the problem's end (module :mod:`bilevel.mpc`).
    kappa : float
        Complementarity of the replan's Jacobians where it is one iLQR stage (``stages``
        empty, or None for a contact model without replan stages), > 0 recommended.
    friction_smoothing : float
        Support-friction smoothing of the controller's model (``eps`` of
        ``dynamics.smoothed``, m/s; 0 = the planner's exact model): below ``eps`` the
        support friction is viscous, so that a push under the friction limit predicts a
        small motion instead of none, and a replan from a sticking box sees that pushing
        harder helps.
    stages : tuple of (kappa, eps) or (kappa, eps, relaxed), or None
        Replan stages: Jacobians at ``kappa`` on the controller's model, smoothed by
        ``eps > 0`` instead of ``friction_smoothing`` and, with ``relaxed``, on Anitescu's relaxed
        contact cone (``dynamics.relaxed()``; the planner's continuation); the stages follow
        the friction estimate; the replan's ``iterations`` are split over them. Empty: one
        stage at ``kappa``. None (the default): the plan's contact model's
        (:data:`MODEL_DEFAULTS`: point 1e-2 then 1e-5; one stage at ``kappa`` for FDLC and
        other models), :meth:`for_model`.
    line_search_steps : int
        Step lengths tried per iteration (the study's iLQR tries 10).
    time_limit : float or None
        Wall-time budget of a replan [s] (``MPC.time_limit``): lowers the iteration limit
        by prediction. Results then depend on the machine's speed.
    warm_start : bool
        Start each replan from the previous solution shifted by one step (else from the
        open-loop plan's rows).
    estimate_friction : bool
        Estimate the support friction online (:class:`FrictionEstimator`) and replan on
        the model with the estimate: the controller's integral action. Admittance only:
        under position commands the applied force is the servo's, not ``u``.
    track_pusher : float
        Weight [1/m^2] of a plan-tracking term :math:`w \\sum_t \\|p_t - \\bar p_t\\|^2` on the
        pusher points (``\\bar p`` the open-loop plan's) added to every stage of the
        controller's cost (:func:`tracking_cost`); 0: none.
    face_margin : float
        Weight [1/m^2] of :class:`FaceMarginCost`, which keeps the executed pad (its nominal
        width) on the face, added to every stage of the controller's cost; 0: none.
    face_clearance : float
        Extra distance [m] from the face's end that the face margin keeps, for a pad wider
        than its nominal width or a measured point that is off by the pad's compliance.
    coasting_guard : bool
        The friction estimate ignores a step through which the box slowed to less than half
        its starting speed (coasting to a stop after a push): :class:`FrictionEstimator`
        ``rates``.
    keep_face : bool
        The face margin measures along the face the plan's point is at (at the same step),
        so that going around a corner onto another face is penalized too
        (:class:`FaceMarginCost` ``faces``); else along whichever face the point is at.
    contact_friction : {"anitescu", "coulomb"} or None
        Contact law of the controller's model (``task.contact_friction``); None: the plan's.
        Default ``"anitescu"``: one program per step on the relaxed cone, which replans 1.6x
        faster than Coulomb's fixed point and lands more trials (README, "Closed loop"). The
        plans stay whatever they were planned with; only the one-step predictions of the
        replans use this law, and the next measurement corrects their error.
    control_weight_scale : float or None
        The controller's effort weight as a multiple of the plan's (``cost.control_weight``),
        > 0: small pulses, each corrected by the next replan. None (the default): the plan's
        contact model's and task's (:data:`TASK_MODEL_DEFAULTS`: 25 for a point plan of the
        box task, else 100), :meth:`for_model`.
    model_set : tuple of str
        ``KEY=VALUE`` overrides (TOML values, as ``bilevel run --set``) of the plan's
        configuration for the controller's model and cost, e.g. ``cost.yaw_reference=true``
        or ``task.mu_pusher=0.35``, applied after ``contact_friction`` and
        ``control_weight_scale`` (so they win); empty: none.
    extra_steps : int
        Planner steps the controller keeps running after the plan's last one (0: none).
        The controller's problem then has horizon ``T + extra_steps``: the task's cost
        built for that horizon with its terminal term added to every added stage
        (:class:`HoldGoalCost`), zero controls as the first guess of the added steps, and
        the plan's last state as the added steps' reference of ``track_pusher`` and
        ``face_margin``. The execution runs
        ``T + extra_steps`` steps before it settles, the added ones with the trial's force
        noise of steps ``0, 1, ...`` again. Default 35.
    """

    iterations: int | None = None
    horizon: int | None = 20
    kappa: float = 1e-5
    friction_smoothing: float = 1e-3
    stages: tuple[tuple[float, float, bool], ...] | None = None
    line_search_steps: int = 10
    time_limit: float | None = None
    warm_start: bool = True
    estimate_friction: bool = True
    track_pusher: float = 0.0
    face_margin: float = 1e8
    face_clearance: float = 0.0
    keep_face: bool = True
    coasting_guard: bool = False
    contact_friction: str | None = "anitescu"
    control_weight_scale: float | None = None
    model_set: tuple[str, ...] = ()
    extra_steps: int = 35

    @classmethod
    def plain(cls, **changes: Any) -> MPCSettings:
        """The controller before the defaults of 2026-12-22: the plan's own model and cost
        (Coulomb's law, its effort weight), shrinking window, no face margin, no steps past
        the plan's end; ``changes`` on top."""
        base: dict[str, Any] = {"iterations": 4, "horizon": None, "face_margin": 0.0,
                                "keep_face": False, "contact_friction": None,
                                "control_weight_scale": 1.0, "extra_steps": 0, "stages": ()}
        return cls(**{**base, **changes})

    def for_model(self, model: str, task: str | None = None) -> MPCSettings:
        """These settings with every field of :data:`GENERAL_DEFAULTS` that is None
        (``iterations``, ``stages``, ``control_weight_scale``) resolved for the contact model
        ``model`` of a plan of ``task`` (the plan's ``model`` and ``task_name``): the
        :data:`TASK_MODEL_DEFAULTS` entry, else the :data:`MODEL_DEFAULTS` entry, else the
        general default. Idempotent; the other fields are unchanged. Raises
        :class:`InvalidInputError` where the resolved iterations are fewer than the stages."""
        own = {**MODEL_DEFAULTS.get(model, {}), **TASK_MODEL_DEFAULTS.get((task, model), {})}
        changes = {name: own.get(name, default) for name, default in GENERAL_DEFAULTS.items()
                   if getattr(self, name) is None}
        return dataclasses.replace(self, **changes) if changes else self

    def model_overrides(self, config: Any) -> tuple[str, ...]:
        """The ``KEY=VALUE`` changes of the plan's resolved configuration ``config`` that
        make the controller's model and cost: ``contact_friction``, the scaled effort weight,
        then ``model_set``."""
        if self.control_weight_scale is None:
            raise InvalidInputError("mpc.control_weight_scale", "unresolved (None): call "
                                    "for_model(plan.model, plan.task_name) first")
        out: list[str] = []
        if self.contact_friction is not None:
            out.append(f'task.contact_friction="{self.contact_friction}"')
        if self.control_weight_scale != 1.0:
            weight = getattr(config.cost, "control_weight", None)
            if weight is None:
                raise InvalidInputError("mpc.control_weight_scale", f"the task "
                                        f"{config.task.name!r} has no cost.control_weight to "
                                        f"scale; use 1, got {self.control_weight_scale!r}")
            out.append(f"cost.control_weight={float(weight) * self.control_weight_scale!r}")
        return (*out, *self.model_set)

    def __post_init__(self) -> None:
        def integer(name: str, value: Any, low: int) -> None:
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) \
                    or value < low:
                raise InvalidInputError(f"mpc.{name}", f"must be an integer >= {low}, "
                                        f"got {value!r}")

        def number(name: str, value: Any, low: float, high: float = math.inf,
                   unit: str = "", above: bool = False) -> None:
            """A finite number in [low, high] (in (low, high] with ``above``)."""
            ok = not isinstance(value, bool) and isinstance(value, (int, float)) \
                and math.isfinite(value) and (value > low if above else value >= low) \
                and value <= high
            if not ok:
                allowed = (f"> {low:g}" if above else f">= {low:g}") if high == math.inf \
                    else f"in [{low:g}, {high:g}]"
                raise InvalidInputError(f"mpc.{name}", f"must be a number {allowed}"
                                        f"{f' ({unit})' if unit else ''}, got {value!r}")

        if self.iterations is not None:
            integer("iterations", self.iterations, 1)
        integer("extra_steps", self.extra_steps, 0)
        number("friction_smoothing", self.friction_smoothing, 0.0, 1.0, "m/s")
        integer("line_search_steps", self.line_search_steps, 1)
        if self.horizon is not None:
            integer("horizon", self.horizon, 1)
        number("kappa", self.kappa, 0.0, 1.0)
        if self.time_limit is not None:
            number("time_limit", self.time_limit, 0.0, unit="s; or None", above=True)
        self._check_stages(number)
        number("track_pusher", self.track_pusher, 0.0, unit="1/m^2")
        number("face_margin", self.face_margin, 0.0, unit="1/m^2")
        number("face_clearance", self.face_clearance, 0.0, 0.1, "m")
        for name in ("keep_face", "coasting_guard"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise InvalidInputError(f"mpc.{name}", f"must be true or false, got "
                                        f"{getattr(self, name)!r}")
        if self.control_weight_scale is not None:
            number("control_weight_scale", self.control_weight_scale, 0.0,
                   unit="x the plan's; or None", above=True)
        if self.contact_friction not in (None, "anitescu", "coulomb"):
            raise InvalidInputError("mpc.contact_friction", f"must be 'anitescu', 'coulomb' "
                                    f"or None (the plan's), got {self.contact_friction!r}")
        if isinstance(self.model_set, str) or not all(
                isinstance(item, str) and "=" in item for item in self.model_set):
            raise InvalidInputError("mpc.model_set", f"must be a tuple of KEY=VALUE strings, "
                                    f"got {self.model_set!r}")
        object.__setattr__(self, "model_set", tuple(self.model_set))

    def _check_stages(self, number: Any) -> None:
        """Validate :attr:`stages` (``number`` as in ``__post_init__``), normalized to
        ``(kappa, eps, relaxed)`` triples."""
        if self.stages is None:
            needed = max(len(entry.get("stages", ())) for entry in MODEL_DEFAULTS.values())
            if self.iterations is not None and self.iterations < needed:
                raise InvalidInputError("mpc.iterations", f"must be >= {needed} with the "
                                        f"contact models' replan stages (or one stage: "
                                        f"stages=(), --mpc-kappa), got {self.iterations}")
            return
        if isinstance(self.stages, str) or not all(
                isinstance(st, (tuple, list)) and len(st) in (2, 3) for st in self.stages):
            raise InvalidInputError("mpc.stages", f"must be a tuple of (kappa, eps) pairs or "
                                    f"(kappa, eps, relaxed) triples, got {self.stages!r}")
        for st in self.stages:
            number("stages.kappa", st[0], 0.0, 1.0)
            number("stages.eps", st[1], 0.0, 1.0, "m/s")
            if len(st) == 3 and not isinstance(st[2], (bool, np.bool_)):
                raise InvalidInputError("mpc.stages.relaxed", f"must be true or false, got "
                                        f"{st[2]!r}")
        object.__setattr__(self, "stages", tuple(
            (float(st[0]), float(st[1]), bool(st[2]) if len(st) == 3 else False)
            for st in self.stages))
        if self.stages and self.iterations is not None and self.iterations < len(self.stages):
            raise InvalidInputError("mpc.iterations", f"must be >= the number of stages "
                                    f"({len(self.stages)}), got {self.iterations}")

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def extended_plan(plan: Plan, extra_steps: int) -> Plan:
    """``plan`` with ``extra_steps`` more steps: zero controls, the last state repeated (the
    problem :class:`MPCController` solves with :attr:`MPCSettings.extra_steps`)."""
    if extra_steps == 0:
        return plan
    k = int(extra_steps)
    return dataclasses.replace(
        plan,
        states=np.vstack([plan.states, np.repeat(plan.states[-1:], k, axis=0)]),
        controls=np.vstack([plan.controls, np.zeros((k, plan.controls.shape[1]))]),
        contact_forces=np.concatenate(
            [plan.contact_forces, np.zeros((k, *plan.contact_forces.shape[1:]))]),
    )


class HoldGoalCost:
    r"""``cost`` with its terminal term added to every stage from ``start`` on:
    :math:`l_t(x, u) + l_T(x)` for :math:`t \ge` ``start``. The steps a controller runs past
    the plan's end (:attr:`MPCSettings.extra_steps`) then ask for the goal at once and for
    holding it, instead of for a last-step correction."""

    def __init__(self, cost: Any, start: int):
        self.cost, self.start = cost, int(start)
        self.nonnegative = bool(getattr(cost, "nonnegative", False))

    def stage(self, x: np.ndarray, u: np.ndarray, t: int) -> float:
        value = self.cost.stage(x, u, t)
        return value + self.cost.terminal(x) if t >= self.start else value

    def stage_derivatives(self, x: np.ndarray, u: np.ndarray, t: int) -> Any:
        d = self.cost.stage_derivatives(x, u, t)
        if t < self.start:
            return d
        lx, lxx = self.cost.terminal_derivatives(x)
        return dataclasses.replace(d, lx=d.lx + lx, lxx=d.lxx + lxx)

    def stage_batch(self, xs: np.ndarray, us: np.ndarray, start: int = 0) -> np.ndarray:
        """(T,) :meth:`stage` at the stages ``start..start+T-1``."""
        from bilevel.optimizers.base import stage_batch

        values = np.array(stage_batch(self.cost, xs, us, start), dtype=float)
        for r in range(max(0, self.start - start), us.shape[0]):
            values[r] = values[r] + self.cost.terminal(xs[r])
        return values

    def stage_derivatives_batch(self, xs: np.ndarray, us: np.ndarray, start: int = 0) -> Any:
        """Stacked :meth:`stage_derivatives` at the stages ``start..start+T-1``: the wrapped
        cost's batch, with the terminal derivatives added to the rows from ``self.start``."""
        from bilevel.optimizers.base import stage_derivatives_batch

        d = stage_derivatives_batch(self.cost, xs, us, start)
        first = max(0, self.start - start)
        if first >= us.shape[0]:
            return d
        lx, lxx = np.array(d.lx, dtype=float), np.array(d.lxx, dtype=float)
        for r in range(first, us.shape[0]):
            gx, hxx = self.cost.terminal_derivatives(xs[r])
            lx[r] = lx[r] + gx
            lxx[r] = lxx[r] + hxx
        return dataclasses.replace(d, lx=lx, lxx=lxx)

    def terminal(self, x: np.ndarray) -> float:
        return self.cost.terminal(x)

    def terminal_derivatives(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.cost.terminal_derivatives(x)


def check_plan(plan: Plan) -> None:
    """Raise :class:`InvalidInputError` unless ``plan`` carries what MPC needs: the planner's
    configuration (``meta.config``) and goal (``meta.goal``)."""
    if not isinstance(plan.meta.get("config"), dict):
        raise InvalidInputError(f"{plan.source}:meta.config", "missing: MPC rebuilds the "
                                "planner's model from the plan's configuration, which plans "
                                "written by `bilevel run` carry")
    if "goal" not in plan.meta:
        raise InvalidInputError(f"{plan.source}:meta.goal", "missing: MPC needs the goal "
                                "of the planner's cost")


def planner_model(plan: Plan, overrides: tuple[str, ...] = ()) -> tuple[Any, Any, Any]:
    """The planner's dynamics, cost and config of ``plan``, from its ``meta.config`` with
    ``overrides`` (``KEY=VALUE``, :func:`bilevel.config.apply_overrides`).

    Raises
    ------
    InvalidInputError
        The plan carries no configuration (e.g. a synthetic plan), or its model does not
        match its arrays.
    ConfigError
        A bad override.
    """
    from bilevel.config import apply_overrides, resolve
    from bilevel.dynamics import make_dynamics

    check_plan(plan)
    cfg = resolve(apply_overrides(plan.meta["config"], list(overrides)))
    dynamics = make_dynamics(cfg)
    if dynamics.nx != plan.states.shape[1] or dynamics.nu != plan.controls.shape[1]:
        raise InvalidInputError(f"{plan.source}:meta.config", f"its model has nx = "
                                f"{dynamics.nx}, nu = {dynamics.nu}; the plan's arrays have "
                                f"{plan.states.shape[1]}, {plan.controls.shape[1]}")
    cost = dynamics.task.make_cost(dynamics, plan.meta["goal"], cfg.cost, plan.horizon)
    return dynamics, cost, cfg


def plan_config(plan: Plan) -> Any:
    """The resolved configuration the plan was made with (its ``meta.config``)."""
    from bilevel.config import resolve

    check_plan(plan)
    return resolve(plan.meta["config"])


class FrictionEstimator:
    r"""Online estimate of the support friction :math:`\mu_s = s\,\mu_s^{0}` from the box's
    measured motion.

    After each planner step the model is asked which scale ``s`` explains what the box did:
    with :math:`\Delta(s)` the box's motion that the model with friction :math:`s \mu_s^0`
    predicts for the measured state and the applied control of the step, and
    :math:`\Delta^{obs}` the measured one (yaw, and for a translating box the position over
    the half side, so both are angles),

    .. math:: \hat s = \arg\min_{s \in [s_{lo}, s_{hi}]} \|\Delta(s) - \Delta^{obs}\|,

    searched on a geometric grid and refined by golden sections in :math:`\log s`. When the
    box did not move, every ``s`` above the scale :math:`s_0` at which the model starts to
    stick explains the step: the estimate becomes :math:`s_0` (bisection, rounded up). A
    step that the current estimate explains (within ``tolerance`` rad), e.g. one in which
    nothing moved and nothing was predicted to, leaves it unchanged. Models are built once
    per scale rounded to ``resolution``.

    Given ``rates`` (the motion that the box's measured rates at the step's start and at its
    end would make over one step, in the units of :math:`\Delta`), a step through which the
    box slowed to less than half its starting speed leaves the estimate unchanged too: it
    is coasting to a stop, moved by its momentum from the previous push, which the
    quasi-static model has no state for (it would read that motion, under a small push, as
    low friction). Steady sliding and starts from rest still update it.
    """

    def __init__(self, dynamics: Any, low: float = 0.5, high: float = 2.0,
                 resolution: float = 0.01, grid: int = 7, refinements: int = 6,
                 tolerance: float = 1e-4):
        self.base = dynamics
        self.mu0 = float(dynamics.task.table.mu_surface)
        self.low, self.high, self.resolution = float(low), float(high), float(resolution)
        self.grid, self.refinements, self.tolerance = int(grid), int(refinements), tolerance
        self.scale = 1.0
        self.models: dict[float, Any] = {1.0: dynamics}
        self.evaluations = 0

    def key(self, scale: float) -> float:
        """``scale`` clipped to the bounds and rounded to the resolution."""
        r = self.resolution
        return round(round(max(self.low, min(self.high, scale)) / r) * r, 10)

    def model(self, scale: float) -> Any:
        """The dynamics with support friction ``scale * mu_s0`` (cached)."""
        key = self.key(scale)
        if key not in self.models:
            from bilevel.dynamics import OptimizationDynamics
            from bilevel.tasks import make_task

            task = self.base.task
            table = task.table.model_copy(update={"mu_surface": key * self.mu0})
            self.models[key] = OptimizationDynamics(make_task(table, task.contact_model),
                                                    self.base.options)
        return self.models[key]

    def _scaled(self, yaw: float, position: np.ndarray) -> np.ndarray:
        """A yaw change and a position change as one motion: the position over the half
        side (so both are angles); the yaw alone for a box that does not translate."""
        out = [yaw]
        if self.base.layout.position is not None:
            out.extend(position / (self.base.task.table.box_side / 2))
        return np.asarray(out)

    def _motion(self, x_prev: np.ndarray, x_next: np.ndarray) -> np.ndarray:
        layout = self.base.layout
        position = None
        if layout.position is not None:
            a, b = layout.position
            position = x_next[a:b] - x_prev[a:b]
        return self._scaled(x_next[layout.yaw] - x_prev[layout.yaw], position)

    def _error(self, scale: float, x: np.ndarray, u: np.ndarray, t: int,
               observed: np.ndarray) -> float:
        self.evaluations += 1
        try:
            predicted = self.model(scale).step(x, u, t)
        except SolverError:
            return math.inf
        return float(np.linalg.norm(self._motion(x, predicted) - observed))

    def coasting_motion(self, box: BoxState, step: float) -> np.ndarray:
        """The motion (as :meth:`update` measures it) that the box's rates in ``box`` make
        over ``step`` seconds."""
        return self._scaled(box.yaw_rate * step, np.asarray(box.velocity, dtype=float) * step)

    def update(self, x: np.ndarray, u: np.ndarray, t: int, x_next: np.ndarray,
               rates: tuple[np.ndarray, np.ndarray] | None = None) -> float:
        """Update the estimate from the step ``(x, u) -> x_next`` at time ``t``; returns it.
        ``rates``: see the class docstring."""
        observed = self._motion(x, x_next)
        if rates is not None:
            start, end = (float(np.linalg.norm(r)) for r in rates)
            if start > self.tolerance and end < 0.5 * start:
                return self.scale  # coasting to a stop: momentum moved it, not the push
        if self._error(self.scale, x, u, t, observed) <= self.tolerance:
            return self.scale  # the current estimate explains the step (or nothing moved)
        logs = np.linspace(math.log(self.low), math.log(self.high), self.grid)
        errors = np.array([self._error(math.exp(v), x, u, t, observed) for v in logs])
        if float(np.linalg.norm(observed)) <= self.tolerance:
            # the box stuck: the smallest scale at which the model sticks too
            sticks = np.flatnonzero(errors <= self.tolerance)
            if sticks.size == 0:
                return self.scale
            j = int(sticks[0])
            if j == 0:
                self.scale = self.key(self.low)
                return self.scale
            lo, hi = logs[j - 1], logs[j]
            for _ in range(self.refinements):
                mid = 0.5 * (lo + hi)
                if self._error(math.exp(mid), x, u, t, observed) <= self.tolerance:
                    hi = mid
                else:
                    lo = mid
            self.scale = self.key(math.exp(hi) + 0.5 * self.resolution)  # round up: sticks
            return self.scale
        best = float(np.min(errors))
        if not math.isfinite(best):
            return self.scale
        # the box moved: the best grid point (nearest the estimate among ties), refined by
        # golden sections on log s
        near = np.flatnonzero(errors <= best + self.tolerance)
        i = int(near[np.argmin(np.abs(logs[near] - math.log(self.scale)))])
        lo, hi = logs[max(i - 1, 0)], logs[min(i + 1, len(logs) - 1)]
        golden = (math.sqrt(5.0) - 1.0) / 2.0
        for _ in range(self.refinements):
            m1, m2 = hi - golden * (hi - lo), lo + golden * (hi - lo)
            if self._error(math.exp(m1), x, u, t, observed) <= \
                    self._error(math.exp(m2), x, u, t, observed):
                hi = m2
            else:
                lo = m1
        candidate = math.exp(0.5 * (lo + hi))
        if self._error(candidate, x, u, t, observed) > errors[i]:
            candidate = math.exp(logs[i])
        self.scale = self.key(candidate)
        return self.scale


def tracking_cost(cost: Any, plan: Plan, layout: Any, weight: float) -> Any:
    r"""``cost`` plus :math:`w \sum_i \|p_{i,t} - \bar p_{i,t}\|^2` at every stage ``t``,
    with :math:`\bar p` the plan's pusher points (:class:`bilevel.costs.QuadraticCost`
    with the plan's states as the reference and weight ``w`` on the pusher coordinates
    only; no terminal term)."""
    from bilevel.costs import QuadraticCost, SumCost

    nx = plan.states.shape[1]
    q = np.zeros(nx)
    a, b = layout.pusher
    q[a:b] = weight
    track = QuadraticCost(q, np.zeros(plan.controls.shape[1]), np.zeros(nx), plan.states[-1],
                          x_ref=plan.states[:-1])
    return SumCost(cost, track)


class FaceMarginCost:
    r"""Keep the executed pad on the face: :math:`w \sum_i \max(0, |b_i| + e - a/2)^2` at
    every stage.

    :math:`b_i` is point ``i``'s coordinate along the face it is at (the box-frame coordinate
    of smaller magnitude of :math:`R(\theta)^\top (p_i - c)`, ``c`` the box centre, the
    origin for a box that only yaws), ``a`` the box side and ``e`` how far the executed pad
    reaches past the point along the face: half the pad width for a point plan (its pad is
    centred on the point), half the pad width beyond the outermost planned point for a
    line contact. The planner's point or points stay on the face by themselves; a wider pad
    centred on them does not, and a replan that drives the point to the face's end slides
    the pad off the corner. No terminal term; Gauss-Newton Hessian
    :math:`2 w\, g g^\top` with ``g`` the gradient of the margin violation.

    With ``faces`` (an int array (K, N): per stage ``t`` and point ``i`` the box-frame axis
    along the face the plan's point is at, 0 for x and 1 for y; stages past ``K - 1`` use
    row ``K - 1``) :math:`b_i` is the coordinate along *that* face, so that a point that
    goes around a corner onto another face stays penalized (by its distance past the
    plan's face's end) instead of starting afresh on the new face.
    """

    nonnegative = True

    def __init__(self, layout: Any, half_side: float, reach: float, weight: float,
                 nu: int, faces: np.ndarray | None = None):
        self.layout, self.half, self.reach = layout, float(half_side), float(reach)
        self.weight, self.nu = float(weight), int(nu)
        if faces is not None:
            faces = np.asarray(faces)
            if faces.ndim != 2 or faces.shape[0] < 1 or faces.shape[1] != layout.n_points \
                    or not np.isin(faces, (0, 1)).all():
                raise InvalidInputError("faces", f"must be a (K >= 1, {layout.n_points}) "
                                        f"array of 0 and 1, got {faces!r}")
            faces = faces.astype(int)
        self.faces = faces

    def _axis_row(self, t: int) -> np.ndarray | None:
        """The faces' axes (N,) at stage ``t``, None without ``faces``."""
        if self.faces is None:
            return None
        return self.faces[min(t, self.faces.shape[0] - 1)]

    def _violations(self, x: np.ndarray, t: int = 0) -> list[tuple[float, np.ndarray]]:
        """``(v_i, dv_i/dx)`` of the points past the face's end (``v_i > 0``), in order: one
        row of :meth:`_batch_violations`."""
        v, g = self._batch_violations(np.asarray(x, dtype=float)[None], t)
        return [(float(v[0, i]), g[0, i]) for i in range(v.shape[1]) if v[0, i] > 0]

    def stage(self, x: np.ndarray, u: np.ndarray, t: int) -> float:
        # the arithmetic of _batch_violations on Python floats (a rollout's hot loop)
        lay = self.layout
        values = (x if type(x) is np.ndarray else np.asarray(x, dtype=float)).tolist()
        th = values[lay.yaw]
        c, s = math.cos(th), math.sin(th)
        cx, cy = (0.0, 0.0) if lay.position is None else values[lay.position[0]:
                                                               lay.position[0] + 2]
        a, _ = lay.pusher
        axes = self._axis_row(t)
        total = 0.0
        for i in range(lay.n_points):
            dx, dy = values[a + 2 * i] - cx, values[a + 2 * i + 1] - cy
            b0, b1 = c * dx + s * dy, -s * dx + c * dy
            j = int(abs(b0) < abs(b1)) ^ 1 if axes is None else axes[i]
            v = abs(b0 if j == 0 else b1) + self.reach - self.half
            if v > 0:
                total += v * v
        return self.weight * total

    def stage_derivatives(self, x: np.ndarray, u: np.ndarray, t: int) -> Any:
        from bilevel.optimizers.base import StageDerivatives

        d = self.stage_derivatives_batch(np.asarray(x, dtype=float)[None],
                                         np.zeros((1, self.nu)), t)
        return StageDerivatives(lx=d.lx[0], lu=d.lu[0], lxx=d.lxx[0], luu=d.luu[0],
                                lux=d.lux[0])

    def _batch_violations(self, xs: np.ndarray, start: int) -> tuple[np.ndarray, np.ndarray]:
        """``v`` (T, N), zero where a point is on the face, and ``dv/dx`` (T, N, nx) (zero
        there too) for the stages ``start..start+T-1``. Gauss-Newton: ``v`` is
        ``|b_j| + e - a/2``, its gradient ``sign(b_j) d b_j / dx`` (yaw, the point, minus the
        box centre)."""
        lay = self.layout
        T, nx = xs.shape
        n = lay.n_points
        c, s = np.cos(xs[:, lay.yaw])[:, None], np.sin(xs[:, lay.yaw])[:, None]
        a, b = lay.pusher
        d = xs[:, a:b].reshape(T, n, 2)
        if lay.position is not None:
            d = d - xs[:, None, lay.position[0]:lay.position[1]]
        b0, b1 = c * d[:, :, 0] + s * d[:, :, 1], -s * d[:, :, 0] + c * d[:, :, 1]
        if self.faces is None:
            along_x = np.abs(b0) < np.abs(b1)  # _face_axis: the smaller coordinate
        else:
            rows = np.minimum(np.arange(start, start + T), self.faces.shape[0] - 1)
            along_x = self.faces[rows] == 0
        bj = np.where(along_x, b0, b1)
        v = np.abs(bj) + self.reach - self.half
        active = v > 0
        sign = np.where(bj >= 0, 1.0, -1.0) * active  # 0 where on the face: g = 0 there
        r0 = sign * np.where(along_x, c, -s)  # sign * d pb_j / d p
        r1 = sign * np.where(along_x, s, c)
        g = np.zeros((T, n, nx))
        g[:, :, lay.yaw] = sign * np.where(along_x, b1, -b0)
        points = np.arange(n)
        g[:, points, a + 2 * points] = r0
        g[:, points, a + 2 * points + 1] = r1
        if lay.position is not None:
            g[:, :, lay.position[0]] = -r0
            g[:, :, lay.position[0] + 1] = -r1
        return np.where(active, v, 0.0), g

    def stage_batch(self, xs: np.ndarray, us: np.ndarray, start: int = 0) -> np.ndarray:
        """(T,) :meth:`stage` at the stages ``start..start+T-1``."""
        v, _ = self._batch_violations(xs, start)
        return self.weight * np.sum(v * v, axis=1)

    def stage_derivatives_batch(self, xs: np.ndarray, us: np.ndarray, start: int = 0) -> Any:
        """Stacked :meth:`stage_derivatives` at the stages ``start..start+T-1``."""
        from bilevel.optimizers.base import StageDerivatives

        T, nx = xs.shape
        v, g = self._batch_violations(xs, start)
        w2 = 2 * self.weight
        lx = np.sum((w2 * v)[:, :, None] * g, axis=1)
        lxx = np.sum(w2 * (g[:, :, :, None] * g[:, :, None, :]), axis=1)
        return StageDerivatives(lx=lx, lu=np.zeros((T, self.nu)), lxx=lxx,
                                luu=np.zeros((T, self.nu, self.nu)),
                                lux=np.zeros((T, self.nu, nx)))

    def terminal(self, x: np.ndarray) -> float:
        return 0.0

    def terminal_derivatives(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = x.shape[0]
        return np.zeros(n), np.zeros((n, n))


def face_margin_cost(cost: Any, plan: Plan, layout: Any, pad_width: float,
                     weight: float, clearance: float = 0.0, keep_face: bool = False) -> Any:
    """``cost`` plus :class:`FaceMarginCost` for the plan's pusher on a pad of ``pad_width``
    (the nominal executed width: the controller does not know a perturbed one), kept
    ``clearance`` [m] further from the face's end; with ``keep_face`` on the faces that the
    plan's points are at (:func:`plan_faces`)."""
    from bilevel.costs import SumCost

    offsets = _pad_offsets(plan)
    reach = max(0.0, pad_width / 2 - float(np.max(np.abs(offsets)))) + clearance
    margin = FaceMarginCost(layout, plan.task.box_side / 2, reach, weight,
                            plan.controls.shape[1],
                            faces=plan_faces(plan, layout) if keep_face else None)
    return SumCost(cost, margin)


def plan_faces(plan: Plan, layout: Any) -> np.ndarray:
    """(T + 1, N): for every state of ``plan`` and point, the box-frame axis along the face
    the point is at (0: x, 1: y), read as :class:`FaceMarginCost` reads it."""
    return np.array([[_face_axis(pb) for pb in _points_in_box_frame(x, layout)[2]]
                     for x in plan.states], dtype=int)


def _points_in_box_frame(x: np.ndarray, layout: Any) -> tuple[float, float, np.ndarray]:
    """``cos``, ``sin`` of the box's yaw in ``x`` and the pusher points in the box's frame,
    :math:`R(\theta)^\top (p_i - c)` (N, 2), ``c`` the box centre (the origin for a box that
    only yaws)."""
    th = x[layout.yaw]
    c, s = math.cos(th), math.sin(th)
    centre = x[layout.position[0]:layout.position[1]] if layout.position is not None \
        else np.zeros(2)
    a, b = layout.pusher
    d = x[a:b].reshape(-1, 2) - centre
    return c, s, np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def _face_axis(pb: np.ndarray) -> int:
    """The box-frame axis along the face a point ``pb`` (box frame) is at: the coordinate of
    smaller magnitude (0: x, 1: y)."""
    return int(abs(pb[0]) < abs(pb[1])) ^ 1


def _pad_offsets(plan: Plan) -> np.ndarray:
    """Planned positions ``y_i`` (N,) of the points along the pad's line (m)."""
    n = plan.n_points
    if n == 1:
        return np.zeros(1)
    width = plan.contact_model.width
    return np.linspace(-width / 2, width / 2, n)


#: Points along a flat pad at which a point plan's contact point is looked for.
PAD_SAMPLES = 11


def _configuration(dynamics: Any, state: ControlInput, points: np.ndarray) -> np.ndarray:
    layout = dynamics.layout
    q = np.zeros(dynamics.nq)
    q[layout.yaw] = state.box.yaw
    if layout.position is not None:
        a, b = layout.position
        q[a:b] = state.box.position
    a, b = layout.pusher
    q[a:b] = np.asarray(points, dtype=float).reshape(-1)
    return q


def _contact_offset(dynamics: Any, state: ControlInput, body: np.ndarray, along: np.ndarray,
                    width: float) -> float:
    """Where along a flat pad a single planned point is: the pressure centre of the pad's
    samples pressed into the box (weights = depth), or the nearest sample without contact."""
    ys = np.linspace(-width / 2, width / 2, PAD_SAMPLES)
    phi = np.array([dynamics.signed_distance(_configuration(dynamics, state,
                                                            (body + y * along)[None]))[0]
                    for y in ys])
    depth = np.maximum(-phi, 0.0)
    if depth.sum() > 0:
        return float(np.sum(depth * ys) / depth.sum())
    return float(ys[int(np.argmin(phi))])


def touch_off_shift(box: BoxState, point: np.ndarray, half: float, dx: float) -> np.ndarray:
    """World vector ``w`` (2,) that moves a point near the executed box into the plan's
    frame, ``p_plan = p + w``.

    The executed box (half side ``half``) is larger than the planned one by ``-2 dx``
    (``dx = (a_plan - a_exec) / 2``, as for the open-loop touch-off). A point beside a face
    moves with the face, ``w = dx R(theta) n_b`` with the face's outward normal ``n_b`` (box
    frame); beside a corner (both box-frame coordinates outside) with the corner,
    ``n_b = (sign x_b, sign y_b)``.
    """
    c, s_ = math.cos(box.yaw), math.sin(box.yaw)
    d = np.asarray(point, dtype=float) - box.position
    pb = np.array([c * d[0] + s_ * d[1], -s_ * d[0] + c * d[1]])
    outside = np.abs(pb) - half
    if np.all(outside > 0):
        nb = np.sign(pb)
    else:
        k = int(np.argmax(outside))
        nb = np.zeros(2)
        nb[k] = 1.0 if pb[k] >= 0 else -1.0
    wb = dx * nb
    return np.array([c * wb[0] - s_ * wb[1], s_ * wb[0] + c * wb[1]])


@dataclass(frozen=True)
class Measurement:
    """The planner's state read from the scene (:func:`measured_state`).

    Attributes
    ----------
    x : (nx,) array
        The state in the plan's frame.
    offset : (2,) array
        The pusher body's point minus the points' centroid (plan frame, before the points
        are moved onto the surface): position commands keep it.
    shift : (2,) array
        Touch-off: plan frame = world + ``shift`` near the pusher.
    """

    x: np.ndarray
    offset: np.ndarray
    shift: np.ndarray


def measured_state(plan: Plan, dynamics: Any, state: ControlInput, dx: float = 0.0,
                   pad: str = "point", pad_width: float = 0.0,
                   box_half: float | None = None) -> Measurement:
    """The planner's state measured from the scene (module docstring).

    Parameters
    ----------
    plan : Plan
        Its layout and planned pad (point spacing).
    dynamics : OptimizationDynamics
        The planner's model: ``layout``, ``nq``, ``nx`` and ``signed_distance(_jacobian)``
        for moving pressed-in points back onto the surface.
    state : ControlInput
        What the loop read before this physics step.
    dx : float
        Touch-off, ``(a_plan - a_exec) / 2`` (:func:`touch_off_shift`).
    pad : {"point", "flat"}
        The executed pad. A single planned point on a flat pad of nominal width
        ``pad_width`` is the pad's contact point (:func:`_contact_offset`): the pressure
        centre of the pad's part pressed into the box, else its point nearest to the box.
    box_half : float, optional
        Half side of the executed box (default the plan's minus ``dx``).
    """
    layout = dynamics.layout
    nq = dynamics.nq
    psi = state.pad_yaw
    along = np.array([-math.sin(psi), math.cos(psi)])
    half = plan.task.box_side / 2 - dx if box_half is None else box_half
    world = np.asarray(state.pusher, dtype=float)
    shift = touch_off_shift(state.box, world, half, dx)
    body = world + shift
    if plan.n_points == 1 and pad == "flat" and pad_width > 0:
        y = np.array([_contact_offset(dynamics, state, body, along, pad_width)])
    else:
        y = _pad_offsets(plan)
    points = body + y[:, None] * along
    offset = body - points.mean(axis=0)
    q = _configuration(dynamics, state, points)
    a = layout.pusher[0]
    phi = dynamics.signed_distance(q)
    if np.any(phi < 0):
        dphi = dynamics.signed_distance_jacobian(q)[:, :nq]
        for i in np.flatnonzero(phi < 0):
            cols = slice(a + 2 * i, a + 2 * i + 2)
            normal = dphi[i, cols]
            norm = float(np.linalg.norm(normal))
            if norm > 0:
                q[cols] += -phi[i] * normal / norm
    if not layout.velocity:
        return Measurement(q, offset, shift)
    v = np.zeros(nq)
    v[layout.yaw] = state.box.yaw_rate
    if layout.position is not None:
        a_p, b_p = layout.position
        v[a_p:b_p] = state.box.velocity
    across = np.array([-math.cos(psi), -math.sin(psi)])
    point_v = (np.asarray(state.pusher_velocity, dtype=float)
               + y[:, None] * state.pad_yaw_rate * across)
    a, b = layout.pusher
    v[a:b] = point_v.reshape(-1)
    return Measurement(np.concatenate([q, v]), offset, shift)


class MPCController:
    """Model-predictive pusher controller of the MuJoCo execution loop (module docstring).

    Parameters
    ----------
    settings : MPCSettings, optional
    model : (dynamics, cost), optional
        The planner's model and cost; default rebuilt from the plan (:func:`planner_model`).
        With :attr:`MPCSettings.extra_steps` the given cost must define the stages up to
        ``T + extra_steps``.

    After a run, :attr:`mpc` holds the replans' records; :meth:`summary` returns the
    timing summary and per-step arrays; :attr:`measured` the measured states.
    """

    def __init__(self, settings: MPCSettings | None = None,
                 model: tuple[Any, Any] | None = None):
        self.requested = settings or MPCSettings()
        self.settings = self.requested  # resolved for the plan's contact model at start
        self.model = model
        self.context: ExecutionContext | None = None
        self.mpc: MPC | None = None
        self.dynamics: Any = None
        self.measured: list[np.ndarray] = []
        self.applied: list[np.ndarray] = []
        self.predicted: list[np.ndarray] = []
        self._commands: np.ndarray | None = None
        self._hold: np.ndarray | None = None

    # ------------------------------------------------------------------ loop hooks
    def start(self, context: ExecutionContext) -> None:
        """Bind to a scene and reset the MPC with the plan's controls as the warm start."""
        s = self.settings = self.requested.for_model(context.plan.model,
                                                     context.plan.task_name)
        plan = extended_plan(context.plan, s.extra_steps)  # the controller's problem
        options: dict[str, Any] = {"line_search_steps": s.line_search_steps}
        if self.model is None:
            dynamics, cost, cfg = planner_model(plan, s.model_overrides(plan_config(plan)))
            options = {**cfg.optimizer.options(), **options}
        else:
            dynamics, cost = self.model
        # the estimator identifies the exact model; the controller plans on its smoothed copy
        # only forces identify friction: under position commands the servo makes whatever
        # force the path needs, so the step (x, u) -> x' is not the model's
        estimate = s.estimate_friction and context.actuation == "admittance"
        self.estimator = FrictionEstimator(dynamics) if estimate else None
        self._smoothed: dict[float, Any] = {}
        exact = dynamics
        if s.friction_smoothing > 0:
            dynamics = self._smoothed.setdefault(1.0, exact.smoothed(s.friction_smoothing))
        if s.track_pusher > 0:
            cost = tracking_cost(cost, plan, dynamics.layout, s.track_pusher)
        self._pad_width = _pad_width(plan, context.scene.sim)  # nominal: not the perturbed
        if s.face_margin > 0:  # a point pad (a sphere) reaches no further than the point
            width = self._pad_width if context.scene.pad.kind == "flat" else 0.0
            cost = face_margin_cost(cost, plan, dynamics.layout, width, s.face_margin,
                                    s.face_clearance, s.keep_face)
        if s.extra_steps:
            cost = HoldGoalCost(cost, context.plan.horizon)
        self._stage_models: dict[tuple[int, float, bool], Any] = {}
        schedule = self._schedule(dynamics)
        self.mpc = MPC(dynamics, cost, horizon=s.horizon, max_iterations=s.iterations,
                       time_limit=s.time_limit, schedule=schedule,
                       options=options, warm_start=s.warm_start,
                       planner_step=plan.task.time_step)
        self.mpc.reset(plan.states[0], plan.controls)
        self.friction_scale: list[float] = []
        self._last: tuple[np.ndarray, np.ndarray, int] | None = None
        self._coasting: np.ndarray | None = None
        self.dynamics = dynamics
        self.context = context
        self.measured, self.applied, self.predicted = [], [], []
        self._commands = None
        self._hold = None

    @property
    def extra_steps(self) -> int:
        """Planner steps the execution runs after the plan's last (:class:`MPCSettings`)."""
        return self.settings.extra_steps

    def command(self, state: ControlInput) -> np.ndarray:
        ctx = self.context
        if ctx is None or self.mpc is None:
            raise InvalidInputError("controller", "start(context) was not called")
        if state.substep == 0:
            self._replan(state)
        assert self._commands is not None
        return self._commands[state.substep]

    def settle_command(self) -> np.ndarray:
        if self._hold is None:
            raise InvalidInputError("controller", "no planner step was executed")
        return self._hold

    # ------------------------------------------------------------------ pieces
    def _model(self, scale: float) -> Any:
        """The controller's model at the estimated friction scale (smoothed if asked)."""
        assert self.estimator is not None
        exact = self.estimator.model(scale)
        eps = self.settings.friction_smoothing
        if eps <= 0:
            return exact
        key = self.estimator.key(scale)
        if key not in self._smoothed:
            self._smoothed[key] = exact.smoothed(eps)
        return self._smoothed[key]

    def _schedule(self, model: Any) -> list[Any]:
        """The replan stages of :attr:`MPCSettings.stages` on ``model`` (the controller's
        model at the current friction estimate); one forward model per distinct stage."""
        from bilevel.optimizers import ContinuationStage

        s = self.settings
        if not s.stages:
            return [ContinuationStage(kappa=s.kappa)]
        stages = []
        for kappa, eps, relax in s.stages:
            key = (id(model), eps, relax)
            if (eps, relax) == (0.0, False):
                stage_model = None
            elif key in self._stage_models:
                stage_model = self._stage_models[key]
            else:
                stage_model = model.smoothed(eps) if eps > 0 else model
                stage_model = self._stage_models[key] = (stage_model.relaxed() if relax
                                                         else stage_model)
            label = f"friction_smoothing={eps:g}" + (", relaxed contact" if relax else "")
            stages.append(ContinuationStage(kappa=kappa, dynamics=stage_model, label=label))
        return stages

    def _replan(self, state: ControlInput) -> None:
        ctx, mpc, dynamics = self.context, self.mpc, self.dynamics
        assert ctx is not None and mpc is not None
        t = state.step
        plan = ctx.plan
        dx = (plan.task.box_side - ctx.scene.box.side) / 2
        m = measured_state(plan, dynamics, state, dx, ctx.scene.pad.kind, self._pad_width,
                           ctx.scene.box.side / 2)
        x = m.x
        if self.estimator is not None:
            coasting = self.estimator.coasting_motion(state.box, plan.task.time_step) \
                if self.settings.coasting_guard else None
            if self._last is not None:
                rates = None if coasting is None or self._coasting is None \
                    else (self._coasting, coasting)
                scale = self.estimator.update(*self._last, x, rates=rates)
                model = self._model(scale)
                if model is not dynamics:
                    mpc.dynamics = dynamics = model
                    mpc.schedule = self._schedule(model)
            self.friction_scale.append(self.estimator.scale)
            self._coasting = coasting  # the next step's starting rates
        u = mpc.control(x, t)
        window = mpc.plan
        if window is not None and window.states is not None:
            x_next = window.states[1]
        else:  # the replan failed: predict with the model, or hold the state
            try:
                x_next = dynamics.step(x, u, t)
            except SolverError:
                x_next = x
        try:
            forces = np.asarray(dynamics.readouts(x, u, t)["contact_forces"], dtype=float)
        except SolverError:
            forces = np.zeros((ctx.plan.n_points, 2))
        step_plan = dataclasses.replace(
            ctx.plan, states=np.stack([x, x_next]), controls=u[None, :],
            contact_forces=forces.reshape(1, ctx.plan.n_points, 2))
        # back to the world: the touch-off of the measured state, held over the step
        self._commands = _commands(step_plan, ctx.actuation, ctx.scene, ctx.n_sub,
                                   np.tile(-m.shift, (2, 1)))
        if ctx.actuation == "position":  # the body keeps its offset from the contact point
            self._commands[:, :2] += m.offset
        if ctx.actuation == "admittance":
            self._hold = np.zeros(self._commands.shape[1])
        else:
            self._hold = self._commands[-1].copy()
        self._last = (x, u, t)
        self.measured.append(x)
        self.applied.append(u)
        self.predicted.append(np.asarray(x_next, dtype=float))

    def summary(self) -> dict[str, Any]:
        """The replans' timing summary (:func:`bilevel.mpc.timing_summary`) and per-step
        arrays: ``wall_time_s``, ``iterations``, ``lower_level_solves``, ``failed`` (T,),
        ``controls`` (T, nu) applied, ``measured`` and ``predicted`` (T, nx) states,
        ``effort`` :math:`\\sum_t u_t^\\top u_t` [N^2]."""
        if self.mpc is None:
            raise InvalidInputError("controller", "start(context) was not called")
        records = self.mpc.records
        controls = np.array(self.applied, dtype=float)
        return {
            "timing": timing_summary(records, self.mpc.planner_step),
            "wall_time_s": np.array([r.wall_time_s for r in records], dtype=float),
            "iterations": np.array([r.iterations for r in records], dtype=np.int64),
            "lower_level_solves": np.array([r.lower_level_solves for r in records],
                                           dtype=np.int64),
            "failed": np.array([r.failure is not None for r in records], dtype=bool),
            "controls": controls,
            "measured": np.array(self.measured, dtype=float),
            "predicted": np.array(self.predicted, dtype=float),
            "effort": float(np.sum(controls * controls)),
            "friction_scale": np.array(self.friction_scale, dtype=float),
        }

