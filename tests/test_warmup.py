"""The study's kernel warm-up (bilevel.warmup): it compiles what the runs compile, changes
nothing they read, and never fails a study."""

import json
import os
import subprocess
import sys

import pytest

from bilevel import sensitivity
from bilevel.study import plan_runs
from bilevel.warmup import PARTS, warm_up


@pytest.mark.parametrize("task", ["box_rotation", "planar_push"])
def test_each_part_runs_and_leaves_the_order_cache_as_it_was(task):
    config = plan_runs({"task": {"name": task}})[0].config.to_dict()
    sentinel = object()
    sensitivity._orders["warmup-test"] = sentinel
    before = dict(sensitivity._orders)
    try:
        for part in PARTS:
            assert warm_up({"part": part, "config": config}) == "ok"
            assert sensitivity._orders == before
    finally:
        sensitivity._orders.pop("warmup-test", None)


def test_failures_are_returned_not_raised():
    config = plan_runs(None)[0].config.to_dict()
    assert warm_up({"part": "nope", "config": config}).startswith("KeyError")
    broken = {**config, "task": {**config["task"], "name": "no_such_task"}}
    assert warm_up({"part": "step", "config": broken}) != "ok"


_AFTER_WARM_UP = """
import json
from numba.core import event
from bilevel.study import plan_runs, run_one
from bilevel.warmup import PARTS, warm_up
runs = plan_runs({"study": {"goals_deg": [20.0]},
                  "optimizer": {"max_iterations": 2, "goal_retries": 0}})
for part in PARTS:
    assert warm_up({"part": part, "config": runs[0].config.to_dict()}) == "ok"
compiled = []
class Listener(event.Listener):
    def on_start(self, ev):
        compiled.append(ev.data["dispatcher"].py_func.__qualname__)
    def on_end(self, ev):
        pass
event.register("numba:compile", Listener())
for spec in runs:  # point and FDLC
    run_one(spec)
print(json.dumps(sorted(set(compiled))))
"""


def test_a_plan_compiles_nothing_after_the_warm_up(tmp_path):
    """With an empty numba cache (a new machine): after the two parts, short point and FDLC
    plans compile no kernel at all (a kernel new on the hot path belongs in bilevel.warmup;
    an argument that reaches a kernel read-only in one run and writable in another compiles
    it twice, which this test found for the FDLC spring index)."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    run = subprocess.run([sys.executable, "-c", _AFTER_WARM_UP], env=env, capture_output=True,
                         text=True, check=True, timeout=900)
    compiled = json.loads(run.stdout.strip().splitlines()[-1])
    assert compiled == []
