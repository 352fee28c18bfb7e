"""The bilevel command end to end on a short study."""

import csv
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bilevel.cli import main
from bilevel.config import tomllib

BILEVEL = str(Path(sys.executable).with_name("bilevel"))  # the console script of this env

SHORT = """
[study]
name = "short"
goals_deg = [5.0]
contact_models = ["point", "fdlc"]
seed = 3

[task]
horizon = 6

[optimizer]
kappa_schedule = [1e-3, 1e-6]
friction_smoothing_schedule = [1e-3, 0.0]
max_iterations = 15
"""

FILES = ["config.toml", "summary.json", "summary.csv"]


@pytest.fixture(scope="module")
def short_config(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "short.toml"
    path.write_text(SHORT)
    return path


@pytest.fixture(scope="module")
def short_run(short_config, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert main(["run", str(short_config), "--out", str(out)]) == 0
    return out


def test_run_writes_every_file_and_they_parse(short_run):
    for name in FILES:
        assert (short_run / name).is_file(), name
    summary = json.loads((short_run / "summary.json").read_text())
    assert {"runs", "versions", "machine"} <= set(summary)
    ids = [r["id"] for r in summary["runs"]]
    assert ids == ["point_goal5", "fdlc2_goal5"]
    with open(short_run / "summary.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["id"] for r in rows] == ids
    for field in ("model", "n_points", "goal_deg", "final_error_deg", "control_effort",
                  "weighted_control_effort", "travel_distance", "goal_reached_step",
                  "zero_force_steps", "mode_switches", "iterations", "lower_level_solves",
                  "wall_time_s", "converged"):
        assert field in rows[0] and field in summary["runs"][0]
    resolved = tomllib.loads((short_run / "config.toml").read_text())
    assert resolved["task"]["horizon"] == 6 and resolved["study"]["seed"] == 3
    assert resolved["task"]["box_side"] == 0.02  # defaults filled in
    for run in summary["runs"]:
        data = np.load(short_run / "runs" / f"{run['id']}.npz")
        n = run["n_points"]
        assert data["states"].shape == (7, 1 + 2 * n)
        assert data["controls"].shape == (6, 2 * n)
        assert data["contact_forces"].shape == (6, n, 2)
        assert data["cost_history"].ndim == 1 and data["cost_history"].size >= 1
        meta = json.loads(str(data["meta"]))
        assert meta["model"] == run["model"] and meta["goal_deg"] == 5.0
        # the summary's metrics are those of the saved trajectory
        assert np.degrees(data["states"][-1, 0]) - 5.0 == pytest.approx(run["final_error_deg"])
        assert np.sum(data["controls"] ** 2) == pytest.approx(run["control_effort"])
    figures = sorted(p.name for p in (short_run / "figures").glob("*.png"))
    assert "control_effort.png" in figures and len(figures) >= 5


def test_same_config_and_seed_give_identical_numbers(short_config, short_run, tmp_path):
    assert main(["run", str(short_config), "--out", str(tmp_path), "--no-figures"]) == 0
    first = json.loads((short_run / "summary.json").read_text())["runs"]
    second = json.loads((tmp_path / "summary.json").read_text())["runs"]
    for a, b in zip(first, second, strict=True):
        a.pop("wall_time_s")
        b.pop("wall_time_s")
        assert a == b
    for run in first:
        x = np.load(short_run / "runs" / f"{run['id']}.npz")
        y = np.load(tmp_path / "runs" / f"{run['id']}.npz")
        np.testing.assert_array_equal(x["controls"], y["controls"])


def test_set_overrides_apply(short_config, tmp_path):
    code = main(["run", str(short_config), "--out", str(tmp_path), "--no-figures",
                 "--set", "study.contact_models=['fdlc']", "--set", "contact_model.n_points=3",
                 "--set", "study.goals_deg=[4]"])
    assert code == 0
    runs = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert [(r["id"], r["n_points"], r["goal_deg"]) for r in runs] == [("fdlc3_goal4", 3, 4.0)]
    resolved = tomllib.loads((tmp_path / "config.toml").read_text())
    assert resolved["contact_model"]["n_points"] == 3


def test_plot_redraws_from_saved_results(short_run, tmp_path):
    figures = tmp_path / "figs"
    assert main(["plot", str(short_run), "--out", str(figures)]) == 0
    drawn = sorted(p.name for p in figures.glob("*.png"))
    assert drawn == sorted(p.name for p in (short_run / "figures").glob("*.png"))
    for path in figures.glob("*.png"):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--set", "task.box_mass=-1"], "task.box_mass"),
        (["--set", "study.goals_deg=[]"], "study.goals_deg"),
        (["--set", "task.colour=1"], "task.colour: unknown key; allowed keys:"),
        (["--set", "nope.key=1"], "nope: unknown table"),
        (["--set", "contact_model.name=bogus"], "contact_model.name"),
        (["--set", "solver.name=bogus"], "solver.name"),
        (["--set", "optimizer.max_iterations=0"], "optimizer.max_iterations"),
        (["--set", "optimizer.bogus=0"], "optimizer.bogus"),
        (["--set", "novalue"], "--set"),
        (["missing.toml"], "file not found: missing.toml"),
    ],
)
def test_bad_configs_give_one_line_errors(args, needle, capsys, tmp_path):
    code = main(["run", *args, "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2
    assert needle in err
    assert err.count("\n") == 1 and err.startswith("bilevel: error:")
    assert not (tmp_path / "summary.json").exists()


def test_bad_toml_file(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[study\nname = 1")
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "not valid TOML" in capsys.readouterr().err


def test_list_names_builtins(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in ("point", "fdlc", "clarabel", "ilqr"):
        assert name in out
    assert "built-in" in out


def test_check_gradients_reports_small_errors(capsys):
    """Along a rollout that turns the box: seed 9's perturbed pushes turn the FDLC box by
    -4.3 deg in step 1, a step without a kink, where A and B carry the rotation."""
    args = ["check-gradients", "--steps", "3", "--set", "study.contact_models=['fdlc']",
            "--set", "study.seed=9"]
    assert main(args) == 0
    out = capsys.readouterr().out.strip().splitlines()
    rows = [re.match(r"\s+t=\s*(\d+) yaw=\s*(\S+) deg\s+A (\S+)\s+B (\S+)(\s+kink)?$", line)
            for line in out if line.lstrip().startswith("t=")]
    assert len(rows) == 3 and all(rows)
    yaw = [float(r[2]) for r in rows]
    errors = [max(float(r[3]), float(r[4])) for r in rows]
    kink = [r[5] is not None for r in rows]
    turning = [t for t in range(len(rows) - 1) if abs(yaw[t + 1] - yaw[t]) > 1.0 and not kink[t]]
    assert turning == [1], (yaw, kink)
    assert max(errors[t] for t in turning) < 1e-6  # measured: 3.9e-9
    worst = float(out[-1].split()[-1])
    assert out[-1].startswith("worst error at smooth steps")
    assert worst == pytest.approx(max(e for e, k in zip(errors, kink) if not k), rel=1e-2)
    assert worst < 1e-6


def test_a_run_killed_midway_leaves_no_summary(short_config, tmp_path):
    """Killed after the first run's file is written, while the second run is being solved.

    Serial in-process runs (``--workers 1``) write each run file when that run finishes; the
    first (point, converges in ~0.5 s) is quick and the second (fdlc with 6 points, ~3.5 s)
    is slow, so the kill lands between the two files.
    """
    out = tmp_path / "killed"
    out.mkdir()
    (out / "summary.json").write_text("{}")  # a stale summary must not survive
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "bilevel.cli", "run", str(short_config), "--out", str(out),
         "--workers", "1", "--overwrite",  # the stale summary is of an unknown configuration
         "--set", "study.goals_deg=[60]", "--set", "contact_model.n_points=6",
         "--set", "optimizer.max_iterations=200",
         "--set", "optimizer.kappa_schedule=[1e-3, 1e-5, 1e-7]",
         "--set", "optimizer.friction_smoothing_schedule=[1e-3, 1e-4, 0.0]"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    first = out / "runs" / "point_goal60.npz"
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not first.exists() and proc.poll() is None:
            time.sleep(0.02)
        assert first.exists(), "the first run file never appeared"
        assert proc.poll() is None, "the run finished before it could be killed"
    finally:
        proc.kill()
        proc.wait()
    assert not (out / "summary.json").exists()
    assert not (out / "summary.csv").exists()
    # the finished run's file is complete; the killed run left none, not even a temporary
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["point_goal60.npz"]
    with np.load(first) as data:
        assert data["states"].shape == (7, 3) and data["controls"].shape == (6, 2)
        assert np.all(np.isfinite(data["controls"]))
        assert json.loads(str(data["meta"]))["goal_deg"] == 60.0


def test_console_script_is_installed():
    result = subprocess.run([BILEVEL, "list"], capture_output=True, text=True)
    assert result.returncode == 0 and "fdlc" in result.stdout
    bad = subprocess.run([BILEVEL, "run", "--set", "task.time_step=0"], capture_output=True,
                         text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr


def test_resume_reuses_finished_runs(short_config, tmp_path):
    out = tmp_path / "resumed"
    args = ["run", str(short_config), "--out", str(out), "--no-figures", "--resume",
            "--workers", "1", "--set", "study.goals_deg=[4]"]
    assert main(args) == 0
    first = json.loads((out / "summary.json").read_text())["runs"]
    stored = sorted((out / "runs").glob("*.npz"))  # the run files are the resume store
    assert len(stored) == len(first) == 2
    mtimes = [p.stat().st_mtime_ns for p in stored]
    (out / "summary.json").unlink()  # as if the first invocation had been interrupted
    assert main(args) == 0
    second = json.loads((out / "summary.json").read_text())
    # loaded, not recomputed: even the measured wall times are the stored ones
    assert second["runs"] == first
    assert second["reused_runs"] == [r["id"] for r in first]
    assert [p.stat().st_mtime_ns for p in sorted((out / "runs").glob("*.npz"))] == mtimes
