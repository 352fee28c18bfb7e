"""The study runner: goals x contact models, one upper-level solve each, saved atomically.

Layout of the output directory::

    config.toml          the fully resolved configuration
    runs/<id>.npz        states, controls, per-point contact forces, cost history, meta
                         (meta: the run's config, its summary row, config_hash, run_hash)
    summary.json         {"runs": [row, ...], "config_hash", "versions", "machine", ...}
    summary.csv          the same rows, with a config_hash column
    figures/*.png        drawn from the saved files (bilevel.plots)

Summary rows (``SUMMARY_FIELDS``) are the metrics of :mod:`bilevel.metrics` replayed
through the exact model; ``goal_reached_step`` is the first step whose yaw is within 0.5 deg
of the goal, and -1 when the yaw never gets there.

Rules that keep results from being lost or mixed:

* **One writer.** A study holds ``out/.bilevel.lock`` (with its pid) while it writes; a
  second command on the same directory fails at once, naming the first
  (:class:`bilevel.io.DirectoryLock`).
* **One study per directory.** ``config_hash`` (SHA-256 of the resolved configuration) is
  written into every run file and the summary. An output directory may be new, empty, or
  hold results of the same configuration (they are replaced, or reused with ``resume``).
  Results of another configuration are replaced only with ``overwrite=True``, which first
  removes them (config.toml, summary.*, runs/, figures/, validation/); a non-empty directory
  without bilevel results is refused. Results are written only inside the directory named.
* **No stale files.** ``summary.json``/``summary.csv`` and the figures are removed when a
  study starts and written after every run finished, so an interrupted study leaves no
  summary; run files the new study does not plan are removed.
* **Unique ids.** Goals, models and point counts must be distinct (config validation), goal
  values appear in the id exactly (``point_goal5`` vs ``point_goal5.0000001``), and two runs
  with one id are rejected by :func:`plan_runs`.
* **Resume.** Every finished run is saved as it finishes, whatever the options. With
  ``resume=True`` a run whose file matches its ``run_hash`` (the run's resolved config and
  seed) is loaded instead of solved again: an interrupted or failed study continues where it
  stopped.

:func:`check_results` is what ``bilevel plot`` and ``bilevel validate`` run first: it
refuses a directory whose files carry different config hashes.
"""

from __future__ import annotations

import csv
import io
import json
import platform
import re
import shutil
import time
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from bilevel import io as bio
from bilevel.config import Config, dumps_toml, load, resolve
from bilevel.dynamics import make_dynamics
from bilevel.errors import ConfigError, InvalidInputError
from bilevel.executors import ResultStore, stable_hash, task_hash
from bilevel.optimizers import get_optimizer
from bilevel.optimizers.base import ContinuationStage, OptimizerResult
from bilevel.tasks import get_task_class
from bilevel.tasks.box_rotation import BoxRotation

__all__ = [
    "SUMMARY_FIELDS",
    "OutputExistsError",
    "RunSpec",
    "StudyProgress",
    "check_output",
    "check_results",
    "config_hash",
    "plan_runs",
    "run_one",
    "run_study",
    "summary_fields",
]

#: summary columns of every task: the run, then the task's goal and metric columns, then these
RUN_FIELDS = ("id", "model", "n_points")
SOLVE_FIELDS = ("iterations", "lower_level_solves", "wall_time_s", "converged", "attempts")


def summary_fields(task_cls: Any) -> tuple[str, ...]:
    """The summary columns of a study of ``task_cls``."""
    return RUN_FIELDS + tuple(task_cls.goal_fields) + tuple(task_cls.metric_fields) + SOLVE_FIELDS


SUMMARY_FIELDS = summary_fields(BoxRotation)  # the default task's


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

    def note(self, message: str) -> None:
        """A study-level event (reused runs, the summary, the figures), one line."""


@dataclass(frozen=True)
class RunSpec:
    """One (contact model, goal) run of a study with its resolved config; ``goal`` is in
    the task's form (box rotation: goal yaw in degrees)."""

    id: str
    model: str
    n_points: int
    goal: Any
    config: Config


#: A run id is a file name (``runs/<id>.npz``): letters, digits and ._+-
_SAFE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]*")


def _run_id(model: str, n_points: int, goal_label: str) -> str:
    suffix = str(n_points) if model != "point" else ""
    return f"{model}{suffix}_{goal_label}"


def config_hash(config: Config | Mapping[str, Any] | None) -> str:
    """SHA-256 (hex) of the resolved configuration: equal configurations, whether defaults
    were given or left out, have equal hashes (:func:`bilevel.executors.stable_hash`)."""
    return stable_hash(resolve(config).to_dict())


def plan_runs(config: Config | Mapping[str, Any] | None = None) -> list[RunSpec]:
    """The runs of a study, in order: for each contact model (and each of
    ``study.n_points`` for models that take ``n_points``), each goal."""
    from contact_models import get_contact_model_class

    cfg = resolve(config)
    task_cls = get_task_class(cfg.task.name)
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
            for goal in cfg.study.goals:
                runs.append(RunSpec(_run_id(model, n_points, task_cls.goal_id(goal)), model,
                                    n_points, goal, run_cfg))
    seen: dict[str, RunSpec] = {}
    for spec in runs:
        if not _SAFE_ID.fullmatch(spec.id):
            raise ConfigError("study.contact_models", f"run id {spec.id!r} is not a file name "
                              "(letters, digits and ._+-): rename the contact model")
        other = seen.setdefault(spec.id, spec)
        if other is not spec:
            raise ConfigError(
                "study.contact_models", f"runs ({other.model}, N = {other.n_points}) and "
                f"({spec.model}, N = {spec.n_points}) would share the id {spec.id!r}")
    return runs


def relaxed_stages(cfg: Config) -> list[bool]:
    """Per stage, whether its forward model uses Anitescu's relaxed cone
    (``optimizer.relaxed_contact_schedule``; unset: every stage but the last two)."""
    n = len(cfg.optimizer.kappa_schedule)
    given = cfg.optimizer.relaxed_contact_schedule
    return list(given) if given is not None else [i < n - 2 for i in range(n)]


def _schedule(cfg: Config, dynamics: Any) -> list[ContinuationStage]:
    """The continuation stages: ``kappa_schedule`` for the gradients, and per stage a forward
    model smoothed by ``friction_smoothing_schedule`` (``dynamics.smoothed(eps)``) and, where
    :func:`relaxed_stages` says so, on Anitescu's relaxed cone (``dynamics.relaxed()``); one
    model per distinct pair, shared by its stages; the exact pair (0, not relaxed) is
    ``dynamics`` itself."""
    kappas = cfg.optimizer.kappa_schedule
    eps_list = cfg.optimizer.friction_smoothing_schedule or [0.0] * len(kappas)
    models: dict[tuple[float, bool], Any] = {}
    stages = []
    relaxed = relaxed_stages(cfg)
    for kappa, eps, relax in zip(kappas, eps_list, relaxed):
        key = (eps, relax)
        if key != (0.0, False) and key not in models:
            model = dynamics.smoothed(eps) if eps > 0 else dynamics
            models[key] = model.relaxed() if relax else model
        label = f"friction_smoothing={eps:g}" + (", relaxed contact" if relax else "")
        stages.append(ContinuationStage(kappa=kappa, dynamics=models.get(key), label=label))
    return stages


def run_one(
    spec: RunSpec, progress: Callable[[int, int, float, float], None] | None = None
) -> tuple[dict[str, Any], dict[str, np.ndarray], OptimizerResult]:
    """Solve one run; returns its summary row, its arrays and the optimizer result."""
    cfg = spec.config
    dynamics = make_dynamics(cfg)
    task = dynamics.task
    horizon = cfg.task.horizon
    cost = task.make_cost(dynamics, spec.goal, cfg.cost, horizon)
    optimizer = get_optimizer(cfg.optimizer.name)
    scales = [1.0, *cfg.optimizer.goal_retry_force_scales[: cfg.optimizer.goal_retries]]
    attempts: list[tuple[bool, OptimizerResult]] = []
    for scale in scales:
        # a retry starts from another initial guess with the same schedule: making relaxed
        # stages exact instead (the previous retry) reached the planar 90 degree goal in 0 of
        # 8 runs, other initial forces in 22 of 32 (experiments/planar_retry_sweep.py)
        u_init = task.initial_controls(horizon, cfg.optimizer.initial_force * scale)
        result = optimizer(
            dynamics, cost, dynamics.x0, u_init, schedule=_schedule(cfg, dynamics),
            options=cfg.optimizer.options(), progress=progress,
        )
        met = bool(task.goal_met(result.states[-1], spec.goal, dynamics.layout))
        attempts.append((met, result))
        if met:
            break
    # a plan that reaches the goal before any that does not, then the lowest cost (every
    # cost is an exact-model replay)
    result = min(attempts, key=lambda a: (not a[0], a[1].cost))[1]
    readouts = replay_readouts(dynamics, result.states, result.controls)
    forces = readouts["contact_forces"]
    metrics = task.metrics(result.states, result.controls, readouts, spec.goal,
                           dynamics.layout, cfg.cost)
    goal_row = task.goal_row(spec.goal)
    row = {
        "id": spec.id, "model": spec.model, "n_points": spec.n_points, **goal_row, **metrics,
        "iterations": int(sum(r.iterations for _, r in attempts)),
        "lower_level_solves": int(sum(r.lower_level_solves for _, r in attempts)),
        "wall_time_s": float(sum(r.wall_time_s for _, r in attempts)),
        "converged": bool(result.converged),
        "attempts": len(attempts),
    }
    meta = {
        "id": spec.id, "model": spec.model, "n_points": spec.n_points, **goal_row,
        "goal": spec.goal, "task_name": task.name, "mode": cfg.task.mode, **task.meta(),
        "layout": dynamics.layout.to_dict(), "stop_reason": result.stop_reason,
        "config": cfg.to_dict(), "contact_model": cfg.contact_model.model_dump(),
    }
    arrays = {
        "states": result.states, "controls": result.controls, "contact_forces": forces,
        "contact_velocity": np.stack([readouts["normal_velocity"],
                                      readouts["tangential_velocity"]], axis=-1),
        "cost_history": np.asarray(result.cost_history, dtype=float),
        "meta": np.array(json.dumps(meta)),
    }
    return row, arrays, result


def replay_readouts(dynamics: Any, states: np.ndarray, controls: np.ndarray
                    ) -> dict[str, np.ndarray]:
    """The task's readouts of every step of a replayed trajectory, stacked over time.

    The replay's solves are in the dynamics' cache, so this costs no lower-level solve.
    """
    steps = [dynamics.readouts(states[t], controls[t], t) for t in range(len(controls))]
    return {k: np.stack([np.asarray(s[k], dtype=float) for s in steps]) for k in steps[0]}


def environment() -> tuple[dict[str, str], dict[str, Any]]:
    """Package versions and machine facts for ``summary.json``."""
    versions = {}
    for pkg in ("bilevel", "numpy", "scipy", "clarabel", "numba", "qdldl", "pydantic",
                "matplotlib"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            continue
    import os

    machine = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.machine(),
        "cpu": _cpu_model(),
        "cpu_features": _vector_features(),
        "cpu_count": os.cpu_count(),
    }
    return versions, machine


def _cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; else ``platform.processor()``)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _vector_features() -> list[str]:
    """The vector instruction sets numpy detected (AVX2, AVX512F, ...): BLAS and the compiled
    kernels pick their code paths by them, and results move in the last bits with them (a plan
    can then land in another local optimum; README: the paper's study)."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features
    except ImportError:  # numpy < 2
        try:
            from numpy.core._multiarray_umath import __cpu_features__ as features
        except ImportError:
            return []
    wanted = ("SSE42", "AVX", "FMA3", "AVX2", "AVX512F", "AVX512_SKX", "ASIMD", "SVE")
    return [name for name in wanted if features.get(name)]


def _csv_text(rows: list[dict[str, Any]], fields: tuple[str, ...], digest: str) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=[*fields, "config_hash"],
                            extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({**{k: (f"{v:.6g}" if isinstance(v, float) else v)
                            for k, v in row.items()}, "config_hash": digest})
    return buffer.getvalue()


def _payload(spec: RunSpec) -> dict[str, Any]:
    return {"id": spec.id, "model": spec.model, "n_points": spec.n_points,
            "goal": spec.goal, "config": spec.config.to_dict()}


def _run_task(payload: dict[str, Any], seed: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """Executor task: one run from a picklable payload (the planning is deterministic, so
    the task seed is not needed)."""
    spec = RunSpec(payload["id"], payload["model"], payload["n_points"], payload["goal"],
                   resolve(payload["config"]))
    row, arrays, _ = run_one(spec)
    return row, arrays


# ----------------------------------------------------------------------------- run files


class _RunFiles(ResultStore):
    """The run files ``runs/<id>.npz`` as the resume store of :func:`run_tasks`.

    A run's digest (``run_hash``) is :func:`~bilevel.executors.task_hash` of its payload,
    which holds the run's resolved config; the file records it in its meta, with the
    study's ``config_hash`` and the summary row, so a rerun can load the run instead of
    solving it. A file that cannot be read, or records another hash, is solved again.
    """

    def __init__(self, root: Path, runs: list[RunSpec], digest: str, seed: int,
                 on_saved: Callable[[RunSpec, dict[str, Any], bool], None]):
        super().__init__(root)
        self.config_hash = digest
        self.on_saved = on_saved
        self.by_digest = {task_hash(_run_task, s.id, _payload(s), seed): s for s in runs}
        self.digests = {s.id: d for d, s in self.by_digest.items()}
        self.unreadable: list[str] = []

    def path(self, digest: str) -> Path:
        return self.root / f"{self.by_digest[digest].id}.npz"

    def _meta(self, digest: str) -> dict[str, Any] | None:
        path = self.path(digest)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as npz:
                meta = json.loads(str(npz["meta"]))
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            self.unreadable.append(path.name)
            return None
        return meta if isinstance(meta, dict) else None

    def has(self, digest: str) -> bool:
        meta = self._meta(digest)
        return (meta is not None and meta.get("run_hash") == digest
                and isinstance(meta.get("row"), dict))

    def load(self, digest: str) -> tuple[dict[str, Any], dict[str, Any]]:
        with np.load(self.path(digest), allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
        row = json.loads(str(arrays["meta"]))["row"]
        self.on_saved(self.by_digest[digest], row, True)
        return row, arrays

    def save(self, digest: str, key: str, result: Any) -> Path:
        row, arrays = result
        meta = json.loads(str(arrays["meta"]))
        meta.update(row=row, config_hash=self.config_hash, run_hash=digest)
        path = bio.write_npz(self.path(digest), **{**arrays, "meta": np.array(json.dumps(meta))})
        self.on_saved(self.by_digest[digest], row, False)
        return path


# ----------------------------------------------------------------------------- output rules

#: What a study writes into its output directory (and ``overwrite`` removes).
_OWNED = ("config.toml", "summary.json", "summary.csv", "runs", "figures", "validation",
          ".tasks")


class OutputExistsError(InvalidInputError):
    """The output directory holds other results or files that a study would replace."""


def _recorded_hash(out: Path) -> str | None:
    """The config hash of the results in ``out`` ('' if unknown: legacy or unreadable)."""
    try:
        summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
        if isinstance(summary, dict) and isinstance(summary.get("config_hash"), str):
            return summary["config_hash"]
    except (OSError, ValueError):
        pass
    try:
        return config_hash(load(out / "config.toml"))
    except (OSError, ValueError):
        return None


def check_output(out: str | Path, digest: str, *, overwrite: bool = False) -> str:
    """Which output rule (module docstring) applies to ``out`` for a study of config hash
    ``digest``: ``"new"`` (missing or empty), ``"same"`` (results of this configuration) or
    ``"replace"`` (another configuration's, with ``overwrite``). Changes nothing.

    Raises
    ------
    OutputExistsError
        Another configuration's results without ``overwrite``; a non-empty directory
        without bilevel results; a file.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(str(out), "is a file, not a directory")
    present = [p.name for p in out.iterdir() if p.name != bio.LOCK_NAME] if out.is_dir() else []
    if not present:
        return "new"
    if not ((out / "config.toml").is_file() or (out / "summary.json").is_file()):
        raise OutputExistsError(
            str(out), f"is not empty ({', '.join(sorted(present)[:3])}"
            f"{', ...' if len(present) > 3 else ''}) and holds no bilevel results; choose a "
            "new or empty output directory")
    previous = _recorded_hash(out)
    if previous == digest:
        return "same"
    if not overwrite:
        what = (f"config hash {previous[:12]}" if previous else
                "an unknown configuration (no readable config hash)")
        raise OutputExistsError(
            str(out), f"holds the results of another configuration ({what}; this one is "
            f"{digest[:12]}). Choose another --out or study.name, or pass --overwrite to "
            "replace them")
    return "replace"


def _prepare_output(out: Path, digest: str, runs: list[RunSpec], overwrite: bool) -> None:
    """Apply the output rules (module docstring) to ``out``, which this process has locked."""
    if check_output(out, digest, overwrite=overwrite) == "replace":
        for name in _OWNED:
            target = out / name
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
            elif target.exists() or target.is_symlink():
                target.unlink()
    # the same configuration: its summary and figures are redrawn, files of runs it does not
    # plan (left by hand or by an older bilevel) are removed
    for stale in ("summary.json", "summary.csv"):
        (out / stale).unlink(missing_ok=True)
    figures = out / "figures"
    if figures.is_dir():
        for path in figures.iterdir():
            if path.is_file() and path.suffix in (".png", ".gif"):
                path.unlink()
    planned = {f"{spec.id}.npz" for spec in runs}
    if (out / "runs").is_dir():
        for path in (out / "runs").iterdir():
            if path.suffix == ".npz" and path.name not in planned:
                path.unlink()


def check_results(results_dir: str | Path) -> str | None:
    """Check that a results directory is one study's; returns its config hash.

    ``summary.json``, ``summary.csv``, ``config.toml`` and every run file must carry (or,
    for ``config.toml``, hash to) one config hash, and ``runs/`` may hold only the runs the
    summary lists. Results written before hashes existed (none of the files has one) are
    accepted as they are: None is returned.

    Raises
    ------
    InvalidInputError
        The directory is being written by a running study, or it mixes the files of
        different studies (the message names them).
    """
    root = Path(results_dir)
    owner = bio.lock_holder(root)
    if owner is not None:
        raise InvalidInputError(
            str(root), f"is being written by {owner.get('command', 'bilevel')} (pid "
            f"{owner.get('pid')}); wait for it to finish (if no such process runs, delete "
            f"{root / bio.LOCK_NAME})")
    try:
        summary = json.loads((root / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None  # no readable summary: the loaders report it, naming the file
    rows = summary.get("runs") if isinstance(summary, dict) else None
    if not isinstance(rows, list):
        return None
    found: dict[str, str | None] = {"summary.json": summary.get("config_hash")}
    if (root / "config.toml").is_file():
        try:
            found["config.toml"] = config_hash(load(root / "config.toml"))
        except ValueError as exc:
            raise InvalidInputError(str(root / "config.toml"), f"does not load: {exc}") from None
    try:
        with open(root / "summary.csv", newline="", encoding="utf-8") as handle:
            csv_hashes = {r.get("config_hash") for r in csv.DictReader(handle)}
        found["summary.csv"] = csv_hashes.pop() if len(csv_hashes) == 1 else (
            "several" if csv_hashes else None)
    except OSError:
        pass
    listed = set()
    for row in rows:
        run_id = row.get("id") if isinstance(row, dict) else None
        if not isinstance(run_id, str):
            continue
        listed.add(f"{run_id}.npz")
        path = root / "runs" / f"{run_id}.npz"
        try:
            with np.load(path, allow_pickle=False) as npz:
                meta = json.loads(str(npz["meta"]))
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            continue  # missing or unreadable: the loaders report it, naming the file
        found[f"runs/{run_id}.npz"] = meta.get("config_hash") if isinstance(meta, dict) else None
    hashes = {name: h for name, h in found.items() if name != "config.toml"}
    if not any(hashes.values()):
        return None  # written before config hashes
    values = set(found.values())
    if len(values) > 1:
        groups: dict[str, list[str]] = {}
        for name, h in found.items():
            groups.setdefault(str(h)[:12] if h else "none", []).append(name)
        detail = "; ".join(f"{h}: {', '.join(names[:3])}{', ...' if len(names) > 3 else ''}"
                           for h, names in groups.items())
        raise InvalidInputError(
            str(root), f"mixes the results of different configurations (config hash {detail});"
            " rerun the study into an empty directory")
    extra = sorted(p.name for p in (root / "runs").glob("*.npz") if p.name not in listed) \
        if (root / "runs").is_dir() else []
    if extra:
        raise InvalidInputError(
            str(root / "runs" / extra[0]), "is not listed in summary.json (left by another "
            "study?); rerun the study into an empty directory")
    return values.pop()


def run_study(
    config: Config | Mapping[str, Any] | None,
    out_dir: str | Path | None = None,
    *,
    progress: StudyProgress | None = None,
    figures: bool = True,
    executor: Any = None,
    resume: bool = False,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Run every (model, goal) of a study and write the results (module docstring).

    Parameters
    ----------
    out_dir : path, optional
        Output directory (default ``results/<study.name>``); see the module docstring for
        which directories are accepted.
    executor : bilevel.executors.Executor, optional
        Runs go through it (local processes, Dask); ``None`` runs them in this process,
        with per-iteration progress. Results do not depend on the executor.
    resume : bool
        Load every run already finished in ``out_dir`` for this configuration (by an
        interrupted or failed invocation, with any options) instead of solving it again.
    overwrite : bool
        Replace the results of another configuration in ``out_dir``.

    Returns the summary dict (as written to ``summary.json``), plus ``figures_time_s``
    (drawing the figures, after the summary was written) and ``total_time_s``.

    Raises
    ------
    DirectoryInUseError
        Another command is writing ``out_dir``.
    OutputExistsError
        ``out_dir`` holds other results (without ``overwrite``) or files that are not
        bilevel results.
    """
    started_total = time.perf_counter()
    cfg = resolve(config)
    out = Path(out_dir) if out_dir is not None else Path("results") / cfg.study.name
    runs = plan_runs(cfg)  # validates every model's config before any solve
    digest = config_hash(cfg)
    progress = progress or StudyProgress()
    with bio.DirectoryLock(out, "bilevel run"):
        _prepare_output(out, digest, runs, overwrite)
        bio.write_text(out / "config.toml", f"# bilevel study, config_hash {digest}\n"
                       + dumps_toml(cfg))
        started = time.perf_counter()
        index = {spec.id: i for i, spec in enumerate(runs, start=1)}
        finished: dict[str, dict[str, Any]] = {}
        reused: list[str] = []

        def saved(spec: RunSpec, row: dict[str, Any], from_file: bool) -> None:
            finished[spec.id] = row
            if from_file:
                reused.append(spec.id)
            progress.run_finished(index[spec.id], len(runs), spec, row)

        store = _RunFiles(out / "runs", runs, digest, cfg.study.seed, saved)
        if executor is not None:
            _run_parallel(runs, store, executor, cfg.study.seed, resume, progress)
        else:
            for spec in runs:
                key = store.digests[spec.id]
                if resume and store.has(key):
                    store.load(key)
                    continue
                progress.run_started(index[spec.id], len(runs), spec)

                def callback(stage, it, cost, elapsed, _spec=spec):
                    progress.iteration(_spec, stage, it, cost, elapsed)

                row, arrays, _ = run_one(spec, callback)
                store.save(key, spec.id, (row, arrays))
        for name in store.unreadable:
            progress.note(f"runs/{name} was unreadable and was solved again")
        rows = [finished[spec.id] for spec in runs]
        versions, machine = environment()
        summary = {
            "study": cfg.study.name, "seed": cfg.study.seed, "config_hash": digest,
            "runs": rows, "reused_runs": reused,
            "wall_time_s": time.perf_counter() - started, "versions": versions,
            "machine": machine,
        }
        fields = summary_fields(get_task_class(cfg.task.name))
        bio.write_text(out / "summary.csv", _csv_text(rows, fields, digest))
        bio.write_json(out / "summary.json", summary)
        progress.note(f"summary written: {len(rows)} run{'s' if len(rows) != 1 else ''} "
                      f"({len(reused)} reused) in {summary['wall_time_s']:.1f} s")
        figures_time = 0.0
        if figures:
            from bilevel.plots import plot_study  # drawn from the saved files only

            t0 = time.perf_counter()
            drawn = plot_study(out, executor=executor)  # in parallel on local workers
            figures_time = time.perf_counter() - t0
            progress.note(f"figures: {len(drawn)} files in {figures_time:.1f} s")
    return {**summary, "figures_time_s": figures_time,
            "total_time_s": time.perf_counter() - started_total}


def _run_parallel(runs: list[RunSpec], store: _RunFiles, executor: Any, seed: int,
                  resume: bool, progress: StudyProgress) -> None:
    from bilevel.executors import Task, run_tasks

    tasks = [Task(spec.id, _payload(spec)) for spec in runs]
    progress.runs_done(0, len(runs))
    todo = [spec for spec in runs if not (resume and store.has(store.digests[spec.id]))]
    seconds = _warm_up(executor, todo, seed)
    if seconds > WARM_UP_NOTE_S:
        progress.note(f"compiled the numba kernels in {seconds:.0f} s (once per machine: "
                      "they are cached)")
    run_tasks(_run_task, tasks, executor=executor, root_seed=seed, store=store, resume=resume,
              progress=progress.runs_done)


#: a warm-up longer than this [s] compiled something, and the progress says so
WARM_UP_NOTE_S = 5.0


def _warm_up(executor: Any, runs: list[RunSpec], seed: int) -> float:
    """With local worker processes, compile the kernels' two parts in two of them before
    the runs (:mod:`bilevel.warmup`: halves a new machine's first compilation; with a warm
    cache it only loads what the workers' first runs would load); returns its seconds."""
    from bilevel.executors import LocalExecutor, task_seed
    from bilevel.warmup import PARTS, warm_up

    if not runs or not isinstance(executor, LocalExecutor) or executor.workers < 2:
        return 0.0
    started = time.perf_counter()
    config = runs[0].config.to_dict()
    jobs = [(f"warmup-{part}", {"part": part, "config": config},
             task_seed(seed, f"warmup-{part}")) for part in PARTS]
    for _ in executor.run(warm_up, jobs):
        pass
    return time.perf_counter() - started
