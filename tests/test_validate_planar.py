"""MuJoCo execution of planar-push plans: the free-box scene, plan files, the loop, the study."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bilevel.dynamics import make_dynamics
from bilevel.validate import (
    BoxSpec,
    PadSpec,
    PlanError,
    PusherSpec,
    SimConfig,
    load_plan,
    plan_from_arrays,
    save_plan,
    support_positions,
)
from bilevel.validate.plans import plan_meta

SIDE, MASS, MU_S, G = 0.09, 1.05, 0.35, 9.81
F_MAX = MU_S * MASS * G


def rollout_plan(u_point, steps=10, model="point", goal=(0.05, 0.0, 0.0), mode="quasi_dynamic",
                 support="ellipsoid", run_id="planar"):
    """A plan made by the planner's own step: a constant push (per point) from the start."""
    cm = {"name": model} if model == "point" else {"name": model, "n_points": 2}
    dyn = make_dynamics({"task": {"name": "planar_push", "mode": mode,
                                  "support_friction": support}, "contact_model": cm})
    u = np.tile(np.asarray(u_point, float), dyn.n_points)
    xs, fs = [dyn.x0], []
    for _ in range(steps):
        fs.append(dyn.contact_forces(xs[-1], u))
        xs.append(dyn.step(xs[-1], u))
    meta = {"model": model, "n_points": dyn.n_points, "mode": mode, "goal": list(goal),
            "goal_x_mm": goal[0] * 1e3, "goal_y_mm": goal[1] * 1e3, "goal_yaw_deg": goal[2],
            "task_name": "planar_push", "layout": dyn.layout.to_dict(),
            "task": dyn.task.table.model_dump(),
            "contact_model": {"name": model, "n_points": dyn.n_points, "width": 0.005,
                              "stiffness": 1000.0, "damping": 10.0}}
    return plan_from_arrays(np.array(xs), np.tile(u, (steps, 1)), np.array(fs), meta,
                            run_id=run_id)


# ----------------------------------------------------------------------------- plan files


def test_planar_plan_roundtrip_and_layout(tmp_path):
    plan = rollout_plan([20.0, 0.0], steps=4, goal=(0.1, 0.05, 45.0))
    assert plan.task_name == "planar_push" and plan.translating
    assert plan.goal_pose == (0.1, 0.05, 45.0) and plan.goal_deg == 45.0
    np.testing.assert_allclose(plan.goal_position, [0.1, 0.05])
    assert plan.points.shape == (5, 1, 2) and plan.position.shape == (5, 2)
    assert plan.position[-1, 0] > 0.005 and np.abs(plan.yaw).max() < 1e-15
    back = load_plan(save_plan(tmp_path / "p.npz", plan))
    np.testing.assert_array_equal(back.states, plan.states)
    assert back.goal_pose == plan.goal_pose and back.layout == plan.layout
    assert back.meta["task"]["support_friction"] == "ellipsoid"
    # the planned contact: the left face, inward normal +x; force on the box = f_n along +x
    np.testing.assert_allclose(plan.contact_normal_world, np.tile([1.0, 0.0], (4, 1)),
                               atol=1e-12)
    np.testing.assert_allclose(plan.contact_force_world[:, 0], plan.contact_forces[:, 0, 0])
    meta = plan_meta(plan)
    del meta["goal"]
    with pytest.raises(PlanError, match="goal_deg.*pose goal"):
        plan_from_arrays(plan.states, plan.controls, plan.contact_forces, meta)


def test_support_spheres_match_the_plans_friction_model():
    corners = support_positions(SIDE, "corners")
    np.testing.assert_allclose(np.abs(corners), SIDE / 2)
    from bilevel.tasks.planar_push import uniform_pressure_radius

    ellipse = support_positions(SIDE, "ellipsoid")
    np.testing.assert_allclose(np.linalg.norm(ellipse, axis=1), uniform_pressure_radius(SIDE))


# ----------------------------------------------------------------------------- MuJoCo physics


@pytest.fixture(scope="module")
def mujoco():
    return pytest.importorskip("mujoco")


def free_box(mujoco, support):
    from bilevel.validate import build_planar_model

    sc = build_planar_model(BoxSpec(side=SIDE, mass=MASS, mu_surface=MU_S),
                            PusherSpec(mass=1.0, damping=200.0),
                            PadSpec(kind="point", stiffness=1e5), SimConfig(), "force", support)
    d = mujoco.MjData(sc.model)
    d.qpos[2] = -MASS * G / sc.support_calibration.stiffness
    d.qpos[sc.pusher_qpos] = [-0.2, 0.0]  # out of contact
    return sc, d


def push(mujoco, sc, d, dof, value, seconds):
    for _ in range(int(round(seconds / sc.sim.physics_dt))):
        d.qfrc_applied[dof] = value
        mujoco.mj_step(sc.model, d)


@pytest.mark.parametrize("support", ["corners", "ellipsoid"])
@pytest.mark.parametrize("fraction", [0.9, 0.99])
def test_free_box_holds_below_the_friction_limits(mujoco, support, fraction):
    sc, d = free_box(mujoco, support)
    push(mujoco, sc, d, 0, fraction * F_MAX, 0.3)
    assert np.abs(d.qpos[[0, 1]]).max() < 1e-7 and abs(d.qpos[3]) < 1e-5
    sc, d = free_box(mujoco, support)
    moment = F_MAX * np.linalg.norm(sc.support_positions[0])
    push(mujoco, sc, d, 3, fraction * moment, 0.3)
    assert abs(d.qpos[3]) < 1e-5 and np.abs(d.qpos[[0, 1]]).max() < 1e-7
    # the four supports share the weight equally
    f6 = np.zeros(6)
    normals = []
    for i in range(d.ncon):
        mujoco.mj_contactForce(sc.model, d, i, f6)
        normals.append(f6[0])
    np.testing.assert_allclose(normals, MASS * G / 4, rtol=1e-3)


@pytest.mark.parametrize("support", ["corners", "ellipsoid"])
def test_free_box_slides_and_turns_above_the_limits_at_the_coulomb_rate(mujoco, support):
    seconds, excess = 0.3, 1.1
    sc, d = free_box(mujoco, support)
    push(mujoco, sc, d, 0, excess * F_MAX, seconds)
    expected = 0.5 * (excess - 1) * F_MAX / MASS * seconds**2
    assert d.qpos[0] == pytest.approx(expected, rel=0.01)
    assert abs(d.qpos[1]) < 1e-9 and abs(d.qpos[3]) < 1e-9  # through the centre: no turn
    sc, d = free_box(mujoco, support)
    moment = F_MAX * np.linalg.norm(sc.support_positions[0])  # pure rotation: every support
    push(mujoco, sc, d, 3, excess * moment, seconds)  # slides at mu N along its circle
    inertia = MASS * SIDE**2 / 6
    assert d.qpos[3] == pytest.approx(0.5 * (excess - 1) * moment / inertia * seconds**2,
                                      rel=0.01)


def test_position_playback_reproduces_a_planned_push(mujoco):
    from bilevel.validate import execute_plan

    plan = rollout_plan([20.0, 0.0], steps=10, support="corners")
    ex = execute_plan(plan, "position", "point")
    # 37 mm planned; the 50 Hz servo lags the ramp by 0.4 mm and the box coasts 0.4 mm after
    np.testing.assert_allclose(ex.horizon_position, plan.position[-1], atol=5e-4)
    np.testing.assert_allclose(ex.final_position, plan.position[-1], atol=5e-4)
    assert abs(ex.horizon_yaw) < 1e-6
    assert ex.position.shape == (ex.time.size, 2) and ex.position[0, 0] == 0.0


def test_the_loop_asks_the_policy_every_physics_step(mujoco):
    """The hook for closed-loop control: a policy sees the box's state before each step."""
    from bilevel.validate import ControlInput, execute_plan

    plan = rollout_plan([20.0, 0.0], steps=3)

    class Recorder:
        def __init__(self, force):
            self.force, self.seen = force, []

        def command(self, state: ControlInput) -> np.ndarray:
            self.seen.append((state.step, state.substep, state.box.position[0]))
            return np.array([self.force, 0.0])

        def settle_command(self) -> np.ndarray:
            return np.zeros(2)

    idle = Recorder(0.0)
    ex = execute_plan(plan, "admittance", "point", SimConfig(settle_time=0.0), policy=idle)
    assert len(idle.seen) == 3 * 50 and idle.seen[-1][:2] == (2, 49)
    assert abs(ex.horizon_position[0]) < 1e-7  # no force, no motion
    pushing = Recorder(30.0)
    ex = execute_plan(plan, "admittance", "point", SimConfig(settle_time=0.0), policy=pushing)
    xs = [x for _, _, x in pushing.seen]
    assert xs[0] == 0.0 and xs[-1] > 1e-3 and ex.horizon_position[0] > xs[-1]


def test_validate_reports_position_errors_for_planar_plans(mujoco, tmp_path):
    from bilevel.validate import validate_plans, write_results_dir

    plans = [rollout_plan([20.0, 0.0], steps=6, goal=(0.02, 0.0, 0.0), run_id="point_a"),
             rollout_plan([10.0, 0.0], steps=6, model="fdlc", goal=(0.02, 0.0, 0.0),
                          run_id="fdlc2_a")]
    results = write_results_dir(tmp_path / "res", plans)
    report = validate_plans(plans, tmp_path / "out", trials=2, seed=1, pad="matched",
                            figure=True)
    header = (tmp_path / "out" / "validation.csv").read_text().splitlines()[0].split(",")
    assert header[-6:] == ["goal_x_mm", "goal_y_mm", "mean_position_error_mm",
                           "std_position_error_mm", "nominal_position_error_mm",
                           "planned_position_error_mm"]
    for row in report.rows:
        plan = next(p for p in plans if p.run_id == row["run_id"])
        planned = 1e3 * np.linalg.norm(plan.position[-1] - [0.02, 0.0])
        assert row["planned_position_error_mm"] == pytest.approx(planned)
        with np.load(tmp_path / "out" / "trials" /
                     f"{row['run_id']}__admittance__{row['pad']}.npz") as z:
            dist = 1e3 * np.linalg.norm(z["final_position"] - [0.02, 0.0], axis=1)
            err = z["final_yaw_deg"]
            assert z["position"].shape[:2] == z["yaw_deg"].shape
        assert row["mean_position_error_mm"] == pytest.approx(np.mean(dist))
        assert row["success_rate"] == pytest.approx(np.mean((dist < 5.0) & (np.abs(err) < 2)))
    doc = json.loads((tmp_path / "out" / "validation.json").read_text())
    assert doc["settings"]["success_threshold_mm"] == 5.0
    assert (tmp_path / "out" / "validation.png").read_bytes()[:4] == b"\x89PNG"
    assert math.isfinite(report.rows[0]["nominal_position_error_mm"])
    assert results.is_dir()
