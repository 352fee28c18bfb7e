"""Replan time of shrinking-horizon MPC on the box-rotation task (bilevel.mpc).

For each contact model (point, FDLC N = 2) the default study's open-loop plan for one goal
(`bilevel.study.run_one`) is the warm start; MPC then runs in closed loop for the whole
horizon on the planner's own model (quasi-dynamic, h = 50 ms), replanning every step with
one iLQR stage at a given kappa on the exact forward model and a budget of a few
iterations. Two plants, both the planner's model class: the model itself (``nominal``)
and the model with the box-surface friction scaled (``mu_surface``, a model error the
replans have to correct). No MuJoCo here: that is phase 2 (``bilevel validate``).

Reported per run: the replan timing summary (median / p95 / max wall time, real-time
factor over h, iterations, lower-level solves and Jacobian evaluations per replan), the
share of replan time spent in the model's ``step`` and ``jacobians`` (the lower level), and
the final yaw error of the closed loop and of the open-loop plan on the same plant.

    python experiments/mpc_replan_timing.py --out mpc_timing.json
    python experiments/mpc_replan_timing.py --iterations 2 3 5 --kappa 1e-7 1e-5 \\
        --line-search-steps 10 4 --mu-scale 1.25
"""

from __future__ import annotations

import argparse
import itertools
import math
import platform
import time
from typing import Any

import numpy as np

from bilevel import io as bio
from bilevel.config import resolve
from bilevel.dynamics import make_dynamics
from bilevel.mpc import MPC, OpenLoop, simulate
from bilevel.optimizers import ContinuationStage
from bilevel.study import plan_runs, run_one


class LowerLevelTimer:
    """The model with the seconds spent in ``step`` and ``jacobians`` summed."""

    def __init__(self, dynamics: Any):
        self.dynamics = dynamics
        self.nx, self.nu, self.h = dynamics.nx, dynamics.nu, dynamics.h
        self.seconds = 0.0

    @property
    def solve_count(self) -> int:
        return self.dynamics.solve_count

    def step(self, x, u, t=None):
        t0 = time.perf_counter()
        try:
            return self.dynamics.step(x, u, t)
        finally:
            self.seconds += time.perf_counter() - t0

    def jacobians(self, x, u, t=None, kappa=None):
        t0 = time.perf_counter()
        try:
            return self.dynamics.jacobians(x, u, t, kappa=kappa)
        finally:
            self.seconds += time.perf_counter() - t0


def _plant(cfg: Any, mu_scale: float):
    data = cfg.to_dict()
    data["task"]["mu_surface"] = cfg.task.mu_surface * mu_scale
    plant = make_dynamics(resolve(data))
    return lambda x, u, t: plant.step(x, u, t)


def run(models: list[str], goal: float, budgets: list[int], mu_scale: float,
        kappas: list[float], line_search_steps: list[int]) -> dict[str, Any]:
    out: dict[str, Any] = {"goal_deg": goal, "mu_surface_scale": mu_scale, "runs": []}
    for model in models:
        spec = plan_runs({"study": {"goals_deg": [goal], "contact_models": [model]}})[0]
        cfg = spec.config
        t0 = time.perf_counter()
        row, _, plan = run_one(spec)
        plan_s = time.perf_counter() - t0
        dynamics = make_dynamics(cfg)
        cost = dynamics.task.make_cost(dynamics, spec.goal, cfg.cost, cfg.task.horizon)
        T, yaw, goal_rad = cfg.task.horizon, dynamics.layout.yaw, math.radians(goal)
        print(f"{spec.id}: plan {plan_s:.1f} s, {row['iterations']} iterations, "
              f"{row['lower_level_solves']} solves, final error {row['final_error_deg']:.3f} deg")
        for plant_name, scale in (("nominal", 1.0), ("mu_surface", mu_scale)):
            plant = _plant(cfg, scale)
            open_loop = simulate(OpenLoop(), plant, dynamics.x0, T, u_init=plan.controls,
                                 cost=cost)
            ol_error = math.degrees(open_loop.states[-1, yaw] - goal_rad)
            for kappa, ls, budget in itertools.product(kappas, line_search_steps, budgets):
                model_timer = LowerLevelTimer(dynamics)
                controller = MPC(model_timer, cost, horizon=None, max_iterations=budget,
                                 schedule=[ContinuationStage(kappa=kappa)],
                                 options={**cfg.optimizer.options(), "line_search_steps": ls})
                loop = simulate(controller, plant, dynamics.x0, T, u_init=plan.controls)
                timing = loop.timing
                entry = {
                    "id": spec.id, "plant": plant_name, "mu_surface_scale": scale,
                    "kappa": kappa, "line_search_steps": ls, "max_iterations": budget,
                    "horizon": T, "timing": timing,
                    "lower_level_share": model_timer.seconds / timing["wall_time_s"]["total"],
                    "final_error_deg": math.degrees(loop.states[-1, yaw] - goal_rad),
                    "open_loop_final_error_deg": ol_error,
                    "cost": loop.cost, "open_loop_cost": open_loop.cost,
                    "replans": [r.to_dict() for r in loop.records],
                }
                out["runs"].append(entry)
                w, r = timing["wall_time_s"], timing["real_time_factor"]
                s, j = timing["lower_level_solves"], timing["jacobian_calls"]
                print(f"  {plant_name:10s} kappa {kappa:.0e} ls {ls:2d} it<={budget}: replan "
                      f"median {1e3 * w['median']:.0f} ms, p95 {1e3 * w['p95']:.0f}, max "
                      f"{1e3 * w['max']:.0f} (RTF median {r['median']:.1f}, max {r['max']:.1f});"
                      f" per replan median {s['median']:.0f} solves (max {s['max']:.0f}), "
                      f"{j['median']:.0f} jacobians; lower level "
                      f"{100 * entry['lower_level_share']:.0f} %; final error "
                      f"{entry['final_error_deg']:+.2f} deg (open loop {ol_error:+.2f})")
    out["machine"] = {"python": platform.python_version(), "platform": platform.platform()}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", default=["point", "fdlc"])
    p.add_argument("--goal", type=float, default=20.0, help="goal yaw, degrees")
    p.add_argument("--iterations", nargs="+", type=int, default=[2, 3, 5])
    p.add_argument("--kappa", nargs="+", type=float, default=[1e-7, 1e-5],
                   help="replan kappa (1e-7: the last of the study's schedule)")
    p.add_argument("--line-search-steps", nargs="+", type=int, default=[10, 4],
                   help="iLQR line-search steps of a replan (10: the study's)")
    p.add_argument("--mu-scale", type=float, default=1.25,
                   help="mu_surface of the mismatched plant over the model's")
    p.add_argument("--out", default=None, help="JSON output file")
    args = p.parse_args()
    result = run(args.models, args.goal, args.iterations, args.mu_scale, args.kappa,
                 args.line_search_steps)
    if args.out:
        bio.write_json(args.out, result)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
