"""``bilevel validate``: execute saved plans in MuJoCo with Monte Carlo perturbations.

Mount with::

    sub = subparsers.add_parser("validate", help="...")
    bilevel.validate.command.add_arguments(sub)
    sub.set_defaults(func=bilevel.validate.command.run)

``run(args)`` returns the exit status: 0 on success, 2 for bad input (the message names the
field and the allowed values), 1 when a trial failed and 130 when interrupted (finished
trials are kept under ``OUT/tasks``; rerun the same command to resume).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bilevel.errors import BilevelError, InvalidInputError
from bilevel.executors import EXECUTORS, MissingDependencyError, TaskError, make_executor

if TYPE_CHECKING:
    from bilevel.validate.model import SimConfig

__all__ = ["add_arguments", "add_mpc_arguments", "mpc_settings", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``validate`` options to ``parser``."""
    from bilevel.validate.perturb import PERTURBATION_NAMES
    from bilevel.validate.study import CONTROLLER_CHOICES, PAD_CHOICES, POINT_COUNTS

    parser.add_argument("results_dir", type=Path, metavar="RESULTS_DIR",
                        help="planner results directory (summary.json, runs/*.npz)")
    parser.add_argument("--trials", type=int, default=100,
                        help="Monte Carlo trials per plan, controller and pad (default 100)")
    parser.add_argument("--controller", choices=CONTROLLER_CHOICES, action="append",
                        default=None,
                        help="admittance (open-loop force replay, default), position (open-loop "
                        "path playback), both (the two), mpc (closed-loop model-predictive "
                        "control through the admittance interface) or mpc-position (through "
                        "position commands); repeatable, e.g. --controller admittance "
                        "--controller mpc compares open loop and MPC on identical trials")
    parser.add_argument("--pad", choices=PAD_CHOICES, default="flat",
                        help="executed pad: flat = the same compliant pad of width d for every "
                        "plan (default; the paper's robot), point, matched (point pad for "
                        "point plans, flat for FDLC) or all")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output directory (default RESULTS_DIR/validation)")
    parser.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    parser.add_argument("--perturb", action="append", default=None, metavar="NAME=VALUE",
                        help="perturbation magnitude, repeatable; names: "
                        + ", ".join(PERTURBATION_NAMES))
    parser.add_argument("--no-perturb", action="store_true",
                        help="execute nominal parameters only (every trial identical)")
    parser.add_argument("--model", action="append", default=None,
                        help="only plans of this model (repeatable)")
    parser.add_argument("--n-points", type=int, action="append", default=None,
                        help="only plans with this many points (repeatable)")
    parser.add_argument("--goal", type=float, action="append", default=None,
                        help="only plans with this goal in degrees (repeatable)")
    parser.add_argument("--point-count-study", type=int, nargs="*", default=None,
                        metavar="N", help="FDLC point-count study on one flat pad (default "
                        f"N = {' '.join(map(str, POINT_COUNTS))}); writes "
                        "OUT/point_count.{json,csv,png}")
    sim = parser.add_argument_group("simulation")
    sim.add_argument("--reference", choices=("control", "contact"), default="control",
                     help="admittance force reference: planned controls or planned contact "
                     "forces (default control)")
    sim.add_argument("--pad-width", type=float, default=None, metavar="M",
                     help="executed flat-pad width in m (default: the plan's width)")
    sim.add_argument("--pad-stiffness", type=float, default=None, metavar="N_PER_M",
                     help="flat-pad total normal stiffness (default 5e4 N/m)")
    sim.add_argument("--point-stiffness", type=float, default=None, metavar="N_PER_M",
                     help="point-pad normal stiffness (default 1e5 N/m)")
    sim.add_argument("--admittance-mass", type=float, default=None, metavar="KG",
                     help="virtual mass (default: damping x 2 ms for quasi-dynamic plans, "
                     "the planner's pusher mass for dynamic ones)")
    sim.add_argument("--admittance-damping", type=float, default=None, metavar="NS_PER_M",
                     help="virtual damping (default M/h, or 0 for dynamic plans)")
    sim.add_argument("--pad-yaw", choices=("fixed", "actuated"), default=None,
                     help="flat pad also turns about its centre under the planned moment, as "
                     "a robot wrist tracking it (actuated, default), or only translates "
                     "(fixed)")
    sim.add_argument("--box-damping", type=float, default=None, metavar="NMS_PER_RAD",
                     help="hinge viscous damping (default 0; I/h reproduces the "
                     "quasi-dynamic planner's box)")
    sim.add_argument("--box-linear-damping", type=float, default=None, metavar="NS_PER_M",
                     help="planar pushing: viscous damping of the box's slides (default 0; "
                     "m/h with --box-damping I/h reproduces the quasi-dynamic planner's box)")
    sim.add_argument("--settle", type=float, default=None, metavar="S",
                     help="time simulated after the plan before reading the yaw (0.25 s)")
    add_mpc_arguments(parser)
    ex = parser.add_argument_group("execution")
    ex.add_argument("--executor", choices=EXECUTORS, default="local",
                    help="local processes (default) or Dask distributed")
    ex.add_argument("--workers", type=int, default=None,
                    help="worker processes (default: CPU count; 1 = serial)")
    ex.add_argument("--address", default=None, metavar="tcp://HOST:PORT",
                    help="Dask scheduler address (default: start a local Dask cluster)")
    ex.add_argument("--no-resume", action="store_true",
                    help="recompute trials already stored under OUT/tasks")
    parser.add_argument("--no-figure", action="store_true", help="skip the PNG figure")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def add_mpc_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``--mpc-*`` options (read back by :func:`mpc_settings`) to ``parser``."""
    mpc = parser.add_argument_group("closed loop (--controller mpc, mpc-position)")
    mpc.add_argument("--mpc-iterations", type=int, default=None, metavar="K",
                     help="iLQR iterations per replan (default: 6 for FDLC plans, 4 "
                          "for the others)")
    mpc.add_argument("--mpc-plain", action="store_true",
                     help="start from the controller before the defaults of 2026-12-22 "
                     "(MPCSettings.plain: the plan's own contact law and effort weight, a "
                     "shrinking window, no face margin, no extra steps); the other --mpc-* "
                     "options apply on top")
    mpc.add_argument("--mpc-horizon", type=int, default=None, metavar="N",
                     help="receding window of N planner steps; 0 = shrinking to the plan's "
                     "end (default 20)")
    mpc.add_argument("--mpc-kappa", type=float, default=None, metavar="KAPPA",
                     help="replan with one stage, Jacobians at complementarity KAPPA (default: "
                     "the contact model's stages, --mpc-stage)")
    mpc.add_argument("--mpc-stage", action="append", default=None, metavar="KAPPA[:EPS[:relaxed]]",
                     help="a stage of every replan: Jacobians at KAPPA on the forward model "
                     "with support-friction smoothing EPS m/s (default 0, exact), on the "
                     "relaxed (Anitescu) contact cone if ':relaxed' is given; repeatable, "
                     "in order; overrides --mpc-kappa (default: the contact model's, point "
                     "1e-2 then 1e-5; FDLC and other models one stage at 1e-5)")
    mpc.add_argument("--mpc-line-search-steps", type=int, default=None, metavar="L",
                     help="step lengths tried per replan iteration (default 10)")
    mpc.add_argument("--mpc-time-limit", type=float, default=None, metavar="S",
                     help="wall-time budget of a replan in seconds, enforced by predicting "
                     "the iterations that fit (default none; results then depend on the "
                     "machine's speed)")
    mpc.add_argument("--mpc-friction-smoothing", type=float, default=None, metavar="EPS",
                     help="the controller's model: support friction viscous below EPS m/s "
                     "(default 1e-3; 0 = the planner's exact model)")
    mpc.add_argument("--mpc-no-estimate", action="store_true",
                     help="do not estimate the support friction online (by default the "
                     "controller replans on the model with the friction that explains the "
                     "box's measured motion)")
    mpc.add_argument("--mpc-track", type=float, default=None, metavar="W",
                     help="weight [1/m^2] of tracking the open-loop plan's pusher points in "
                     "the replans' cost (default 0)")
    mpc.add_argument("--mpc-face-margin", type=float, default=None, metavar="W",
                     help="weight [1/m^2] of keeping the executed pad (nominal width) on the "
                     "box's face in the controller's cost (default 1e8; 0: none)")
    mpc.add_argument("--mpc-face-clearance", type=float, default=None, metavar="M",
                     help="extra distance [m] from the face's end that --mpc-face-margin keeps "
                     "(default 0)")
    mpc.add_argument("--mpc-keep-face", action=argparse.BooleanOptionalAction, default=None,
                     help="the face margin keeps the pad on the face the plan's point is at, "
                     "so that going around a corner is penalized too (default on)")
    mpc.add_argument("--mpc-coasting-guard", action="store_true",
                     help="the friction estimate ignores steps through which the box slowed "
                     "to less than half its speed (coasting after a push)")
    mpc.add_argument("--mpc-extra-steps", type=int, default=None, metavar="K",
                     help="planner steps the controller keeps correcting after the plan's "
                     "last one (default 35); the execution runs T + K steps")
    mpc.add_argument("--mpc-contact-friction", choices=("anitescu", "coulomb", "plan"),
                     default=None, help="contact law of the controller's one-step "
                     "predictions (default anitescu; plan: the plan's own)")
    mpc.add_argument("--mpc-control-weight-scale", type=float, default=None, metavar="S",
                     help="the controller's effort weight as S times the plan's (default: 25 for "
                          "point plans, 100 for the others)")
    mpc.add_argument("--mpc-set", action="append", default=None, metavar="KEY=VALUE",
                     help="override a key of the plan's configuration for the controller's "
                     "model and cost (TOML value, as bilevel run --set), repeatable, e.g. "
                     "cost.yaw_reference=true; applied last")
    mpc.add_argument("--mpc-cold-start", action="store_true",
                     help="start every replan from the open-loop plan instead of the previous "
                     "solution shifted by one step")


def _progress(quiet: bool) -> Callable[[int, int], None] | None:
    if quiet:
        return None
    last = [-1]

    def report(done: int, total: int) -> None:
        pct = int(100 * done / max(total, 1))
        if pct // 10 != last[0] // 10 or done == total:
            last[0] = pct
            print(f"validate: {done}/{total} trials ({pct}%)", file=sys.stderr, flush=True)

    return report


def _sim_config(args: argparse.Namespace) -> SimConfig:
    from bilevel.validate.model import SimConfig

    changes: dict[str, Any] = {}
    for opt, name in (("pad_width", "pad_width"), ("pad_stiffness", "pad_stiffness"),
                      ("point_stiffness", "point_stiffness"),
                      ("admittance_mass", "admittance_mass"),
                      ("admittance_damping", "admittance_damping"), ("settle", "settle_time"),
                      ("pad_yaw", "pad_yaw"), ("box_damping", "box_damping"),
                      ("box_linear_damping", "box_linear_damping")):
        v = getattr(args, opt, None)
        if v is not None:
            changes[name] = v
    changes["reference"] = getattr(args, "reference", "control")
    return SimConfig(**changes)


def mpc_settings(args: argparse.Namespace) -> Any:
    """The :class:`~bilevel.validate.feedback.MPCSettings` of the options of
    :func:`add_mpc_arguments` (absent options: the defaults)."""
    from bilevel.validate.feedback import MPCSettings

    changes: dict[str, Any] = {}
    for opt, name in (("mpc_iterations", "iterations"), ("mpc_kappa", "kappa"),
                      ("mpc_line_search_steps", "line_search_steps"),
                      ("mpc_time_limit", "time_limit"), ("mpc_track", "track_pusher"),
                      ("mpc_friction_smoothing", "friction_smoothing"),
                      ("mpc_face_margin", "face_margin"),
                      ("mpc_face_clearance", "face_clearance"),
                      ("mpc_extra_steps", "extra_steps"),
                      ("mpc_control_weight_scale", "control_weight_scale")):
        v = getattr(args, opt, None)
        if v is not None:
            changes[name] = v
    horizon = getattr(args, "mpc_horizon", None)
    if horizon is not None:
        if horizon < 0:
            raise InvalidInputError("mpc.horizon", f"must be 0 (shrinking) or an integer >= 1, "
                                    f"got {horizon}")
        changes["horizon"] = horizon or None
    stages = getattr(args, "mpc_stage", None)
    if stages:
        parsed = []
        for item in stages:
            kappa, _, rest = str(item).partition(":")
            eps, _, relaxed = rest.partition(":")
            try:
                if relaxed not in ("", "relaxed"):
                    raise ValueError(relaxed)
                parsed.append((float(kappa), float(eps or 0.0), relaxed == "relaxed"))
            except ValueError:
                raise InvalidInputError("mpc.stages", f"expected KAPPA[:EPS[:relaxed]], got "
                                        f"{item!r}") from None
        changes["stages"] = tuple(parsed)
    elif "kappa" in changes:
        changes["stages"] = ()  # one stage at that kappa
    law = getattr(args, "mpc_contact_friction", None)
    if law is not None:
        changes["contact_friction"] = None if law == "plan" else law
    if getattr(args, "mpc_coasting_guard", False):
        changes["coasting_guard"] = True
    if getattr(args, "mpc_keep_face", None) is not None:
        changes["keep_face"] = bool(args.mpc_keep_face)
    if getattr(args, "mpc_no_estimate", False):
        changes["estimate_friction"] = False
    if getattr(args, "mpc_cold_start", False):
        changes["warm_start"] = False
    if getattr(args, "mpc_set", None):
        changes["model_set"] = tuple(args.mpc_set)
    if getattr(args, "mpc_plain", False):
        return MPCSettings.plain(**changes)
    return MPCSettings(**changes)


def _table(rows: list[dict[str, Any]]) -> str:
    planar = any("mean_position_error_mm" in r for r in rows)
    closed = any("replan_median_ms" in r for r in rows)
    head = f"{'run':<22} {'controller':<12} {'pad':<5} {'goal':>5} {'mean|e|':>8} " \
           f"{'std e':>7} {'success':>7}"
    if planar:
        head += f" {'mean|d| mm':>10}"
    if closed:
        head += f" {'replan ms':>9} {'p95':>6} {'max':>6}"
    lines = [head, "-" * len(head)]
    for r in rows:
        line = (f"{r['run_id']:<22} {r['controller']:<12} {r['pad']:<5} "
                f"{r['goal_deg']:>5.1f} {r['mean_abs_error_deg']:>8.2f} "
                f"{r['std_error_deg']:>7.2f} {r['success_rate']:>7.2f}")
        if planar:
            line += f" {r.get('mean_position_error_mm', float('nan')):>10.2f}"
        if closed and "replan_median_ms" in r:
            line += (f" {r['replan_median_ms']:>9.0f} {r['replan_p95_ms']:>6.0f} "
                     f"{r['replan_max_ms']:>6.0f}")
        lines.append(line)
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run ``bilevel validate`` with parsed ``args``; returns the exit status."""
    from bilevel.io import DirectoryLock
    from bilevel.study import check_results
    from bilevel.validate.perturb import Perturbations, parse_perturbations
    from bilevel.validate.study import point_count_study, validate

    try:
        if not Path(args.results_dir).is_dir():  # before the output lock creates it
            raise InvalidInputError(str(args.results_dir), "results directory not found")
        check_results(args.results_dir)  # refuse a directory that mixes two studies
        base = Perturbations.none() if getattr(args, "no_perturb", False) else Perturbations()
        perturb = parse_perturbations(getattr(args, "perturb", None), base)
        sim = _sim_config(args)
        workers = getattr(args, "workers", None)
        executor_name = getattr(args, "executor", "local")
        address = getattr(args, "address", None)
        common = dict(
            trials=getattr(args, "trials", 100),
            controller=getattr(args, "controller", None) or "admittance",
            mpc=mpc_settings(args),
            perturb=perturb, sim=sim, seed=getattr(args, "seed", 0),
            resume=not getattr(args, "no_resume", False),
            figure=not getattr(args, "no_figure", False),
            progress=_progress(getattr(args, "quiet", False)),
        )
        counts = getattr(args, "point_count_study", None)
        out = args.out
        if out is None:  # the defaults of validate() and point_count_study()
            out = Path(args.results_dir) / "validation"
            if counts is not None:
                out = out / "point_count"
        with make_executor(executor_name, workers=workers, address=address) as executor, \
                DirectoryLock(out, "bilevel validate"):
            if counts is not None:
                from bilevel.validate.study import POINT_COUNTS

                report = point_count_study(args.results_dir, out,
                                           counts=counts or POINT_COUNTS,
                                           goals=getattr(args, "goal", None),
                                           executor=executor, **common)
            else:
                report = validate(args.results_dir, out,
                                  models=getattr(args, "model", None),
                                  n_points=getattr(args, "n_points", None),
                                  goals=getattr(args, "goal", None),
                                  pad=getattr(args, "pad", "matched"),
                                  executor=executor, **common)
    except KeyboardInterrupt:
        print("bilevel validate: interrupted; finished trials are stored, rerun to resume",
              file=sys.stderr)
        return 130
    except TaskError as exc:
        print(f"bilevel validate: {exc}; finished trials are stored, rerun to resume",
              file=sys.stderr)
        return 1
    except (InvalidInputError, MissingDependencyError) as exc:
        print(f"bilevel validate: error: {exc}", file=sys.stderr)
        return 2
    except BilevelError as exc:
        print(f"bilevel validate: error: {exc}", file=sys.stderr)
        return 1
    print(_table(report.rows))
    missing = report.settings.get("missing_point_counts")
    if missing:
        print(f"note: no FDLC plans with N = {missing}", file=sys.stderr)
    print(f"wrote {len(report.files)} files to {report.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry: ``python -m bilevel.validate.command RESULTS_DIR ...``."""
    parser = argparse.ArgumentParser(prog="bilevel validate", description=__doc__.split("\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
