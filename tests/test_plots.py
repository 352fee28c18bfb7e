"""Tests of bilevel.plots: the study figures drawn from a synthetic results directory."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from bilevel.errors import InvalidInputError
from bilevel.plots import (
    GOAL_TOLERANCE_DEG,
    cumulative_travel,
    goal_reached_step,
    load_study,
    plot_study,
    pusher_centre,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
H, SIDE, RADIUS, WIDTH = 0.05, 0.02, 0.001, 0.005


def _run_id(model: str, n: int, goal: float) -> str:
    return f"{model}{'' if model == 'point' else n}_goal{goal:g}"


def _synthetic_run(model: str, n: int, goal: float, T: int, reach: bool) -> dict:
    """A hand-made run: the yaw ramps to the goal at step T-1 (or to 90 % of it)."""
    k = np.arange(T + 1)
    frac = np.minimum(1.0, k / (T - 1)) * (1.0 if reach else 0.9)
    theta = np.radians(goal) * frac
    offsets = np.linspace(-WIDTH / 2, WIDTH / 2, n) if n > 1 else np.zeros(1)
    x = -(SIDE / 2 + RADIUS) + 0.001 * k
    states = np.zeros((T + 1, 1 + 2 * n))
    states[:, 0] = theta
    for p in range(n):
        states[:, 1 + 2 * p] = x
        states[:, 2 + 2 * p] = offsets[p] + 0.0005 * k
    controls = np.tile(np.linspace(10.0, 2.0, T)[:, None], (1, 2 * n))
    controls[:, 1::2] *= 0.1
    forces = np.zeros((T, n, 2))
    forces[:, :, 0] = np.linspace(5.0, 1.0, T)[:, None] * (1 + np.arange(n))[None, :]
    forces[:, :, 1] = 0.2
    run_id = _run_id(model, n, goal)
    meta = dict(id=run_id, model=model, n_points=n, goal_deg=goal, mode="quasi_dynamic",
                time_step=H, box_side=SIDE, pusher_radius=RADIUS, mu_pusher=0.5)
    centre = states[:, 1 : 1 + 2 * n].reshape(T + 1, n, 2).mean(axis=1)
    row = dict(
        id=run_id, model=model, n_points=n, goal_deg=goal,
        final_error_deg=float(abs(np.degrees(theta[-1]) - goal)),
        control_effort=float(np.sum(controls**2)),
        weighted_control_effort=float(1e-4 * np.sum(controls**2)),
        travel_distance=float(np.sum(np.linalg.norm(np.diff(centre, axis=0), axis=1))),
        goal_reached_step=T - 1 if reach else -1, zero_force_steps=0, mode_switches=0,
        iterations=3, lower_level_solves=40, wall_time_s=0.1, converged=reach,
    )
    arrays = dict(states=states, controls=controls, contact_forces=forces,
                  cost_history=np.array([3.0, 2.0, 1.0]), meta=np.array(json.dumps(meta)))
    return {"row": row, "arrays": arrays}


def make_results(root: Path, models: Sequence[tuple[str, int]] = (("point", 1), ("fdlc", 2)),
                 goals: Sequence[float] = (10.0, 20.0), T: int = 5) -> Path:
    """Write a results directory with one run per model and goal (point misses goal 20)."""
    (root / "runs").mkdir(parents=True)
    rows = []
    for model, n in models:
        for g in goals:
            run = _synthetic_run(model, n, g, T, reach=not (model == "point" and g == 20.0))
            np.savez(root / "runs" / f"{run['row']['id']}.npz", **run["arrays"])
            rows.append(run["row"])
    summary = {"runs": rows, "versions": {"numpy": np.__version__}, "machine": {"cpu": "x"}}
    (root / "summary.json").write_text(json.dumps(summary))
    return root


@pytest.fixture
def results(tmp_path: Path) -> Path:
    return make_results(tmp_path / "results")


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def _check_png(path: Path) -> None:
    from matplotlib.image import imread
    from PIL import Image

    assert path.read_bytes()[:8] == PNG_SIGNATURE, path
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.format == "PNG"
        assert im.size[0] > 100 and im.size[1] > 100
    img = imread(path)
    assert img.ndim == 3 and img.shape[0] > 0 and img.shape[1] > 0
    assert np.ptp(img[..., :3]) > 0  # not a blank canvas


# --------------------------------------------------------------------------- numeric helpers
def test_cumulative_travel_on_a_hand_made_path():
    path = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(cumulative_travel(path), [0.0, 5.0, 5.0, 9.0, 12.0])
    np.testing.assert_allclose(cumulative_travel(np.array([[1.0, 2.0]])), [0.0])


def test_cumulative_travel_rejects_bad_shapes():
    with pytest.raises(InvalidInputError, match="path"):
        cumulative_travel(np.array([1.0, 2.0, 3.0]))
    with pytest.raises(InvalidInputError, match="NaN"):
        cumulative_travel(np.array([[0.0, 0.0], [np.nan, 1.0]]))


def test_pusher_centre_is_the_mean_of_the_points():
    states = np.array([[0.1, 1.0, 2.0, 3.0, 6.0, 9.0, 9.0],   # trailing column: velocity
                       [0.2, -1.0, 0.0, 1.0, 2.0, 9.0, 9.0]])
    np.testing.assert_allclose(pusher_centre(states, 2), [[2.0, 4.0], [0.0, 1.0]])
    np.testing.assert_allclose(pusher_centre(states[:, :3], 1), [[1.0, 2.0], [-1.0, 0.0]])


def test_goal_reached_step_is_the_first_step_within_tolerance():
    yaw = np.radians([0.0, 5.0, 9.4, 9.6, 10.2, 9.0])
    assert goal_reached_step(yaw, 10.0) == 3              # 9.6 is within 0.5, 9.4 is not
    assert goal_reached_step(yaw, 10.0, tol_deg=0.7) == 2
    assert goal_reached_step(yaw, 10.0, tol_deg=0.3) == 4
    assert goal_reached_step(yaw, 5.0) == 1               # first reached, later left
    assert goal_reached_step(yaw, 20.0) == -1
    assert goal_reached_step(np.radians([30.0]), 30.0) == 0
    assert GOAL_TOLERANCE_DEG == 0.5


def test_load_study_exposes_models_goals_and_metrics(results: Path):
    study = load_study(results)
    assert [s.label for s in study.series] == ["point", "fdlc (N=2)"]
    assert study.series[0].color != study.series[1].color
    assert study.goals == (10.0, 20.0)
    assert len(study.runs) == 4
    by_id = {r.id: r for r in study.runs}
    assert by_id["fdlc2_goal10"].reached_step == 4
    assert by_id["point_goal20"].reached_step == -1   # only 90 % of the goal
    run = by_id["fdlc2_goal20"]
    centre = run.points.mean(axis=1)
    expected = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(centre, axis=0).T))])
    np.testing.assert_allclose(run.travel, expected)
    assert run.travel[-1] == pytest.approx(run.row["travel_distance"])
    np.testing.assert_allclose(run.state_times, np.arange(6) * H)
    assert run.yaw_deg[-1] == pytest.approx(20.0)
    assert run.control_effort == pytest.approx(run.row["control_effort"])


# --------------------------------------------------------------------------- figures
def test_plot_study_writes_every_expected_file(results: Path, tmp_path: Path):
    out = tmp_path / "figs"
    written = plot_study(results, out)
    ids = ["point_goal10", "point_goal20", "fdlc2_goal10", "fdlc2_goal20"]
    expected = {"control_inputs.png", "control_effort.png", "travel_distance.png",
                "yaw_and_force.png", "force_distribution.png"}
    expected |= {f"snapshots_{i}.png" for i in ids} | {f"snapshots_{i}.gif" for i in ids}
    assert [p.parent for p in written] == [out] * len(written)
    assert {p.name for p in written} == expected
    assert {p.name for p in out.iterdir()} == expected      # no temporary files left
    for p in written:
        if p.suffix == ".png":
            _check_png(p)
    from PIL import Image

    with Image.open(out / "snapshots_fdlc2_goal20.gif") as im:
        assert im.format == "GIF"
        assert im.n_frames == 6                              # T + 1 states
    assert not (results / "figures").exists()


def test_blitted_animation_frames_equal_full_redraws(results: Path):
    """The GIF redraws only the moving artists over a saved background: every frame must
    be the full redraw's, pixel for pixel (a missing or misordered artist changes pixels)."""
    from bilevel.plots import _gif_frames

    study = load_study(results)
    for run in study.runs:
        blitted = _gif_frames(study, run, 80)
        full = _gif_frames(study, run, 80, blit=False)
        assert len(blitted) == len(full) == run.horizon + 1
        for a, b in zip(blitted, full):
            np.testing.assert_array_equal(a, b)
        assert not np.array_equal(blitted[0], blitted[-1])  # the scene does move


def test_figures_drawn_by_workers_are_the_same_files(results: Path, tmp_path: Path):
    from bilevel.executors import LocalExecutor

    serial = plot_study(results, tmp_path / "serial")
    with LocalExecutor(2) as executor:
        parallel = plot_study(results, tmp_path / "parallel", executor=executor)
    assert [p.name for p in parallel] == [p.name for p in serial]   # the same order
    assert {p.parent for p in parallel} == {tmp_path / "parallel"}
    for a, b in zip(serial, parallel):
        assert a.read_bytes() == b.read_bytes(), a.name


def test_default_out_dir_and_png_only(results: Path):
    written = plot_study(results, animate=False)
    assert {p.parent for p in written} == {results / "figures"}
    assert all(p.suffix == ".png" for p in written)
    assert len(written) == 5 + 4


def test_any_models_and_goals(tmp_path: Path):
    only_fdlc4 = make_results(tmp_path / "a", models=[("fdlc", 4)], goals=[30.0], T=7)
    names = {p.name for p in plot_study(only_fdlc4, animate=False)}
    assert names == {"control_inputs.png", "control_effort.png", "travel_distance.png",
                     "yaw_and_force.png", "force_distribution.png",
                     "snapshots_fdlc4_goal30.png"}
    only_point = make_results(tmp_path / "b", models=[("point", 1)], goals=[10.0, 40.0])
    names = {p.name for p in plot_study(only_point, animate=False)}
    assert "force_distribution.png" not in names               # no multi-point model
    assert "control_effort.png" in names
    three = make_results(tmp_path / "c", models=[("point", 1), ("fdlc", 2), ("fdlc", 4),
                                                 ("mylines", 3)], goals=[10.0])
    study = load_study(three)
    assert [s.label for s in study.series] == ["point", "fdlc (N=2)", "fdlc (N=4)",
                                               "mylines (N=3)"]
    assert len({s.color for s in study.series}) == 4
    for p in plot_study(three, animate=False):
        _check_png(p)


def test_figure_contents(results: Path):
    """Panels per model and goal, one line per force component, yaw drawn in degrees."""
    from bilevel import plots

    study = load_study(results)
    fig = plots._control_inputs_figure(study, 80)
    axes = fig.get_axes()
    assert len(axes) == 2 * 2
    # row (a) point: u_x1, u_y1; row (b) fdlc: 4 components (stairs are patches)
    n_stairs = [sum(1 for a in ax.patches if a.get_label().startswith("$u_"))
                for ax in axes]
    assert n_stairs == [2, 2, 4, 4]

    fig = plots._yaw_and_force_figure(study, 80)
    yaw_ax = fig.get_axes()[1]                                 # row (a), goal 20
    yaw_lines = {ln.get_label(): ln for ln in yaw_ax.get_lines()}
    fdlc_yaw = yaw_lines["$\\theta$ fdlc (N=2)"].get_ydata()
    assert fdlc_yaw[-1] == pytest.approx(20.0)                 # degrees, not radians
    assert yaw_lines["$\\theta$ point"].get_ydata()[-1] == pytest.approx(18.0)

    fig = plots._travel_distance_figure(study, 80)
    ax20 = fig.get_axes()[1]
    dots = [ln for ln in ax20.get_lines() if ln.get_marker() == "o"]
    assert len(dots) == 1                                      # point never reaches 20
    run = {r.id: r for r in study.runs}["fdlc2_goal20"]
    assert dots[0].get_xdata()[0] == pytest.approx(4 * H)
    assert dots[0].get_ydata()[0] == pytest.approx(run.travel[4] * 1e3)


# --------------------------------------------------------------------------- bad input
def test_missing_run_file_names_it_and_writes_nothing(results: Path):
    (results / "runs" / "fdlc2_goal20.npz").unlink()
    before = _tree(results)
    with pytest.raises(InvalidInputError, match="fdlc2_goal20.npz") as info:
        plot_study(results)
    assert isinstance(info.value, ValueError)
    assert "not found" in str(info.value)
    assert _tree(results) == before
    assert not (results / "figures").exists()


def test_corrupt_run_file_names_it_and_writes_nothing(results: Path, tmp_path: Path):
    (results / "runs" / "point_goal10.npz").write_bytes(b"PK\x03\x04 this is not a zip")
    out = tmp_path / "out"
    with pytest.raises(InvalidInputError, match="point_goal10.npz"):
        plot_study(results, out)
    assert not out.exists()


def test_missing_summary_names_it(tmp_path: Path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InvalidInputError, match="summary.json"):
        plot_study(tmp_path / "empty")
    assert list((tmp_path / "empty").iterdir()) == []
    (tmp_path / "empty" / "summary.json").write_text("{not json")
    with pytest.raises(InvalidInputError, match="summary.json.*JSON"):
        plot_study(tmp_path / "empty")
    (tmp_path / "empty" / "summary.json").write_text(json.dumps({"runs": []}))
    with pytest.raises(InvalidInputError, match="runs"):
        plot_study(tmp_path / "empty")


@pytest.mark.parametrize("damage, field", [
    (lambda a: a.update(controls=a["controls"][:, :1]), "controls"),
    (lambda a: a.update(states=a["states"][:-1]), "states"),
    (lambda a: a.update(contact_forces=a["contact_forces"][:, :, :1]), "contact_forces"),
    (lambda a: a["states"].__setitem__((2, 0), np.nan), "states"),
    (lambda a: a.pop("contact_forces"), "contact_forces"),
    (lambda a: a.update(meta=np.array("{bad json")), "meta"),
    (lambda a: a.update(meta=np.array(json.dumps({"model": "fdlc", "n_points": 2,
                                                  "goal_deg": 99.0, "time_step": H,
                                                  "box_side": SIDE, "pusher_radius": 0.0}))),
     "meta"),
])
def test_malformed_run_file_names_file_and_field(results: Path, damage, field):
    path = results / "runs" / "fdlc2_goal10.npz"
    with np.load(path) as npz:
        arrays = {k: npz[k].copy() for k in npz.files}
    damage(arrays)
    np.savez(path, **arrays)
    with pytest.raises(InvalidInputError, match=f"fdlc2_goal10.npz:{field}"):
        plot_study(results)
    assert not (results / "figures").exists()


def test_unsafe_or_duplicate_ids_are_rejected(results: Path):
    summary = json.loads((results / "summary.json").read_text())
    summary["runs"][0]["id"] = "../escape"
    (results / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(InvalidInputError, match=r"runs\[0\]\.id"):
        load_study(results)
    summary["runs"][0]["id"] = summary["runs"][1]["id"]
    (results / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(InvalidInputError, match="duplicate"):
        load_study(results)


def test_nested_task_meta_is_accepted(results: Path):
    """meta may carry time_step/box_side/pusher_radius in a nested 'task' object."""
    path = results / "runs" / "point_goal10.npz"
    with np.load(path) as npz:
        arrays = {k: npz[k].copy() for k in npz.files}
    meta = json.loads(str(arrays["meta"]))
    meta["task"] = {k: meta.pop(k) for k in ("time_step", "box_side", "pusher_radius")}
    meta["task"]["time_step"] = 0.1
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(path, **arrays)
    run = {r.id: r for r in load_study(results).runs}["point_goal10"]
    assert run.time_step == 0.1


def test_dynamic_mode_states_and_effort_fallback(results: Path):
    """'dynamic' runs append velocities; a row without control_effort falls back to u'u."""
    path = results / "runs" / "fdlc2_goal10.npz"
    with np.load(path) as npz:
        arrays = {k: npz[k].copy() for k in npz.files}
    meta = json.loads(str(arrays["meta"]))
    meta["mode"] = "dynamic"
    q = arrays["states"]
    arrays["states"] = np.hstack([q, np.full_like(q, 123.0)])  # velocities: not positions
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(path, **arrays)
    summary = json.loads((results / "summary.json").read_text())
    summary["runs"][2].pop("control_effort")
    (results / "summary.json").write_text(json.dumps(summary))
    run = {r.id: r for r in load_study(results).runs}["fdlc2_goal10"]
    assert run.travel[-1] == pytest.approx(summary["runs"][2]["travel_distance"])
    assert run.control_effort == pytest.approx(np.sum(arrays["controls"] ** 2))
    assert len(plot_study(results, animate=False)) == 5 + 4
    meta["mode"] = "quasi_dynamic"                            # now the shape is wrong
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(path, **arrays)
    with pytest.raises(InvalidInputError, match="fdlc2_goal10.npz:states"):
        load_study(results)


def test_two_runs_of_one_model_and_goal_warn_and_still_plot(results: Path):
    src = results / "runs" / "fdlc2_goal10.npz"
    with np.load(src) as npz:
        arrays = {k: npz[k].copy() for k in npz.files}
    meta = json.loads(str(arrays["meta"]))
    meta["id"] = "fdlc2_goal10_seed1"
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(results / "runs" / "fdlc2_goal10_seed1.npz", **arrays)
    summary = json.loads((results / "summary.json").read_text())
    summary["runs"].append({**summary["runs"][2], "id": "fdlc2_goal10_seed1"})
    (results / "summary.json").write_text(json.dumps(summary))
    with pytest.warns(UserWarning, match="fdlc2_goal10_seed1"):
        names = {p.name for p in plot_study(results, animate=False)}
    assert "snapshots_fdlc2_goal10_seed1.png" in names


# --------------------------------------------------------------------------- atomic writes
def test_interrupted_save_keeps_the_old_file_and_leaves_no_temp(tmp_path: Path, monkeypatch):
    from matplotlib.figure import Figure

    from bilevel import plots

    target = tmp_path / "control_inputs.png"
    target.write_bytes(b"old")

    def broken_savefig(self, fh, **kw):
        fh.write(PNG_SIGNATURE + b"half a png")
        raise KeyboardInterrupt

    fig = plots._new_figure(2, 2, 50)
    monkeypatch.setattr(Figure, "savefig", broken_savefig)
    with pytest.raises(KeyboardInterrupt):
        plots._save_png(fig, target, 50)
    assert target.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["control_inputs.png"]


def test_import_is_cheap():
    code = ("import sys, bilevel.plots; "
            "print(any(m == 'matplotlib' or m.startswith('matplotlib.') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


def test_contact_artefact_figure_from_rows_that_carry_the_artefact(tmp_path: Path):
    """Drawn only for runs whose summary row has ``artefact_impulse``; its bars are the
    run file's total normal impulse h sum f_n, split by the row's artefact impulse."""
    from bilevel.plots import artefact_impulses

    root = make_results(tmp_path / "r")
    assert "contact_artefact.png" not in {p.name for p in plot_study(root, animate=False)}
    summary = json.loads((root / "summary.json").read_text())
    for i, row in enumerate(summary["runs"]):
        row["artefact_impulse"] = 0.01 * (i + 1)
    (root / "summary.json").write_text(json.dumps(summary))
    names = {p.name for p in plot_study(root, tmp_path / "f", animate=False)}
    assert "contact_artefact.png" in names
    _check_png(tmp_path / "f" / "contact_artefact.png")
    study = load_study(root)
    for s in study.series:
        total, artefact = artefact_impulses(study, s)
        for j, g in enumerate(study.goals):
            run = study.run(s, g)
            assert total[j] == pytest.approx(H * run.contact_forces[..., 0].sum())
            assert artefact[j] == run.row["artefact_impulse"]
