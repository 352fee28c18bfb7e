"""Synthetic identification: data from the planner's own model at known, non-default values.

    python experiments/identify_synthetic.py --out results/identify_synthetic
    bilevel identify results/identify_synthetic/fdlc.npz \\
        --params mu_surface,mu_pusher,pusher_mass,box_mass,pusher_radius,stiffness,damping \\
        --out results/identify_synthetic/fdlc
    python experiments/identify_synthetic.py --task planar_push --out results/identify_planar

box_rotation (default) writes ``fdlc.npz`` and ``point.npz`` (plain NPZ data files: 6
trajectories of 8 steps, random pushes from random spots of the face, Gaussian noise of 1 um
on positions and 10 urad on the yaw; the same data as ``tests/test_identify.py``);
planar_push writes ``<model>_<support>_<mode>.npz`` for the four cases of
``tests/test_identify_planar.py::test_recovers_every_parameter_within_2_percent`` (6
trajectories of 8 steps each, the same data). Unless ``--no-fit``, each file is fitted and
the recovered values are printed against the true ones.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from bilevel.identify import Dataset, identify, simulated_dataset, write_outputs

TRUE = {"mu_surface": 0.8, "mu_pusher": 0.4, "pusher_mass": 8.0, "box_mass": 1.3,
        "pusher_radius": 0.0012, "stiffness": 1500.0, "damping": 6.0}


def simulate(model: str, true: dict[str, float], B: int = 6, T: int = 8, noise: float = 1e-6,
             seed: int = 1) -> Dataset:
    """The data of ``tests/test_identify.py::simulate`` (same seeds, same numbers)."""
    return simulated_dataset({"task": {"mode": "quasi_dynamic"},
                              "contact_model": {"name": model}}, true, trajectories=B,
                             steps=T, noise=noise, seed=seed, start_spread=0.007)


#: the planar data's true values (mu_surface differs from the box's: the planar default is
#: 0.35, Hogan and Rodriguez's)
PLANAR_TRUE = {**TRUE, "mu_surface": 0.45}
#: (contact model, support friction, mode) of the planar recovery test
PLANAR_CASES = (("point", "ellipsoid", "quasi_dynamic"), ("point", "corners", "dynamic"),
                ("fdlc", "ellipsoid", "quasi_dynamic"), ("fdlc", "corners", "quasi_dynamic"))


def simulate_planar(model: str, support: str, mode: str, true: dict[str, float], B: int = 6,
                    T: int = 8, noise: float = 1e-6, seed: int = 1) -> Dataset:
    """The data of ``tests/test_identify_planar.py::simulate`` with its defaults (same seeds,
    same numbers): the points start at a random spot of the left face and are pushed by
    random forces, normal 5..25 N and tangential up to 8 N per step plus 3 N per point."""
    cfg = {"task": {"name": "planar_push", "mode": mode, "support_friction": support},
           "contact_model": {"name": model}}
    return simulated_dataset(cfg, true, trajectories=B, steps=T, noise=noise, seed=seed,
                             start_spread=0.02)


def cases(task: str) -> list[tuple[str, Dataset, dict[str, float]]]:
    """``(label, data, true values of the fitted parameters)`` of every case of ``task``."""
    out = []
    if task == "box_rotation":
        for model in ("fdlc", "point"):
            names = [n for n in TRUE if model == "fdlc" or n not in ("stiffness", "damping")]
            true = {n: TRUE[n] for n in names}
            out.append((model, simulate(model, true), true))
    else:
        for model, support, mode in PLANAR_CASES:
            names = ["mu_surface", "mu_pusher", "box_mass", "pusher_mass", "pusher_radius"]
            names += ["stiffness", "damping"] if model == "fdlc" else []
            true = {n: PLANAR_TRUE[n] for n in names}
            out.append((f"{model}_{support}_{mode}",
                        simulate_planar(model, support, mode, true), true))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=["box_rotation", "planar_push"],
                        default="box_rotation")
    parser.add_argument("--out", type=Path, default=None,
                        help="default results/identify_synthetic (box_rotation), "
                        "results/identify_planar (planar_push)")
    parser.add_argument("--no-fit", action="store_true")
    args = parser.parse_args()
    out = args.out or Path("results/identify_synthetic" if args.task == "box_rotation"
                           else "results/identify_planar")
    for label, ds, true in cases(args.task):
        names = list(true)
        out.mkdir(parents=True, exist_ok=True)
        np.savez(out / f"{label}.npz",
                 states=np.stack([t.states for t in ds.trajectories]),
                 controls=np.stack([t.controls for t in ds.trajectories]),
                 meta=np.array(json.dumps({"config": ds.config})))
        if args.no_fit:
            continue
        result = identify(ds, names)
        write_outputs(result, out / label)
        print(f"\n{label}: {ds.n_transitions} steps, {result.iterations} iterations, "
              f"{result.solves} lower-level solves, {result.wall_time_s:.1f} s; one-step "
              f"weighted RMS {result.before_one_step['weighted_rms']:.3g} -> "
              f"{result.after_one_step['weighted_rms']:.3g}")
        print("| parameter | true | start | identified | error | std. error | status |")
        print("|---|---:|---:|---:|---:|---:|---|")
        for j, name in enumerate(names):
            v, se = result.values[j], result.standard_errors[j]
            se_text = "-" if not np.isfinite(se) else f"{se:.2g}"
            why = f" ({result.reasons[j]})" if result.reasons[j] else ""
            print(f"| {name} | {true[name]:g} | {result.initial[j]:g} | {v:.5g} | "
                  f"{100 * (v / true[name] - 1):+.2f}% | {se_text} | {result.status[j]}{why} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
