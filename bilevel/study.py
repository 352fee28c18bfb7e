"""The study runner: goals x contact models, one upper-level solve each, saved atomically.

Layout of the output directory::

    config.toml          the fully resolved configuration
    runs/<id>.npz        states, controls, per-point contact forces, cost history, meta
    summary.json         {"runs": [row, ...], "versions": {...}, "machine": {...}}
    summary.csv          the same rows
    figures/*.png        drawn from the saved files (bilevel.plots)

``summary.json``/``summary.csv`` are written after every run finished (figures follow,
drawn from the saved files): a study that is interrupted leaves no summary (an old one is
removed when the study starts).
"""

from __future__ import annotations

import csv
import io
import json
import math
import platform
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from bilevel import io as bio
from bilevel.config import Config, dumps_toml, resolve
from bilevel.costs import box_rotation_cost
from bilevel.dynamics import make_dynamics
from bilevel.metrics import run_metrics
from bilevel.optimizers import get_optimizer
from bilevel.optimizers.base import ContinuationStage, OptimizerResult

__all__ = ["SUMMARY_FIELDS", "RunSpec", "StudyProgress", "plan_runs", "run_one", "run_study"]

SUMMARY_FIELDS = (
    "id", "model", "n_points", "goal_deg", "final_error_deg", "control_effort",
    "weighted_control_effort", "travel_distance", "goal_reached_step", "zero_force_steps",
    "mode_switches", "iterations", "lower_level_solves", "wall_time_s", "converged",
)


class StudyProgress:
    """Callbacks of :func:`run_study` (all no-ops here; the CLI draws a progress line)."""

    def run_started(self, index: int, total: int, spec: RunSpec) -> None:
        pass

    def iteration(self, spec: RunSpec, stage: int, iteration: int, cost: float,
                  elapsed: float) -> None:
        pass

    def run_finished(self, index: int, total: int, spec: RunSpec, row: dict[str, Any]) -> None:
        pass

    def runs_done(self, done: int, total: int) -> None:
        """Parallel execution: ``done`` of ``total`` runs have finished."""


@dataclass(frozen=True)
class RunSpec:
    """One (contact model, goal) run of a study with its resolved config."""

    id: str
    model: str
    n_points: int
    goal_deg: float
    config: Config


def _run_id(model: str, n_points: int, goal_deg: float) -> str:
    suffix = str(n_points) if model != "point" else ""
    return f"{model}{suffix}_goal{goal_deg:g}"


def plan_runs(config: Config | Mapping[str, Any] | None = None) -> list[RunSpec]:
    """The runs of a study, in order: for each contact model (and each of
    ``study.n_points`` for models that take ``n_points``), each goal."""
    from contact_models import get_contact_model_class

    cfg = resolve(config)
    runs = []
    for model in cfg.study.contact_models:
        takes_n = "n_points" in get_contact_model_class(model).parameters
        counts = cfg.study.n_points if (takes_n and cfg.study.n_points) else [None]
        for count in counts:
            data = cfg.to_dict()
            data["contact_model"]["name"] = model
            if count is not None:
                data["contact_model"]["n_points"] = count
            run_cfg = resolve(data)
            n_points = make_dynamics(run_cfg).n_points
            for goal in cfg.study.goals_deg:
                runs.append(RunSpec(_run_id(model, n_points, goal), model, n_points, goal,
                                    run_cfg))
    return runs


def initial_controls(dynamics: Any, horizon: int, total_force: float) -> np.ndarray:
    """The paper's initial guess: an equal force along +x on every point, (T, nu)."""
    per_point = np.tile([total_force / dynamics.n_points, 0.0], dynamics.n_points)
    return np.tile(per_point, (horizon, 1))


def _schedule(cfg: Config, dynamics: Any) -> list[ContinuationStage]:
    """The continuation stages: ``kappa_schedule`` for the gradients, and per stage a forward
    model smoothed by ``friction_smoothing_schedule`` (``dynamics.smoothed(eps)``, one model
    per distinct eps, shared by its stages; eps = 0 is ``dynamics`` itself)."""
    kappas = cfg.optimizer.kappa_schedule
    eps_list = cfg.optimizer.friction_smoothing_schedule or [0.0] * len(kappas)
    models: dict[float, Any] = {}
    stages = []
    for kappa, eps in zip(kappas, eps_list):
        if eps > 0 and eps not in models:
            models[eps] = dynamics.smoothed(eps)
        stages.append(ContinuationStage(kappa=kappa, dynamics=models.get(eps),
                                        label=f"friction_smoothing={eps:g}"))
    return stages


def _contact_forces(dynamics: Any, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """(T, n_points, 2) normal and tangential force per point along the replayed trajectory
    (the dynamics keeps its recent solves, so this re-solves nothing)."""
    return np.stack([np.asarray(dynamics.contact_forces(x, u), dtype=float)
                     for x, u in zip(states[:-1], controls)])


def run_one(
    spec: RunSpec, progress: Callable[[int, int, float, float], None] | None = None
) -> tuple[dict[str, Any], dict[str, np.ndarray], OptimizerResult]:
    """Solve one run; returns its summary row, its arrays and the optimizer result."""
    cfg = spec.config
    dynamics = make_dynamics(cfg)
    horizon = cfg.task.horizon
    goal = math.radians(spec.goal_deg)
    cost = box_rotation_cost(dynamics, goal, horizon=horizon, **cfg.cost.model_dump())
    u_init = initial_controls(dynamics, horizon, cfg.optimizer.initial_force)
    optimizer = get_optimizer(cfg.optimizer.name)
    result = optimizer(
        dynamics, cost, dynamics.x0, u_init, schedule=_schedule(cfg, dynamics),
        options=cfg.optimizer.options(), progress=progress,
    )
    forces = _contact_forces(dynamics, result.states, result.controls)
    metrics = run_metrics(
        result.states, result.controls, forces, goal=goal, n_points=dynamics.n_points,
        mu_pusher=cfg.task.mu_pusher, control_weight=cfg.cost.control_weight,
    )
    row = {
        "id": spec.id, "model": spec.model, "n_points": spec.n_points,
        "goal_deg": spec.goal_deg, **metrics,
        "iterations": int(result.iterations),
        "lower_level_solves": int(result.lower_level_solves),
        "wall_time_s": float(result.wall_time_s),
        "converged": bool(result.converged),
    }
    meta = {
        "id": spec.id, "model": spec.model, "n_points": spec.n_points, "goal_deg": spec.goal_deg,
        "mode": cfg.task.mode, "time_step": cfg.task.time_step, "box_side": cfg.task.box_side,
        "pusher_radius": cfg.task.pusher_radius, "mu_pusher": cfg.task.mu_pusher,
        "stop_reason": result.stop_reason, "config": cfg.to_dict(),
        "task": cfg.task.model_dump(), "contact_model": cfg.contact_model.model_dump(),
    }
    arrays = {
        "states": result.states, "controls": result.controls, "contact_forces": forces,
        "cost_history": np.asarray(result.cost_history, dtype=float),
        "meta": np.array(json.dumps(meta)),
    }
    return row, arrays, result


def environment() -> tuple[dict[str, str], dict[str, Any]]:
    """Package versions and machine facts for ``summary.json``."""
    versions = {}
    for pkg in ("bilevel", "numpy", "scipy", "clarabel", "pydantic", "matplotlib"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            continue
    import os

    machine = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.machine(),
        "cpu_count": os.cpu_count(),
    }
    return versions, machine


def _csv_text(rows: list[dict[str, Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(SUMMARY_FIELDS), extrasaction="ignore",
                            lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    return buffer.getvalue()


def _run_task(payload: dict[str, Any], seed: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """Executor task: one run from a picklable payload (the planning is deterministic, so
    the task seed is not needed)."""
    spec = RunSpec(payload["id"], payload["model"], payload["n_points"], payload["goal_deg"],
                   resolve(payload["config"]))
    row, arrays, _ = run_one(spec)
    return row, arrays


def _run_parallel(runs: list[RunSpec], out: Path, executor: Any, seed: int, resume: bool,
                  progress: StudyProgress) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    from bilevel.executors import Task, run_tasks

    tasks = [Task(spec.id, {"id": spec.id, "model": spec.model, "n_points": spec.n_points,
                            "goal_deg": spec.goal_deg, "config": spec.config.to_dict()})
             for spec in runs]
    progress.runs_done(0, len(runs))
    results = run_tasks(_run_task, tasks, executor=executor, root_seed=seed,
                        store=out / ".tasks" if resume else None, resume=resume,
                        progress=progress.runs_done)
    for index, (spec, (row, _)) in enumerate(zip(runs, results), start=1):
        progress.run_finished(index, len(runs), spec, row)
    return results


def run_study(
    config: Config | Mapping[str, Any] | None,
    out_dir: str | Path | None = None,
    *,
    progress: StudyProgress | None = None,
    figures: bool = True,
    executor: Any = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Run every (model, goal) of a study and write the results (module docstring).

    Parameters
    ----------
    executor : bilevel.executors.Executor, optional
        Runs go through it (local processes, Dask); ``None`` runs them in this process,
        with per-iteration progress. Results do not depend on the executor.
    resume : bool
        Keep each finished run in ``out_dir/.tasks`` and reuse it when the same run (same
        resolved config) is asked for again, e.g. after an interruption.

    Returns the summary dict (as written to ``summary.json``).
    """
    cfg = resolve(config)
    out = Path(out_dir) if out_dir is not None else Path("results") / cfg.study.name
    runs = plan_runs(cfg)  # validates every model's config before any solve
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("summary.json", "summary.csv"):
        (out / stale).unlink(missing_ok=True)
    bio.write_text(out / "config.toml", dumps_toml(cfg))
    rows = []
    started = time.perf_counter()
    progress = progress or StudyProgress()
    if executor is not None or resume:
        for row, arrays in _run_parallel(runs, out, executor, cfg.study.seed, resume, progress):
            bio.write_npz(out / "runs" / f"{row['id']}.npz", **arrays)
            rows.append(row)
    else:
        for index, spec in enumerate(runs, start=1):
            progress.run_started(index, len(runs), spec)

            def callback(stage, it, cost, elapsed, _spec=spec):
                progress.iteration(_spec, stage, it, cost, elapsed)

            row, arrays, _ = run_one(spec, callback)
            bio.write_npz(out / "runs" / f"{spec.id}.npz", **arrays)
            rows.append(row)
            progress.run_finished(index, len(runs), spec, row)
    versions, machine = environment()
    summary = {
        "study": cfg.study.name, "seed": cfg.study.seed, "runs": rows,
        "wall_time_s": time.perf_counter() - started, "versions": versions, "machine": machine,
    }
    bio.write_text(out / "summary.csv", _csv_text(rows))
    bio.write_json(out / "summary.json", summary)
    if figures:
        from bilevel.plots import plot_study  # drawn from the saved files only

        plot_study(out)
    return summary
