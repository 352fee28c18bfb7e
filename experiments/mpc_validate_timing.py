"""Where the time of a closed-loop replan in MuJoCo goes (bilevel.validate.feedback).

Runs the MPC controller on a few perturbed trials of saved plans, in this process and one
after the other (so that the timings are not shared with other trials), and splits every
planner step's controller time into

- the replan (``bilevel.mpc.MPC.control``: the iLQR call and its bookkeeping), of which
  ``step`` (forward solves of the lower level, incl. the Coulomb fixed point) and
  ``jacobians`` (KKT derivatives) are the lower level; the rest is the upper level (backward
  passes, line-search bookkeeping, cost derivatives);
- the friction estimate (:class:`~bilevel.validate.feedback.FrictionEstimator`, its model
  steps included), and the measurement and command conversion.

The same trials as ``bilevel validate --controller mpc`` (trial k of the open-loop
admittance key), so the numbers belong to the validation table's runs.

    python experiments/mpc_validate_timing.py results/box_rotation --goal 20 --trials 3 \\
        --out mpc_validate_timing.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from bilevel.dynamics import OptimizationDynamics
from bilevel.executors import task_seed
from bilevel.validate import (
    MPCController,
    MPCSettings,
    Perturbations,
    SimConfig,
    execute_plan,
    load_results,
)
from bilevel.validate.command import add_mpc_arguments, mpc_settings
from bilevel.validate.feedback import FrictionEstimator

CLOCK = time.perf_counter


class Clocks:
    """Seconds and calls per name."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}

    def add(self, name: str, seconds: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + seconds
        self.calls[name] = self.calls.get(name, 0) + 1


@contextlib.contextmanager
def timed(clocks: Clocks) -> Iterator[None]:
    """Time every model step and Jacobian, every estimator update and every replan."""
    originals = {(OptimizationDynamics, "step"): OptimizationDynamics.step,
                 (OptimizationDynamics, "jacobians"): OptimizationDynamics.jacobians,
                 (FrictionEstimator, "update"): FrictionEstimator.update,
                 (MPCController, "_replan"): MPCController._replan}
    inside_estimator = [False]

    def wrap(cls: type, name: str, label: str) -> None:
        fn = originals[(cls, name)]

        def timed_fn(self: Any, *args: Any, **kwargs: Any) -> Any:
            t0 = CLOCK()
            if name == "update":
                inside_estimator[0] = True
            try:
                return fn(self, *args, **kwargs)
            finally:
                if name == "update":
                    inside_estimator[0] = False
                key = f"estimator {label}" if inside_estimator[0] and name != "update" \
                    else label
                clocks.add(key, CLOCK() - t0)

        setattr(cls, name, timed_fn)

    wrap(OptimizationDynamics, "step", "step")
    wrap(OptimizationDynamics, "jacobians", "jacobians")
    wrap(FrictionEstimator, "update", "estimator")
    wrap(MPCController, "_replan", "controller")
    try:
        yield
    finally:
        for (cls, name), fn in originals.items():
            setattr(cls, name, fn)


def run(results_dir: str, goals: list[float] | None, trials: int, controller: str,
        pad: str, settings: MPCSettings, seed: int) -> dict[str, Any]:
    plans = [p for p in load_results(results_dir)
             if not goals or any(abs(p.goal_deg - g) < 1e-9 for g in goals)]
    actuation = "admittance" if controller == "mpc" else "position"
    sim, perturb = SimConfig(), Perturbations()
    out: dict[str, Any] = {"settings": settings.as_dict(), "controller": controller,
                           "pad": pad, "runs": []}
    for plan in plans:
        for k in range(trials):
            rng = np.random.default_rng(task_seed(seed, f"{plan.run_id}/{actuation}/{pad}/"
                                                        f"{k:04d}"))
            sample = perturb.sample(rng, plan.horizon)
            clocks = Clocks()
            policy = MPCController(settings)
            with timed(clocks):
                execute_plan(plan, actuation, pad, sim, sample, policy=policy)
            records = policy.mpc.records
            replan = sum(r.wall_time_s for r in records)
            total = clocks.seconds["controller"]
            lower = clocks.seconds.get("step", 0.0) + clocks.seconds.get("jacobians", 0.0)
            estimator = clocks.seconds.get("estimator", 0.0)
            wall = np.array([r.wall_time_s for r in records])
            solves = np.array([r.lower_level_solves for r in records])
            entry = {
                "id": plan.run_id, "trial": k, "steps": plan.horizon,
                "replan_ms": {"median": 1e3 * float(np.median(wall)),
                              "p95": 1e3 * float(np.percentile(wall, 95)),
                              "max": 1e3 * float(np.max(wall))},
                "controller_s": total, "replan_s": replan, "estimator_s": estimator,
                "lower_level_s": lower,
                "lower_level_share_of_replan": lower / replan if replan else None,
                "step_calls": clocks.calls.get("step", 0),
                "jacobian_calls": clocks.calls.get("jacobians", 0),
                "estimator_step_calls": clocks.calls.get("estimator step", 0),
                "ms_per_step_call": 1e3 * clocks.seconds.get("step", 0.0)
                / max(clocks.calls.get("step", 0), 1),
                "ms_per_jacobian_call": 1e3 * clocks.seconds.get("jacobians", 0.0)
                / max(clocks.calls.get("jacobians", 0), 1),
                "solves_per_replan_median": float(np.median(solves)),
                "iterations_per_replan_mean": float(np.mean([r.iterations for r in records])),
            }
            out["runs"].append(entry)
            print(f"{plan.run_id} trial {k}: replan median {entry['replan_ms']['median']:.0f} "
                  f"ms (p95 {entry['replan_ms']['p95']:.0f}, max {entry['replan_ms']['max']:.0f});"
                  f" per step: replan {1e3 * replan / plan.horizon:.0f} ms, of which lower "
                  f"level {100 * entry['lower_level_share_of_replan']:.0f} % "
                  f"({entry['step_calls'] / plan.horizon:.0f} steps at "
                  f"{entry['ms_per_step_call']:.2f} ms, "
                  f"{entry['jacobian_calls'] / plan.horizon:.0f} Jacobians at "
                  f"{entry['ms_per_jacobian_call']:.2f} ms); estimator "
                  f"{1e3 * estimator / plan.horizon:.1f} ms; measurement and commands "
                  f"{1e3 * (total - replan - estimator) / plan.horizon:.1f} ms", flush=True)
    out["machine"] = {"python": platform.python_version(), "platform": platform.platform()}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results_dir")
    p.add_argument("--goal", type=float, action="append", default=None)
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--controller", choices=("mpc", "mpc-position"), default="mpc")
    p.add_argument("--pad", default="flat")
    p.add_argument("--seed", type=int, default=0)
    add_mpc_arguments(p)  # the --mpc-* options of bilevel validate
    p.add_argument("--out", default=None, help="JSON output file")
    args = p.parse_args()
    result = run(args.results_dir, args.goal, args.trials, args.controller, args.pad,
                 mpc_settings(args), args.seed)
    if args.out:
        from bilevel import io as bio

        bio.write_json(args.out, json.loads(json.dumps(result)))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
