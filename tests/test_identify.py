"""Parameter derivatives and `bilevel identify`: gradients, recovery, identifiability, I/O."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bilevel.config import load, resolve
from bilevel.dynamics import OptimizationDynamics, make_dynamics
from bilevel.errors import ConfigError, InvalidInputError
from bilevel.identify import (
    DataError,
    Dataset,
    PredictionProblem,
    Trajectory,
    identify,
    load_dataset,
    simulated_dataset,
)
from bilevel.sensitivity import use_compiled
from contact_models import FDLC

#: non-default "true" parameters of the synthetic data
TRUE = {"mu_surface": 0.8, "mu_pusher": 0.4, "pusher_mass": 8.0, "box_mass": 1.3,
        "pusher_radius": 0.0012, "stiffness": 1500.0, "damping": 6.0}


def simulate(model: str, true: dict[str, float], *, B: int, T: int, noise: float, seed: int,
             mode: str = "quasi_dynamic") -> Dataset:
    """Trajectories of the planner's own model at ``true`` parameters, pushed by random
    forces from a random spot of the face (within 7 mm of its centre), with Gaussian state
    noise (``noise`` m on positions, 10 x on the yaw in rad)."""
    return simulated_dataset({"task": {"mode": mode}, "contact_model": {"name": model}}, true,
                             trajectories=B, steps=T, noise=noise, seed=seed,
                             start_spread=0.007)


def test_simulated_data_are_seeded_rollouts_of_the_model_at_the_true_values():
    clean = simulate("point", {"mu_pusher": 0.4}, B=2, T=3, noise=0.0, seed=7)
    again = simulate("point", {"mu_pusher": 0.4}, B=2, T=3, noise=0.0, seed=7)
    other = simulate("point", {"mu_pusher": 0.4}, B=2, T=3, noise=0.0, seed=8)
    base = make_dynamics({"contact_model": {"name": "point"}})
    dyn = OptimizationDynamics(base.task.with_parameters({"mu_pusher": 0.4}), base.options)
    for tr, tr2, tr3 in zip(clean.trajectories, again.trajectories, other.trajectories):
        np.testing.assert_array_equal(tr.states, tr2.states)
        assert not np.array_equal(tr.controls, tr3.controls)
        for t, u in enumerate(tr.controls):  # without noise, every state is the model's step
            np.testing.assert_array_equal(tr.states[t + 1], dyn.step(tr.states[t], u))
    noisy = simulate("point", {"mu_pusher": 0.4}, B=2, T=3, noise=1e-6, seed=7)
    diff = noisy.trajectories[0].states - clean.trajectories[0].states
    assert 0 < np.max(np.abs(diff[:, 1:])) < 1e-5 < np.max(np.abs(diff[:, 0])) * 10


def dense(d, n: int, m: int):
    dP, dA = np.zeros((n, n, d.p)), np.zeros((m, n, d.p))
    if d.dP is not None:
        np.add.at(dP, tuple(d.dP[:3]), d.dP[3])
    if d.dA is not None:
        np.add.at(dA, tuple(d.dA[:3]), d.dA[3])
    return dP, np.asarray(d.dq), dA, np.asarray(d.db)


# ----------------------------------------------------------------------------- the interface


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("model,mode,smoothing", [("point", "quasi_dynamic", 0.0),
                                                  ("fdlc", "quasi_dynamic", 0.0),
                                                  ("fdlc", "dynamic", 1e-3)])
def test_parameter_derivatives_match_finite_differences_of_the_program(model, mode, smoothing,
                                                                       compiled):
    dyn = make_dynamics({"contact_model": {"name": model, "n_points": 3},
                         "task": {"mode": mode, "friction_smoothing": smoothing}})
    task = dyn.task
    names = list(task.parameters())
    expected = ["mu_surface", "mu_pusher", "box_mass", "pusher_mass", "pusher_radius"]
    assert names == expected + (["stiffness", "damping"] if model == "fdlc" else [])
    rng = np.random.default_rng(0)
    q = task.q0 + rng.normal(0, 2e-4, task.nq)
    q[0] = 0.2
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
                (*plus.dense()[:1], plus.q, plus.dense()[1], plus.b),
                (*minus.dense()[:1], minus.q, minus.dense()[1], minus.b))]
            scale = max(np.abs(f).max() for f in fd)
            assert scale > 0, name  # every parameter enters the program
            for f, g in zip(fd, got):
                np.testing.assert_allclose(g[..., j], f, atol=1e-7 * scale, err_msg=name)


def test_parameters_rebuild_the_task_and_bad_values_name_the_key():
    task = make_dynamics({"contact_model": {"name": "fdlc"}}).task
    other = task.with_parameters({"mu_surface": 0.7, "contact_model.stiffness": 250.0})
    assert other.parameter_values(["mu_surface", "stiffness"]) == {"mu_surface": 0.7,
                                                                  "stiffness": 250.0}
    assert other.params.friction_torque_limit == pytest.approx(0.7 * 9.81 * 0.02 / 2**0.5)
    assert task.parameter_values(["mu_surface"]) == {"mu_surface": 1.0}  # unchanged
    assert other.contact_model.damping == task.contact_model.damping
    with pytest.raises(ConfigError, match="task.box_mass"):
        task.with_parameters({"box_mass": -1.0})
    with pytest.raises(InvalidInputError, match="differentiable: mu_surface, .*damping"):
        task.parameter("gravity")
    point = make_dynamics({}).task
    with pytest.raises(InvalidInputError, match="unknown parameter 'stiffness'"):
        point.parameter("stiffness")


def test_a_model_that_changes_its_cones_must_supply_their_parameter_derivatives():
    class SoftCones(FDLC):
        def contact_cones(self, geometry, h, mu):
            return super().contact_cones(geometry, h, 0.9 * mu)

    task = make_dynamics({"contact_model": {"name": "fdlc"}}).task
    custom = type(task)(task.table, SoftCones())
    _, data = custom.program(custom.q0, np.zeros(custom.nq), np.ones(custom.nu))
    with pytest.raises(NotImplementedError, match="cone_mu_derivative"):
        custom.parameter_derivatives(data, ["mu_pusher"])
    with pytest.raises(NotImplementedError, match="cone_gap_derivative"):
        custom.parameter_derivatives(data, ["pusher_radius"])
    custom.parameter_derivatives(data, ["stiffness", "mu_surface"])  # unaffected ones work


# ----------------------------------------------------------------------------- gradients


GRADIENT_CASES = [("fdlc", "quasi_dynamic", 1, 0.0), ("fdlc", "dynamic", 3, 0.0),
                  ("point", "quasi_dynamic", 2, 1e-5)]


@pytest.fixture(scope="module", params=GRADIENT_CASES, ids=lambda c: f"{c[0]}-{c[1]}-K{c[2]}")
def gradient_case(request):
    model, mode, K, kappa = request.param
    ds = simulate(model, {}, B=3, T=5, noise=1e-5, seed=2, mode=mode)
    names = list(make_dynamics(ds.config).task.parameters())
    problem = PredictionProblem(ds, names, multi_step=K, kappa=kappa)
    theta = problem.initial * np.random.default_rng(5).uniform(0.8, 1.2, len(names))
    return problem, theta, problem.evaluate(theta, jacobian=True, gradient=True)


def test_adjoint_gradient_matches_central_differences(gradient_case):
    problem, theta, ev = gradient_case
    assert ev.degenerate == 0  # smooth steps: the KKT matrix is regular everywhere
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


def test_recovers_every_parameter_of_fdlc_data_within_2_percent():
    names = list(TRUE)
    ds = simulate("fdlc", TRUE, B=6, T=8, noise=1e-6, seed=1)
    result = identify(ds, names)
    for name, value in zip(result.names, result.values):
        assert value == pytest.approx(TRUE[name], rel=0.02), name
    assert result.status == ["identified"] * len(names)
    assert result.after_one_step["weighted_rms"] < 0.01 * result.before_one_step["weighted_rms"]
    # the standard errors are consistent with the errors actually made
    err = np.abs(result.values - np.array([TRUE[n] for n in names]))
    assert np.all(err < 5 * result.standard_errors + 1e-12)


def test_point_data_determine_only_the_product_of_box_mass_and_surface_friction():
    names = ["mu_surface", "mu_pusher", "pusher_mass", "box_mass", "pusher_radius"]
    true = {k: TRUE[k] for k in names}
    ds = simulate("point", true, B=6, T=8, noise=1e-6, seed=1)
    result = identify(ds, names)
    got = result.identified
    status = dict(zip(result.names, result.status))
    reasons = dict(zip(result.names, result.reasons))
    assert status["mu_surface"] == status["box_mass"] == "not determined"
    assert "box_mass" in reasons["mu_surface"] and "mu_surface" in reasons["box_mass"]
    assert got["mu_surface"] * got["box_mass"] == pytest.approx(0.8 * 1.3, rel=0.02)
    for name in ("mu_pusher", "pusher_mass", "pusher_radius"):
        assert status[name] == "identified"
        assert got[name] == pytest.approx(true[name], rel=0.02), name
    doc = result.to_dict()
    assert set(doc["identifiability"]["not_determined"]) == {"mu_surface", "box_mass"}
    assert doc["parameters"]["box_mass"]["standard_error"] is None


def free_space_pad(stretch: float, noise: float, B: int = 3, T: int = 6, seed: int = 4
                   ) -> Dataset:
    """FDLC points away from the box, pushed so that the link keeps its length (``stretch``
    beyond the rest length): the recorded pad moves rigidly and its spring never changes.
    Measurement noise is common to both points (one marker on the pad)."""
    cfg = {"task": {}, "contact_model": {"name": "fdlc"}}
    base = make_dynamics(cfg)
    dyn = OptimizationDynamics(base.task.with_parameters(
        {"pusher_mass": 8.0, "stiffness": 1500.0, "damping": 6.0}), base.options)
    k, L = 1500.0, dyn.contact_model.rest_length
    rng = np.random.default_rng(seed)
    trajectories = []
    for _ in range(B):
        x = np.array([0.0, -0.03, -(L + stretch) / 2, -0.03, (L + stretch) / 2])
        xs, us = [x], []
        for _ in range(T):
            common = rng.normal(0, 5, 2)
            n = (x[3:5] - x[1:3]) / np.linalg.norm(x[3:5] - x[1:3])
            balance = k * stretch * n  # cancels the spring force on each point
            u = np.concatenate([common - balance, common + balance])
            x = dyn.step(x, u)
            xs.append(x)
            us.append(u)
        X = np.array(xs)
        shift = rng.normal(0, noise, (X.shape[0], 2))
        X[:, 1:3] += shift
        X[:, 3:5] += shift
        trajectories.append(Trajectory(X, np.array(us)))
    return Dataset(trajectories, cfg)


def test_springs_that_never_move_leave_their_parameters_undetermined():
    names = ["pusher_mass", "stiffness", "damping"]
    rest = identify(free_space_pad(stretch=0.0, noise=1e-6), names)
    status = dict(zip(rest.names, rest.status))
    assert status == {"pusher_mass": "identified", "stiffness": "not determined",
                      "damping": "not determined"}
    assert rest.identified["pusher_mass"] == pytest.approx(8.0, rel=0.02)
    assert "do not depend on it" in rest.reasons[2]
    assert rest.identified["stiffness"] == pytest.approx(1000.0, rel=1e-6)  # where it started
    # a pre-stretched spring that keeps its length: its force gives k, nothing gives c
    # (structural identifiability: noise-free data)
    held = identify(free_space_pad(stretch=1e-3, noise=0.0), names)
    status = dict(zip(held.names, held.status))
    assert status == {"pusher_mass": "identified", "stiffness": "identified",
                      "damping": "not determined"}
    assert held.identified["stiffness"] == pytest.approx(1500.0, rel=0.02)
    assert held.identified["damping"] == pytest.approx(10.0, rel=1e-6)  # not moved


@pytest.mark.parametrize("options", [{"method": "lbfgsb", "max_iterations": 200},
                                     {"kappa": [1e-6, 0.0], "multi_step": 3}],
                         ids=["lbfgsb", "kappa-continuation-3-step"])
def test_other_outer_loops_recover_the_parameters(options):
    names = ["mu_surface", "mu_pusher", "pusher_mass", "stiffness"]
    true = {k: TRUE[k] for k in names}
    ds = simulate("fdlc", true, B=4, T=6, noise=1e-6, seed=3)
    result = identify(ds, names, **options)
    for name, value in zip(result.names, result.values):
        assert value == pytest.approx(true[name], rel=0.02), name
    assert len(result.stages) == len(options.get("kappa", [0.0]))


def test_a_value_on_a_zero_bound_is_judged_on_the_parameters_scale():
    from bilevel.identify import _at_bound

    # the MuJoCo fit of the FDLC damping: from 10 N s/m to 7.4e-11, i.e. on its bound 0
    assert _at_bound(7.4e-11, 0.0, math.inf, scale=10.0)
    assert not _at_bound(1e-6, 0.0, math.inf, scale=10.0)
    assert not _at_bound(7.4e-11, 0.0, math.inf, scale=1e-6)  # a radius of 1 um is not 0


def test_bounds_and_initial_values_are_respected():
    ds = simulate("fdlc", {"pusher_mass": 8.0}, B=2, T=4, noise=1e-6, seed=1)
    result = identify(ds, ["pusher_mass"], bounds={"pusher_mass": (9.0, 20.0)},
                      initial={"pusher_mass": 12.0})
    assert result.initial[0] == 12.0
    assert result.values[0] == pytest.approx(9.0)
    assert result.to_dict()["parameters"]["pusher_mass"]["at_bound"]
    assert result.status == ["at bound"] and "past its bound 9" in result.reasons[0]
    with pytest.raises(InvalidInputError, match="bounds.pusher_mass"):
        identify(ds, ["pusher_mass"], bounds={"pusher_mass": (1.0, 5.0)})
    evaluated = identify(ds, ["pusher_mass"], max_iterations=0)
    assert evaluated.values[0] == 10.0 and evaluated.iterations == 0


# ----------------------------------------------------------------------------- data and I/O


def _plain(path, ds: Dataset, **extra):
    meta = json.dumps({"task": ds.config["task"], "contact_model": ds.config["contact_model"]})
    arrays = {"states": np.stack([t.states for t in ds.trajectories]),
              "controls": np.stack([t.controls for t in ds.trajectories]),
              "meta": np.array(meta)}
    arrays.update(extra)
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    return path


def test_npz_and_csv_give_the_same_trajectories(tmp_path):
    ds = simulate("fdlc", {}, B=2, T=3, noise=0.0, seed=1)
    npz = load_dataset(_plain(tmp_path / "d.npz", ds))
    assert npz.config["contact_model"]["name"] == "fdlc"
    lines = ["trajectory," + ",".join(f"x{j}" for j in range(5)) + ","
             + ",".join(f"u{j}" for j in range(4))]
    for b, t in enumerate(ds.trajectories):
        for k, x in enumerate(t.states):
            u = t.controls[k] if k < t.horizon else [""] * 4
            lines.append(f"run{b}," + ",".join(repr(float(v)) for v in x) + ","
                         + ",".join(str(v) if v == "" else repr(float(v)) for v in u))
    (tmp_path / "d.csv").write_text("\n".join(lines) + "\n")
    csv_ds = load_dataset(tmp_path / "d.csv", config={"contact_model": {"name": "fdlc"}})
    for a, b in zip(npz.trajectories, csv_ds.trajectories):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.controls, b.controls)
    # one plain-NPZ trajectory, unbatched, also loads
    t = ds.trajectories[0]
    np.savez(tmp_path / "one.npz", states=t.states, controls=t.controls)
    assert len(load_dataset(tmp_path / "one.npz").trajectories) == 1


def test_bad_data_give_errors_naming_the_file_and_array(tmp_path):
    ds = simulate("fdlc", {}, B=1, T=3, noise=0.0, seed=1)
    S = np.stack([t.states for t in ds.trajectories])
    U = np.stack([t.controls for t in ds.trajectories])
    np.savez(tmp_path / "nocontrols.npz", states=S)
    with pytest.raises(DataError, match="nocontrols.npz:controls: missing"):
        load_dataset(tmp_path / "nocontrols.npz")
    np.savez(tmp_path / "short.npz", states=S, controls=U[:, :2])
    with pytest.raises(DataError, match=r"short.npz:controls: has shape \(1, 2, 4\)"):
        load_dataset(tmp_path / "short.npz")
    bad = S.copy()
    bad[0, 2, 1] = np.nan
    np.savez(tmp_path / "nan.npz", states=bad, controls=U)
    with pytest.raises(DataError, match=r"nan.npz:states: contains NaN .*\(0, 2, 1\)"):
        load_dataset(tmp_path / "nan.npz")
    # the model's state size (point: 3) disagrees with the data (5 columns)
    np.savez(tmp_path / "plain.npz", states=S, controls=U)
    wrong = load_dataset(tmp_path / "plain.npz")
    with pytest.raises(DataError, match=r"states: has shape \(4, 5\); .* needs \(T\+1, 3\)"):
        identify(wrong, ["pusher_mass"])
    (tmp_path / "cols.csv").write_text("x0,x2,u0\n1,2,3\n")
    with pytest.raises(DataError, match="cols.csv:header: x columns must be x0..x1 without gaps"):
        load_dataset(tmp_path / "cols.csv")
    (tmp_path / "text.csv").write_text("x0,u0\n1,oops\n2,\n")
    with pytest.raises(DataError, match="text.csv:u0: line 2: not a number"):
        load_dataset(tmp_path / "text.csv")
    with pytest.raises(DataError, match="data file not found"):
        load_dataset(tmp_path / "missing.npz")
    with pytest.raises(DataError, match="unknown data format '.txt'"):
        (tmp_path / "x.txt").write_text("")
        load_dataset(tmp_path / "x.txt")
    trial = tmp_path / "val" / "trials" / "fdlc2_goal5__admittance__flat.npz"
    trial.parent.mkdir(parents=True)
    np.savez(trial, time=np.zeros(3), yaw_deg=np.zeros((1, 3)), pusher=np.zeros((1, 3, 2)),
             meta=np.array(json.dumps({"run_id": "fdlc2_goal5"})))
    with pytest.raises(DataError, match="meta.run_id: the plan 'fdlc2_goal5' was not found"):
        load_dataset(trial)
    point = simulate("point", {}, B=1, T=2, noise=0.0, seed=1)
    with pytest.raises(DataError, match="fit one model at a time"):
        load_dataset([_plain(tmp_path / "a.npz", ds), _plain(tmp_path / "b.npz", point)])
    good = load_dataset(_plain(tmp_path / "a.npz", ds))
    with pytest.raises(InvalidInputError, match="params: unknown parameter 'gravity'"):
        identify(good, ["gravity"])
    with pytest.raises(InvalidInputError, match="params: listed twice: stiffness"):
        identify(good, ["stiffness", "contact_model.stiffness"])
    with pytest.raises(InvalidInputError, match="multi_step: K = 9 is longer"):
        identify(good, ["stiffness"], multi_step=9)


def test_outputs_and_the_identified_config_runs_a_study(tmp_path, capsys):
    from bilevel.cli import main

    names = ["mu_surface", "pusher_mass", "stiffness"]
    ds = simulate("fdlc", {k: TRUE[k] for k in names}, B=3, T=6, noise=1e-6, seed=1)
    data = _plain(tmp_path / "data.npz", ds)
    out = tmp_path / "ident"
    assert main(["identify", str(data), "--params", ",".join(names), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "one-step prediction error" in printed and "stiffness" in printed
    doc = json.loads((out / "identify.json").read_text())
    assert set(doc["parameters"]) == set(names)
    for name in names:
        row = doc["parameters"][name]
        assert row["value"] == pytest.approx(TRUE[name], rel=0.02)
        assert row["range_95"][0] < row["value"] < row["range_95"][1]
    assert doc["prediction_error"]["after"]["weighted_rms"] < \
        doc["prediction_error"]["before"]["weighted_rms"]
    assert doc["iterations"] >= 1 and doc["lower_level_solves"] > 0 and doc["wall_time_s"] > 0
    assert (out / "identify.png").stat().st_size > 0
    # identified.toml is a config `bilevel run` takes as it is
    cfg = resolve(load(out / "identified.toml"))
    dyn = make_dynamics(cfg)
    assert dyn.task.parameter_values(names) == pytest.approx(
        {n: doc["parameters"][n]["value"] for n in names}, rel=1e-12)
    assert cfg.study.contact_models == ["fdlc"]
    run = tmp_path / "replan"
    assert main(["run", str(out / "identified.toml"), "--out", str(run), "--no-figures",
                 "--set", "study.goals_deg=[5]", "--set", "task.horizon=3",
                 "--set", "optimizer.max_iterations=2",
                 "--set", "optimizer.kappa_schedule=[1e-4]",
                 "--set", "optimizer.friction_smoothing_schedule=[0.0]"]) == 0
    planned = load(run / "config.toml")
    assert planned["task"]["mu_surface"] == doc["parameters"]["mu_surface"]["value"]
    assert planned["contact_model"]["stiffness"] == doc["parameters"]["stiffness"]["value"]
    # bad input: one line, exit code 2
    capsys.readouterr()
    assert main(["identify", str(data), "--params", "gravity", "--out", str(out)]) == 2
    assert "unknown parameter 'gravity'" in capsys.readouterr().err
    assert main(["identify", str(data), "--params", "stiffness", "--kappa", "x"]) == 2


def test_validate_trial_files_are_read_and_fitted(tmp_path):
    pytest.importorskip("mujoco")
    from bilevel.validate import constant_push_plan, validate, write_results_dir

    plans = [constant_push_plan("point", 1, 10.0, horizon=4, forces=12.0, tangential=-4.0),
             constant_push_plan("fdlc", 2, 10.0, horizon=4, forces=6.0, tangential=-2.0)]
    results = write_results_dir(tmp_path / "results", plans)
    validate(results, trials=2, seed=3, figure=False)
    trials = sorted((results / "validation" / "trials").glob("*.npz"))
    for path, plan in zip(sorted(trials, key=lambda p: "point" not in p.name),
                          plans):
        ds = load_dataset(path)
        assert len(ds.trajectories) == 2
        with np.load(path) as z:
            k = [int(np.argmin(np.abs(z["time"] - t * 0.05))) for t in range(5)]
            yaw, pusher = np.radians(z["yaw_deg"][:, k]), z["pusher"][:, k]
            pad_yaw = np.radians(z["pad_yaw_deg"][:, k])
        for i, traj in enumerate(ds.trajectories):
            np.testing.assert_allclose(traj.states[:, 0], yaw[i])
            points = traj.states[:, 1:].reshape(5, -1, 2)
            np.testing.assert_allclose(points.mean(axis=1), pusher[i], atol=1e-12)
            np.testing.assert_array_equal(traj.controls, plan.controls)
            if plan.n_points == 2:  # the points sit on the recorded (rigid, turning) pad
                link = points[:, 1] - points[:, 0]
                np.testing.assert_allclose(np.linalg.norm(link, axis=1), 0.005, rtol=1e-12)
                turned = np.arctan2(-link[:, 0], link[:, 1])
                np.testing.assert_allclose(turned, pad_yaw[i] - pad_yaw[i, 0], atol=1e-12)
                assert np.ptp(pad_yaw[i]) > 1e-4  # the pad did turn
        result = identify(ds, ["pusher_mass", "pusher_radius"], max_iterations=5)
        assert result.after_one_step["weighted_rms"] <= result.before_one_step["weighted_rms"]
    # trials elsewhere: the plans are found through plans=
    moved = tmp_path / "elsewhere.npz"
    moved.write_bytes(trials[0].read_bytes())
    with pytest.raises(DataError, match="pass the results directory"):
        load_dataset(moved)
    assert len(load_dataset(moved, plans=results).trajectories) == 2
