"""How a missed goal is best planned again: other initial guesses or less relaxation.

The planar 90 degree turn in place (``task.name = planar_push``, goal ``[0, 0, 90]``) is the
hardest goal of the planar study and its plan depends on the last bits of the lower level.
This script plans it with single attempts (``optimizer.goal_retries = 0``) under four solver
variants that change those bits without changing the tolerance (``solver.warm_steps`` 8, 6,
12 and warm starts off), from

- ``--forces``: the default schedule from several initial forces (what a retry does now,
  ``optimizer.goal_retry_force_scales``), and
- the default initial force with one and two relaxed stages made exact (the previous retry:
  ``relaxed_contact_schedule`` ``[F, T, F, F]`` from 1.25 N and ``[F, F, F, F]`` from 0.9 N),

and prints, per attempt, the final position and yaw errors and whether the goal (2 mm, 1
degree) was reached, then the counts. Two worker processes.

    python experiments/planar_retry_sweep.py --model fdlc
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from typing import Any

VARIANTS = ({"warm_steps": 8}, {"warm_steps": 6}, {"warm_start": False}, {"warm_steps": 12})


def _attempt(args: tuple[str, dict[str, Any], dict[str, Any]]) -> dict[str, Any]:
    from bilevel.study import plan_runs, run_one

    model, solver, optimizer = args
    cfg = {"task": {"name": "planar_push"},
           "study": {"contact_models": [model], "goals": [[0.0, 0.0, 90.0]]},
           "solver": solver, "optimizer": {"goal_retries": 0, **optimizer}}
    row, _, _ = run_one(plan_runs(cfg)[0])
    reached = row["final_position_error_mm"] < 2.0 and abs(row["final_yaw_error_deg"]) < 1.0
    return {"solver": solver, "optimizer": optimizer, "reached": reached,
            "position_error_mm": row["final_position_error_mm"],
            "yaw_error_deg": row["final_yaw_error_deg"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="fdlc", choices=["point", "fdlc"])
    parser.add_argument("--forces", type=float, nargs="+",
                        default=[0.7, 0.8, 0.9, 1.0, 1.1, 1.25, 1.5, 2.0])
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    jobs: list[tuple[str, str, dict[str, Any], dict[str, Any]]] = []
    for solver in VARIANTS:
        for force in args.forces:
            jobs.append(("initial force", args.model, solver, {"initial_force": force}))
        for force, relaxed in ((1.25, [False, True, False, False]), (0.9, [False] * 4)):
            jobs.append(("fewer relaxed", args.model, solver,
                         {"initial_force": force, "relaxed_contact_schedule": relaxed}))
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(_attempt, [job[1:] for job in jobs]))
    counts: dict[str, list[int]] = {}
    for (kind, *_), result in zip(jobs, results):
        print(json.dumps({"kind": kind, **result}), flush=True)
        counts.setdefault(kind, [0, 0])
        counts[kind][0] += result["reached"]
        counts[kind][1] += 1
    for kind, (reached, total) in counts.items():
        print(f"{kind}: goal reached in {reached} of {total} attempts")


if __name__ == "__main__":
    main()
