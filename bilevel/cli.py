"""The ``bilevel`` command: run studies, list plugins, redraw figures, check gradients,
identify parameters.

Errors print one line (``bilevel: error: ...``) and exit non-zero: 2 for bad input
(configuration, arguments, files, an output directory in use or holding other results), 1
for a failed solve, 3 when ``check-gradients`` finds an error above its tolerance (or could
check nothing), 130 when interrupted. A broken pipe (``bilevel list | head``) ends quietly.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bilevel.errors import BilevelError, BilevelWarning, SolverError

EXIT_INPUT, EXIT_SOLVE, EXIT_CHECK, EXIT_INTERRUPT = 2, 1, 3, 130

RUN_RULES = """\
Run every (contact model, goal) of a study and write the results.

Output directory (--out, default results/<study.name>):
  - it belongs to one command at a time: a second `bilevel run` (or `bilevel plot`) on it
    fails at once and names the first (its pid is in OUT/.bilevel.lock while it runs);
  - it must be new, empty, or hold results of the same configuration (same config hash);
    results of another configuration are replaced only with --overwrite, and a non-empty
    directory without bilevel results is refused; nothing is written outside it;
  - the summary and figures are removed when the run starts and written at the end, and
    run files the study does not plan are removed: OUT never mixes two studies;
  - every run file is saved as its run finishes, so --resume continues an interrupted or
    failed invocation of the same configuration, whatever options it had.
study.name is one path component (letters, digits and ._-).
"""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit code 2
        raise _UsageError(message)


class _UsageError(Exception):
    pass


class _Terminal:
    """Progress lines: on a TTY a live line rewritten in place plus a line per finished step;
    in a log (not a TTY) only the finished steps, one plain line each, so that logs and CI
    show what happened and when."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.live = bool(getattr(self.stream, "isatty", lambda: False)())
        self.started = time.perf_counter()

    def elapsed(self) -> str:
        return f"{time.perf_counter() - self.started:.1f} s"

    def line(self, text: str) -> None:
        if self.live:
            self.stream.write("\r\033[K" + text)
            self.stream.flush()

    def done(self, text: str) -> None:
        self.stream.write(("\r\033[K" if self.live else "") + text + "\n")
        self.stream.flush()


class _RunProgress:
    """``run i/n id``: stages and iterations live on a terminal; in a log one line per
    finished continuation stage, per finished run and per study step, with times."""

    def __init__(self, term: _Terminal):
        self.term = term
        self.where = ""
        self.stage: tuple[str, int] | None = None  # (run id, stage) being reported
        self.stage_started = 0.0
        self.last: tuple[int, float] = (0, 0.0)  # iteration, cost of the current stage
        self.n_stages = 0

    def _stage_done(self) -> None:
        if self.stage is not None:
            iteration, cost = self.last
            self.term.done(f"{self.where}: stage {self.stage[1] + 1}/{self.n_stages} done, "
                           f"{iteration} iterations, cost {cost:.6g}, "
                           f"{time.perf_counter() - self.stage_started:.1f} s")
            self.stage = None

    def run_started(self, index, total, spec) -> None:
        self.where = f"run {index}/{total} {spec.id}"
        self.n_stages = len(spec.config.optimizer.kappa_schedule)
        self.stage = None
        self.term.line(self.where)

    def iteration(self, spec, stage, iteration, cost, elapsed) -> None:
        if self.stage != (spec.id, stage):
            self._stage_done()
            self.stage = (spec.id, stage)
            self.stage_started = time.perf_counter()
        self.last = (iteration, cost)
        self.term.line(f"{self.where}: stage {stage + 1}/{self.n_stages} iteration {iteration}"
                       f" cost {cost:.4g} ({self.term.elapsed()})")

    def runs_done(self, done, total) -> None:
        self.term.line(f"{done}/{total} runs finished, {self.term.elapsed()} "
                       "(--workers 1 shows every iteration)")

    def run_finished(self, index, total, spec, row) -> None:
        self._stage_done()
        self.where = f"run {index}/{total} {spec.id}"
        from bilevel.tasks import get_task_class

        shown = get_task_class(spec.config.task.name).metric_fields[:2]
        metrics = ", ".join(f"{k} {_cell(k, row[k])}" for k in shown if k in row)
        state = "converged" if row["converged"] else "not converged"
        self.term.done(f"{self.where}: {metrics}, {row['iterations']} iterations, "
                       f"{state}, {row['wall_time_s']:.1f} s (at {self.term.elapsed()})")

    def note(self, message: str) -> None:
        self.term.done(f"{message} (at {self.term.elapsed()})")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {value}")
    return value


def _finite_float(minimum: float, *, strict: bool) -> Any:
    """An argparse type: a finite float > minimum (strict) or >= minimum."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        ok = math.isfinite(value) and (value > minimum if strict else value >= minimum)
        if not ok:
            bound = f"> {minimum:g}" if strict else f">= {minimum:g}"
            raise argparse.ArgumentTypeError(f"must be a finite number {bound}, got {text}")
        return value

    return parse


def _load_config(path: str | None, overrides: Sequence[str]) -> Any:
    from bilevel.config import apply_overrides, load, resolve

    return resolve(apply_overrides(load(path), list(overrides)))


def _cmd_run(args: argparse.Namespace) -> int:
    from bilevel.executors import make_executor
    from bilevel.io import DirectoryInUseError, lock_holder
    from bilevel.study import check_output, config_hash, plan_runs, run_study

    if args.address is not None and args.executor != "dask":
        raise _UsageError("--address is only used with --executor dask")
    cfg = _load_config(args.config, args.set)
    out = Path(args.out) if args.out else Path("results") / cfg.study.name
    if args.dry_run:
        runs = plan_runs(cfg)
        owner = lock_holder(out)
        if owner is not None:
            raise DirectoryInUseError(str(out), f"is in use by {owner.get('command')} (pid "
                                      f"{owner.get('pid')})")
        rule = check_output(out, config_hash(cfg), overwrite=args.overwrite)
        what = {"new": "a new directory", "same": "results of this configuration, replaced",
                "replace": "results of another configuration, removed (--overwrite)"}[rule]
        plural = "s" if len(runs) != 1 else ""
        print(f"{len(runs)} run{plural} into {out} ({what}): {', '.join(s.id for s in runs)}")
        return 0
    n_runs = len(cfg.study.goals) * len(cfg.study.contact_models)
    workers = args.workers or min(n_runs, os.cpu_count() or 1)
    if args.executor == "local" and workers == 1:
        executor = None  # in this process, with per-iteration progress
    else:
        executor = make_executor(args.executor, workers, args.address)
    try:
        summary = run_study(cfg, out, progress=_RunProgress(_Terminal()),
                            figures=not args.no_figures, executor=executor, resume=args.resume,
                            overwrite=args.overwrite)
    finally:
        if executor is not None:
            executor.close()
    from bilevel.tasks import get_task_class

    _print_table(summary["runs"], get_task_class(cfg.task.name).metric_fields)
    reused = len(summary["reused_runs"])
    count = len(summary["runs"])
    runs = f"{count} run{'s' if count != 1 else ''}" + (f" ({reused} reused)" if reused else "")
    figures = (f", figures {summary['figures_time_s']:.1f} s" if not args.no_figures
               else ", no figures")
    print(f"results in {out}: {runs} in {summary['wall_time_s']:.1f} s{figures}, "
          f"total {summary['total_time_s']:.1f} s")
    return 0


#: how the summary table prints some columns (others: integers as they are, floats .6g)
_FORMATS = {"final_error_deg": "{:+.4f}", "control_effort": "{:.1f}",
            "travel_distance": "{:.5f}", "wall_time_s": "{:.2f}"}


def _cell(key: str, value: Any) -> str:
    if key in _FORMATS:
        return _FORMATS[key].format(value)
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _print_table(rows: list[dict[str, Any]], metric_fields: Sequence[str]) -> None:
    skip = {"weighted_control_effort"}
    cols = (["id"] + [k for k in metric_fields if k not in skip]
            + ["iterations", "lower_level_solves", "wall_time_s", "converged"])
    cells = [cols] + [[_cell(c, r[c]) for c in cols] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(cols))]
    for row in cells:
        print("  ".join(cell.rjust(w) for cell, w in zip(row, widths)))
    if any(r.get("goal_reached_step") == -1 for r in rows):
        print("goal_reached_step -1: the yaw never came within 0.5 deg of the goal")


def _cmd_list(args: argparse.Namespace) -> int:
    import contact_models
    from bilevel import tasks
    from bilevel.optimizers import optimizers
    from bilevel.solvers import backends

    def problems(registry) -> None:
        for entry in registry.broken():
            print(f"  {entry.name:<20} BROKEN: {entry.describe()} {entry.error}")
        for entry in registry.shadowed():
            print(f"  {entry.name:<20} IGNORED: {entry.describe()} has the name of a "
                  "built-in")

    print("tasks:")
    for entry in tasks.registry.entries():
        print(f"  {entry.name:<20} {entry.source}")
    problems(tasks.registry)
    print("contact models:")
    for entry in contact_models.registry.entries():
        print(f"  {entry.name:<20} {entry.source}")
    problems(contact_models.registry)
    print("solvers:")
    for entry in backends.entries():
        state = "installed" if entry.obj.installed() else (
            f"not installed: pip install 'bilevel[{entry.obj.extra}]'")
        print(f"  {entry.name:<20} {entry.source}; {state}")
    problems(backends)
    print("optimizers:")
    for entry in optimizers.entries():
        print(f"  {entry.name:<20} {entry.source}")
    problems(optimizers)
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from bilevel.executors import LocalExecutor
    from bilevel.io import DirectoryLock
    from bilevel.plots import plot_study
    from bilevel.study import check_results

    results = Path(args.results)
    if not results.is_dir():  # before the lock below creates RESULTS/figures
        raise _UsageError(f"{results}: results directory not found")
    check_results(results)  # one study's files only
    figures = Path(args.out) if args.out else results / "figures"
    workers = args.workers or os.cpu_count() or 1
    executor = LocalExecutor(workers) if workers > 1 else None
    try:
        with DirectoryLock(figures, "bilevel plot"):
            paths = plot_study(results, figures, executor=executor)
    finally:
        if executor is not None:
            executor.close()
    for path in paths:
        print(path)
    return 0


def _cmd_check_gradients(args: argparse.Namespace) -> int:
    from bilevel.dynamics import make_dynamics

    cfg = _load_config(args.config, args.set)
    rng = np.random.default_rng(cfg.study.seed)
    worst, checked, skipped = 0.0, 0, 0
    for model in cfg.study.contact_models:
        data = cfg.to_dict()
        data["contact_model"]["name"] = model
        dyn = make_dynamics(data)
        horizon = min(cfg.task.horizon, args.steps)
        # the initial guess plus a seeded perturbation, so that the box turns and slides
        us = dyn.task.initial_controls(horizon, cfg.optimizer.initial_force)
        us = us + rng.uniform(-1, 1, us.shape) * np.tile([20.0, 5.0], dyn.n_points) + np.tile(
            [15.0, 0.0], dyn.n_points) * np.linspace(0, 2, dyn.n_points).repeat(2)
        print(f"{model} (N = {dyn.n_points}), kappa = {args.kappa:g}: max |A - A_fd|, "
              "max |B - B_fd| along a rollout (kink: one-sided differences disagree)")
        x = dyn.x0
        for t, u in enumerate(us):
            err_a, err_b, kink = gradient_errors(dyn, x, u, args.kappa, args.eps)
            if kink:
                skipped += 1
            else:
                worst = max(worst, err_a, err_b)
                checked += 1
            print(f"  t={t:2d} yaw={math.degrees(x[0]):7.3f} deg  A {err_a:.2e}  B {err_b:.2e}"
                  + ("  kink" if kink else ""))
            x = dyn.step(x, u)
    if checked == 0:
        print(f"bilevel: error: nothing was checked: all {skipped} steps are kinks",
              file=sys.stderr)
        return EXIT_CHECK
    verdict = "ok" if worst <= args.tolerance else "FAILED: above the tolerance"
    print(f"{checked} steps checked, {skipped} kinks skipped, tolerance {args.tolerance:g}: "
          f"{verdict}")
    print(f"worst error at smooth steps: {worst:.2e}")
    return 0 if worst <= args.tolerance else EXIT_CHECK


def _pairs(items: Sequence[str], option: str) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise _UsageError(f"{option}: expected NAME=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def _number(text: str, option: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise _UsageError(f"{option}: not a number: {text!r}") from None


def _cmd_identify(args: argparse.Namespace) -> int:
    from bilevel import identify as ident
    from bilevel.config import apply_overrides, load

    config = apply_overrides(load(args.config) if args.config else {}, list(args.set))
    if args.task:
        config.setdefault("task", {})["name"] = args.task
    if args.contact_model:
        config.setdefault("contact_model", {})["name"] = args.contact_model
    params = [p.strip() for p in args.params.split(",") if p.strip()]
    kappa = [_number(k, "--kappa") for k in args.kappa.split(",")]
    initial = {k: _number(v, "--initial") for k, v in _pairs(args.initial, "--initial").items()}
    bounds = {}
    for name, text in _pairs(args.bound, "--bound").items():
        lo, sep, hi = text.partition(":")
        if not sep:
            raise _UsageError(f"--bound: expected NAME=LOWER:UPPER, got {name}={text}")
        bounds[name] = (_number(lo or "-inf", "--bound"), _number(hi or "inf", "--bound"))
    dataset = ident.load_dataset(args.data, config=config, plans=args.plans)
    result = ident.identify(dataset, params, kappa=kappa, multi_step=args.multi_step,
                            method=args.method.replace("-", "_"), initial=initial,
                            bounds=bounds, max_iterations=args.max_iterations)
    out = Path(args.out) if args.out else Path("results") / "identify"
    files = ident.write_outputs(result, out, figure=not args.no_figure)
    doc = result.to_dict()
    print(f"{len(dataset.trajectories)} trajectories, {dataset.n_transitions} steps, "
          f"{result.iterations} iterations, {result.solves} lower-level solves, "
          f"{result.wall_time_s:.1f} s")
    print(f"{'parameter':<16} {'initial':>11} {'identified':>11} {'std. error':>11}  status")
    for name, row in doc["parameters"].items():
        se = row["standard_error"]
        se_text = "-" if se is None else f"{se:.3g}"
        reason = f" ({row['reason']})" if row["reason"] else ""
        bound = ", at bound" if row["at_bound"] and row["status"] != "at bound" else ""
        print(f"{name:<16} {row['initial']:>11.5g} {row['value']:>11.5g} {se_text:>11}  "
              f"{row['status']}{reason}{bound}")
    b, a = result.before_one_step, result.after_one_step
    print(f"one-step prediction error (weighted RMS): {b['weighted_rms']:.4g} -> "
          f"{a['weighted_rms']:.4g}; yaw {b['yaw_rms_deg']:.3g} -> {a['yaw_rms_deg']:.3g} "
          f"deg, positions {b['position_rms_mm']:.3g} -> {a['position_rms_mm']:.3g} mm"
          + (f", box centre {b['box_position_rms_mm']:.3g} -> {a['box_position_rms_mm']:.3g} mm"
             if "box_position_rms_mm" in b else ""))
    if args.multi_step > 1:
        print(f"{args.multi_step}-step prediction error (weighted RMS): "
              f"{result.before['weighted_rms']:.4g} -> {result.after['weighted_rms']:.4g}")
    for note in dataset.notes:
        print(f"note: {note}")
    for path in files:
        print(path)
    return 0


def gradient_errors(dyn: Any, x: np.ndarray, u: np.ndarray, kappa: float,
                    eps: float) -> tuple[float, float, bool]:
    """Max |A - A_fd|, max |B - B_fd| (central differences) and whether the step has a kink
    at (x, u) (one-sided differences disagree by more than 1e-3 relative)."""
    A, B = dyn.jacobians(x, u, kappa=kappa)
    base = dyn.step(x, u)
    columns, kink = [], False
    for j in range(dyn.nx + dyn.nu):
        d = np.zeros(dyn.nx + dyn.nu)
        d[j] = eps
        plus = dyn.step(x + d[: dyn.nx], u + d[dyn.nx :])
        minus = dyn.step(x - d[: dyn.nx], u - d[dyn.nx :])
        fwd, bwd = (plus - base) / eps, (base - minus) / eps
        kink |= bool(np.abs(fwd - bwd).max() > 1e-3 * max(1.0, np.abs(fwd).max()))
        columns.append((plus - minus) / (2 * eps))
    fd = np.column_stack(columns)
    return (float(np.abs(A - fd[:, : dyn.nx]).max()), float(np.abs(B - fd[:, dyn.nx :]).max()),
            kink)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="bilevel", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", parser_class=_Parser, required=True)

    def config_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("config", nargs="?", help="TOML study file (default: the paper's study)")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a config key with a TOML value, e.g. study.goals_deg=[20]")

    run = sub.add_parser("run", help="run a study (default: the paper's box-rotation study)",
                         description=RUN_RULES,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    config_args(run)
    run.add_argument("--out", help="output directory (default: results/<study.name>); it must "
                     "be new, empty or hold results of the same configuration (see above)")
    run.add_argument("--overwrite", action="store_true",
                     help="replace results of another configuration in the output directory "
                     "(its config.toml, summary.*, runs/, figures/ and validation/ are removed)")
    run.add_argument("--resume", action="store_true",
                     help="reuse every run an earlier invocation of the same configuration "
                     "finished in the output directory (interrupted, failed or complete, with "
                     "any --workers/--executor/--no-figures); the other runs are solved")
    run.add_argument("--no-figures", action="store_true", help="skip drawing the figures")
    run.add_argument("--workers", type=_positive_int, default=None,
                     help="parallel runs (default: one per core, at most one per run)")
    run.add_argument("--executor", choices=["local", "dask"], default="local",
                     help="local processes (default) or a Dask cluster")
    run.add_argument("--address", default=None,
                     help="Dask scheduler tcp://HOST:PORT, with --executor dask (default: a "
                     "local Dask cluster)")
    run.add_argument("--dry-run", action="store_true",
                     help="validate the configuration, list the runs and the output "
                     "directory, and exit")
    run.set_defaults(func=_cmd_run)

    lst = sub.add_parser("list", help="registered contact models, solvers and optimizers")
    lst.set_defaults(func=_cmd_list)

    plot = sub.add_parser("plot", help="redraw the figures of a results directory")
    plot.add_argument("results", help="results directory written by `bilevel run`")
    plot.add_argument("--out", help="figure directory (default: RESULTS/figures)")
    plot.add_argument("--workers", type=_positive_int, default=None,
                      help="worker processes drawing the figures (default: the CPU count; "
                      "1 draws them in this process)")
    plot.set_defaults(func=_cmd_plot)

    check = sub.add_parser(
        "check-gradients", help="A, B against finite differences",
        description="Compare A, B with central finite differences along a perturbed rollout "
        "of each model of study.contact_models. Exits 0 when the worst error at smooth steps "
        "is within --tolerance, 3 when it is not or when every step was a kink.")
    config_args(check)
    check.add_argument("--kappa", type=_finite_float(0.0, strict=False), default=0.0,
                       help="0 = exact (default)")
    check.add_argument("--steps", type=_positive_int, default=10, help="rollout length")
    check.add_argument("--eps", type=_finite_float(0.0, strict=True), default=1e-7,
                       help="finite-difference step, > 0 (default 1e-7)")
    check.add_argument("--tolerance", type=_finite_float(0.0, strict=True), default=1e-5,
                       help="largest accepted max |A - A_fd|, |B - B_fd| (default 1e-5)")
    check.set_defaults(func=_cmd_check_gradients)

    from bilevel.identify import FORMAT_HELP

    ident = sub.add_parser(
        "identify", help="fit task and contact-model parameters to recorded trajectories",
        description="Fit physical parameters of the planner's model to recorded trajectories "
        "by minimizing the prediction error of the optimization-based dynamics, with "
        "gradients from the KKT adjoint of every step (see bilevel.identify).",
        epilog=FORMAT_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    ident.add_argument("data", nargs="+", metavar="DATA",
                       help="trial files of bilevel validate (trials/*.npz), plain .npz or "
                       ".csv files (formats below)")
    ident.add_argument("--params", required=True, metavar="A,B,...",
                       help="parameters to fit, e.g. mu_surface,mu_pusher,stiffness,damping "
                       "(box_rotation and planar_push: mu_surface, mu_pusher, box_mass, "
                       "pusher_mass, pusher_radius; fdlc: stiffness, damping)")
    ident.add_argument("--task", default=None, help="task of the model (default: the data's, "
                       "else box_rotation)")
    ident.add_argument("--contact-model", default=None,
                       help="contact model (default: the data's, else point)")
    ident.add_argument("--config", default=None, metavar="TOML",
                       help="config file whose [task] and [contact_model] tables override "
                       "the data's model")
    ident.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a model key, e.g. contact_model.n_points=4")
    ident.add_argument("--plans", default=None, metavar="RESULTS_DIR",
                       help="bilevel run results of the trial files' plans (default: found "
                       "next to the trials)")
    ident.add_argument("--out", default=None, metavar="DIR",
                       help="output directory (default results/identify)")
    ident.add_argument("--kappa", default="0", metavar="K[,K...]",
                       help="complementarity of the smoothed predictions; a list is a "
                       "continuation, e.g. 1e-5,0 (default 0: exact)")
    ident.add_argument("--multi-step", type=int, default=1, metavar="K",
                       help="prediction windows of K steps (default 1: one-step error)")
    ident.add_argument("--method", choices=["gauss-newton", "lbfgsb"], default="gauss-newton",
                       help="bounded Gauss-Newton (trust region, default) or L-BFGS-B on the "
                       "adjoint gradient")
    ident.add_argument("--initial", action="append", default=[], metavar="NAME=VALUE",
                       help="start value (default: the model's)")
    ident.add_argument("--bound", action="append", default=[], metavar="NAME=LO:HI",
                       help="bounds (default: the declared physical ones)")
    ident.add_argument("--max-iterations", type=int, default=50,
                       help="per kappa stage; 0 evaluates the start values only")
    ident.add_argument("--no-figure", action="store_true", help="skip identify.png")
    ident.set_defaults(func=_cmd_identify)

    try:
        from bilevel.validate import command as validate_command
    except ImportError:  # pragma: no cover - the validate package is part of bilevel
        validate_command = None
    if validate_command is not None:
        val = sub.add_parser("validate", help="execute saved plans open loop in MuJoCo")
        validate_command.add_arguments(val)
        val.set_defaults(func=validate_command.run)

    try:
        from bilevel import bench
    except ImportError:  # pragma: no cover
        bench = None
    if bench is not None:
        b = sub.add_parser("bench", help="benchmark the lower level and the iLQR solve")
        bench.add_arguments(b)
        b.set_defaults(func=bench.run)
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """bilevel's own warnings as one line each (``bilevel: warning: ...``)."""
    if issubclass(category, BilevelWarning):
        print(f"bilevel: warning: {message}", file=sys.stderr)
    else:
        _default_show_warning(message, category, filename, lineno, file, line)


_default_show_warning = warnings.showwarning


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    warnings.showwarning = _show_warning
    try:
        args = parser.parse_args(argv)
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe fails here, inside the handler below
        return code
    except BrokenPipeError:
        # the reader went away (`bilevel list | head`): stop quietly; point stdout at
        # /dev/null so that the interpreter's final flush does not fail again
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except _UsageError as exc:
        print(f"bilevel: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except SolverError as exc:
        print(f"bilevel: error: {exc}", file=sys.stderr)
        return EXIT_SOLVE
    except (BilevelError, ValueError, OSError) as exc:
        print(f"bilevel: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("bilevel: interrupted", file=sys.stderr)
        return EXIT_INTERRUPT
    finally:
        warnings.showwarning = _default_show_warning


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
