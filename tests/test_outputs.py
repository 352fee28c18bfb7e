"""Output rules (issue 14): one writer per directory, one study per directory, no stale or
overwritten files, unambiguous ids, resume whatever the first invocation's options, progress
in logs. Real runs use a tiny study (one goal, horizon 3, a few iterations: ~0.1 s each)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bilevel.cli import main
from bilevel.executors import ResultStore, Task, run_tasks
from bilevel.io import LOCK_NAME, DirectoryInUseError, DirectoryLock, lock_holder
from bilevel.study import check_results, config_hash

TINY = """
[study]
name = "tiny"
goals_deg = [5.0]
contact_models = ["point"]

[task]
horizon = 3

[optimizer]
kappa_schedule = [1e-3]
friction_smoothing_schedule = [0.0]
max_iterations = 3
"""

#: a study that runs for minutes: the first writer of the two-process test
LONG = ["--set", "task.horizon=26", "--set", "optimizer.max_iterations=200",
        "--set", "optimizer.kappa_schedule=[1e-3, 1e-5, 1e-7]",
        "--set", "optimizer.friction_smoothing_schedule=[1e-3, 1e-4, 0.0]",
        "--set", "study.contact_models=['fdlc']"]


@pytest.fixture
def tiny(tmp_path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return path


def _run(tiny: Path, out: Path, *extra: str) -> int:
    return main(["run", str(tiny), "--out", str(out), "--no-figures", *extra])


def _error(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines()
             if line.startswith(("bilevel: error:", "bilevel validate: error:"))]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ----------------------------------------------------------------------------- one writer


def _wait_for(path: Path, proc: subprocess.Popen, seconds: float = 120.0) -> None:
    deadline = time.time() + seconds
    while time.time() < deadline and not path.exists():
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    assert path.exists(), f"{path} did not appear"


def test_two_writers_in_two_processes(tiny, tmp_path):
    out = tmp_path / "shared"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    first = subprocess.Popen([sys.executable, "-m", "bilevel.cli", "run", str(tiny), "--out",
                              str(out), *LONG], env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(out / "config.toml", first)  # written under the lock
        owner = json.loads((out / LOCK_NAME).read_text())
        assert owner["pid"] == first.pid and owner["command"] == "bilevel run"
        second = subprocess.run([sys.executable, "-m", "bilevel.cli", "run", str(tiny), "--out",
                                 str(out), "--no-figures"], env=env, capture_output=True,
                                text=True, timeout=120)
        assert second.returncode == 2, second.stderr
        assert f"is in use by bilevel run (pid {first.pid}" in second.stderr
        assert second.stderr.count("\n") == 1
        assert first.poll() is None  # the second one left the first alone
        # the first writer's files, untouched: its config, no summary yet
        assert "max_iterations = 200" in (out / "config.toml").read_text()
        assert not (out / "summary.json").exists()
        # plot and validate refuse a directory that is being written
        plot = subprocess.run([sys.executable, "-m", "bilevel.cli", "plot", str(out)],
                              env=env, capture_output=True, text=True, timeout=120)
        assert plot.returncode == 2 and f"pid {first.pid}" in plot.stderr
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    # a killed writer leaves its lock file, but not its lock: the next run takes over
    assert (out / LOCK_NAME).exists() and lock_holder(out) is None
    assert _run(tiny, out, "--overwrite") == 0
    assert not (out / LOCK_NAME).exists()
    assert check_results(out) == config_hash(_tiny_config(tiny))


def _tiny_config(tiny: Path):
    from bilevel.config import load

    return load(tiny)


def test_lock_is_exclusive_and_released(tmp_path):
    with DirectoryLock(tmp_path / "d", "first"):
        with pytest.raises(DirectoryInUseError, match=rf"in use by first \(pid {os.getpid()}"):
            DirectoryLock(tmp_path / "d", "second").acquire()
        assert lock_holder(tmp_path / "d")["command"] == "first"
    assert not (tmp_path / "d" / LOCK_NAME).exists()
    with DirectoryLock(tmp_path / "d", "third"):  # free again
        pass


# ----------------------------------------------------------------------------- one study


def test_run_files_and_summary_carry_the_config_hash(tiny, tmp_path):
    out = tmp_path / "r"
    assert _run(tiny, out) == 0
    digest = config_hash(_tiny_config(tiny))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config_hash"] == digest
    assert (out / "summary.csv").read_text().splitlines()[1].endswith(digest)
    with np.load(out / "runs" / "point_goal5.npz") as npz:
        meta = json.loads(str(npz["meta"]))
    assert meta["config_hash"] == digest and meta["row"] == summary["runs"][0]
    assert check_results(out) == digest


def test_plot_and_validate_refuse_a_mixture(tiny, tmp_path, capsys):
    one, other = tmp_path / "one", tmp_path / "other"
    assert _run(tiny, one) == 0
    assert _run(tiny, other, "--set", "cost.control_weight=1e-3") == 0
    # the other study's run file under the same id: a mixture
    shutil.copy(other / "runs" / "point_goal5.npz", one / "runs" / "point_goal5.npz")
    for command in (["plot", str(one)], ["validate", str(one), "--trials", "1", "--quiet"]):
        assert main(command) == 2
        assert "mixes the results of different configurations" in _error(capsys)
    assert not (one / "figures").exists()
    # a run file no summary lists is refused too
    shutil.copy(other / "summary.json", one / "summary.json")
    shutil.copy(other / "summary.csv", one / "summary.csv")
    shutil.copy(other / "config.toml", one / "config.toml")
    (one / "runs" / "point_goal7.npz").write_bytes(b"")
    assert main(["plot", str(one)]) == 2
    assert "point_goal7.npz: is not listed in summary.json" in _error(capsys)


def test_other_results_are_never_overwritten_without_asking(tiny, tmp_path, capsys):
    out = tmp_path / "r"
    assert _run(tiny, out) == 0
    before = (out / "config.toml").read_text()
    assert _run(tiny, out, "--set", "task.horizon=4") == 2
    message = _error(capsys)
    assert "holds the results of another configuration" in message and "--overwrite" in message
    assert (out / "config.toml").read_text() == before
    # --dry-run applies the same rules and writes nothing
    assert main(["run", str(tiny), "--out", str(out), "--dry-run",
                 "--set", "task.horizon=4"]) == 2
    capsys.readouterr()
    # with --overwrite the previous study's files go, the user's own file stays
    (out / "figures").mkdir()
    (out / "figures" / "old.png").write_bytes(b"png")
    (out / "validation").mkdir()
    (out / "validation" / "validation.json").write_text("{}")
    (out / "notes.txt").write_text("mine")
    assert _run(tiny, out, "--set", "task.horizon=4", "--set", "study.goals_deg=[6]",
                "--overwrite") == 0
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["point_goal6.npz"]
    assert not (out / "figures").exists() and not (out / "validation").exists()
    assert (out / "notes.txt").read_text() == "mine"
    assert check_results(out) is not None


def test_a_directory_without_results_is_refused(tiny, tmp_path, capsys):
    out = tmp_path / "project"
    out.mkdir()
    (out / "config.toml.bak").write_text("x")
    assert _run(tiny, out, "--overwrite") == 2
    assert "holds no bilevel results" in _error(capsys)
    assert sorted(p.name for p in out.iterdir()) == ["config.toml.bak"]
    file = tmp_path / "a_file"
    file.write_text("")
    assert _run(tiny, file) == 2
    assert "is a file" in _error(capsys)


def test_rerun_of_the_same_study_removes_stale_files(tiny, tmp_path):
    out = tmp_path / "r"
    assert main(["run", str(tiny), "--out", str(out)]) == 0
    assert (out / "figures" / "control_effort.png").exists()
    (out / "runs" / "point_goal99.npz").write_bytes(b"left by hand")
    assert _run(tiny, out) == 0  # same configuration, no figures this time
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["point_goal5.npz"]
    assert not list((out / "figures").glob("*.png"))  # figures of the old results are gone


@pytest.mark.parametrize("name", ["../escape", "a/b", ".hidden", "", "x" * 65, "a b"])
def test_study_name_is_one_path_component(name, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--dry-run", "--set", f'study.name="{name}"']) == 2
    assert "study.name: must be one path component" in _error(capsys)
    assert not (tmp_path / "results").exists()


# ----------------------------------------------------------------------------- run ids


def test_duplicate_goals_models_and_point_counts_are_rejected(capsys):
    for override, field in (("study.goals_deg=[5, 5]", "study.goals_deg"),
                            ("study.goals_deg=[5, 5.0]", "study.goals_deg"),
                            ("study.contact_models=['fdlc', 'fdlc']", "study.contact_models"),
                            ("study.n_points=[2, 2]", "study.n_points")):
        assert main(["run", "--dry-run", "--set", override]) == 2
        message = _error(capsys)
        assert field in message and "listed twice" in message


def test_close_goals_get_distinct_ids(capsys, tmp_path):
    assert main(["run", "--dry-run", "--out", str(tmp_path / "new"),
                 "--set", "study.goals_deg=[5, 5.0000001, 1e-7]",
                 "--set", "study.contact_models=['point']"]) == 0
    out = capsys.readouterr().out
    assert "point_goal5, point_goal5.0000001, point_goal1e-07" in out


def test_ids_that_would_collide_are_rejected(monkeypatch):
    from bilevel import study
    from bilevel.errors import ConfigError
    from bilevel.tasks.box_rotation import BoxRotation

    # the README's ids are unchanged; goals appear exactly
    assert study._run_id("fdlc", 2, BoxRotation.goal_id(20.0)) == "fdlc2_goal20"
    assert study._run_id("point", 1, BoxRotation.goal_id(10.5)) == "point_goal10.5"
    assert BoxRotation.goal_id(5.0000001) == "goal5.0000001"
    specs = study.plan_runs({"study": {"goals_deg": [3.0], "contact_models": ["point", "fdlc"]}})
    assert [s.id for s in specs] == ["point_goal3", "fdlc2_goal3"]
    # ids built from names that end in digits could meet (a plugin "fdlc2" with N = 2 and
    # "fdlc" with N = 22): simulated here by an id that drops the model
    monkeypatch.setattr(study, "_run_id", lambda model, n, goal: f"x_{goal}")
    with pytest.raises(ConfigError, match="would share the id 'x_goal1'"):
        study.plan_runs({"study": {"goals_deg": [1.0], "contact_models": ["point", "fdlc"]}})
    monkeypatch.setattr(study, "_run_id", lambda model, n, goal: "../x")
    with pytest.raises(ConfigError, match="is not a file name"):
        study.plan_runs({"study": {"goals_deg": [1.0], "contact_models": ["point"]}})


# ----------------------------------------------------------------------------- resume


def test_resume_reuses_runs_of_an_invocation_without_resume(tiny, tmp_path, capsys):
    out = tmp_path / "r"
    two_goals = ["--set", "study.goals_deg=[5, 6]"]
    assert _run(tiny, out, *two_goals, "--workers", "1") == 0  # serial, no --resume
    first = json.loads((out / "summary.json").read_text())
    kept = out / "runs" / "point_goal5.npz"
    mtime = kept.stat().st_mtime_ns
    (out / "runs" / "point_goal6.npz").unlink()  # as if interrupted before its end
    (out / "summary.json").unlink()
    capsys.readouterr()
    # resumed through the parallel executor, i.e. with different options
    assert _run(tiny, out, *two_goals, "--resume", "--workers", "2") == 0
    second = json.loads((out / "summary.json").read_text())
    assert second["reused_runs"] == ["point_goal5"]
    assert kept.stat().st_mtime_ns == mtime
    assert second["runs"][0] == first["runs"][0]  # loaded: even the wall time is the stored
    a, b = dict(first["runs"][1]), dict(second["runs"][1])
    a.pop("wall_time_s"), b.pop("wall_time_s")
    assert a == b  # solved again, deterministically
    assert "(1 reused)" in capsys.readouterr().out


def test_a_corrupt_run_file_is_solved_again(tiny, tmp_path, capsys):
    out = tmp_path / "r"
    assert _run(tiny, out) == 0
    (out / "runs" / "point_goal5.npz").write_bytes(b"PK\x03\x04 not a zip")
    (out / "summary.json").unlink()
    capsys.readouterr()
    assert _run(tiny, out, "--resume") == 0
    captured = capsys.readouterr()
    assert "runs/point_goal5.npz was unreadable and was solved again" in captured.err
    assert json.loads((out / "summary.json").read_text())["reused_runs"] == []


def _constant(payload, seed):
    return payload


def test_a_corrupt_store_entry_is_recomputed_not_raised(tmp_path):
    store = ResultStore(tmp_path / "store")
    tasks = [Task("a", 1.0), Task("b", 2.0)]
    assert run_tasks(_constant, tasks, store=store) == [1.0, 2.0]
    for path in (tmp_path / "store").glob("*.pkl"):
        path.write_bytes(b"I12x\n.")  # unpickles into int("12x"): ValueError
    assert run_tasks(_constant, tasks, store=store) == [1.0, 2.0]


def test_resume_help_says_what_it_reuses(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--resume reuse every run an earlier invocation of the same configuration" in text
    assert "with any --workers/--executor/--no-figures" in text
    assert "results of another configuration are replaced only with --overwrite" in text


# ----------------------------------------------------------------------------- progress


def test_progress_lines_in_a_log_and_wall_time_wording(tiny, tmp_path, capsys):
    out = tmp_path / "r"
    two_stages = ["--set", "optimizer.kappa_schedule=[1e-3, 1e-5]",
                  "--set", "optimizer.friction_smoothing_schedule=[0.0, 0.0]"]
    assert main(["run", str(tiny), "--out", str(out), *two_stages]) == 0
    captured = capsys.readouterr()
    err = captured.err.splitlines()  # capsys is not a terminal: plain lines, no \r
    assert not any("\r" in line for line in err)
    assert any(line.startswith("run 1/1 point_goal5: stage 1/2 done, ") for line in err)
    assert any(line.startswith("run 1/1 point_goal5: stage 2/2 done, ") for line in err)
    assert any(line.startswith("run 1/1 point_goal5: final_error_deg ") and " s (at " in line
               for line in err)
    assert any(line.startswith("summary written: 1 run (0 reused)") for line in err)
    assert any(line.startswith("figures: ") and " files in " in line for line in err)
    last = captured.out.splitlines()[-1]
    assert last.startswith(f"results in {out}: 1 run in ") and ", figures " in last
    assert "goal_reached_step -1: the yaw never came within 0.5 deg" in captured.out
    assert _run(tiny, out, *two_stages) == 0
    assert ", no figures, total " in capsys.readouterr().out.splitlines()[-1]
