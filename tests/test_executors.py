"""Tests of bilevel.executors: seeding, hashing, atomic files, executors, resume."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from bilevel.errors import InvalidInputError
from bilevel.executors import (
    EXECUTORS,
    LocalExecutor,
    ResultStore,
    Task,
    TaskError,
    atomic_write_bytes,
    atomic_write_text,
    make_executor,
    run_tasks,
    stable_hash,
    task_hash,
    task_seed,
)

# ----------------------------------------------------------------------------- task functions
# Module level so that worker processes (spawned) and Dask workers can import them.


@dataclass(frozen=True)
class Job:
    value: float
    log_dir: str = ""


def noisy_square(payload: Job, seed: np.random.SeedSequence) -> dict:
    """Deterministic given (payload, seed); logs each successful call to a counter file."""
    rng = np.random.default_rng(seed)
    log = Path(payload.log_dir) if payload.log_dir else None
    if log is not None and (log / "poison").exists():
        poisoned = (log / "poison").read_text().split()
        if f"{payload.value:g}" in poisoned:
            raise RuntimeError(f"poisoned value {payload.value:g}")
    out = {"square": payload.value**2, "noise": rng.standard_normal(3), "pid": os.getpid()}
    if log is not None:
        with open(log / "calls.txt", "a") as fh:
            fh.write(f"{payload.value:g}\n")
    return out


def always_fails(payload, seed):
    raise ValueError("boom")


def _tasks(n: int, log_dir: str = "") -> list[Task]:
    return [Task(f"job/{i:02d}", Job(float(i), log_dir)) for i in range(n)]


def _strip(results: list[dict]) -> list[tuple]:
    return [(r["square"], tuple(np.round(r["noise"], 15))) for r in results]


def _calls(log_dir: Path) -> list[str]:
    f = log_dir / "calls.txt"
    return f.read_text().split() if f.exists() else []


# ----------------------------------------------------------------------------- seeds, hashes


def test_task_seed_depends_only_on_root_and_key():
    a = np.random.default_rng(task_seed(7, "x/1")).random(4)
    b = np.random.default_rng(task_seed(7, "x/1")).random(4)
    c = np.random.default_rng(task_seed(7, "x/2")).random(4)
    d = np.random.default_rng(task_seed(8, "x/1")).random(4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert not np.allclose(a, d)


def test_task_seed_rejects_bad_input():
    with pytest.raises(InvalidInputError, match="root_seed"):
        task_seed(-1, "k")
    with pytest.raises(InvalidInputError, match="task.key"):
        task_seed(0, "")


def test_stable_hash_is_stable_across_processes_and_sensitive():
    obj = {"b": [1, 2.5, "x"], "a": np.arange(3.0), "j": Job(1.0)}
    here = stable_hash(obj)
    code = (
        f"import numpy as np, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
        "from test_executors import Job; from bilevel.executors import stable_hash; "
        "print(stable_hash({'a': np.arange(3.0), 'j': Job(1.0), 'b': [1, 2.5, 'x']}))"
    )
    env = dict(os.environ, PYTHONHASHSEED="123")
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env=env, check=True).stdout.strip()
    assert other == here
    assert stable_hash({**obj, "a": np.arange(3.0) + 1e-12}) != here
    assert task_hash(noisy_square, "k", Job(1.0), 0) != task_hash(noisy_square, "k", Job(1.0), 1)
    with pytest.raises(InvalidInputError, match="payload"):
        stable_hash(object())


# ----------------------------------------------------------------------------- atomic files


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "sub" / "f.json"
    atomic_write_text(p, "one")
    atomic_write_bytes(p, b"two")
    assert p.read_bytes() == b"two"
    assert sorted(x.name for x in p.parent.iterdir()) == ["f.json"]


def test_atomic_write_crash_keeps_old_file(tmp_path, monkeypatch):
    p = tmp_path / "f.txt"
    atomic_write_text(p, "old")

    def crash(src, dst):
        raise OSError("disk on fire")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="disk on fire"):
        atomic_write_text(p, "new")
    monkeypatch.undo()
    assert p.read_text() == "old"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["f.txt"]


# ----------------------------------------------------------------------------- executors


def test_make_executor_rejects_unknown_names():
    with pytest.raises(InvalidInputError, match="allowed: local, dask"):
        make_executor("slurm")
    with pytest.raises(InvalidInputError, match="address"):
        make_executor("local", address="tcp://127.0.0.1:8786")
    with pytest.raises(InvalidInputError, match="workers"):
        LocalExecutor(0)
    assert EXECUTORS == ("local", "dask")


def test_run_tasks_rejects_duplicate_keys():
    with pytest.raises(InvalidInputError, match="duplicate task key 'a'"):
        run_tasks(noisy_square, [Task("a", Job(1.0)), Task("a", Job(2.0))])


def test_failing_task_is_named():
    with pytest.raises(TaskError, match="'bad/1'.*boom"):
        run_tasks(always_fails, [Task("bad/1", None)])


#: A real study small enough for a test: two runs (point, FDLC) of 4 steps.
TINY_STUDY = {
    "study": {"name": "tiny", "goals_deg": [5.0], "contact_models": ["point", "fdlc"],
              "seed": 3},
    "task": {"horizon": 4},
    "optimizer": {"kappa_schedule": [1e-3, 1e-6], "friction_smoothing_schedule": [1e-3, 0.0],
                  "max_iterations": 5},
}


def _study_numbers(summary: dict, out: Path) -> tuple[list[dict], list[dict]]:
    rows = [{k: v for k, v in r.items() if k != "wall_time_s"} for r in summary["runs"]]
    arrays = []
    for row in rows:
        with np.load(out / "runs" / f"{row['id']}.npz") as data:
            arrays.append({k: data[k] for k in data.files if k != "meta"})
    return rows, arrays


def test_local_and_dask_executors_give_identical_results(tmp_path):
    from bilevel.study import run_study

    tasks = _tasks(6)
    serial = run_tasks(noisy_square, tasks, root_seed=3)
    serial_study = _study_numbers(run_study(TINY_STUDY, tmp_path / "serial", figures=False),
                                  tmp_path / "serial")
    with LocalExecutor(workers=2) as ex:
        pooled = run_tasks(noisy_square, tasks, root_seed=3, executor=ex)
        pooled_study = _study_numbers(
            run_study(TINY_STUDY, tmp_path / "pooled", figures=False, executor=ex),
            tmp_path / "pooled")
    with make_executor("dask", workers=2) as ex:  # a local cluster of worker processes
        dasked = run_tasks(noisy_square, tasks, root_seed=3, executor=ex)
        dask_study = _study_numbers(
            run_study(TINY_STUDY, tmp_path / "dask", figures=False, executor=ex),
            tmp_path / "dask")
    # really ran in other processes
    assert os.getpid() not in {r["pid"] for r in pooled} | {r["pid"] for r in dasked}
    assert _strip(serial) == _strip(pooled) == _strip(dasked)
    assert [r["square"] for r in serial] == [float(i) ** 2 for i in range(6)]
    # a different root seed changes the streams, not the deterministic part
    other = run_tasks(noisy_square, tasks, root_seed=4)
    assert [r["square"] for r in other] == [r["square"] for r in serial]
    assert _strip(other) != _strip(serial)
    # the study: the same summary rows and the same arrays, bit for bit
    rows, arrays = serial_study
    assert [r["id"] for r in rows] == ["point_goal5", "fdlc2_goal5"]
    assert all(r["lower_level_solves"] > 0 for r in rows)
    for other_rows, other_arrays in (pooled_study, dask_study):
        assert other_rows == rows
        for got, want in zip(other_arrays, arrays, strict=True):
            assert got.keys() == want.keys()
            for key in want:
                np.testing.assert_array_equal(got[key], want[key], err_msg=key)


@pytest.mark.parametrize("workers", [1, 2])
def test_resume_skips_finished_tasks(tmp_path, workers):
    log = tmp_path / "log"
    log.mkdir()
    store = tmp_path / "store"
    tasks = _tasks(6, str(log))
    (log / "poison").write_text("3")  # the task with value 3 fails: the sweep is interrupted
    with LocalExecutor(workers=workers) as ex, pytest.raises(TaskError, match="job/03"):
        run_tasks(noisy_square, tasks, executor=ex, store=store, root_seed=1)
    first = _calls(log)
    assert "3" not in first and len(first) == len(ResultStore(store)) >= 1
    (log / "poison").unlink()
    with LocalExecutor(workers=workers) as ex:
        resumed = run_tasks(noisy_square, tasks, executor=ex, store=store, root_seed=1)
    calls = _calls(log)
    # every task ran successfully exactly once over both runs: finished ones were skipped
    assert sorted(calls) == sorted(f"{i}" for i in range(6))
    fresh = run_tasks(noisy_square, _tasks(6), root_seed=1)
    assert _strip(resumed) == _strip(fresh)
    # a complete sweep is not recomputed at all
    again = run_tasks(noisy_square, tasks, store=store, root_seed=1)
    assert _calls(log) == calls
    assert _strip(again) == _strip(fresh)


def test_resume_recomputes_changed_payload_and_no_resume(tmp_path):
    log = tmp_path / "log"
    log.mkdir()
    store = tmp_path / "store"
    run_tasks(noisy_square, _tasks(2, str(log)), store=store)
    assert len(_calls(log)) == 2
    changed = [Task("job/00", Job(5.0, str(log))), Task("job/01", Job(1.0, str(log)))]
    res = run_tasks(noisy_square, changed, store=store)
    assert _calls(log) == ["0", "1", "5"]  # only the changed payload reran
    assert res[0]["square"] == 25.0
    run_tasks(noisy_square, changed, store=store, resume=False)
    assert len(_calls(log)) == 5


def test_unreadable_stored_result_is_recomputed(tmp_path):
    log = tmp_path / "log"
    log.mkdir()
    store = ResultStore(tmp_path / "store")
    tasks = _tasks(1, str(log))
    run_tasks(noisy_square, tasks, store=store)
    digest = task_hash(noisy_square, tasks[0].key, tasks[0].payload, 0)
    store.path(digest).write_bytes(b"not a pickle")
    res = run_tasks(noisy_square, tasks, store=store)
    assert res[0]["square"] == 0.0 and len(_calls(log)) == 2
