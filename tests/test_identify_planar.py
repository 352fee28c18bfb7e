"""`bilevel identify` on the planar-push task: derivatives, gradients, recovery, trial files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bilevel.config import load, resolve
from bilevel.dynamics import make_dynamics
from bilevel.errors import InvalidInputError
from bilevel.identify import (
    Dataset,
    PredictionProblem,
    identify,
    load_dataset,
    simulated_dataset,
)
from bilevel.sensitivity import use_compiled

#: non-default "true" parameters of the synthetic data
TRUE = {"mu_surface": 0.45, "mu_pusher": 0.4, "box_mass": 1.3, "pusher_mass": 8.0,
        "pusher_radius": 0.0012, "stiffness": 1500.0, "damping": 6.0}
TASK_PARAMETERS = ["mu_surface", "mu_pusher", "box_mass", "pusher_mass", "pusher_radius"]


def config(model: str, support: str, mode: str = "quasi_dynamic") -> dict:
    return {"task": {"name": "planar_push", "mode": mode, "support_friction": support},
            "contact_model": {"name": model}}


def simulate(model: str, support: str, true: dict[str, float], *, B: int, T: int,
             noise: float, seed: int, mode: str = "quasi_dynamic",
             normal: tuple[float, float] = (5.0, 25.0), tangential: float = 8.0,
             spread: float = 3.0, gap: float = 0.0) -> Dataset:
    """Trajectories of the planner's planar model at ``true`` parameters: the points start
    ``gap`` off the left face at a random spot (within 20 mm of its centre) and are pushed by
    random forces (normal in ``normal``, tangential up to ``tangential`` N, per step, plus a
    Gaussian ``spread`` N per point), with Gaussian state noise (``noise`` m on positions,
    10 x on the yaw in rad)."""
    return simulated_dataset(config(model, support, mode), true, trajectories=B, steps=T,
                             noise=noise, seed=seed, start_spread=0.02, gap=gap,
                             normal=normal, tangential=tangential, spread=spread)


def dense(d, n: int, m: int):
    dP, dA = np.zeros((n, n, d.p)), np.zeros((m, n, d.p))
    if d.dP is not None:
        np.add.at(dP, tuple(d.dP[:3]), d.dP[3])
    if d.dA is not None:
        np.add.at(dA, tuple(d.dA[:3]), d.dA[3])
    return dP, np.asarray(d.dq), dA, np.asarray(d.db)


# ----------------------------------------------------------------------------- the interface


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("support", ["ellipsoid", "corners"])
@pytest.mark.parametrize("model,mode,smoothing", [("point", "quasi_dynamic", 0.0),
                                                  ("fdlc", "quasi_dynamic", 0.0),
                                                  ("point", "dynamic", 1e-3),
                                                  ("fdlc", "dynamic", 1e-3)])
def test_parameter_derivatives_match_finite_differences_of_the_program(support, model, mode,
                                                                       smoothing, compiled):
    dyn = make_dynamics({"task": {"name": "planar_push", "mode": mode,
                                  "support_friction": support,
                                  "friction_smoothing": smoothing},
                         "contact_model": {"name": model, "n_points": 3}})
    task = dyn.task
    names = list(task.parameters())
    assert names == TASK_PARAMETERS + (["stiffness", "damping"] if model == "fdlc" else [])
    rng = np.random.default_rng(0)
    q = task.q0 + rng.normal(0, 2e-4, task.nq)
    q[2] = 0.3  # a turned box: the corner rows depend on the yaw
    v_prev = rng.normal(0, 0.01, task.nq) if mode == "dynamic" else np.zeros(task.nq)
    u = rng.normal(0, 5, task.nu)
    values = task.parameter_values()
    with use_compiled(compiled):
        _, data = task.program(q, v_prev, u)
        got = dense(task.parameter_derivatives(data, names), task.n, task.m)
        for j, name in enumerate(names):
            e = 1e-6 * values[name]
            plus = task.with_parameters({name: values[name] + e}).program(q, v_prev, u)[0]
            minus = task.with_parameters({name: values[name] - e}).program(q, v_prev, u)[0]
            fd = [(a - b) / (2 * e) for a, b in zip(
                (plus.dense()[0], plus.q, plus.dense()[1], plus.b),
                (minus.dense()[0], minus.q, minus.dense()[1], minus.b))]
            scale = max(np.abs(f).max() for f in fd)
            assert scale > 0, name  # every parameter enters the program
            for f, g in zip(fd, got):
                np.testing.assert_allclose(g[..., j], f, atol=1e-7 * scale, err_msg=name)


def test_undeclared_keys_are_refused_with_the_declared_ones_named():
    task = make_dynamics(config("fdlc", "ellipsoid")).task
    for key in ("box_side", "gravity"):
        with pytest.raises(InvalidInputError, match=f"unknown parameter '{key}' of task "
                           "'planar_push'.*differentiable: mu_surface, .*damping"):
            task.parameter(key)
    other = task.with_parameters({"box_mass": 2.0, "mu_surface": 0.5})
    assert other.f_max == pytest.approx(0.5 * 2.0 * 9.81)
    assert other.inertia == pytest.approx(2.0 * 0.09**2 / 6)


# ----------------------------------------------------------------------------- gradients


GRADIENT_CASES = [("fdlc", "ellipsoid", "quasi_dynamic", 1, 0.0),
                  ("point", "ellipsoid", "dynamic", 3, 0.0),
                  ("point", "corners", "quasi_dynamic", 1, 0.0),
                  ("fdlc", "corners", "quasi_dynamic", 2, 1e-5)]


@pytest.fixture(scope="module", params=GRADIENT_CASES,
                ids=lambda c: f"{c[0]}-{c[1]}-{c[2]}-K{c[3]}-kappa{c[4]:g}")
def gradient_case(request):
    model, support, mode, K, kappa = request.param
    ds = simulate(model, support, {}, B=3, T=5, noise=1e-5, seed=2, mode=mode, normal=(10.0, 25.0))
    names = list(make_dynamics(ds.config).task.parameters())
    problem = PredictionProblem(ds, names, multi_step=K, kappa=kappa)
    theta = problem.initial * np.random.default_rng(5).uniform(0.8, 1.2, len(names))
    return problem, theta, problem.evaluate(theta, jacobian=True, gradient=True)


def test_adjoint_gradient_matches_central_differences(gradient_case):
    problem, theta, ev = gradient_case
    assert ev.degenerate == 0  # the box slides every step: the KKT matrix is regular
    for j, name in enumerate(problem.names):
        e = 1e-5 * abs(theta[j])
        plus, minus = theta.copy(), theta.copy()
        plus[j] += e
        minus[j] -= e
        fd = (problem.evaluate(plus).cost - problem.evaluate(minus).cost) / (2 * e)
        assert ev.gradient[j] == pytest.approx(fd, rel=1e-6), name


def test_adjoint_gradient_equals_the_forward_jacobian_gradient(gradient_case):
    _, _, ev = gradient_case
    np.testing.assert_allclose(ev.gradient, ev.jacobian.T @ ev.residuals, rtol=1e-10)


# ----------------------------------------------------------------------------- recovery


@pytest.mark.parametrize("model,support,mode", [("point", "ellipsoid", "quasi_dynamic"),
                                                ("point", "corners", "dynamic"),
                                                ("fdlc", "ellipsoid", "quasi_dynamic"),
                                                ("fdlc", "corners", "quasi_dynamic")])
def test_recovers_every_parameter_within_2_percent(model, support, mode):
    names = TASK_PARAMETERS + (["stiffness", "damping"] if model == "fdlc" else [])
    true = {k: TRUE[k] for k in names}
    ds = simulate(model, support, true, B=6, T=8, noise=1e-6, seed=1, mode=mode)
    result = identify(ds, names)
    for name, value in zip(result.names, result.values):
        assert value == pytest.approx(true[name], rel=0.02), name
    # the box's own mass is determined apart from its friction (unlike the box-rotation
    # point pusher's): its inertia m v / h is comparable to the friction mu_s m g
    assert result.status == ["identified"] * len(names)
    assert result.after_one_step["weighted_rms"] < 0.01 * result.before_one_step["weighted_rms"]
    err = np.abs(result.values - np.array([true[n] for n in names]))
    assert np.all(err < 5 * result.standard_errors)


def test_a_box_that_never_slides_leaves_its_mass_and_friction_undetermined():
    """Gentle pushes (at most 2.6 N against the 5.7 N friction limit) from 1.5 mm off the
    face: the points cross free space, touch and slide along the face, the box stays.

    The residuals are weighted by the known noise (1e-6 m, 1e-5 rad): the default weights
    scale each group by its typical step, and the yaw's is noise alone here."""
    true = {k: TRUE[k] for k in TASK_PARAMETERS}
    ds = simulate("point", "ellipsoid", true, B=3, T=6, noise=1e-6, seed=4,
                  normal=(1.5, 2.5), tangential=1.2, spread=0.0, gap=0.0015)
    assert max(np.abs(t.states[:, :3]).max() for t in ds.trajectories) < 1e-4  # noise only
    weights = np.array([1e6, 1e6, 1e5, 1e6, 1e6])
    result = identify(ds, TASK_PARAMETERS, weights=weights)
    status = dict(zip(result.names, result.status))
    assert status == {"mu_surface": "not determined", "box_mass": "not determined",
                      "mu_pusher": "identified", "pusher_mass": "identified",
                      "pusher_radius": "identified"}
    got = result.identified
    for name in ("mu_pusher", "pusher_mass", "pusher_radius"):
        assert got[name] == pytest.approx(true[name], rel=0.02), name
    for name in ("mu_surface", "box_mass"):  # left where they started
        assert got[name] == pytest.approx(result.initial[result.names.index(name)], rel=1e-6)
    assert "do not depend on it" in result.reasons[result.names.index("mu_surface")]


# ----------------------------------------------------------------------------- files and CLI


def rollout_plan(model: str, u_point: list[float], steps: int, run_id: str):
    """A plan made by the planner's own planar step (a constant push), as `bilevel run`
    writes it."""
    from bilevel.validate import plan_from_arrays

    cm = {"name": model} if model == "point" else {"name": model, "n_points": 2}
    dyn = make_dynamics({"task": {"name": "planar_push"}, "contact_model": cm})
    u = np.tile(np.asarray(u_point, float), dyn.n_points)
    xs, fs = [dyn.x0], []
    for _ in range(steps):
        fs.append(dyn.contact_forces(xs[-1], u))
        xs.append(dyn.step(xs[-1], u))
    meta = {"model": model, "n_points": dyn.n_points, "mode": "quasi_dynamic",
            "goal": [0.02, 0.0, 0.0], "task_name": "planar_push",
            "layout": dyn.layout.to_dict(), "task": dyn.task.table.model_dump(),
            "contact_model": {"name": model, "n_points": dyn.n_points, "width": 0.005,
                              "stiffness": 1000.0, "damping": 10.0}}
    return plan_from_arrays(np.array(xs), np.tile(u, (steps, 1)), np.array(fs), meta,
                            run_id=run_id)


def test_planar_validate_trial_files_are_read_and_fitted(tmp_path):
    pytest.importorskip("mujoco")
    from bilevel.validate import validate, write_results_dir

    plans = [rollout_plan("point", [20.0, 3.0], 4, "point_a"),
             rollout_plan("fdlc", [10.0, 1.0], 4, "fdlc2_a")]
    results = write_results_dir(tmp_path / "results", plans)
    validate(results, trials=2, seed=3, figure=False)
    for plan in plans:
        path = results / "validation" / "trials" / (
            f"{plan.run_id}__admittance__{'point' if plan.n_points == 1 else 'flat'}.npz")
        ds = load_dataset(path)
        assert ds.config["task"]["name"] == "planar_push" and len(ds.trajectories) == 2
        with np.load(path) as z:
            k = [int(np.argmin(np.abs(z["time"] - t * 0.05))) for t in range(5)]
            yaw, pusher = np.radians(z["yaw_deg"][:, k]), z["pusher"][:, k]
            position, pad_yaw = z["position"][:, k], np.radians(z["pad_yaw_deg"][:, k])
        for i, traj in enumerate(ds.trajectories):
            assert traj.states.shape == (5, 3 + 2 * plan.n_points)
            np.testing.assert_allclose(traj.states[:, :2], position[i])
            np.testing.assert_allclose(traj.states[:, 2], yaw[i])
            assert position[i, -1, 0] > 0.01  # the box was pushed along +x
            points = traj.states[:, 3:].reshape(5, -1, 2)
            np.testing.assert_allclose(points.mean(axis=1), pusher[i], atol=1e-12)
            np.testing.assert_array_equal(traj.controls, plan.controls)
            if plan.n_points == 2:  # the points sit on the recorded (rigid, turning) pad
                link = points[:, 1] - points[:, 0]
                np.testing.assert_allclose(np.linalg.norm(link, axis=1), 0.005, rtol=1e-12)
                turned = np.arctan2(-link[:, 0], link[:, 1])
                np.testing.assert_allclose(turned, pad_yaw[i] - pad_yaw[i, 0], atol=1e-12)
                assert np.ptp(pad_yaw[i]) > 1e-4  # the pad did turn
        result = identify(ds, ["mu_surface", "pusher_mass"], max_iterations=5)
        assert result.after_one_step["weighted_rms"] < result.before_one_step["weighted_rms"]
        assert "box_position_rms_mm" in result.after_one_step
    # a planar trial file without the box centre cannot be read
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "position"}
    broken = path.with_name("broken.npz")
    np.savez(broken, **arrays)
    with pytest.raises(InvalidInputError, match="broken.npz:position: missing"):
        load_dataset(broken, plans=results)


def test_cli_identifies_planar_data_and_the_identified_config_runs_a_study(tmp_path, capsys):
    from bilevel.cli import main

    names = ["mu_surface", "box_mass", "pusher_mass"]
    ds = simulate("point", "ellipsoid", {k: TRUE[k] for k in names}, B=3, T=5, noise=1e-6,
                  seed=1)
    data = tmp_path / "data.npz"  # a user's log: states and controls, no meta
    np.savez(data, states=np.stack([t.states for t in ds.trajectories]),
             controls=np.stack([t.controls for t in ds.trajectories]))
    out = tmp_path / "ident"
    assert main(["identify", str(data), "--task", "planar_push", "--params", ",".join(names),
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "box centre" in printed and "box_mass" in printed
    doc = json.loads((out / "identify.json").read_text())
    assert doc["data"]["model"]["task"] == "planar_push"
    for name in names:
        assert doc["parameters"][name]["value"] == pytest.approx(TRUE[name], rel=0.02), name
        assert doc["parameters"][name]["status"] == "identified"
    assert (out / "identify.png").read_bytes()[:4] == b"\x89PNG"
    cfg = resolve(load(out / "identified.toml"))
    dyn = make_dynamics(cfg)
    assert dyn.task.name == "planar_push"
    assert dyn.task.parameter_values(names) == pytest.approx(
        {n: doc["parameters"][n]["value"] for n in names}, rel=1e-12)
    run = tmp_path / "replan"
    assert main(["run", str(out / "identified.toml"), "--out", str(run), "--no-figures",
                 "--set", "study.goals=[[0.01, 0.0, 0.0]]", "--set", "task.horizon=3",
                 "--set", "optimizer.max_iterations=2",
                 "--set", "optimizer.kappa_schedule=[1e-4]",
                 "--set", "optimizer.friction_smoothing_schedule=[0.0]",
                 "--set", "optimizer.goal_retries=0"]) == 0
    planned = load(run / "config.toml")
    assert planned["task"]["name"] == "planar_push"
    assert planned["task"]["box_mass"] == doc["parameters"]["box_mass"]["value"]
