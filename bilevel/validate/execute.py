r"""Execution of a plan in MuJoCo: admittance force tracking or position playback.

Both interfaces run open loop by default (nothing they command depends on the box's yaw);
a closed-loop policy (:class:`bilevel.validate.feedback.MPCController`) replaces the
replayed plan by its own commands through the same interface.

**Admittance** (the paper's experiment). The pusher obeys the admittance law

.. math:: M_v \ddot p + D \dot p = F_{\mathrm{ref}}(t) + F_c + w(t),

with :math:`F_c` the contact force on the pusher, :math:`w` the force noise and
:math:`F_{\mathrm{ref}}` the planned force, held over each planner step: by default the net
planned control :math:`\sum_i u_i` (``reference="control"``), or the net planned contact
force on the box (``reference="contact"``). The virtual dynamics match the planner's
pusher (:func:`admittance_gains`): for quasi-dynamic plans, whose lower level drops the
velocity every step, :math:`(M/h)\,(p_{t+1} - p_t)/h = u + f` is a damper
:math:`D = M/h` (200 N s/m for the default 10 kg pusher), realised with a small virtual
mass :math:`M_v = D \cdot 2\,\mathrm{ms}`; with :math:`M_v = M` instead the pusher lags by
:math:`M/D = h` and a 17 deg plan step executes as 6 deg. For dynamic plans
:math:`M_v = M`, :math:`D = 0`. The law is realised exactly (an ideal admittance
controller with a perfect inner loop): the simulated pusher has mass :math:`M_v`, joint
damping :math:`D`, and force actuators apply :math:`F_{\mathrm{ref}}`. The damping bounds the
pusher's speed when the box gives way, which keeps the tiny box inertia
(:math:`m a^2/6 = 6.7\cdot10^{-5}` kg m^2) from running away as it does under a raw force.
With ``pad_yaw = "actuated"`` a flat pad also turns about its centre under the planned
moment :math:`\sum_i (p_i - \bar p) \times u_i` (:func:`planned_moment`), which is how a
rigid pad can reproduce an FDLC force distribution.

**Position playback**. Stiff servos (:math:`k_p = M (2\pi f)^2`, default f = 50 Hz, with
the planner's mass M) track the planned pusher path - the centroid of the planned points,
linearly interpolated between planner steps and shifted by the touch-off offset (and the
planned line angle, :func:`planned_line_angle`, with an actuated pad yaw). With
``position_feedforward`` the command is offset by the planned force over the servo and
contact compliance, :math:`\Delta = F/k_p + (f_n / K)\,\hat n(\theta_t)`, so that a rigid
planner's force is produced at the planned position despite the calibrated softness.

After the horizon, ``settle_time`` more seconds are simulated (admittance: reference 0 and
damping at least :math:`M_v/h`; position: hold the last command) and the final yaw is read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bilevel.errors import InvalidInputError
from bilevel.validate.controllers import ControlInput, Controller, ExecutionContext, OpenLoop
from bilevel.validate.model import (
    PAD_KINDS,
    BoxSpec,
    PadSpec,
    PusherSpec,
    SceneModel,
    SimConfig,
    import_mujoco,
)
from bilevel.validate.perturb import PerturbationSample
from bilevel.validate.plans import Plan
from bilevel.validate.scenes import scene_for

__all__ = [
    "CONTROLLERS",
    "AdmittanceGains",
    "Execution",
    "admittance_gains",
    "contact_force_on_box",
    "execute_plan",
    "make_scene",
    "planned_line_angle",
    "planned_moment",
]

#: Open-loop controllers.
CONTROLLERS = ("admittance", "position")


def check_choice(field_name: str, value: Any, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise InvalidInputError(field_name, f"unknown {field_name} {value!r}; allowed: "
                                f"{', '.join(allowed)}")
    return value


@dataclass
class Execution:
    """Result of executing one plan once.

    Attributes
    ----------
    time : ndarray (K,)
        Sample times (s), every ``record_stride`` physics steps from 0.
    yaw : ndarray (K,)
        Box yaw (rad).
    pusher : ndarray (K, 2)
        Pusher body position (m).
    force : ndarray (K, 2)
        Net contact force of the pad on the box, world frame (N).
    final_yaw : float
        Yaw after the settle period (rad).
    horizon_yaw : float
        Yaw at the end of the plan, ``t = T h`` (rad).
    params : dict
        The executed parameters (friction, sizes, pad, gains, calibration).
    position : ndarray (K, 2)
        Box centre (m); the origin for the box-rotation hinge.
    final_position, horizon_position : ndarray (2,)
        Box centre after the settle period and at ``t = T h`` (m).
    pad_yaw : ndarray (K,)
        Pad yaw (rad) with ``pad_yaw = "actuated"``, else zeros.
    controller : dict or None
        The policy's ``summary()`` when it has one (the MPC's replan timing and per-step
        arrays, :meth:`bilevel.validate.feedback.MPCController.summary`).
    """

    time: np.ndarray
    yaw: np.ndarray
    pusher: np.ndarray
    force: np.ndarray
    final_yaw: float
    horizon_yaw: float
    params: dict[str, Any] = field(default_factory=dict)
    position: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    final_position: np.ndarray = field(default_factory=lambda: np.zeros(2))
    horizon_position: np.ndarray = field(default_factory=lambda: np.zeros(2))
    pad_yaw: np.ndarray | None = None
    controller: dict[str, Any] | None = None


@dataclass(frozen=True)
class AdmittanceGains:
    """Virtual dynamics of the admittance law.

    Attributes
    ----------
    mass, damping : float
        Translational virtual mass :math:`M_v` (kg) and damping :math:`D` (N s/m).
    inertia, yaw_damping : float
        Pad-yaw virtual inertia (kg m^2) and damping (N m s/rad), used with
        ``pad_yaw = "actuated"``.
    """

    mass: float
    damping: float
    inertia: float
    yaw_damping: float


def _spread2(plan: Plan, pad_width: float) -> float:
    """Mean squared distance of the planned points from their centroid at t = 0 (m^2).

    A point plan has no spread; it gets the one of two points at the pad's ends.
    """
    if plan.n_points == 1:
        return (pad_width / 2) ** 2
    r = plan.points[0] - plan.centroid[0]
    return float(np.mean(np.sum(r**2, axis=1)))


def admittance_gains(plan: Plan, sim: SimConfig, pad_width: float = 0.005) -> AdmittanceGains:
    """Virtual dynamics matching the planner's pusher.

    The planner's N points of mass :math:`M/N` each obey, per step,
    :math:`(M/N)(v_{t+1} - v_t^{\\ast})/h = u_i + f_i` with :math:`v_t^{\\ast} = 0`
    (``quasi_dynamic``) or :math:`v_t` (``dynamic``). For their centroid this is

    * quasi-dynamic: a damper :math:`D \\dot p = \\sum u + \\sum f` with :math:`D = M/h`,
      given a small virtual mass :math:`M_v = D\\,\\tau_a` (``sim.admittance_time``,
      2 ms) so that it acts within a fraction of a step; yaw about the centroid:
      :math:`D_\\psi = D \\overline{r^2}`, :math:`J_v = D_\\psi \\tau_a`;
    * dynamic: a mass :math:`M_v = M`, :math:`D = 0`; :math:`J_v = M \\overline{r^2}`,
      :math:`D_\\psi = 0`,

    with :math:`\\overline{r^2}` the points' mean squared distance from their centroid.
    ``sim.admittance_mass`` / ``sim.admittance_damping`` override :math:`M_v` and D.
    """
    m = plan.task.pusher_mass
    r2 = _spread2(plan, pad_width)
    tau = sim.admittance_time
    if plan.dynamic:
        damping = 0.0
        mass = m
        inertia, yaw_damping = m * r2, 0.0
    else:
        damping = m / plan.task.time_step
        mass = damping * tau
        yaw_damping = damping * r2
        inertia = yaw_damping * tau
    if sim.admittance_damping is not None:
        damping = float(sim.admittance_damping)
    if sim.admittance_mass is not None:
        mass = float(sim.admittance_mass)
    return AdmittanceGains(float(mass), float(damping), float(inertia), float(yaw_damping))


def substeps(plan: Plan, sim: SimConfig) -> int:
    """Physics steps per planner step, ``h / dt`` (must be an integer)."""
    ratio = plan.task.time_step / sim.physics_dt
    n = int(round(ratio))
    if n < 1 or abs(ratio - n) > 1e-6 * max(1.0, ratio):
        raise InvalidInputError("sim.physics_dt", f"planner step h = {plan.task.time_step} s "
                                f"is not an integer multiple of dt = {sim.physics_dt} s")
    return n


def _pad_width(plan: Plan, sim: SimConfig) -> float:
    return float(sim.pad_width or plan.contact_model.width or 0.005)


def make_scene(
    plan: Plan, controller: str, pad: str, sim: SimConfig,
    sample: PerturbationSample | None = None,
) -> SceneModel:
    r"""Build the (perturbed) MuJoCo scene of the plan's task to execute ``plan``.

    Admittance: the pusher has the virtual dynamics of :func:`admittance_gains`.
    Position: the pusher has the planner's mass M (yaw inertia :math:`M \overline{r^2}`)
    and stiff servos. The task's scene (:func:`bilevel.validate.scenes.scene_for`) builds
    the box.
    """
    check_choice("controller", controller, CONTROLLERS)
    check_choice("pad", pad, PAD_KINDS)
    s = sample or PerturbationSample.nominal()
    task = plan.task
    box = BoxSpec(side=task.box_side * s.box_size_scale, mass=task.box_mass,
                  mu_surface=task.mu_surface * s.mu_surface_scale, gravity=task.gravity,
                  damping=sim.box_damping)
    width = _pad_width(plan, sim)
    yaw = sim.pad_yaw == "actuated" and pad == "flat"  # a sphere has no orientation
    if controller == "admittance":
        g = admittance_gains(plan, sim, width)
        pusher = PusherSpec(mass=g.mass, radius=task.pusher_radius, damping=g.damping,
                            yaw=yaw, inertia=max(g.inertia, 1e-9), yaw_damping=g.yaw_damping)
    else:
        pusher = PusherSpec(mass=task.pusher_mass, radius=task.pusher_radius, yaw=yaw,
                            inertia=max(task.pusher_mass * _spread2(plan, width), 1e-9))
    padspec = PadSpec(
        kind=pad, width=width * s.pad_width_scale, radius=task.pusher_radius,
        n_spheres=sim.pad_spheres, sphere_radius=sim.pad_sphere_radius,
        stiffness=sim.point_stiffness if pad == "point" else sim.pad_stiffness,
        offset=s.pad_offset, mu=task.mu_pusher * s.mu_pusher_scale,
    )
    actuation = "force" if controller == "admittance" else "position"
    return scene_for(plan).build(plan, box, pusher, padspec, sim, actuation)


def contact_force_on_box(model: Any, data: Any) -> np.ndarray:
    """Net force (3,) the pad exerts on the box, world frame, from ``mj_contactForce``.

    ``mj_contactForce`` gives the force in the contact frame, whose first axis is the normal
    from geom1 (pad) to geom2 (box); the world force is ``frame.T @ f[:3]``.
    """
    mujoco = import_mujoco()
    total = np.zeros(3)
    f6 = np.zeros(6)
    for i in range(data.ncon):
        con = data.contact[i]
        mujoco.mj_contactForce(model, data, i, f6)
        total += con.frame.reshape(3, 3).T @ f6[:3]
    return total


def planned_moment(plan: Plan, reference: str = "control") -> np.ndarray:
    """Planned moment about the points' centroid (T,), N m.

    ``control``: :math:`\\sum_i (p_i - \\bar p) \\times u_i`; ``contact``: the same with the
    planned contact forces on the box (world frame). The FDLC springs act along the line
    between points and contribute nothing.
    """
    T, n = plan.horizon, plan.n_points
    r = plan.points[:-1] - plan.centroid[:-1, None, :]  # (T, N, 2)
    if reference == "control":
        f = plan.controls.reshape(T, n, 2)
    else:
        th = plan.yaw[:-1, None]
        fn, ft = plan.contact_forces[..., 0], plan.contact_forces[..., 1]
        c, s_ = np.cos(th), np.sin(th)
        f = np.stack([fn * c - ft * s_, fn * s_ + ft * c], axis=-1)
    return np.sum(r[..., 0] * f[..., 1] - r[..., 1] * f[..., 0], axis=1)


def planned_line_angle(plan: Plan) -> np.ndarray:
    """Planned pad angle (T+1,): the line from the first to the last point vs. +y (rad)."""
    if plan.n_points == 1:
        return np.zeros(plan.horizon + 1)
    d = plan.points[:, -1] - plan.points[:, 0]
    return np.arctan2(-d[:, 0], d[:, 1])


def _interp(values: np.ndarray, n_sub: int) -> np.ndarray:
    """Linear interpolation of (T+1, k) values to the end of every physics step."""
    frac = (np.arange(n_sub) + 1.0) / n_sub
    seg = values[:-1, None, :] + frac[None, :, None] * (values[1:] - values[:-1])[:, None, :]
    return seg.reshape(-1, values.shape[1])


def _commands(plan: Plan, controller: str, scene: SceneModel, n_sub: int,
              shift: np.ndarray) -> np.ndarray:
    """Actuator commands (T n_sub, n_act) for the plan's horizon; ``shift`` (T+1, 2) moves
    the planned pusher path by the touch-off offset."""
    T = plan.horizon
    yaw = scene.pusher.yaw
    ref_kind = scene.sim.reference
    if controller == "admittance":
        ref = plan.total_control if ref_kind == "control" else plan.contact_force_world
        if yaw:
            ref = np.concatenate([ref, planned_moment(plan, ref_kind)[:, None]], axis=1)
        return np.repeat(ref, n_sub, axis=0)
    path = _interp(plan.centroid, n_sub) + _interp(shift, n_sub)
    if scene.sim.position_feedforward:
        f_box = plan.contact_force_world
        normal = plan.contact_normal_world
        comp = f_box / scene.kp + (plan.normal_force / scene.pad.stiffness)[:, None] * normal
        path = path + np.repeat(comp, n_sub, axis=0)
    if yaw:
        psi = _interp(planned_line_angle(plan)[:, None], n_sub)
        path = np.concatenate([path, psi], axis=1)
    assert path.shape[0] == T * n_sub
    return path


def execute_plan(
    plan: Plan,
    controller: str = "admittance",
    pad: str = "point",
    sim: SimConfig | None = None,
    sample: PerturbationSample | None = None,
    *,
    policy: Controller | None = None,
) -> Execution:
    """Execute ``plan`` in MuJoCo and record the box's yaw (and position).

    Every physics step: read the state, compute the pusher command (``policy``), apply it,
    advance (see :mod:`bilevel.validate.controllers`).

    Parameters
    ----------
    plan : Plan
        The plan (its ``task_name`` selects the scene).
    controller : {"admittance", "position"}
        Force tracking with the planner's virtual pusher, or stiff position playback: the
        scene's actuation and, without ``policy``, the open-loop command.
    pad : {"point", "flat"}
        Executed pad geometry.
    sim : SimConfig, optional
        Settings (default: calibrated defaults).
    sample : PerturbationSample, optional
        Perturbation of this trial (default: nominal).
    policy : Controller, optional
        Computes the commands instead of the open-loop replay of the plan (forces for
        ``admittance``, positions for ``position``); its ``start(ExecutionContext)``, if it
        has one, is called before the first step, and its ``summary()`` is returned as
        ``Execution.controller``.

    Returns
    -------
    Execution
    """
    mujoco = import_mujoco()
    sim = sim or SimConfig()
    s = sample or PerturbationSample.nominal()
    task_scene = scene_for(plan)
    scene = make_scene(plan, controller, pad, sim, s)
    m = scene.model
    d = mujoco.MjData(m)
    n_sub = substeps(plan, sim)
    T = plan.horizon
    # touch-off: keep the plan's stand-off from the actual face of a resized box
    shift = task_scene.touch_off(plan, (plan.task.box_side - scene.box.side) / 2.0)
    p = scene.pusher_qpos
    task_scene.set_initial_state(scene, d, plan)
    d.qpos[p] = plan.centroid[0] + shift[0]
    d.qvel[p] = plan.centroid_velocity0
    if scene.pusher.yaw:
        d.qpos[scene.pad_yaw_qpos] = planned_line_angle(plan)[0]
    if policy is None:
        cmds = _commands(plan, controller, scene, n_sub, shift)
        hold = np.zeros(cmds.shape[1]) if controller == "admittance" else cmds[-1]
        policy = OpenLoop(cmds, hold)
        d.ctrl[:] = cmds[0]
    start = getattr(policy, "start", None)
    if callable(start):
        start(ExecutionContext(plan=plan, scene=scene, actuation=controller, n_sub=n_sub,
                               shift=shift))
    mujoco.mj_forward(m, d)

    noise = s.force_noise if s.force_noise is not None else np.zeros((T, 2))
    if noise.shape != (T, 2):
        raise InvalidInputError("sample.force_noise", f"has shape {noise.shape}, expected "
                                f"({T}, 2)")
    extra = int(getattr(policy, "extra_steps", 0))  # a controller that keeps going
    steps = T + extra
    n_settle = int(round(sim.settle_time / sim.physics_dt))
    n_total = steps * n_sub + n_settle
    stride = sim.record_stride
    k = n_total // stride + 1
    rec_t = np.empty(k)
    rec_yaw = np.empty(k)
    rec_pos = np.empty((k, 2))
    rec_p = np.empty((k, 2))
    rec_f = np.empty((k, 2))
    rec_psi = np.zeros(k)

    def record(i: int) -> None:
        box = task_scene.read(scene, d)
        rec_t[i] = d.time
        rec_yaw[i] = box.yaw
        rec_pos[i] = box.position
        rec_p[i] = d.qpos[p]
        rec_f[i] = contact_force_on_box(m, d)[:2]
        if scene.pusher.yaw:
            rec_psi[i] = d.qpos[scene.pad_yaw_qpos]

    record(0)
    counter = {"step": 0, "row": 1}

    def advance() -> None:  # one physics step, recorded every `stride` steps
        mujoco.mj_step(m, d)
        counter["step"] += 1
        if counter["step"] % stride == 0:
            record(counter["row"])
            counter["row"] += 1

    pad_yaw = scene.pad_yaw_qpos if scene.pusher.yaw else None
    for t in range(steps):
        d.qfrc_applied[p] = noise[t % T]
        for j in range(n_sub):
            state = ControlInput(time=float(d.time), step=t, substep=j, index=t * n_sub + j,
                                 box=task_scene.read(scene, d), pusher=np.array(d.qpos[p]),
                                 pad_yaw=float(d.qpos[pad_yaw]) if pad_yaw is not None
                                 else 0.0, pusher_velocity=np.array(d.qvel[p]),
                                 pad_yaw_rate=float(d.qvel[pad_yaw]) if pad_yaw is not None
                                 else 0.0)  # read the state
            d.ctrl[:] = policy.command(state)  # compute and apply the pusher command
            advance()  # advance the physics
        if not np.all(np.isfinite(d.qpos)):
            raise FloatingPointError(f"simulation of {plan.run_id} diverged at step {t}")
    end = task_scene.read(scene, d)
    horizon_yaw, horizon_position = end.yaw, end.position
    d.qfrc_applied[:] = 0.0
    if controller == "admittance":  # the robot stops: no force, at least the damping M/h
        h = plan.task.time_step
        m.dof_damping[p] = max(scene.pusher.damping, scene.pusher.mass / h)
        if scene.pusher.yaw:
            m.dof_damping[scene.pad_yaw_qpos] = max(scene.pusher.yaw_damping,
                                                    scene.pusher.inertia / h)
    d.ctrl[:] = policy.settle_command()
    for _ in range(n_settle):
        advance()
    if not np.all(np.isfinite(d.qpos)):
        raise FloatingPointError(f"simulation of {plan.run_id} diverged while settling")
    final = task_scene.read(scene, d)
    cal = scene.calibration
    params = {
        **s.scalars(),
        "controller": controller,
        "pad": pad,
        "box_side": scene.box.side,
        "mu_surface": scene.box.mu_surface,
        "mu_pusher": scene.pad.mu,
        "friction_torque": scene.box.friction_torque,
        "pad_width": scene.pad.width if pad == "flat" else 0.0,
        "pad_stiffness": scene.pad.stiffness,
        "contact_solref": list(cal.solref),
        "contact_impedance": cal.impedance,
        "contact_damping": cal.damping,
        "pusher_mass": scene.pusher.mass,
        "pusher_damping": scene.pusher.damping,
        "pad_yaw": sim.pad_yaw,
        "final_pad_yaw": float(d.qpos[scene.pad_yaw_qpos]) if scene.pusher.yaw else 0.0,
        "kp": scene.kp,
        "kv": scene.kv,
        "max_noise": float(np.max(np.abs(noise))) if noise.size else 0.0,
    }
    r = counter["row"]
    summary = getattr(policy, "summary", None)
    return Execution(time=rec_t[:r], yaw=rec_yaw[:r], pusher=rec_p[:r], force=rec_f[:r],
                     final_yaw=final.yaw, horizon_yaw=horizon_yaw, params=params,
                     position=rec_pos[:r], final_position=final.position,
                     horizon_position=horizon_position, pad_yaw=rec_psi[:r],
                     controller=summary() if callable(summary) else None)


def yaw_error_deg(execution: Execution, goal_deg: float) -> float:
    """Final yaw error in degrees, :math:`\\theta_{\\mathrm{final}} - \\theta_{\\mathrm{goal}}`."""
    return math.degrees(execution.final_yaw) - goal_deg
