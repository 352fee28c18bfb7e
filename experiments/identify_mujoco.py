"""Identify the planner's parameters on MuJoCo trials, re-plan, and execute on held-out trials.

    bilevel run --out results/box_rotation            # the paper's plans (if not there yet)
    python experiments/identify_mujoco.py results/box_rotation --out results/identify_mujoco

1. training trials: every plan of RESULTS executed ``--train-trials`` times open loop
   (``bilevel validate``'s defaults: admittance, flat pad, the default perturbations,
   seed ``--train-seed``);
2. ``bilevel identify`` on them, one fit per contact model (point, fdlc), of ``--params``
   (``--params-fdlc`` adds the FDLC springs);
3. re-plan the study's goals with each identified model (``bilevel run identified.toml``);
4. held-out trials: the original and the re-planned plans executed ``--test-trials`` times
   on perturbations of another seed (``--test-seed``), in the *same* world: the re-planned
   plans are executed with the original plans' task and pad parameters, so that only the
   planner's model differs;
5. the one-step (and, with ``--multi-step K``, the K-step) prediction error on the held-out
   trials of the original plans, with the planner's nominal parameters and with the
   identified ones.

Writes ``OUT/summary.json`` and prints the tables of the README section.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from bilevel.config import load, resolve
from bilevel.executors import make_executor
from bilevel.identify import PredictionProblem, identify, load_dataset, write_outputs
from bilevel.io import write_json
from bilevel.study import run_study
from bilevel.validate import load_results
from bilevel.validate.study import validate_plans

POINT = "mu_surface,mu_pusher,pusher_mass,pusher_radius"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, help="`bilevel run` results (the default study)")
    parser.add_argument("--out", type=Path, default=Path("results/identify_mujoco"))
    parser.add_argument("--train-trials", type=int, default=50)
    parser.add_argument("--test-trials", type=int, default=100)
    parser.add_argument("--train-seed", type=int, default=0)
    parser.add_argument("--test-seed", type=int, default=1)
    parser.add_argument("--params", default=POINT, help="parameters of both fits")
    parser.add_argument("--params-fdlc", default="stiffness,damping",
                        help="added for the FDLC fit")
    parser.add_argument("--kappa", default="0", help="identify's kappa (list: continuation)")
    parser.add_argument("--multi-step", type=int, default=1,
                        help="identify's prediction window K (1: one-step error)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    kappa = [float(k) for k in args.kappa.split(",")]
    out: Path = args.out
    started = time.perf_counter()
    plans = load_results(args.results)
    models = sorted({p.model for p in plans}, key=lambda m: m != "point")
    summary: dict[str, Any] = {"settings": {k: (str(v) if isinstance(v, Path) else v)
                                            for k, v in vars(args).items()}, "models": {}}
    with make_executor("local", workers=args.workers) as executor:
        common = dict(controller="admittance", pad="flat", executor=executor, figure=False)
        train = validate_plans(plans, out / "train", trials=args.train_trials,
                               seed=args.train_seed, **common)
        before = validate_plans(plans, out / "test_before", trials=args.test_trials,
                                seed=args.test_seed, **common)
        replanned = []
        for model in models:
            names = args.params.split(",") + (args.params_fdlc.split(",")
                                              if model != "point" else [])
            files = sorted((out / "train" / "trials").glob(f"{model}*__admittance__flat.npz"))
            dataset = load_dataset(files, plans=args.results)
            t0 = time.perf_counter()
            result = identify(dataset, names, kappa=kappa, multi_step=args.multi_step)
            write_outputs(result, out / f"identify_{model}")
            # the held-out one-step error of the original plans' trials
            test_files = sorted((out / "test_before" / "trials").glob(
                f"{model}*__admittance__flat.npz"))
            test_data = load_dataset(test_files, plans=args.results)
            test = PredictionProblem(test_data, names)
            nominal = test.error_summary(test.evaluate(test.initial))
            fitted = test.error_summary(test.evaluate(result.values))
            test_k = {}
            if args.multi_step > 1:
                k_problem = PredictionProblem(test_data, names, multi_step=args.multi_step,
                                              weights=test.weights)
                test_k = {"before": k_problem.error_summary(k_problem.evaluate(test.initial)),
                          "after": k_problem.error_summary(k_problem.evaluate(result.values))}
            doc = result.to_dict()
            summary["models"][model] = {
                "parameters": doc["parameters"],
                "identifiability": {k: doc["identifiability"][k] for k in
                                    ("condition_number", "eigenvalues", "eigenvectors",
                                     "not_determined", "poorly_determined")},
                "train_one_step": {"before": result.before_one_step,
                                   "after": result.after_one_step},
                "test_one_step": {"before": nominal, "after": fitted},
                "test_multi_step": test_k,
                "fit_time_s": time.perf_counter() - t0, "iterations": result.iterations,
                "lower_level_solves": result.solves,
                "transitions": dataset.n_transitions,
            }
            cfg = resolve(load(out / f"identify_{model}" / "identified.toml"))
            cfg.study.name = f"replan_{model}"
            run_study(cfg, out / f"replan_{model}", figures=False, executor=executor)
            original = {p.run_id: p for p in plans}
            for plan in load_results(out / f"replan_{model}"):
                world = original[plan.run_id]  # same world: only the planner's model differs
                replanned.append(dataclasses.replace(plan, task=world.task,
                                                     contact_model=world.contact_model))
        after = validate_plans(replanned, out / "test_after", trials=args.test_trials,
                               seed=args.test_seed, **common)
    rows = []
    for row in before.rows:
        new = after.row(row["run_id"], row["controller"], row["pad"])
        rows.append({"run_id": row["run_id"], "model": row["model"],
                     "goal_deg": row["goal_deg"],
                     "before": {k: row[k] for k in ("mean_abs_error_deg", "std_error_deg",
                                                    "success_rate", "nominal_error_deg")},
                     "after": {k: new[k] for k in ("mean_abs_error_deg", "std_error_deg",
                                                   "success_rate", "nominal_error_deg")}})
    summary["held_out"] = rows
    summary["train_rows"] = train.rows
    summary["wall_time_s"] = time.perf_counter() - started
    write_json(out / "summary.json", summary)
    _print(summary)
    return 0


def _print(summary: dict[str, Any]) -> None:
    for model, m in summary["models"].items():
        print(f"\n{model}: {m['transitions']} training steps, {m['iterations']} iterations, "
              f"{m['fit_time_s']:.0f} s")
        print("| parameter | nominal | identified | std. error | status |")
        print("|---|---:|---:|---:|---|")
        for name, p in m["parameters"].items():
            se = "-" if p["standard_error"] is None else f"{p['standard_error']:.3g}"
            why = f" ({p['reason']})" if p["reason"] else ""
            print(f"| {name} | {p['initial']:.4g} | {p['value']:.4g} | {se} | "
                  f"{p['status']}{why}{', at bound' if p['at_bound'] else ''} |")
        for part in ("train_one_step", "test_one_step", "test_multi_step"):
            if not m.get(part):
                continue
            b, a = m[part]["before"], m[part]["after"]
            print(f"{part}: weighted RMS {b['weighted_rms']:.3f} -> {a['weighted_rms']:.3f}, "
                  f"yaw {b['yaw_rms_deg']:.2f} -> {a['yaw_rms_deg']:.2f} deg, positions "
                  f"{b['position_rms_mm']:.3f} -> {a['position_rms_mm']:.3f} mm")
    print("\n| plan | mean abs error before [deg] | success before | mean abs error after "
          "[deg] | success after |")
    print("|---|---:|---:|---:|---:|")
    for r in summary["held_out"]:
        b, a = r["before"], r["after"]
        print(f"| {r['run_id']} | {b['mean_abs_error_deg']:.2f} | {100 * b['success_rate']:.0f}% "
              f"| {a['mean_abs_error_deg']:.2f} | {100 * a['success_rate']:.0f}% |")
    for model in summary["models"]:
        sel = [r for r in summary["held_out"] if r["model"] == model]
        sb = np.mean([r["before"]["success_rate"] for r in sel])
        sa = np.mean([r["after"]["success_rate"] for r in sel])
        print(f"{model}: mean success {100 * sb:.1f}% -> {100 * sa:.1f}%")
    print(json.dumps({"wall_time_s": round(summary["wall_time_s"], 1)}))


if __name__ == "__main__":
    raise SystemExit(main())
