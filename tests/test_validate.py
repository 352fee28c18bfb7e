"""Tests of bilevel.validate: plan files, calibration, MuJoCo physics, the study, the CLI."""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from bilevel.errors import InvalidInputError
from bilevel.validate import (
    BoxSpec,
    PadSpec,
    Perturbations,
    PlanError,
    PusherSpec,
    SimConfig,
    TaskParams,
    constant_push_plan,
    contact_solref,
    load_plan,
    load_results,
    parse_perturbations,
    plan_from_arrays,
    save_plan,
    write_results_dir,
)
from bilevel.validate.plans import plan_meta

TAU_MAX = 1.0 * 1.0 * 9.81 * 0.02 / math.sqrt(2.0)


# ----------------------------------------------------------------------------- no MuJoCo


def test_import_does_not_load_optional_dependencies():
    code = (
        "import sys, bilevel.validate, bilevel.executors, bilevel.validate.command; "
        "print([m for m in ('mujoco', 'matplotlib', 'dask', 'distributed') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"


def test_task_friction_torque_matches_the_paper():
    assert TaskParams().friction_torque_limit == pytest.approx(0.13873, abs=1e-5)
    assert BoxSpec().friction_torque == pytest.approx(TAU_MAX)


def test_plan_roundtrip(tmp_path):
    plan = constant_push_plan("fdlc", 3, 30.0, horizon=5, forces=[3.0, 2.0, 1.0])
    path = save_plan(tmp_path / "p.npz", plan)
    back = load_plan(path)
    assert back.run_id == "p" and back.n_points == 3 and back.goal_deg == 30.0
    np.testing.assert_array_equal(back.states, plan.states)
    np.testing.assert_array_equal(back.controls, plan.controls)
    assert back.task == plan.task and back.contact_model == plan.contact_model
    # initial state convention: on the left face, spread over d = 5 mm at y = 0
    np.testing.assert_allclose(back.points[0, :, 0], -0.011)
    np.testing.assert_allclose(back.points[0, :, 1], [-0.0025, 0.0, 0.0025])
    np.testing.assert_allclose(back.total_control[0], [6.0, 0.0])


def test_dynamic_plan_has_doubled_state(tmp_path):
    plan = constant_push_plan("fdlc", 2, 10.0, horizon=3, mode="dynamic")
    assert plan.states.shape == (4, 10) and plan.dynamic
    assert load_plan(save_plan(tmp_path / "d.npz", plan)).dynamic


def test_loader_errors_name_file_and_field(tmp_path):
    with pytest.raises(PlanError, match="missing.npz.*not found"):
        load_plan(tmp_path / "missing.npz")
    plan = constant_push_plan("point", 1, 10.0, horizon=4)
    bad = tmp_path / "bad.npz"
    np.savez(bad, states=plan.states[:, :2], controls=plan.controls,
             contact_forces=plan.contact_forces, meta=np.array(json.dumps(plan_meta(plan))))
    with pytest.raises(PlanError, match=r"bad.npz:states: has shape \(5, 2\), expected "
                                        r"\(T\+1, nx\) = \(5, 3\)"):
        load_plan(bad)
    np.savez(bad, states=plan.states, controls=plan.controls,
             meta=np.array(json.dumps(plan_meta(plan))))
    with pytest.raises(PlanError, match="bad.npz:contact_forces: missing"):
        load_plan(bad)
    meta = plan_meta(plan)
    del meta["task"]["pusher_mass"]
    np.savez(bad, states=plan.states, controls=plan.controls,
             contact_forces=plan.contact_forces, meta=np.array(json.dumps(meta)))
    with pytest.raises(PlanError, match="bad.npz:meta.task.pusher_mass: missing"):
        load_plan(bad)
    with pytest.raises(PlanError, match="contact_forces: has shape"):
        plan_from_arrays(plan.states, plan.controls, plan.contact_forces[:-1], plan_meta(plan))


def test_load_results_checks_summary(tmp_path):
    with pytest.raises(PlanError, match="summary.json not found"):
        load_results(tmp_path)
    plan = constant_push_plan("point", 1, 10.0, horizon=3, run_id="point_goal10")
    write_results_dir(tmp_path, [plan])
    assert [p.run_id for p in load_results(tmp_path)] == ["point_goal10"]
    (tmp_path / "summary.json").write_text(json.dumps(
        {"runs": [{"id": "point_goal10", "model": "fdlc"}]}))
    with pytest.raises(PlanError, match=r"runs\[0\].model.*disagrees"):
        load_results(tmp_path)


def test_contact_calibration_formula():
    cal = contact_solref(5e4, invweight=0.1, n_rows=11)
    d = cal.impedance
    # per-row steady state: f = (-solref0)/((1-d) w) * delta  ->  total K exactly
    k_row = -cal.solref[0] / ((1 - d) * 0.1)
    assert 11 * k_row == pytest.approx(5e4, rel=1e-12)
    b_row = -cal.solref[1] / ((1 - d) * 0.1)
    assert 11 * b_row == pytest.approx(cal.damping, rel=1e-12)
    assert cal.inflation == pytest.approx(1 + 11 * d / (1 - d))
    assert 0 < d < 1 and cal.solimp[0] == cal.solimp[1] == d


def test_bad_choices_name_the_allowed_values():
    with pytest.raises(InvalidInputError, match="allowed: mu_pusher, mu_surface"):
        parse_perturbations(["friction=0.1"])
    with pytest.raises(InvalidInputError, match="perturb.box_size"):
        parse_perturbations({"box_size": 1.5})
    with pytest.raises(InvalidInputError, match="sim.reference.*allowed: control, contact"):
        SimConfig(reference="force")
    with pytest.raises(InvalidInputError, match="allowed: point, flat"):
        PadSpec(kind="round")
    assert parse_perturbations(["mu_pusher=0.1"]).mu_pusher == 0.1


def test_perturbation_draws_are_seeded():
    pert = Perturbations()
    a = pert.sample(np.random.default_rng(5), 4)
    b = pert.sample(np.random.default_rng(5), 4)
    assert a.scalars() == b.scalars()
    np.testing.assert_array_equal(a.force_noise, b.force_noise)
    assert 0.7 <= a.mu_pusher_scale <= 1.3 and abs(a.pad_offset) <= 5e-4
    assert Perturbations.none().sample(np.random.default_rng(0), 4).scalars() == \
        {"mu_pusher_scale": 1.0, "mu_surface_scale": 1.0, "pad_width_scale": 1.0,
         "pad_offset": 0.0, "box_size_scale": 1.0}


# ----------------------------------------------------------------------------- MuJoCo physics


@pytest.fixture(scope="module")
def mujoco():
    import mujoco  # part of the test dependencies: a missing install fails, never skips

    return mujoco


def _scene(mujoco, pad="point", mass=10.0, damping=200.0, stiffness=None):
    from bilevel.validate import build_model

    stiffness = stiffness or (1e5 if pad == "point" else 5e4)
    sc = build_model(BoxSpec(), PusherSpec(mass=mass, damping=damping),
                     PadSpec(kind=pad, stiffness=stiffness), SimConfig(), "force")
    return sc, mujoco.MjData(sc.model)


@pytest.mark.parametrize("fraction", [0.9, 0.99])
def test_hinge_holds_below_friction_torque(mujoco, fraction):
    sc, d = _scene(mujoco)
    d.qpos[1:3] = [-0.05, 0.0]  # pusher out of contact
    for _ in range(500):
        d.qfrc_applied[0] = fraction * sc.box.friction_torque
        mujoco.mj_step(sc.model, d)
    assert abs(d.qpos[0]) < 1e-9 and abs(d.qvel[0]) < 1e-9


@pytest.mark.parametrize("fraction", [1.01, 1.1])
def test_hinge_turns_above_friction_torque(mujoco, fraction):
    sc, d = _scene(mujoco)
    d.qpos[1:3] = [-0.05, 0.0]
    t_end = 0.2
    for _ in range(int(round(t_end / sc.sim.physics_dt))):
        d.qfrc_applied[0] = fraction * sc.box.friction_torque
        mujoco.mj_step(sc.model, d)
    inertia = 1.0 * 0.02**2 / 6
    expected = 0.5 * (fraction - 1) * sc.box.friction_torque / inertia * t_end**2
    assert d.qpos[0] == pytest.approx(expected, rel=0.02)


def test_hinge_stops_when_torque_drops(mujoco):
    sc, d = _scene(mujoco)
    d.qpos[1:3] = [-0.05, 0.0]
    for i in range(300):
        d.qfrc_applied[0] = (1.1 if i < 100 else 0.5) * sc.box.friction_torque
        mujoco.mj_step(sc.model, d)
        if i == 150:
            stopped = d.qpos[0]
    assert stopped > 0.1 and abs(d.qpos[0] - stopped) < 1e-9


@pytest.mark.parametrize("pad", ["point", "flat"])
@pytest.mark.parametrize("force", [1.0, 10.0, 30.0])
def test_push_at_face_centre_reads_back_and_penetrates_as_calibrated(mujoco, pad, force):
    from bilevel.validate import contact_force_on_box

    sc, d = _scene(mujoco, pad)
    d.qpos[1:3] = [-0.011, 0.0]  # touching the left face at its centre
    for _ in range(600):
        d.ctrl[:] = [force, 0.0]
        mujoco.mj_step(sc.model, d)
    f = contact_force_on_box(sc.model, d)
    np.testing.assert_allclose(f[:2], [force, 0.0], rtol=1e-6, atol=1e-6 * force)
    assert d.ncon == sc.pad.count
    penetration = -np.mean([d.contact[i].dist for i in range(d.ncon)])
    assert penetration == pytest.approx(force / sc.pad.stiffness, rel=1e-3)
    assert abs(d.qpos[0]) < 1e-9  # a push through the hinge axis does not turn the box


def test_pad_sticks_below_and_slides_at_the_friction_cone(mujoco):
    from bilevel.validate import contact_force_on_box

    sc, d = _scene(mujoco, "flat")
    d.qpos[1:3] = [-0.011, 0.0]
    for _ in range(100):
        d.ctrl[:] = [10.0, 0.0]
        mujoco.mj_step(sc.model, d)
    for _ in range(50):
        d.ctrl[:] = [10.0, -7.0]  # beyond mu_p * 10 N = 5 N
        mujoco.mj_step(sc.model, d)
    f = contact_force_on_box(sc.model, d)
    assert f[1] / f[0] == pytest.approx(-0.5, rel=1e-3)  # kinetic friction = mu_p f_n
    assert d.qvel[2] < -1e-3
    for _ in range(100):
        d.ctrl[:] = [10.0, -3.0]  # inside the cone: sticks again
        mujoco.mj_step(sc.model, d)
    y0 = d.qpos[2]
    for _ in range(500):
        mujoco.mj_step(sc.model, d)
    assert abs(d.qpos[2] - y0) < 2e-5  # creep below 0.04 mm/s


def test_admittance_reproduces_a_matched_point_plan(mujoco):
    from bilevel.validate import execute_plan

    # a push 4 mm below the centre; 28 N gives 0.11 N m < tau_max: the box must not turn
    held = constant_push_plan("point", 1, 0.0, horizon=4, forces=28.0, y_offset=-0.004)
    assert abs(execute_plan(held, "admittance", "point").final_yaw) < 1e-8
    # 45 N gives 0.18 N m > tau_max: it turns, and stops when the force is removed
    plan = constant_push_plan("point", 1, 10.0, horizon=4, forces=45.0, y_offset=-0.004)
    ex = execute_plan(plan, "admittance", "point")
    assert ex.horizon_yaw > math.radians(1.0)
    assert ex.final_yaw - ex.horizon_yaw < math.radians(0.5)
    # the pusher cannot outrun its damper: |v| <= |F| / D
    speed = np.abs(np.diff(ex.pusher[:, 0]) / np.diff(ex.time))
    assert speed.max() <= 45.0 / 200.0 * 1.01


def test_execution_is_deterministic_and_rejects_bad_choices(mujoco):
    from bilevel.validate import execute_plan

    plan = constant_push_plan("fdlc", 2, 10.0, horizon=3, forces=[20.0, 5.0])
    pert = Perturbations()
    s = pert.sample(np.random.default_rng(1), 3)
    a = execute_plan(plan, "position", "flat", sample=s)
    b = execute_plan(plan, "position", "flat", sample=s)
    np.testing.assert_array_equal(a.yaw, b.yaw)
    with pytest.raises(InvalidInputError, match="allowed: admittance, position"):
        execute_plan(plan, "impedance", "flat")
    with pytest.raises(InvalidInputError, match="allowed: point, flat"):
        execute_plan(plan, "position", "wide")


def test_actuated_pad_yaw_follows_the_planned_moment(mujoco):
    """The pad turns by the planned moment over its contact's rotational stiffness.

    The flat pad's n spheres at offsets r_i along it each press with stiffness K/n; a pad yaw
    psi changes their penetrations by r_i psi, which resists it with the moment
    (K/n) sum r_i^2 psi as long as every sphere stays pressed (|r_i psi| < F/K). With the
    admittance's yaw time constant (D_psi / k_rot = 10 ms) well inside a 50 ms step, the pad
    yaw at the end of the plan (no settling) is the last step's moment over that stiffness.
    """
    from bilevel.validate import execute_plan
    from bilevel.validate.execute import planned_moment

    sim = SimConfig(pad_yaw="actuated", settle_time=0.0)
    width = 0.005  # the plan's FDLC pad width
    r = np.linspace(-width / 2, width / 2, sim.pad_spheres)
    k_rot = sim.pad_stiffness / sim.pad_spheres * np.sum(r**2)  # 0.125 N m/rad

    def pad_yaw(forces, settings=sim):
        plan = constant_push_plan("fdlc", 2, 10.0, horizon=3, forces=forces)
        ex = execute_plan(plan, "admittance", "flat", settings)
        assert abs(ex.final_yaw) < 1e-7  # 16 N near the centre: the box holds
        return ex.params["final_pad_yaw"], planned_moment(plan)

    # more force on the lower point: a positive moment (5 mN m) about the pad centre
    turned, moment = pad_yaw([9.0, 7.0])
    assert moment[0] == pytest.approx(0.005, rel=1e-12)
    expected = moment[-1] / k_rot  # 0.0397 rad
    assert width / 2 * expected < 16.0 / sim.pad_stiffness  # every sphere stays pressed
    assert turned == pytest.approx(expected, rel=1e-2)  # measured: 0.12% off
    # mirrored forces turn it the other way by as much; equal forces do not turn it
    mirrored, _ = pad_yaw([7.0, 9.0])
    assert mirrored == pytest.approx(-turned, rel=1e-4)
    equal, _ = pad_yaw([8.0, 8.0])
    assert abs(equal) < 1e-9 * abs(turned)
    fixed, _ = pad_yaw([9.0, 7.0], SimConfig(pad_yaw="fixed", settle_time=0.0))
    assert fixed == 0.0


# ----------------------------------------------------------------------------- the study


def _tiny_results(tmp_path, counts=(1, 2)):
    plans = []
    for n in counts:
        model = "point" if n == 1 else "fdlc"
        for goal in (10.0, 20.0):
            plans.append(constant_push_plan(model, n, goal, horizon=4, forces=12.0 / n,
                                            tangential=-4.0 / n))
    return write_results_dir(tmp_path / "results", plans)


def test_validate_writes_its_files(mujoco, tmp_path):
    from bilevel.validate import validate

    results = _tiny_results(tmp_path)
    out = tmp_path / "out"
    report = validate(results, out, trials=2, seed=3, figure=False)
    doc = json.loads((out / "validation.json").read_text())
    assert len(doc["runs"]) == 4
    keys = {"model", "n_points", "goal_deg", "controller", "pad", "trials",
            "mean_abs_error_deg", "std_error_deg", "success_rate"}
    for row in doc["runs"]:
        assert keys <= set(row)
        assert row["trials"] == 2 and 0.0 <= row["success_rate"] <= 1.0
        assert row["pad"] == ("point" if row["model"] == "point" else "flat")
    assert doc["runs"] == json.loads(json.dumps(report.rows))
    csv_lines = (out / "validation.csv").read_text().splitlines()
    assert len(csv_lines) == 5 and csv_lines[0].startswith("run_id,model,n_points,goal_deg")
    trials = sorted(p.name for p in (out / "trials").glob("*.npz"))
    assert trials == ["fdlc2_goal10__admittance__flat.npz", "fdlc2_goal20__admittance__flat.npz",
                      "point_goal10__admittance__point.npz",
                      "point_goal20__admittance__point.npz"]
    with np.load(out / "trials" / trials[0]) as z:
        assert z["yaw_deg"].shape[0] == 2 and z["yaw_deg"].shape[1] == z["time"].shape[0]
        err = z["final_yaw_deg"] - 10.0
        row = report.row("fdlc2_goal10", "admittance", "flat")
        assert row["mean_abs_error_deg"] == pytest.approx(np.mean(np.abs(err)))
        assert row["success_rate"] == pytest.approx(np.mean(np.abs(err) < 2.0))
    assert not list(out.rglob("*.tmp"))
    # rerun: everything comes from the task store, identical output
    before = (out / "validation.json").read_text()
    validate(results, out, trials=2, seed=3, figure=False)
    assert (out / "validation.json").read_text() == before


def test_validate_figure(mujoco, tmp_path):
    from bilevel.validate import validate

    results = _tiny_results(tmp_path)
    out = tmp_path / "out"
    validate(results, out, trials=1, goals=[10.0], figure=True)
    png = (out / "validation.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_point_count_study_uses_one_pad(mujoco, tmp_path):
    from bilevel.validate import point_count_study

    results = _tiny_results(tmp_path, counts=(1, 2, 3, 8))
    out = tmp_path / "pc"
    report = point_count_study(results, out, trials=1, goals=[10.0], figure=False)
    assert sorted(r["n_points"] for r in report.rows) == [2, 3, 8]
    assert {r["pad"] for r in report.rows} == {"flat"}
    doc = json.loads((out / "point_count.json").read_text())
    assert doc["settings"]["missing_point_counts"] == [4]
    with pytest.raises(PlanError, match="FDLC point counts present: \\[2, 3, 8\\]"):
        point_count_study(results, out, counts=[5], trials=1, figure=False)


def test_cli_runs_and_reports_bad_input(mujoco, tmp_path, capsys):
    from bilevel.validate.command import add_arguments, run

    results = _tiny_results(tmp_path, counts=(1,))
    parser = argparse.ArgumentParser(prog="bilevel validate")
    add_arguments(parser)
    out = tmp_path / "cli"
    args = parser.parse_args([str(results), "--trials", "1", "--out", str(out), "--workers",
                              "1", "--no-figure", "--quiet", "--controller", "position"])
    assert run(args) == 0
    rows = json.loads((out / "validation.json").read_text())["runs"]
    assert {r["controller"] for r in rows} == {"position"}
    with pytest.raises(SystemExit):
        parser.parse_args([str(results), "--controller", "impedance"])
    assert "invalid choice: 'impedance'" in capsys.readouterr().err
    bad = parser.parse_args([str(results), "--perturb", "gravity=1", "--out", str(out),
                             "--workers", "1", "--quiet"])
    assert run(bad) == 2
    assert "unknown perturbation 'gravity'; allowed: mu_pusher" in capsys.readouterr().err
    missing = parser.parse_args([str(tmp_path / "nowhere"), "--workers", "1", "--quiet"])
    assert run(missing) == 2
    assert "results directory not found" in capsys.readouterr().err
