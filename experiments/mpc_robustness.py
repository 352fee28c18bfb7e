"""Robustness of open loop and MPC execution to growing friction and pad-width errors.

The paper's experimental question asked again with feedback: does the point or the FDLC
plan, executed open loop or by the closed-loop MPC controller
(:mod:`bilevel.validate.feedback`), tolerate larger perturbations? The amplitude ``s`` of
the pusher and surface friction and the pad width perturbations (``mu_pusher``,
``mu_surface``, ``pad_width``, each a factor ``1 + U(-s, s)``) is raised level by level;
the other perturbations stay at their defaults (pad offset 0.5 mm, box size 5 %, force
noise 0.5 N). Every level is one :func:`bilevel.validate.validate_plans` call on the same
seeds, open loop (admittance) and MPC on identical trials; the sweep stops for a contact
model and controller once its success rate at every goal is below ``--stop`` (0.5).

Writes ``OUT/robustness.json`` (the rows of every level) and ``OUT/robustness.png``
(success rate and mean absolute error against the amplitude). Each level's validation
files stay under ``OUT/level_<s>/`` (rerunning resumes from the stored trials).

    python experiments/mpc_robustness.py results/box_rotation --out results/mpc_robustness \\
        --trials 20 --amplitudes 0.3 0.5 0.7 0.9 --goal 20
"""

from __future__ import annotations

import argparse
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from bilevel.executors import atomic_write_bytes, atomic_write_text, make_executor
from bilevel.validate import MPCSettings, Perturbations, SimConfig, load_results, validate_plans
from bilevel.validate.command import add_mpc_arguments, mpc_settings


def sweep(results_dir: str, out: Path, amplitudes: list[float], trials: int,
          goals: list[float] | None, controllers: list[str], mpc: MPCSettings, seed: int,
          workers: int | None, stop: float, pad: str) -> dict[str, Any]:
    plans = [p for p in load_results(results_dir)
             if not goals or any(abs(p.goal_deg - g) < 1e-9 for g in goals)]
    if not plans:
        raise SystemExit(f"no plans in {results_dir} for goals {goals}")
    levels: list[dict[str, Any]] = []
    active = {(p.model, c) for p in plans for c in controllers}
    with make_executor("local", workers=workers) as executor:
        for s in amplitudes:
            if not active:
                break
            run = [p for p in plans if any((p.model, c) in active for c in controllers)]
            ctrls = [c for c in controllers if any((p.model, c) in active for p in run)]
            perturb = Perturbations(mu_pusher=s, mu_surface=s, pad_width=s)
            report = validate_plans(run, out / f"level_{s:g}", trials=trials,
                                    controller=ctrls, pad=pad, perturb=perturb,
                                    sim=SimConfig(), seed=seed, executor=executor,
                                    figure=False, mpc=mpc)
            rows = [{**r, "amplitude": s} for r in report.rows
                    if (r["model"], r["controller"]) in active]
            levels.append({"amplitude": s, "rows": rows})
            for model, c in sorted(active):
                rates = [r["success_rate"] for r in rows
                         if r["model"] == model and r["controller"] == c]
                print(f"amplitude {s:g}: {model:6s} {c:10s} success "
                      + " ".join(f"{v:.2f}" for v in rates), flush=True)
                if rates and max(rates) < stop:
                    active.discard((model, c))
    return {"amplitudes": amplitudes, "trials": trials, "seed": seed, "pad": pad,
            "stop": stop, "mpc": mpc.as_dict(), "levels": levels}


def figure(doc: dict[str, Any], path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = [r for level in doc["levels"] for r in level["rows"]]
    series: dict[tuple[str, str], dict[float, list[dict[str, Any]]]] = {}
    for r in rows:
        label = "point" if r["model"] == "point" else f"{r['model']} N={r['n_points']}"
        series.setdefault((label, r["controller"]), {}).setdefault(r["amplitude"], []).append(r)
    fig = Figure(figsize=(9.0, 3.8), dpi=110)
    FigureCanvasAgg(fig)
    ax_s, ax_e = fig.subplots(1, 2)
    colors = {"point": "tab:red"}
    for (label, controller), by_level in sorted(series.items()):
        amps = sorted(by_level)
        success = [100 * np.mean([r["success_rate"] for r in by_level[a]]) for a in amps]
        error = [np.mean([r["mean_abs_error_deg"] for r in by_level[a]]) for a in amps]
        color = colors.get(label, "tab:blue")
        closed = controller.startswith("mpc")
        style = dict(ls="-" if closed else "--", marker="o" if closed else "s",
                     fillstyle="full" if closed else "none", color=color, ms=4,
                     label=f"{label}, {'MPC' if closed else 'open loop'}")
        ax_s.plot(amps, success, **style)
        ax_e.plot(amps, error, **style)
    ax_s.axhline(50, color="k", lw=0.6, ls=":")
    ax_s.set_xlabel("perturbation amplitude s of mu_p, mu_s, pad width")
    ax_s.set_ylabel("success (|final yaw error| < 2 deg) [%]")
    ax_s.set_ylim(-3, 103)
    ax_e.set_xlabel("perturbation amplitude s of mu_p, mu_s, pad width")
    ax_e.set_ylabel("mean |final yaw error| [deg]")
    for ax in (ax_s, ax_e):
        ax.grid(alpha=0.3)
    ax_s.legend(fontsize=7)
    goals = sorted({r["goal_deg"] for r in rows})
    fig.suptitle(f"goals {', '.join(f'{g:g}' for g in goals)} deg, {doc['trials']} trials "
                 "per level and goal (mean over goals)", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return atomic_write_bytes(path, buf.getvalue())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results_dir")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--amplitudes", type=float, nargs="+", default=[0.3, 0.5, 0.7, 0.9])
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--goal", type=float, action="append", default=None)
    p.add_argument("--controller", action="append", default=None,
                   help="controllers (default admittance and mpc)")
    p.add_argument("--pad", default="flat")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--stop", type=float, default=0.5,
                   help="drop a model and controller once its success is below this at "
                   "every goal")
    add_mpc_arguments(p)  # the --mpc-* options of bilevel validate
    args = p.parse_args()
    doc = sweep(args.results_dir, args.out, args.amplitudes, args.trials, args.goal,
                args.controller or ["admittance", "mpc"], mpc_settings(args), args.seed,
                args.workers, args.stop, args.pad)
    args.out.mkdir(parents=True, exist_ok=True)
    clean = json.loads(json.dumps(doc, default=lambda v: None if isinstance(v, float)
                                  and not math.isfinite(v) else v))
    atomic_write_text(args.out / "robustness.json", json.dumps(clean, indent=2) + "\n")
    print(f"wrote {figure(doc, args.out / 'robustness.png')}")


if __name__ == "__main__":
    main()
