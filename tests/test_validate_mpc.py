"""Closed-loop execution in MuJoCo (bilevel.validate.feedback): measurement, friction
estimation, the MPC controller in the loop, the study's MPC rows and executors."""

from __future__ import annotations

import json
import math
from functools import cache

import numpy as np
import pytest

from bilevel.config import resolve
from bilevel.dynamics import make_dynamics
from bilevel.errors import InvalidInputError
from bilevel.validate import (
    ControlInput,
    MPCController,
    MPCSettings,
    Perturbations,
    PerturbationSample,
    constant_push_plan,
    plan_from_arrays,
)
from bilevel.validate.feedback import FrictionEstimator, measured_state, touch_off_shift
from bilevel.validate.scenes import BoxState

HALF = 0.01  # the default box's half side [m]
RADIUS = 0.001  # the default pusher radius [m]


def rollout_plan(controls, model: str = "point", run_id: str = "roll", mode="quasi_dynamic"):
    """A plan whose states are the planner's model rolled out under ``controls`` and whose
    goal is where that rollout ends, with the meta ``bilevel run`` writes (config, goal)."""
    controls = np.asarray(controls, dtype=float)
    cfg = resolve({"task": {"horizon": len(controls), "mode": mode},
                   "contact_model": {"name": model}})
    dyn = make_dynamics(cfg)
    xs, forces = [dyn.x0], []
    for t, u in enumerate(controls):
        forces.append(dyn.readouts(xs[-1], u, t)["contact_forces"])
        xs.append(dyn.step(xs[-1], u, t))
    goal = math.degrees(xs[-1][0])
    meta = {"model": model, "n_points": dyn.n_points, "mode": mode, "goal_deg": goal,
            "goal": goal, "task": cfg.task.model_dump(),
            "contact_model": cfg.contact_model.model_dump(), "config": cfg.to_dict(),
            "task_name": "box_rotation", "layout": dyn.layout.to_dict()}
    return plan_from_arrays(np.array(xs), controls, np.array(forces), meta, run_id=run_id)


def planar_rollout_plan(u, steps):
    """A planar-push plan: the planner's model rolled out under a constant push ``u``, its
    goal where the rollout ends."""
    cfg = resolve({"task": {"name": "planar_push", "horizon": steps},
                   "contact_model": {"name": "point"}})
    dyn = make_dynamics(cfg)
    u = np.asarray(u, dtype=float)
    xs, forces = [dyn.x0], []
    for t in range(steps):
        forces.append(dyn.readouts(xs[-1], u, t)["contact_forces"])
        xs.append(dyn.step(xs[-1], u, t))
    goal = [float(xs[-1][0]), float(xs[-1][1]), math.degrees(xs[-1][2])]
    meta = {"model": "point", "n_points": 1, "mode": "quasi_dynamic", "goal": goal,
            "task_name": "planar_push", "layout": dyn.layout.to_dict(),
            "task": cfg.task.model_dump(), "contact_model": cfg.contact_model.model_dump(),
            "config": cfg.to_dict()}
    return plan_from_arrays(np.array(xs), np.tile(u, (steps, 1)), np.array(forces), meta,
                            run_id="planar")


@cache
def turning_plan():
    """Slide the point 7 mm down the face in 5 steps, push once (the box turns 3.6 deg),
    hold: T = 12, so that a controller has six steps to correct what the push did."""
    controls = [[0.5, -6.0]] * 5 + [[22.0, -2.0]] + [[0.3, 0.0]] * 6
    return rollout_plan(controls)


def _input(yaw=0.0, pusher=(-0.011, 0.0), pad_yaw=0.0, position=(0.0, 0.0),
           pusher_velocity=(0.0, 0.0), pad_yaw_rate=0.0, yaw_rate=0.0):
    box = BoxState(np.array(position, float), float(yaw), np.zeros(2), float(yaw_rate))
    return ControlInput(time=0.0, step=0, substep=0, index=0, box=box,
                        pusher=np.array(pusher, float), pad_yaw=float(pad_yaw),
                        pusher_velocity=np.array(pusher_velocity, float),
                        pad_yaw_rate=float(pad_yaw_rate))


# ----------------------------------------------------------------------------- measurement


def test_touch_off_moves_points_with_the_executed_face_and_corner():
    # executed box 1 mm larger (dx = -0.5 mm): a point on its left face maps onto the plan's
    box = BoxState(np.zeros(2), 0.0, np.zeros(2), 0.0)
    w = touch_off_shift(box, np.array([-0.0115, 0.002]), HALF + 5e-4, -5e-4)
    np.testing.assert_allclose(w, [5e-4, 0.0], atol=1e-15)
    # the box turned by 30 deg: the shift follows the face's normal, not the world x axis
    th = math.radians(30.0)
    box = BoxState(np.array([0.1, 0.2]), th, np.zeros(2), 0.0)
    n = np.array([math.cos(th), math.sin(th)])
    t_ = np.array([-math.sin(th), math.cos(th)])
    p = box.position - 0.0115 * n + 0.003 * t_
    np.testing.assert_allclose(touch_off_shift(box, p, HALF + 5e-4, -5e-4), 5e-4 * n,
                               atol=1e-15)
    # beside a corner both coordinates move
    p = box.position - 0.0112 * n - 0.0112 * t_
    np.testing.assert_allclose(touch_off_shift(box, p, HALF + 5e-4, -5e-4),
                               5e-4 * (n + t_), atol=1e-15)


def test_measured_state_puts_pressed_points_on_the_surface():
    plan = constant_push_plan("point", 1, 10.0, horizon=3)
    dyn = make_dynamics(resolve({"task": {"horizon": 3}, "contact_model": {"name": "point"}}))
    # the compliant pad pressed 0.2 mm into the face, 3 mm below the centre
    m = measured_state(plan, dyn, _input(pusher=(-HALF - RADIUS + 2e-4, -0.003)))
    np.testing.assert_allclose(m.x, [0.0, -HALF - RADIUS, -0.003], atol=1e-15)
    assert abs(dyn.signed_distance(m.x)[0]) < 1e-15
    # a gap is kept as it is
    m = measured_state(plan, dyn, _input(pusher=(-HALF - RADIUS - 5e-4, 0.001), yaw=0.1))
    np.testing.assert_allclose(m.x, [0.1, -HALF - RADIUS - 5e-4, 0.001], atol=1e-15)


def test_measured_state_places_fdlc_points_on_the_pad_line():
    plan = constant_push_plan("fdlc", 2, 10.0, horizon=3, width=0.005)
    dyn = make_dynamics(resolve({"task": {"horizon": 3}, "contact_model": {"name": "fdlc"}}))
    psi = 0.2
    body = np.array([-0.02, 0.001])  # away from the box: no projection
    m = measured_state(plan, dyn, _input(pusher=body, pad_yaw=psi), pad="flat",
                       pad_width=0.005)
    along = np.array([-math.sin(psi), math.cos(psi)])
    np.testing.assert_allclose(m.x[1:3], body - 0.0025 * along, atol=1e-15)
    np.testing.assert_allclose(m.x[3:5], body + 0.0025 * along, atol=1e-15)
    np.testing.assert_allclose(m.offset, 0.0, atol=1e-15)
    # dynamic mode: point velocities from the body's and the pad yaw's rates
    dyn_d = make_dynamics(resolve({"task": {"horizon": 3, "mode": "dynamic"},
                                   "contact_model": {"name": "fdlc"}}))
    m = measured_state(plan, dyn_d, _input(pusher=body, pad_yaw=psi, yaw_rate=0.5,
                                           pusher_velocity=(0.01, 0.02), pad_yaw_rate=2.0))
    across = np.array([-math.cos(psi), -math.sin(psi)])
    v = m.x[5:]
    assert v[0] == 0.5
    np.testing.assert_allclose(v[1:3], [0.01, 0.02] - 0.0025 * 2.0 * across, atol=1e-15)
    np.testing.assert_allclose(v[3:5], [0.01, 0.02] + 0.0025 * 2.0 * across, atol=1e-15)


def test_point_plan_on_a_flat_pad_reads_the_touching_end():
    plan = constant_push_plan("point", 1, 10.0, horizon=3)
    dyn = make_dynamics(resolve({"task": {"horizon": 3}, "contact_model": {"name": "point"}}))
    # the box turned 10 deg, the pad did not: only the pad's upper end touches the face
    th = math.radians(10.0)
    n, t_ = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
    end = -(HALF + RADIUS - 1e-4) * n - 0.003 * t_  # 0.1 mm into the face
    body = end - np.array([0.0, 0.0025])  # the end is 2.5 mm above the body on the pad
    m = measured_state(plan, dyn, _input(yaw=th, pusher=body), pad="flat", pad_width=0.005)
    on_face = -(HALF + RADIUS) * n - 0.003 * t_
    # the pressure centre of the pressed samples (0.5 mm apart), put on the face
    assert np.linalg.norm(m.x[1:] - on_face) < 2e-4
    # position commands keep the body where it is relative to that point: along the pad
    assert m.offset[0] == 0.0 and -0.0025 <= m.offset[1] < -0.002
    # the body's centre would have read as a 0.3 mm gap
    assert dyn.signed_distance(np.concatenate([[th], body]))[0] > 2e-4


@pytest.mark.parametrize("task", ["box_rotation", "planar_push"])
@pytest.mark.parametrize("model", ["point", "fdlc"])
def test_face_margin_cost_penalizes_a_pad_past_the_face_end(task, model):
    from bilevel.validate.feedback import FaceMarginCost

    dyn = make_dynamics(resolve({"task": {"name": task}, "contact_model": {"name": model}}))
    lay = dyn.layout
    cost = FaceMarginCost(lay, HALF, 0.0025, 1e6, dyn.nu)
    u = np.zeros(dyn.nu)
    x0 = np.array(dyn.x0, dtype=float)
    assert cost.stage(x0, u, 0) == 0.0  # at the face centre the pad is on the face
    # turn the box and slide the points along the face towards its end (and for the planar
    # box move it): the pad, 2.5 mm past each point, now hangs over the corner
    x = x0.copy()
    th = 0.4
    x[lay.yaw] = th
    a, b = lay.pusher
    centre = np.array([0.003, -0.002]) if lay.position is not None else np.zeros(2)
    if lay.position is not None:
        x[lay.position[0]:lay.position[1]] = centre
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    for i in range(lay.n_points):
        along = -0.0086 + 0.001 * i  # box-frame coordinate along the left face
        x[a + 2 * i: a + 2 * i + 2] = centre + rot @ np.array([-HALF - RADIUS, along])
    worst = 0.0086 + 0.0025 - HALF
    assert cost.stage(x, u, 0) >= 1e6 * worst**2 * (1 - 1e-9)
    d = cost.stage_derivatives(x, u, 0)
    e = 1e-7
    fd = np.array([(cost.stage(x + e * v, u, 0) - cost.stage(x - e * v, u, 0)) / (2 * e)
                   for v in np.eye(x.size)])
    np.testing.assert_allclose(d.lx, fd, rtol=1e-6, atol=1e-6 * np.max(np.abs(fd)))
    # moving the point back towards the face centre lowers the cost
    assert d.lx[a:a + 2] @ (rot @ np.array([0.0, 1.0])) < 0
    assert np.all(np.linalg.eigvalsh(d.lxx) > -1e-9) and np.all(d.lu == 0)


@pytest.mark.parametrize("model", ["point", "fdlc"])
def test_kept_face_penalizes_going_around_the_corner(model):
    from bilevel.validate.feedback import FaceMarginCost, plan_faces

    dyn = make_dynamics(resolve({"contact_model": {"name": model}}))
    lay = dyn.layout
    x0 = np.array(dyn.x0, dtype=float)
    a, b = lay.pusher
    # the plan's points are on the left face (x = -HALF): the face runs along y, axis 1
    plan = rollout_plan(np.zeros((1, dyn.nu)), model)
    faces = plan_faces(plan, lay)
    assert faces.shape == (2, lay.n_points) and np.all(faces == 1)
    free = FaceMarginCost(lay, HALF, 0.0, 1e6, dyn.nu)
    kept = FaceMarginCost(lay, HALF, 0.0, 1e6, dyn.nu, faces=faces)
    u = np.zeros(dyn.nu)
    assert kept.stage(x0, u, 0) == free.stage(x0, u, 0) == 0.0
    # the points went around the lower-left corner onto the bottom face (y = -HALF)
    x = x0.copy()
    for i in range(lay.n_points):
        x[a + 2 * i: a + 2 * i + 2] = [-0.004 + 0.001 * i, -HALF - RADIUS]
    assert free.stage(x, u, 0) == 0.0  # on the bottom face, far from its ends
    want = 1e6 * lay.n_points * RADIUS**2  # past the left face's end by the radius
    assert kept.stage(x, u, 5) == pytest.approx(want, rel=1e-9)  # rows past K - 1: the last
    d = kept.stage_derivatives(x, u, 1)
    e = 1e-7
    fd = np.array([(kept.stage(x + e * v, u, 1) - kept.stage(x - e * v, u, 1)) / (2 * e)
                   for v in np.eye(x.size)])
    np.testing.assert_allclose(d.lx, fd, rtol=1e-6, atol=1e-6 * np.max(np.abs(fd)))
    with pytest.raises(InvalidInputError) as err:
        FaceMarginCost(lay, HALF, 0.0, 1e6, dyn.nu, faces=np.full((2, lay.n_points), 2))
    assert err.value.field == "faces"


def _assert_batches_equal_per_step(cost, xs, us, start=0, exact=True):
    """``stage_batch`` / ``stage_derivatives_batch`` from ``start`` against the per-step
    methods at ``start + s``: bit for bit when ``exact`` (the rollouts' and quadratize's
    numbers must not depend on which path ran), else to 1e-12."""
    from bilevel.optimizers.base import stage_batch, stage_derivatives_batch

    check = (np.testing.assert_array_equal if exact else
             lambda a, b, err_msg="": np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12,
                                                                 err_msg=err_msg))
    T = us.shape[0]
    check(stage_batch(cost, xs, us, start),
          np.array([cost.stage(xs[s], us[s], start + s) for s in range(T)]))
    batch = stage_derivatives_batch(cost, xs, us, start)
    for k in ("lx", "lu", "lxx", "luu", "lux"):
        ref = np.stack([getattr(cost.stage_derivatives(xs[s], us[s], start + s), k)
                        for s in range(T)])
        check(getattr(batch, k), ref, err_msg=k)


@pytest.mark.parametrize("task", ["box_rotation", "planar_push"])
@pytest.mark.parametrize("model", ["point", "fdlc"])
def test_face_margin_cost_paths_agree(task, model):
    """The rollouts' scalar ``stage``, the per-step derivatives and the batches (free faces
    and kept ones, stages past the faces' last row) give the same numbers; the states put
    points on the face, past either end and around a corner."""
    from bilevel.validate.feedback import FaceMarginCost

    dyn = make_dynamics(resolve({"task": {"name": task}, "contact_model": {"name": model}}))
    lay = dyn.layout
    rng = np.random.default_rng(3)
    T = 12
    xs = np.tile(np.array(dyn.x0, dtype=float), (T, 1))
    xs[:, lay.yaw] = rng.uniform(-0.8, 0.8, T)
    if lay.position is not None:
        xs[:, lay.position[0]:lay.position[1]] = rng.uniform(-0.01, 0.01, (T, 2))
    a, b = lay.pusher
    # box-frame points at the face (|b| ~ HALF + RADIUS) with random tangential coordinates
    for t in range(T):
        c, s = math.cos(xs[t, lay.yaw]), math.sin(xs[t, lay.yaw])
        centre = xs[t, lay.position[0]:lay.position[1]] if lay.position is not None else 0.0
        for i in range(lay.n_points):
            pb = np.array([-(HALF + RADIUS), rng.uniform(-1.4, 1.4) * HALF])[::rng.choice([1, -1])]
            xs[t, a + 2 * i: a + 2 * i + 2] = centre + np.array([c * pb[0] - s * pb[1],
                                                                 s * pb[0] + c * pb[1]])
    us = rng.standard_normal((T, dyn.nu))
    faces = rng.integers(0, 2, (5, lay.n_points))
    for cost in (FaceMarginCost(lay, HALF, 0.0025, 1e6, dyn.nu),
                 FaceMarginCost(lay, HALF, 0.001, 1e6, dyn.nu, faces=faces)):
        values = np.array([cost.stage(xs[t], us[t], t) for t in range(T)])
        assert np.count_nonzero(values) >= 3
        assert cost.faces is not None or np.count_nonzero(values == 0) >= 1
        for t in range(T):  # the scalar stage against the violations the derivatives use
            assert values[t] == cost.weight * float(sum(v * v for v, _ in
                                                        cost._violations(xs[t], t)))
        for start in (0, 3):
            _assert_batches_equal_per_step(cost, xs, us, start, exact=lay.n_points <= 2)


def test_hold_goal_and_window_batches_equal_their_per_step_stages():
    """The MPC's cost wrappers batch with the window's offset: the rows before and after
    the hold's start, inside a window that starts later."""
    from bilevel.mpc import WindowCost
    from bilevel.validate.feedback import HoldGoalCost, extended_plan, planner_model

    plan = turning_plan()
    T = plan.horizon
    _, cost, _ = planner_model(extended_plan(plan, 6))
    held = HoldGoalCost(cost, T)
    rng = np.random.default_rng(0)
    L = 5
    xs = plan.states[-1] + 0.01 * rng.standard_normal((L, plan.states.shape[1]))
    us = rng.standard_normal((L, plan.controls.shape[1]))
    for start in (0, T - 2, T + 1):  # all before, across and all after the hold's start
        _assert_batches_equal_per_step(held, xs, us, start)
    window = WindowCost(held, T - 3, T + 6)
    _assert_batches_equal_per_step(window, xs, us, 0)
    _assert_batches_equal_per_step(window, xs[:4], us[:4], 5)
    with pytest.raises(InvalidInputError) as err:  # rows past the window's end
        _assert_batches_equal_per_step(window, xs, us, 5)
    assert err.value.field == "t"


def test_replan_stages_are_the_contact_models_unless_given():
    from bilevel.validate.feedback import GENERAL_DEFAULTS, MODEL_DEFAULTS, TASK_MODEL_DEFAULTS

    default = MPCSettings()
    assert default.stages is None and default.iterations is None
    assert default.control_weight_scale is None
    # iterations and the effort weight too: FDLC replans run more iterations, point replans
    # weigh effort less, the others take the general defaults
    assert default.for_model("fdlc").iterations == MODEL_DEFAULTS["fdlc"]["iterations"] == 6
    assert default.for_model("point").iterations == GENERAL_DEFAULTS["iterations"] == 4
    assert default.for_model("someone_elses_model").iterations == 4
    # a box-task point plan weighs effort less; other tasks' point plans do not
    assert default.for_model("point", "box_rotation").control_weight_scale == \
        TASK_MODEL_DEFAULTS[("box_rotation", "point")]["control_weight_scale"] == 25.0
    assert default.for_model("point", "planar_push").control_weight_scale == 100.0
    assert default.for_model("point").control_weight_scale == 100.0
    assert default.for_model("point", "box_rotation").stages == MODEL_DEFAULTS["point"]["stages"]
    assert default.for_model("fdlc", "box_rotation").control_weight_scale == 100.0
    assert default.for_model("someone_elses_model").control_weight_scale == 100.0
    assert MPCSettings(iterations=3).for_model("fdlc").iterations == 3  # given: kept
    assert MPCSettings(control_weight_scale=7.0).for_model("point").control_weight_scale == 7.0
    assert MPCSettings.plain().iterations == 4  # the previous controller
    for model in ("point", "fdlc", "someone_elses_model"):
        resolved = default.for_model(model, "box_rotation")
        assert all(getattr(resolved, name) is not None for name in GENERAL_DEFAULTS)
        # idempotent: trial keys say what ran
        assert resolved.for_model(model, "box_rotation") is resolved
    assert default.for_model("point").stages == MODEL_DEFAULTS["point"]["stages"]
    assert default.for_model("point").stages[0][0] > default.kappa  # smoothed first
    assert default.for_model("fdlc").stages == ()  # one stage at kappa
    assert default.for_model("someone_elses_model").stages == ()
    given = MPCSettings(iterations=4, stages=((1e-4, 0.0),), control_weight_scale=100.0)
    assert given.for_model("point") is given
    assert MPCSettings.plain().stages == ()  # the previous controller: one stage
    with pytest.raises(InvalidInputError) as err:
        MPCSettings(iterations=1)  # two stages need two iterations
    assert err.value.field == "mpc.iterations"
    assert MPCSettings(iterations=1, stages=()).iterations == 1
    # five given stages and the point's default 4 iterations: refused once resolved
    five = MPCSettings(stages=tuple((1e-5, 0.0) for _ in range(5)))
    with pytest.raises(InvalidInputError) as err:
        five.for_model("point")
    assert err.value.field == "mpc.iterations"
    assert five.for_model("fdlc").iterations == 6


def test_mpc_settings_reject_bad_values():
    for kwargs, name in [({"iterations": 0}, "mpc.iterations"), ({"kappa": -1.0}, "mpc.kappa"),
                         ({"horizon": 0}, "mpc.horizon"),
                         ({"line_search_steps": 0}, "mpc.line_search_steps"),
                         ({"friction_smoothing": 2.0}, "mpc.friction_smoothing"),
                         ({"time_limit": 0.0}, "mpc.time_limit"),
                         ({"track_pusher": -1.0}, "mpc.track_pusher"),
                         ({"face_margin": float("nan")}, "mpc.face_margin"),
                         ({"face_clearance": -1e-3}, "mpc.face_clearance"),
                         ({"model_set": ("noequals",)}, "mpc.model_set"),
                         ({"stages": ((1e-3,),)}, "mpc.stages"),
                         ({"stages": ((1e-3, 0.0, "yes"),)}, "mpc.stages.relaxed"),
                         ({"stages": ((1e-3, -1.0),)}, "mpc.stages.eps"),
                         ({"stages": ((1e-3, 0.0), (1e-5, 0.0)), "iterations": 1},
                          "mpc.iterations"),
                         ({"extra_steps": -1}, "mpc.extra_steps"),
                         ({"extra_steps": 1.5}, "mpc.extra_steps"),
                         ({"contact_friction": "loose"}, "mpc.contact_friction"),
                         ({"keep_face": "yes"}, "mpc.keep_face"),
                         ({"control_weight_scale": 0.0}, "mpc.control_weight_scale"),
                         ({"control_weight_scale": float("inf")}, "mpc.control_weight_scale")]:
        with pytest.raises(InvalidInputError) as err:
            MPCSettings(**kwargs)
        assert err.value.field == name


# ----------------------------------------------------------------------------- estimation


def test_friction_estimator_recovers_the_plants_friction():
    plan = turning_plan()
    dyn = make_dynamics(resolve(plan.meta["config"]))
    est = FrictionEstimator(dyn)
    plant = est.model(1.3)
    x, u = plan.states[5], plan.controls[5]  # the push
    assert plant.step(x, u, 5)[0] < 1e-9 < dyn.step(x, u, 5)[0]  # 1.3x sticks, 1x turns
    # a push that did not move the box raises the estimate to where the model sticks too
    s = est.update(x, u, 5, plant.step(x, u, 5))
    assert 1.0 < s <= 1.3 and est.model(s).step(x, u, 5)[0] < 1e-6
    # a harder push that turned the box less than the model says identifies the scale
    u2 = np.array([30.0, -2.0])
    moved = plant.step(x, u2, 5)
    assert moved[0] > 0.01
    assert est.update(x, u2, 5, moved) == pytest.approx(1.3, abs=0.011)
    # a step in which nothing moved and nothing was predicted leaves it alone
    rest = plan.states[0]
    assert est.update(rest, np.zeros(2), 0, rest) == pytest.approx(1.3, abs=0.011)


def test_friction_estimator_ignores_a_box_coasting_to_a_stop():
    plan = turning_plan()
    dyn = make_dynamics(resolve(plan.meta["config"]))
    x, u = plan.states[5], np.array([0.3, 0.0])  # a small push after the turn
    coasted = x.copy()
    coasted[0] += math.radians(0.2)  # the box turned on by its momentum
    est = FrictionEstimator(dyn)
    est.scale = 1.3
    # as the quasi-static model reads it: a small push that turned the box, low friction
    assert FrictionEstimator(dyn).update(x, u, 5, coasted) < 1.0
    # with the rates: 2 deg per step at the start, 0.2 at the end -> left alone
    fast, slow = np.array([math.radians(2.0)]), np.array([math.radians(0.2)])
    assert est.update(x, u, 5, coasted, rates=(fast, slow)) == 1.3
    # steady sliding (the same speed at both ends) and starts from rest still update it
    assert est.update(x, u, 5, coasted, rates=(fast, fast)) < 1.05
    est.scale = 1.3
    assert est.update(x, u, 5, coasted, rates=(np.zeros(1), slow)) < 1.05
    # the rates as the estimator measures motion: yaw rate times the step
    box = BoxState(np.zeros(2), 0.0, np.array([0.1, 0.0]), 2.0)
    np.testing.assert_allclose(est.coasting_motion(box, 0.05), [0.1])


# ----------------------------------------------------------------------------- MuJoCo


@pytest.fixture(scope="module")
def mujoco():
    import mujoco  # part of the test dependencies: a missing install fails, never skips

    return mujoco


#: the settings of the MuJoCo tests that are about the loop rather than the controller: the
#: controller of MPCSettings.plain (no extra steps) with a short iteration budget
SETTINGS = MPCSettings.plain(iterations=2)


def test_the_default_controller_corrects_a_wrong_friction_that_open_loop_does_not(mujoco):
    from bilevel.validate import execute_plan

    plan = turning_plan()
    goal = plan.goal_deg
    assert goal > 3.0
    stiff = PerturbationSample(mu_surface_scale=1.3)  # the box sticks 30 % harder
    nominal = execute_plan(plan, "admittance", "flat")
    assert abs(math.degrees(nominal.final_yaw) - goal) < 1.0  # the plan transfers
    open_loop = execute_plan(plan, "admittance", "flat", sample=stiff)
    assert math.degrees(open_loop.final_yaw) - goal < -3.0  # the push does not turn it
    controller = MPCController()  # the defaults: relaxed-cone predictions, gentle, 35 more
    closed = execute_plan(plan, "admittance", "flat", sample=stiff, policy=controller)
    # within half the success tolerance (0.80 deg here; one stage at 1e-5 ends at 0.18)
    assert abs(math.degrees(closed.final_yaw) - goal) < 1.0
    # a point plan replans with the point's two stages: smoothed first, then 1e-5
    assert [st.kappa for st in controller.mpc.schedule] == [1e-2, 1e-5]
    summary = closed.controller
    assert summary["friction_scale"][-1] == pytest.approx(1.3, abs=0.1)
    assert summary["timing"]["replans"] == plan.horizon + MPCSettings().extra_steps
    assert summary["effort"] > float(np.sum(plan.controls**2))  # it pushed harder
    # the replans predicted with the relaxed cone; the plan is Coulomb's
    assert controller.mpc.dynamics.options.contact_friction == "anitescu"
    assert plan.meta["config"]["task"].get("contact_friction", "coulomb") == "coulomb"


def test_coulomb_predictions_correct_a_wrong_friction_too(mujoco):
    from bilevel.validate import execute_plan

    plan = turning_plan()
    stiff = PerturbationSample(mu_surface_scale=1.3)
    # the plan's own model and cost (Coulomb's law), 8 iterations per replan, point pad
    controller = MPCController(MPCSettings.plain(iterations=8))
    closed = execute_plan(plan, "admittance", "point", sample=stiff, policy=controller)
    assert abs(math.degrees(closed.final_yaw) - plan.goal_deg) < 1.0
    assert closed.controller["friction_scale"][-1] == pytest.approx(1.3, abs=0.1)
    assert closed.controller["timing"]["replans"] == plan.horizon
    assert controller.mpc.dynamics.options.contact_friction == "coulomb"


def test_the_controllers_model_overrides():
    from bilevel.validate.feedback import plan_config, planner_model

    plan = turning_plan()
    cfg = plan_config(plan)
    assert cfg.cost.control_weight == pytest.approx(1e-4)
    assert MPCSettings().for_model("fdlc").model_overrides(cfg) == (
        'task.contact_friction="anitescu"', "cost.control_weight=0.01")
    # a point plan's replans weigh effort less (MODEL_DEFAULTS)
    assert MPCSettings().for_model("point", "box_rotation").model_overrides(cfg)[1] == \
        "cost.control_weight=0.0025"
    with pytest.raises(InvalidInputError) as err:  # the per-model default is not resolved
        MPCSettings().model_overrides(cfg)
    assert err.value.field == "mpc.control_weight_scale"
    assert MPCSettings.plain().model_overrides(cfg) == ()
    # model_set comes last, so that it wins
    mine = MPCSettings(model_set=("cost.control_weight=1e-3",)).for_model(plan.model,
                                                                          plan.task_name)
    dynamics, _, mine_cfg = planner_model(plan, mine.model_overrides(cfg))
    assert dynamics.options.contact_friction == "anitescu"
    assert mine_cfg.cost.control_weight == 1e-3
    _, _, scaled = planner_model(plan, MPCSettings(control_weight_scale=3.0).model_overrides(cfg))
    assert scaled.cost.control_weight == pytest.approx(3e-4, rel=1e-15)


def test_extra_steps_finish_what_the_horizon_left_short(mujoco):
    """Two iterations per replan leave the stiffer box 3.4 deg short at the plan's end; three
    planner steps more, asking for the goal at every one (HoldGoalCost), turn it there."""
    from bilevel.validate import execute_plan

    plan = turning_plan()
    stiff = PerturbationSample(mu_surface_scale=1.3)
    short = execute_plan(plan, "admittance", "point", sample=stiff,
                         policy=MPCController(SETTINGS))
    assert math.degrees(short.final_yaw) - plan.goal_deg < -3.0
    longer = execute_plan(plan, "admittance", "point", sample=stiff,
                          policy=MPCController(MPCSettings.plain(iterations=2, extra_steps=3)))
    assert abs(math.degrees(longer.final_yaw) - plan.goal_deg) < 0.5
    summary = longer.controller
    assert summary["timing"]["replans"] == plan.horizon + 3
    assert summary["measured"].shape == (plan.horizon + 3, plan.states.shape[1])
    # the execution ran the added steps before settling: 3 planner steps more recorded
    assert longer.time[-1] - short.time[-1] == pytest.approx(3 * plan.task.time_step)


def test_hold_goal_cost_adds_the_terminal_term_from_its_start():
    from bilevel.validate.feedback import HoldGoalCost, extended_plan, planner_model

    plan = turning_plan()
    _, cost, _ = planner_model(extended_plan(plan, 2))
    held = HoldGoalCost(cost, plan.horizon)
    x, u = plan.states[3] + 0.01, plan.controls[3]
    T = plan.horizon
    assert held.stage(x, u, T - 1) == cost.stage(x, u, T - 1)
    assert held.stage(x, u, T + 1) == pytest.approx(cost.stage(x, u, T + 1) + cost.terminal(x))
    d, d0 = held.stage_derivatives(x, u, T), cost.stage_derivatives(x, u, T)
    lx, lxx = cost.terminal_derivatives(x)
    np.testing.assert_allclose(d.lx, d0.lx + lx)
    np.testing.assert_allclose(d.lxx, d0.lxx + lxx)
    np.testing.assert_array_equal(d.lu, d0.lu)
    assert held.terminal(x) == cost.terminal(x)
    # the extended plan: zero controls and the last state held over the added steps
    ext = extended_plan(plan, 2)
    assert ext.horizon == T + 2 and not ext.controls[T:].any()
    np.testing.assert_array_equal(ext.states[T:], np.repeat(plan.states[-1:], 3, axis=0))
    assert extended_plan(plan, 0) is plan


def test_planar_mpc_corrects_a_wrong_support_friction(mujoco):
    from bilevel.validate import execute_plan

    plan = planar_rollout_plan([8.0, 0.0], 10)  # 10 mm along +x
    goal = plan.goal_position
    assert goal[0] > 0.009
    stiff = PerturbationSample(mu_surface_scale=1.3)
    open_loop = execute_plan(plan, "admittance", "point", sample=stiff)
    assert np.linalg.norm(open_loop.final_position - goal) > 2e-3  # 2.7 mm short
    closed = execute_plan(plan, "admittance", "point", sample=stiff,
                          policy=MPCController())  # the default controller
    assert np.linalg.norm(closed.final_position - goal) < 5e-4
    assert abs(closed.final_yaw) < math.radians(0.5)
    # identified while the box is pushed (the steps after it read the box's coasting under
    # a small push as low friction: the estimator's quasi-static model has no momentum)
    assert closed.controller["friction_scale"][plan.horizon - 1] == pytest.approx(1.3, abs=0.1)
    # the box's measured position is the planner's state
    x = closed.controller["measured"]
    assert x.shape == (plan.horizon + MPCSettings().extra_steps, plan.states.shape[1])
    assert x[-1, 0] > 0.5 * goal[0]


def test_replan_stages_follow_the_friction_estimate(mujoco):
    """Stages (kappa, eps, relaxed) build their forward models on the controller's model at
    the current friction estimate: smoothed and on the relaxed cone where asked."""
    from bilevel.validate import execute_plan

    plan = turning_plan()
    settings = MPCSettings.plain(iterations=2, stages=((1e-3, 5e-3, True), (1e-5, 0.0)))
    assert settings.stages == ((1e-3, 5e-3, True), (1e-5, 0.0, False))
    controller = MPCController(settings)
    execute_plan(plan, "admittance", "point", sample=PerturbationSample(mu_surface_scale=1.3),
                 policy=controller)
    first, last = controller.mpc.schedule
    assert (first.kappa, last.kappa) == (1e-3, 1e-5) and last.dynamics is None
    model = controller.mpc.dynamics
    assert controller.friction_scale[-1] > 1.05  # the estimate moved ...
    # ... and the stage models with it: the support friction of the estimate, smoothed by
    # the stage's eps (in place of the controller's), on Anitescu's cone
    mu = first.dynamics.task.table.mu_surface
    assert mu == pytest.approx(model.task.table.mu_surface) and mu > 1.05 * plan.task.mu_surface
    assert first.dynamics.task.table.friction_smoothing == pytest.approx(5e-3)
    assert first.dynamics.options.contact_friction == "anitescu"
    assert model.options.contact_friction == "coulomb"


class Spy(MPCController):
    """Records the state handed to the MPC at every replan."""

    def start(self, context):
        super().start(context)
        self.seen: list[tuple[int, np.ndarray]] = []
        control = self.mpc.control

        def spy(x, t):
            self.seen.append((t, np.array(x)))
            return control(x, t)

        self.mpc.control = spy


def test_the_controller_receives_the_measured_state_every_planner_step(mujoco):
    from bilevel.validate import SimConfig, execute_plan

    plan = turning_plan()
    sim = SimConfig()
    sample = PerturbationSample(mu_surface_scale=0.8, box_size_scale=1.04)
    spy = Spy(SETTINGS)
    ex = execute_plan(plan, "admittance", "point", sim, sample, policy=spy)
    steps = [t for t, _ in spy.seen]
    assert steps == list(range(plan.horizon))
    per_step = round(plan.task.time_step / sim.physics_dt) // sim.record_stride
    yaw = np.array([x[0] for _, x in spy.seen])
    # the recorded yaw at the start of every planner step, read by the loop
    np.testing.assert_allclose(yaw, ex.yaw[: plan.horizon * per_step : per_step], atol=1e-12)
    # ... which is not the plan's: the softer box turns further
    assert np.max(np.abs(yaw - plan.yaw[:-1])) > math.radians(0.5)
    # the pusher: the loop's record moved by the touch-off of the larger box (0.4 mm)
    dx = (plan.task.box_side - plan.task.box_side * 1.04) / 2
    points = np.array([x[1:3] for _, x in spy.seen])
    recorded = ex.pusher[: plan.horizon * per_step : per_step]
    n = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    tangent = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    np.testing.assert_allclose(np.sum(points * tangent, axis=1),
                               np.sum(recorded * tangent, axis=1), atol=1e-12)
    # along the face normal: the touch-off dx, plus the depth of a pad pressed into the face
    # (the measured point is put back on the surface)
    depth = np.sum((recorded - points) * n, axis=1) - dx
    assert np.all(depth > -1e-9) and np.all(depth < 4e-4) and np.any(depth > 1e-5)
    # and what the MPC was given is what the controller recorded as measured
    np.testing.assert_array_equal(np.array([x for _, x in spy.seen]), ex.controller["measured"])


def _numbers(report, out):
    timing = {"replan_median_ms", "replan_p95_ms", "replan_max_ms", "real_time_factor_median",
              "real_time_factor_p95", "real_time_factor_max"}
    rows = [{k: v for k, v in r.items() if k not in timing} for r in report.rows]
    arrays = {}
    for path in sorted((out / "trials").glob("*.npz")):
        with np.load(path) as data:
            arrays[path.name] = {k: data[k] for k in data.files if k != "replan_wall_time_s"}
    return rows, arrays


def test_local_and_dask_executors_give_identical_mpc_sweeps(mujoco, tmp_path):
    from bilevel.executors import LocalExecutor, make_executor
    from bilevel.validate import validate_plans

    plan = turning_plan()
    common = dict(trials=2, controller=["admittance", "mpc"], pad="point", figure=False,
                  seed=5, mpc=SETTINGS, perturb=Perturbations())
    with LocalExecutor(workers=2) as ex:
        local = validate_plans([plan], tmp_path / "local", executor=ex, **common)
    with make_executor("dask", workers=2) as ex:
        dasked = validate_plans([plan], tmp_path / "dask", executor=ex, **common)
    rows, arrays = _numbers(local, tmp_path / "local")
    assert (rows, arrays.keys()) == _numbers(dasked, tmp_path / "dask")[:1] + (
        _numbers(dasked, tmp_path / "dask")[1].keys(),)
    for name, want in arrays.items():
        got = _numbers(dasked, tmp_path / "dask")[1][name]
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=f"{name}:{key}")
    mpc_row = local.row(plan.run_id, "mpc", "point")
    for key in ("replan_median_ms", "replan_p95_ms", "replan_max_ms", "real_time_factor_median",
                "real_time_factor_p95", "real_time_factor_max"):
        assert mpc_row[key] > 0
    assert mpc_row["replans"] == 2 * plan.horizon
    assert mpc_row["replan_median_ms"] <= mpc_row["replan_p95_ms"] <= mpc_row["replan_max_ms"]
    # the closed loop ran on the open loop's perturbations
    ol = arrays[f"{plan.run_id}__admittance__point.npz"]
    cl = arrays[f"{plan.run_id}__mpc__point.npz"]
    for key in ("param_mu_surface", "param_mu_pusher", "param_box_side", "param_max_noise"):
        np.testing.assert_array_equal(cl[key], ol[key])
    assert cl["replan_iterations"].shape == (2, plan.horizon)
    doc = json.loads((tmp_path / "local" / "validation.json").read_text())
    assert doc["settings"]["mpc"]["iterations"] == SETTINGS.iterations
    assert "replan_p95_ms" in (tmp_path / "local" / "validation.csv").read_text()


def test_cli_parses_stages_and_face_options():
    import argparse

    from bilevel.validate.command import mpc_settings

    args = argparse.Namespace(mpc_stage=["1e-3:5e-3:relaxed", "1e-5"], mpc_iterations=3,
                              mpc_face_margin=2e6, mpc_face_clearance=1e-3, mpc_extra_steps=4)
    settings = mpc_settings(args)
    assert settings.stages == ((1e-3, 5e-3, True), (1e-5, 0.0, False))
    assert (settings.face_margin, settings.face_clearance, settings.iterations) == (2e6, 1e-3, 3)
    assert settings.extra_steps == 4
    assert mpc_settings(argparse.Namespace()) == MPCSettings()
    plain = mpc_settings(argparse.Namespace(mpc_plain=True, mpc_extra_steps=2,
                                            mpc_contact_friction="anitescu"))
    assert plain == MPCSettings.plain(extra_steps=2, contact_friction="anitescu")
    own = mpc_settings(argparse.Namespace(mpc_contact_friction="plan",
                                          mpc_control_weight_scale=10.0))
    assert (own.contact_friction, own.control_weight_scale) == (None, 10.0)
    one = mpc_settings(argparse.Namespace(mpc_kappa=1e-4))
    assert (one.stages, one.kappa) == ((), 1e-4)  # one stage at that kappa


def test_cli_mpc_options_and_errors(mujoco, tmp_path, capsys):
    from bilevel.validate import write_results_dir
    from bilevel.validate.command import main

    results = write_results_dir(tmp_path / "res", [turning_plan()])
    assert main([str(results), "--controller", "mpc", "--mpc-iterations", "0", "--quiet"]) == 2
    assert "mpc.iterations" in capsys.readouterr().err
    assert main([str(results), "--controller", "mpc", "--mpc-stage", "x", "--quiet"]) == 2
    assert "mpc.stages" in capsys.readouterr().err
    assert main([str(results), "--controller", "mpc", "--mpc-stage", "1e-3:0:loose",
                 "--quiet"]) == 2
    assert "mpc.stages" in capsys.readouterr().err
    assert main([str(results), "--controller", "mpc", "--mpc-face-margin", "-1", "--quiet"]) == 2
    assert "mpc.face_margin" in capsys.readouterr().err
    synthetic = write_results_dir(tmp_path / "syn", [constant_push_plan("point", 1, 10.0,
                                                                        horizon=3)])
    assert main([str(synthetic), "--controller", "mpc", "--quiet"]) == 2
    assert "meta.config" in capsys.readouterr().err
    out = tmp_path / "out"
    assert main([str(results), "--controller", "mpc", "--mpc-control-weight-scale", "-1",
                 "--quiet"]) == 2
    assert "mpc.control_weight_scale" in capsys.readouterr().err
    assert main([str(results), "--controller", "admittance", "--controller", "mpc",
                 "--mpc-plain", "--mpc-iterations", "2", "--mpc-horizon", "4", "--trials", "1",
                 "--workers", "1", "--pad", "point", "--no-figure", "--quiet", "--out",
                 str(out)]) == 0
    table = capsys.readouterr().out
    assert "replan ms" in table and "mpc" in table
    doc = json.loads((out / "validation.json").read_text())
    assert doc["settings"]["mpc"]["horizon"] == 4
    assert doc["settings"]["mpc"]["extra_steps"] == 0
    assert doc["settings"]["mpc"]["contact_friction"] is None
    # the plan's model's resolved settings say what ran (--mpc-plain: the morning's weight 1)
    ran = doc["settings"]["mpc_by_plan"]["box_rotation/point"]
    assert (ran["iterations"], ran["control_weight_scale"], ran["stages"]) == (2, 1.0, [])
    assert {r["controller"] for r in doc["runs"]} == {"admittance", "mpc"}
