"""The validation study: every plan x controller x pad, nominal and Monte Carlo trials.

For each combination the nominal execution and ``trials`` perturbed executions run as
executor tasks (keys ``"<run id>/<controller>/<pad>/<trial>"``, seeded from the root seed
and the key, results stored under ``OUT/tasks`` for resume). The closed-loop controllers
(``"mpc"``: model-predictive control through the admittance interface, ``"mpc-position"``:
through position commands, :mod:`bilevel.validate.feedback`) draw trial k's perturbation
from the key of the open-loop controller with the same interface
(``"<run id>/admittance/<pad>/<k>"``), so that open loop and MPC are compared on identical
trials. With final yaw
:math:`\\theta_k` of trial k and goal :math:`\\theta_g` (degrees), the error is
:math:`e_k = \\theta_k - \\theta_g` and the study reports

.. math::

   \\overline{|e|} = \\frac1n \\sum_k |e_k|, \\qquad
   s_e = \\sqrt{\\frac{1}{n-1} \\sum_k (e_k - \\bar e)^2}, \\qquad
   \\text{success} = \\frac1n \\#\\{k : |e_k| < 2^\\circ\\}.

Plans whose box translates (planar pushing) also get the final position error
:math:`d_k = |p_k - p_g|` (mm): ``mean_position_error_mm``, ``std_position_error_mm``,
``nominal_position_error_mm``, ``planned_position_error_mm``, and a trial succeeds when
:math:`|e_k| < 2^\\circ` and :math:`d_k <` :data:`SUCCESS_MM` (5 mm).

Every row has ``mean_effort``, the mean over trials of the applied planner controls'
:math:`\\sum_t u_t^\\top u_t` [N^2] (open loop: the plan's). MPC rows also have the replan
timing over every replan of every trial (:data:`MPC_FIELDS`): ``replan_median_ms``,
``replan_p95_ms``, ``replan_max_ms`` (wall time of one replan), the same statistics of the
real-time factor ``real_time_factor_*`` (replan time over the planner step h; below 1 the
controller could run in real time), ``replan_iterations_mean``, ``replan_solves_median``
(lower-level solves), ``replans`` and ``replan_failures`` (replans whose optimizer raised;
the warm start's control was applied).

Outputs (all written atomically) in ``OUT``: ``validation.json`` and ``validation.csv``
(one row per plan, controller and pad), ``trials/<run id>__<controller>__<pad>.npz`` (yaw
over time per trial, perturbation parameters, the nominal run and the plan's yaw) and
``validation.png``. A trial file also holds the pad yaw ``pad_yaw_deg`` over time (read by
``bilevel identify``).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bilevel.errors import InvalidInputError
from bilevel.executors import (
    Executor,
    ResultStore,
    Task,
    atomic_write_text,
    require,
    task_seed,
)
from bilevel.executors import run_tasks as _run_tasks
from bilevel.io import write_npz
from bilevel.validate.execute import CONTROLLERS, execute_plan
from bilevel.validate.feedback import MPCController, MPCSettings, check_plan
from bilevel.validate.model import SimConfig, import_mujoco
from bilevel.validate.perturb import Perturbations, PerturbationSample
from bilevel.validate.plans import Plan, PlanError, load_results

__all__ = [
    "CONTROLLER_CHOICES",
    "MPC_CONTROLLERS",
    "MPC_FIELDS",
    "PAD_CHOICES",
    "POINT_COUNTS",
    "POSITION_FIELDS",
    "ROW_FIELDS",
    "SUCCESS_DEG",
    "SUCCESS_MM",
    "TrialSpec",
    "ValidationReport",
    "point_count_study",
    "run_trial",
    "validate",
    "validate_plans",
]

#: closed-loop controllers -> the interface (actuation) they command through
MPC_CONTROLLERS = {"mpc": "admittance", "mpc-position": "position"}
#: ``--controller`` values ("both" = admittance and position, open loop).
CONTROLLER_CHOICES = (*CONTROLLERS, "both", *MPC_CONTROLLERS)
#: ``--pad`` values: "matched" executes point plans on the point pad and FDLC plans on the
#: flat pad; "all" executes every plan on both.
PAD_CHOICES = ("matched", "point", "flat", "all")
#: Success threshold on the final yaw error (degrees).
SUCCESS_DEG = 2.0
#: Success threshold on the final position error of a translating box (mm).
SUCCESS_MM = 5.0
#: Default FDLC point counts of the point-count study.
POINT_COUNTS = (2, 3, 4, 8)

ROW_FIELDS = (
    "run_id", "model", "n_points", "goal_deg", "controller", "pad", "trials",
    "mean_abs_error_deg", "std_error_deg", "success_rate", "mean_error_deg",
    "mean_final_deg", "std_final_deg", "nominal_final_deg", "nominal_error_deg",
    "planned_final_deg",
)
#: extra columns of closed-loop rows (and the effort of every row when MPC rows exist)
MPC_FIELDS = (
    "mean_effort", "replan_median_ms", "replan_p95_ms", "replan_max_ms",
    "real_time_factor_median", "real_time_factor_p95", "real_time_factor_max",
    "replan_iterations_mean", "replan_solves_median", "replans", "replan_failures",
)
#: extra columns of plans whose box translates (planar pushing)
POSITION_FIELDS = (
    "goal_x_mm", "goal_y_mm", "mean_position_error_mm", "std_position_error_mm",
    "nominal_position_error_mm", "planned_position_error_mm",
)


@dataclass(frozen=True)
class TrialSpec:
    """Payload of one trial task: what to execute and how; ``nominal`` ignores ``perturb``.

    ``mpc`` holds the closed-loop settings of an MPC controller. ``sample_key`` (with
    ``root_seed``), when given, seeds the perturbation instead of the task's own seed: the
    key of the open-loop trial that this one is compared with.
    """

    plan: Plan
    controller: str
    pad: str
    sim: SimConfig
    perturb: Perturbations
    nominal: bool = False
    mpc: MPCSettings | None = None
    sample_key: str | None = None
    root_seed: int = 0


def actuation_of(controller: str) -> str:
    """The interface a controller commands through: ``admittance`` or ``position``."""
    return MPC_CONTROLLERS.get(controller, controller)


def run_trial(spec: TrialSpec, seed: np.random.SeedSequence) -> dict[str, Any]:
    """Task function: draw the trial's perturbation from ``seed`` (or from ``sample_key``)
    and execute the plan, open loop or with the MPC controller.

    Returns a dict with ``final_yaw_deg``, ``horizon_yaw_deg``, ``time``, ``yaw_deg``,
    ``pusher``, ``force``, the executed ``params``, ``effort`` and, for MPC, ``mpc`` (the
    controller's summary, :meth:`~bilevel.validate.feedback.MPCController.summary`).
    """
    if spec.sample_key is not None:
        seed = task_seed(spec.root_seed, spec.sample_key)
    rng = np.random.default_rng(seed)
    if spec.nominal:
        sample = PerturbationSample.nominal()
    else:
        sample = spec.perturb.sample(rng, spec.plan.horizon)
    policy = None
    if spec.controller in MPC_CONTROLLERS:
        policy = MPCController(spec.mpc or MPCSettings())
    ex = execute_plan(spec.plan, actuation_of(spec.controller), spec.pad, spec.sim, sample,
                      policy=policy)
    controls = spec.plan.controls if ex.controller is None else ex.controller["controls"]
    return {
        "effort": float(np.sum(controls * controls)),
        "mpc": ex.controller,
        "final_yaw_deg": math.degrees(ex.final_yaw),
        "horizon_yaw_deg": math.degrees(ex.horizon_yaw),
        "time": ex.time.astype(np.float64),
        "yaw_deg": np.degrees(ex.yaw),
        "pusher": ex.pusher,
        "force": ex.force,
        "pad_yaw_deg": np.degrees(ex.pad_yaw),
        "params": ex.params,
        "position": ex.position,
        "final_position": ex.final_position,
        "horizon_position": ex.horizon_position,
    }


@dataclass
class ValidationReport:
    """Rows of ``validation.json`` and the files written."""

    rows: list[dict[str, Any]]
    out: Path
    files: list[Path] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)

    def row(self, run_id: str, controller: str, pad: str) -> dict[str, Any]:
        for r in self.rows:
            if (r["run_id"], r["controller"], r["pad"]) == (run_id, controller, pad):
                return r
        raise KeyError((run_id, controller, pad))


def _choice(name: str, value: Any, allowed: Sequence[str]) -> str:
    if value not in allowed:
        raise InvalidInputError(name, f"unknown {name} {value!r}; allowed: {', '.join(allowed)}")
    return value


def _pads_for(plan: Plan, pad: str) -> list[str]:
    if pad == "matched":
        return ["point" if plan.n_points == 1 else "flat"]
    if pad == "all":
        return ["point", "flat"]
    return [pad]


def _controllers(controller: str | Sequence[str]) -> list[str]:
    """The controllers to run, in order, with "both" expanded and duplicates dropped."""
    names = [controller] if isinstance(controller, str) else list(controller)
    if not names:
        raise InvalidInputError("controller", f"no controller given; allowed: "
                                f"{', '.join(CONTROLLER_CHOICES)}")
    out: list[str] = []
    for name in names:
        _choice("controller", name, CONTROLLER_CHOICES)
        for c in (CONTROLLERS if name == "both" else (name,)):
            if c not in out:
                out.append(c)
    return out


def _combo_key(plan: Plan, controller: str, pad: str) -> str:
    return f"{plan.run_id}/{controller}/{pad}"


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _save_npz(path: Path, **arrays: Any) -> Path:
    return write_npz(path, **arrays)


def _csv_text(rows: Iterable[dict[str, Any]], fields: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(fields), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.10g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _stack(arrays: list[np.ndarray]) -> np.ndarray:
    """Stack equal-length traces (they are, for one plan), padding with NaN otherwise."""
    k = max(a.shape[0] for a in arrays)
    out = np.full((len(arrays), k, *arrays[0].shape[1:]), np.nan)
    for i, a in enumerate(arrays):
        out[i, : a.shape[0]] = a
    return out


def _position_errors_mm(plan: Plan, trials: list[dict[str, Any]]) -> np.ndarray:
    finals = np.array([t["final_position"] for t in trials], dtype=float).reshape(-1, 2)
    return 1e3 * np.linalg.norm(finals - plan.goal_position, axis=1)


def _replan_fields(trials: list[dict[str, Any]], planner_step: float) -> dict[str, Any]:
    """The :data:`MPC_FIELDS` timing columns over every replan of ``trials``."""
    wall = np.concatenate([t["mpc"]["wall_time_s"] for t in trials])
    iters = np.concatenate([t["mpc"]["iterations"] for t in trials])
    solves = np.concatenate([t["mpc"]["lower_level_solves"] for t in trials])
    failed = np.concatenate([t["mpc"]["failed"] for t in trials])
    if wall.size == 0:
        return {}
    rtf = wall / planner_step
    return {
        "replan_median_ms": float(1e3 * np.median(wall)),
        "replan_p95_ms": float(1e3 * np.percentile(wall, 95)),
        "replan_max_ms": float(1e3 * np.max(wall)),
        "real_time_factor_median": float(np.median(rtf)),
        "real_time_factor_p95": float(np.percentile(rtf, 95)),
        "real_time_factor_max": float(np.max(rtf)),
        "replan_iterations_mean": float(np.mean(iters)),
        "replan_solves_median": float(np.median(solves)),
        "replans": int(wall.size),
        "replan_failures": int(np.sum(failed)),
    }


def _summarise(plan: Plan, controller: str, pad: str, nominal: dict[str, Any],
               trials: list[dict[str, Any]]) -> dict[str, Any]:
    finals = np.array([t["final_yaw_deg"] for t in trials], dtype=float)
    err = finals - plan.goal_deg
    n = len(trials)
    success = np.abs(err) < SUCCESS_DEG
    position: dict[str, Any] = {}
    if plan.translating:
        dist = _position_errors_mm(plan, trials)
        success = success & (dist < SUCCESS_MM)
        goal = plan.goal_position
        position = {
            "goal_x_mm": float(1e3 * goal[0]), "goal_y_mm": float(1e3 * goal[1]),
            "mean_position_error_mm": float(np.mean(dist)) if n else float("nan"),
            "std_position_error_mm": float(np.std(dist, ddof=1)) if n > 1 else 0.0,
            "nominal_position_error_mm": float(_position_errors_mm(plan, [nominal])[0]),
            "planned_position_error_mm": float(1e3 * np.linalg.norm(plan.position[-1] - goal)),
        }
    return {
        "run_id": plan.run_id,
        "model": plan.model,
        "n_points": plan.n_points,
        "goal_deg": float(plan.goal_deg),
        "controller": controller,
        "pad": pad,
        "trials": n,
        "mean_abs_error_deg": float(np.mean(np.abs(err))) if n else float("nan"),
        "std_error_deg": float(np.std(err, ddof=1)) if n > 1 else 0.0,
        "success_rate": float(np.mean(success)) if n else float("nan"),
        "mean_error_deg": float(np.mean(err)) if n else float("nan"),
        "mean_final_deg": float(np.mean(finals)) if n else float("nan"),
        "std_final_deg": float(np.std(finals, ddof=1)) if n > 1 else 0.0,
        "nominal_final_deg": float(nominal["final_yaw_deg"]),
        "nominal_error_deg": float(nominal["final_yaw_deg"] - plan.goal_deg),
        "planned_final_deg": float(np.degrees(plan.yaw[-1])),
        "mean_effort": float(np.mean([t["effort"] for t in trials])) if n else float("nan"),
        **position,
        **(_replan_fields(trials, plan.task.time_step)
           if n and controller in MPC_CONTROLLERS else {}),
    }


def validate_plans(
    plans: Sequence[Plan],
    out: str | os.PathLike[str],
    *,
    trials: int = 100,
    controller: str | Sequence[str] = "admittance",
    pad: str = "matched",
    perturb: Perturbations | None = None,
    sim: SimConfig | None = None,
    seed: int = 0,
    executor: Executor | None = None,
    resume: bool = True,
    figure: bool = True,
    progress: Callable[[int, int], None] | None = None,
    name: str = "validation",
    extra_settings: dict[str, Any] | None = None,
    mpc: MPCSettings | None = None,
) -> ValidationReport:
    """Execute ``plans`` (nominal plus ``trials`` perturbed runs each) and write the outputs.

    Parameters
    ----------
    plans : sequence of Plan
        Plans with unique run ids.
    out : path-like
        Output directory.
    trials : int
        Monte Carlo trials per plan, controller and pad (>= 1).
    controller : str or sequence of str
        Controller(s): ``"admittance"``, ``"position"`` (open loop), ``"both"`` (the two),
        ``"mpc"``, ``"mpc-position"`` (closed loop through the admittance or position
        interface, :mod:`bilevel.validate.feedback`).
    pad : {"matched", "point", "flat", "all"}
        Executed pad(s); "matched" = point pad for point plans, flat pad for FDLC plans.
    perturb : Perturbations, optional
        Perturbation magnitudes (default: :class:`Perturbations` defaults).
    sim : SimConfig, optional
        Simulation settings.
    seed : int
        Root seed; results depend only on it and the task keys.
    executor : Executor, optional
        Where trials run (default: serial in this process).
    resume : bool
        Reuse trial results stored under ``out/tasks``.
    figure : bool
        Write ``<name>.png`` (needs matplotlib).
    progress : callable, optional
        ``progress(done, total)``.
    name : str
        Stem of the summary files (``validation`` -> ``validation.json/.csv/.png``).
    extra_settings : dict, optional
        Added to the ``settings`` object of the JSON file.
    mpc : MPCSettings, optional
        Settings of the MPC controllers (default :class:`MPCSettings`).

    Returns
    -------
    ValidationReport
    """
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise InvalidInputError("trials", f"must be an integer >= 1, got {trials!r}")
    controllers = _controllers(controller)
    _choice("pad", pad, PAD_CHOICES)
    if mpc is not None and not isinstance(mpc, MPCSettings):
        raise InvalidInputError("mpc", f"must be MPCSettings, got {type(mpc).__name__}")
    closed_loop = any(c in MPC_CONTROLLERS for c in controllers)
    mpc = (mpc or MPCSettings()) if closed_loop else None
    perturb = perturb or Perturbations()
    sim = sim or SimConfig()
    plans = list(plans)
    if not plans:
        raise InvalidInputError("plans", "no plans to validate")
    ids = [p.run_id for p in plans]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise InvalidInputError("plans", f"duplicate run ids: {', '.join(dup)}")
    if closed_loop:
        for p in plans:  # fail early: MPC rebuilds the planner's model from the plan
            check_plan(p)
    import_mujoco()  # fail early, with the pip extra named, rather than in every task
    if figure:
        require("matplotlib", "mujoco", "the validation figure")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    combos = [(p, c, pd) for p in plans for c in controllers for pd in _pads_for(p, pad)]
    tasks: list[Task] = []
    for p, c, pd in combos:
        base = _combo_key(p, c, pd)
        # resolved per plan (the contact model's replan stages), so that a trial's key says
        # what ran
        settings_c = mpc.for_model(p.model, p.task_name) if c in MPC_CONTROLLERS else None
        # closed loop draws the perturbations of the open-loop trial with its interface
        paired = _combo_key(p, actuation_of(c), pd) if c in MPC_CONTROLLERS else None
        tasks.append(Task(f"{base}/nominal", TrialSpec(p, c, pd, sim, perturb, nominal=True,
                                                       mpc=settings_c)))
        tasks.extend(Task(f"{base}/{i:04d}", TrialSpec(
            p, c, pd, sim, perturb, mpc=settings_c,
            sample_key=None if paired is None else f"{paired}/{i:04d}", root_seed=seed))
            for i in range(trials))
    results = _run_tasks(run_trial, tasks, executor=executor, root_seed=seed,
                         store=ResultStore(out / "tasks"), resume=resume, progress=progress)

    rows: list[dict[str, Any]] = []
    files: list[Path] = []
    per = trials + 1
    series: list[dict[str, Any]] = []
    for j, (p, c, pd) in enumerate(combos):
        chunk = results[j * per : (j + 1) * per]
        nominal, trs = chunk[0], chunk[1:]
        row = _summarise(p, c, pd, nominal, trs)
        rows.append(row)
        yaw = _stack([t["yaw_deg"] for t in trs])
        params = {k: np.array([t["params"][k] for t in trs], dtype=float)
                  for k in ("mu_pusher", "mu_surface", "pad_width", "pad_offset", "box_side",
                            "friction_torque", "max_noise")}
        path = out / "trials" / f"{_safe(p.run_id)}__{c}__{pd}.npz"
        positions = {}
        if p.translating:
            positions = {
                "position": _stack([t["position"] for t in trs]),
                "final_position": np.array([t["final_position"] for t in trs]),
                "nominal_position": nominal["position"],
                "plan_position": p.position,
                "goal_position": p.goal_position,
            }
        # the pad yaw (for bilevel identify); trials stored by an older version lack it
        pad_yaw = ({"pad_yaw_deg": _stack([t["pad_yaw_deg"] for t in trs])}
                   if all("pad_yaw_deg" in t for t in trs) else {})
        closed = {}
        if c in MPC_CONTROLLERS:  # per trial and replan
            closed = {
                f"replan_{k}": np.stack([t["mpc"][k] for t in trs])
                for k in ("wall_time_s", "iterations", "lower_level_solves", "failed")
            }
            closed.update(mpc_controls=np.stack([t["mpc"]["controls"] for t in trs]),
                          mpc_measured=np.stack([t["mpc"]["measured"] for t in trs]),
                          mpc_predicted=np.stack([t["mpc"]["predicted"] for t in trs]))
        files.append(_save_npz(
            path,
            time=trs[0]["time"],
            yaw_deg=yaw,
            final_yaw_deg=np.array([t["final_yaw_deg"] for t in trs]),
            horizon_yaw_deg=np.array([t["horizon_yaw_deg"] for t in trs]),
            error_deg=np.array([t["final_yaw_deg"] for t in trs]) - p.goal_deg,
            pusher=_stack([t["pusher"] for t in trs]),
            force=_stack([t["force"] for t in trs]),
            nominal_yaw_deg=nominal["yaw_deg"],
            nominal_time=nominal["time"],
            plan_time=np.arange(p.horizon + 1) * p.task.time_step,
            plan_yaw_deg=np.degrees(p.yaw),
            goal_deg=np.array(p.goal_deg),
            meta=np.array(json.dumps({"run_id": p.run_id, "model": p.model,
                                      "n_points": p.n_points, "controller": c, "pad": pd,
                                      "seed": seed, "trials": trials})),
            effort=np.array([t["effort"] for t in trs]),
            **{f"param_{k}": v for k, v in params.items()},
            **positions,
            **pad_yaw,
            **closed,
        ))
        series.append({"row": row, "time": trs[0]["time"], "yaw_deg": yaw,
                       "plan_time": np.arange(p.horizon + 1) * p.task.time_step,
                       "plan_yaw_deg": np.degrees(p.yaw), **positions})

    translating = any(p.translating for p in plans)
    settings = {
        "trials": trials, "seed": seed,
        "controller": controllers[0] if len(controllers) == 1 else controllers, "pad": pad,
        **({"mpc": mpc.as_dict()} if mpc is not None else {}),
        # what ran: the settings with each kind of plan's defaults (MPCSettings.for_model),
        # keyed "task/model"
        **({"mpc_by_plan": {f"{t}/{m}": mpc.for_model(m, t).as_dict()
                            for t, m in sorted({(p.task_name, p.model) for p in plans})}}
           if mpc is not None and any(c in MPC_CONTROLLERS for c in controllers) else {}),
        "success_threshold_deg": SUCCESS_DEG, "perturbations": perturb.as_dict(),
        **({"success_threshold_mm": SUCCESS_MM} if translating else {}),
        "sim": asdict(sim),
        **(extra_settings or {}),
    }
    doc = {"runs": _json_safe(rows), "settings": _json_safe(settings)}
    files.append(atomic_write_text(out / f"{name}.json", json.dumps(doc, indent=2) + "\n"))
    fields = ROW_FIELDS + POSITION_FIELDS if translating else ROW_FIELDS
    if closed_loop:
        fields = fields + MPC_FIELDS
    files.append(atomic_write_text(out / f"{name}.csv", _csv_text(rows, fields)))
    if figure:
        from bilevel.validate.figure import experiment_figure, planar_figure

        draw = planar_figure if translating else experiment_figure
        files.append(draw(series, out / f"{name}.png"))
    return ValidationReport(rows=rows, out=out, files=files, settings=settings)


def _select(plans: list[Plan], models: Sequence[str] | None, n_points: Sequence[int] | None,
            goals: Sequence[float] | None) -> list[Plan]:
    sel = plans
    if models:
        sel = [p for p in sel if p.model in models]
    if n_points:
        sel = [p for p in sel if p.n_points in n_points]
    if goals:
        sel = [p for p in sel if any(abs(p.goal_deg - g) < 1e-9 for g in goals)]
    return sel


def validate(
    results_dir: str | os.PathLike[str],
    out: str | os.PathLike[str] | None = None,
    *,
    models: Sequence[str] | None = None,
    n_points: Sequence[int] | None = None,
    goals: Sequence[float] | None = None,
    **kwargs: Any,
) -> ValidationReport:
    """Validate the plans of a results directory (see :func:`validate_plans`).

    Parameters
    ----------
    results_dir : path-like
        Directory with ``summary.json`` and ``runs/*.npz``.
    out : path-like, optional
        Output directory (default ``RESULTS_DIR/validation``).
    models, n_points, goals : sequences, optional
        Keep only plans of these models, point counts and goals (degrees).
    **kwargs
        Passed to :func:`validate_plans`.
    """
    plans = load_results(results_dir)
    sel = _select(plans, models, n_points, goals)
    if not sel:
        avail = ", ".join(f"{p.run_id} ({p.model}, N={p.n_points}, {p.goal_deg:g} deg)"
                          for p in plans) or "none"
        raise PlanError(str(results_dir), f"no plan matches the selection (models={models}, "
                        f"n_points={n_points}, goals={goals}); available: {avail}")
    out = Path(out) if out is not None else Path(results_dir) / "validation"
    return validate_plans(sel, out, **kwargs)


def point_count_study(
    results_dir: str | os.PathLike[str],
    out: str | os.PathLike[str] | None = None,
    *,
    counts: Sequence[int] = POINT_COUNTS,
    goals: Sequence[float] | None = None,
    **kwargs: Any,
) -> ValidationReport:
    """FDLC point-count study: plans with N = ``counts`` points executed on the same pad.

    Every FDLC plan (``model != "point"``) with a point count in ``counts`` runs on the
    flat pad of one width (``sim.pad_width``, default the plans' 5 mm), so that only the
    planner's N differs. Writes ``point_count.json/.csv/.png`` in ``out`` (default
    ``RESULTS_DIR/validation/point_count``) with one row per N and goal.

    Raises
    ------
    PlanError
        No FDLC plan with any of the requested point counts.
    """
    plans = load_results(results_dir)
    counts = [int(c) for c in counts]
    sel = [p for p in _select(plans, None, counts, goals) if p.model != "point"]
    if not sel:
        have = sorted({p.n_points for p in plans if p.model != "point"})
        raise PlanError(str(results_dir), f"no FDLC plan with n_points in {counts}; FDLC "
                        f"point counts present: {have or 'none'}")
    missing = sorted(set(counts) - {p.n_points for p in sel})
    kwargs["pad"] = "flat"
    sim = kwargs.get("sim") or SimConfig()
    if sim.pad_width is None:
        widths = {p.contact_model.width for p in sel}
        if len(widths) > 1:
            # one executed pad for every N: the widest planned pad
            sim = sim.with_(pad_width=max(widths))
    kwargs["sim"] = sim
    out = Path(out) if out is not None else Path(results_dir) / "validation" / "point_count"
    extra = {"point_counts": counts, "missing_point_counts": missing}
    return validate_plans(sel, out, name="point_count", extra_settings=extra, **kwargs)
