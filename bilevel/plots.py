"""Figures of a pushing study (box rotation, planar pushing), drawn from a saved results directory.

:func:`plot_study` reads ``RESULTS_DIR/summary.json`` and ``RESULTS_DIR/runs/<id>.npz``
(it never solves anything) and writes the paper's simulation figures as PNG:

``control_inputs.png``
    Control inputs over time, one row per contact model (the paper's row (a) point,
    row (b) FDLC), one column per goal, one line per force component.
``control_effort.png``
    Accumulated control effort :math:`\\sum_t u_t^\\top u_t` per goal, models side by side.
``travel_distance.png``
    Cumulative path length of the pusher centre (mean of the points) over time, per goal
    and model, with a dot at the step where the yaw first comes within
    :data:`GOAL_TOLERANCE_DEG` of the goal.
``yaw_and_force.png``
    (a) box yaw against the goal over time, (b) total normal contact force over time.
``force_distribution.png``
    Normal force of every pusher point over time, stacked (models with >= 2 points only;
    not written when no such model is present).
``contact_artefact.png``
    Normal impulse per run, split into the part delivered while the point separated from
    the face (Anitescu's relaxed-cone artefact, :func:`bilevel.metrics.relaxation_artefact`)
    and the rest (runs whose summary row has ``artefact_impulse`` only).
``box_position.png`` (runs whose box translates, e.g. planar pushing)
    The box's x and y against the goal over time, per goal.
``snapshots_<id>.png`` (and ``snapshots_<id>.gif``)
    The paper's simulation figure: the box and the pusher points at six evenly spaced
    times of every run, and optionally an animation of every step.

Goals. A run's goal is a yaw (box rotation: ``meta.goal_deg``, the figures' goals are
floats in degrees) or a pose (planar pushing: ``meta.goal = [x m, y m, yaw deg]``, the
figures' goals are such tuples); the yaw panels show the goal yaw either way and the
snapshots draw the goal outline at the goal pose.

Every file is written atomically (temporary file in the same directory, then
:func:`os.replace`). All inputs are loaded and validated before anything is written, so a
bad results directory raises :class:`~bilevel.errors.InvalidInputError` naming the file
and leaves the disk untouched. matplotlib is imported lazily, inside :func:`plot_study`,
and drawn through its Agg canvas directly (``matplotlib.figure.Figure`` +
``FigureCanvasAgg``): no ``pyplot``, no change to the process-wide backend.

Run-file schema (``runs/<id>.npz``)
-----------------------------------
``states`` (T+1, nx)
    ``[theta, x_1, y_1, ..., x_N, y_N]`` (rad, m, world frame); in ``"dynamic"`` mode the
    velocities follow, ``nx = 2 (1 + 2N)``.
``controls`` (T, 2N)
    Force on each point ``[u_x1, u_y1, ...]`` in N, held over each step of ``h`` seconds.
``contact_forces`` (T, N, 2)
    Per point ``[f_n, f_t]`` (normal, tangential) in N during each step.
``cost_history`` (k,), optional
    Not plotted.
``meta``
    0-d string array holding a JSON object with ``model``, ``n_points``, ``goal_deg``
    (or a pose ``goal``), ``mode``, ``time_step``, ``box_side`` and ``pusher_radius``
    (the last three may also sit in a nested ``meta["task"]`` object), optionally the
    task's state ``layout``.
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np

from bilevel.errors import InvalidInputError
from bilevel.io import atomic_open
from bilevel.metrics import (
    GOAL_TOLERANCE_DEG,
    POSE_TOLERANCE_DEG,
    POSE_TOLERANCE_MM,
    cumulative_travel,
    goal_reached_step,
    pose_goal_reached_step,
    pusher_centre,
)
from bilevel.tasks.base import StateLayout

if TYPE_CHECKING:  # pragma: no cover - typing only
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "FIGURE_NAMES",
    "GOAL_TOLERANCE_DEG",
    "RunData",
    "Series",
    "StudyData",
    "artefact_impulses",
    "cumulative_travel",
    "goal_reached_step",
    "load_study",
    "plot_study",
    "pusher_centre",
]

#: A goal counts as reached once ``|yaw - goal| < GOAL_TOLERANCE_DEG`` (degrees).

#: Study-level figures written by :func:`plot_study` (``force_distribution.png`` only when
#: a model with >= 2 points is present); per-run ``snapshots_<id>.png/.gif`` come on top.
FIGURE_NAMES = (
    "control_inputs.png",
    "control_effort.png",
    "travel_distance.png",
    "yaw_and_force.png",
    "force_distribution.png",
    "contact_artefact.png",
    "box_position.png",
)

N_SNAPSHOTS = 6

_MODEL_COLORS = {"point": "tab:red", "fdlc": "tab:blue"}
_EXTRA_COLORS = ("tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:pink",
                 "tab:olive", "tab:cyan", "tab:gray")
_POINT_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown",
                 "tab:pink", "tab:olive", "tab:cyan")
_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")
_RUN_ARRAYS = ("states", "controls", "contact_forces")


# ----------------------------------------------------------------------------- numeric helpers




# ----------------------------------------------------------------------------- loaded data


@dataclass(frozen=True)
class Series:
    """One contact model of the study (a line colour and a row of panels)."""

    model: str
    n_points: int
    color: str

    @property
    def label(self) -> str:
        """``"point"`` for the one-point model, else e.g. ``"fdlc (N=2)"``."""
        if self.model == "point" and self.n_points == 1:
            return "point"
        return f"{self.model} (N={self.n_points})"

    @property
    def key(self) -> tuple[str, int]:
        return (self.model, self.n_points)


@dataclass(frozen=True, eq=False)
class RunData:
    """One validated run (a row of ``summary.json`` and its ``runs/<id>.npz``)."""

    id: str
    model: str
    n_points: int
    goal_deg: float
    mode: str
    time_step: float
    box_side: float
    pusher_radius: float
    states: np.ndarray
    controls: np.ndarray
    contact_forces: np.ndarray
    row: Mapping[str, Any] = field(default_factory=dict)
    source: str = ""
    layout: StateLayout | None = None  # from the run's meta; None: box-rotation layout
    goal_pose: tuple[float, float, float] | None = None  # (x m, y m, yaw deg) pose goals

    @property
    def key(self) -> tuple[str, int]:
        return (self.model, self.n_points)

    @property
    def goal(self) -> float | tuple[float, float, float]:
        """The goal as the figures group runs: the yaw in degrees, or the pose tuple."""
        return self.goal_deg if self.goal_pose is None else self.goal_pose

    @property
    def translating(self) -> bool:
        """Whether the box's position is part of the state (planar pushing)."""
        return self.state_layout.position is not None

    @property
    def positions(self) -> np.ndarray:
        """Box centre (T+1, 2) in m (zeros for a box that only yaws)."""
        return self.state_layout.position_of(self.states)

    @property
    def state_layout(self) -> StateLayout:
        """Where the yaw and the points are in a state (the task's, stored in the run)."""
        if self.layout is not None:
            return self.layout
        nq = 1 + 2 * self.n_points
        return StateLayout(nq, self.n_points, (0, 1), (1, nq), 0, None,
                           self.mode == "dynamic")

    @property
    def horizon(self) -> int:
        """Number of steps T."""
        return int(self.controls.shape[0])

    @property
    def state_times(self) -> np.ndarray:
        """Times of the T+1 states, ``k h`` in s."""
        return np.arange(self.horizon + 1) * self.time_step

    @property
    def yaw_deg(self) -> np.ndarray:
        """Box yaw (T+1,) in degrees."""
        return np.degrees(self.state_layout.yaw_of(self.states))

    @property
    def points(self) -> np.ndarray:
        """Pusher points (T+1, N, 2) in m."""
        return self.state_layout.points_of(self.states)

    @property
    def travel(self) -> np.ndarray:
        """Cumulative travel (T+1,) of the pusher centre in m."""
        return cumulative_travel(self.points.mean(axis=1))

    @property
    def reached_step(self) -> int:
        """First state index with ``|yaw - goal| < GOAL_TOLERANCE_DEG`` (a pose goal:
        within ``POSE_TOLERANCE_MM`` and ``POSE_TOLERANCE_DEG``), or -1."""
        if self.goal_pose is None:
            return goal_reached_step(self.state_layout.yaw_of(self.states), self.goal_deg)
        x, y, yaw = self.goal_pose
        return pose_goal_reached_step(self.states, np.array([x, y, math.radians(yaw)]),
                                      self.state_layout, POSE_TOLERANCE_MM * 1e-3,
                                      math.radians(POSE_TOLERANCE_DEG))

    @property
    def normal_forces(self) -> np.ndarray:
        """Normal contact force of every point (T, N) in N."""
        return self.contact_forces[:, :, 0]

    @property
    def control_effort(self) -> float:
        """``control_effort`` of the summary row, or :math:`\\sum_t u_t^\\top u_t`."""
        value = self.row.get("control_effort")
        if _is_number(value) and math.isfinite(float(value)):
            return float(value)
        return float(np.sum(self.controls**2))

    @property
    def converged(self) -> bool:
        return bool(self.row.get("converged", True))


@dataclass(frozen=True)
class StudyData:
    """All runs of a results directory, with the models (series) and goals present."""

    root: Path
    runs: tuple[RunData, ...]
    series: tuple[Series, ...]
    goals: tuple[Any, ...]  # yaws [deg] or poses (x m, y m, yaw deg), see RunData.goal

    def run(self, series: Series, goal: Any) -> RunData | None:
        """The run of ``series`` at ``goal`` (the first in ``summary.json``), if any."""
        for r in self.runs:
            if r.key == series.key and _same_goal(r.goal, goal):
                return r
        return None

    @property
    def translating(self) -> tuple[RunData, ...]:
        """The runs whose box translates."""
        return tuple(r for r in self.runs if r.translating)

    @property
    def multi_point_series(self) -> tuple[Series, ...]:
        return tuple(s for s in self.series if s.n_points >= 2)


def _same_goal(a: Any, b: Any) -> bool:
    if isinstance(a, tuple) != isinstance(b, tuple):
        return False
    if isinstance(a, tuple):
        return len(a) == len(b) and all(math.isclose(x, y, abs_tol=1e-12) for x, y in zip(a, b))
    return math.isclose(a, b)


def _goal_order(goal: Any) -> tuple[float, ...]:
    """Yaw goals by yaw; pose goals by yaw, then x, then y."""
    return (goal,) if not isinstance(goal, tuple) else (goal[2], goal[0], goal[1])


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, bool)


def _finite(src: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if not _is_number(value) or not math.isfinite(float(value)):
        raise InvalidInputError(src, f"must be a finite number, got {value!r}")
    v = float(value)
    if positive and v <= 0:
        raise InvalidInputError(src, f"must be > 0, got {v!r}")
    if nonneg and v < 0:
        raise InvalidInputError(src, f"must be >= 0, got {v!r}")
    return v


def _int(src: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise InvalidInputError(src, f"must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _parse_meta(src: str, raw: Any) -> dict[str, Any]:
    arr = np.asarray(raw)
    if arr.shape != () or arr.dtype.kind not in "US":
        raise InvalidInputError(f"{src}:meta", "must be a 0-d string array holding JSON, "
                                f"got dtype {arr.dtype} and shape {arr.shape}")
    text = arr.item()
    if isinstance(text, bytes):
        text = text.decode("utf-8", errors="replace")
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidInputError(f"{src}:meta", f"is not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise InvalidInputError(f"{src}:meta", "must be a JSON object")
    return meta


def _meta_value(src: str, meta: Mapping[str, Any], key: str) -> Any:
    if key in meta:
        return meta[key]
    task = meta.get("task")
    if isinstance(task, Mapping) and key in task:
        return task[key]
    raise InvalidInputError(f"{src}:meta.{key}", "missing")


def _load_run(root: Path, row: Mapping[str, Any], where: str) -> RunData:
    run_id = row["id"]
    path = root / "runs" / f"{run_id}.npz"
    src = str(path)
    if not path.is_file():
        raise InvalidInputError(src, f"run file not found (listed in {where})")
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in (*_RUN_ARRAYS, "meta") if k not in npz.files]
            if missing:
                raise InvalidInputError(f"{src}:{missing[0]}", "missing array; a run file "
                                        f"needs {', '.join((*_RUN_ARRAYS, 'meta'))}")
            meta = _parse_meta(src, npz["meta"])
            arrays = {}
            for k in _RUN_ARRAYS:
                a = np.asarray(npz[k])
                if a.dtype.kind not in "fiu":
                    raise InvalidInputError(f"{src}:{k}", f"must be numeric, got {a.dtype}")
                arrays[k] = a.astype(np.float64)
    except InvalidInputError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise InvalidInputError(src, f"not a readable .npz run file ({exc})") from None

    model = meta.get("model")
    if not isinstance(model, str) or not model:
        raise InvalidInputError(f"{src}:meta.model", f"must be a non-empty string, got "
                                f"{model!r}")
    n = _int(f"{src}:meta.n_points", meta.get("n_points"))
    pose = _pose_goal(src, meta)
    goal = pose[2] if pose is not None else _finite(f"{src}:meta.goal_deg",
                                                    meta.get("goal_deg"))
    mode = meta.get("mode", "quasi_dynamic")
    if not isinstance(mode, str):
        raise InvalidInputError(f"{src}:meta.mode", f"must be a string, got {mode!r}")
    h = _finite(f"{src}:meta.time_step", _meta_value(src, meta, "time_step"), positive=True)
    side = _finite(f"{src}:meta.box_side", _meta_value(src, meta, "box_side"), positive=True)
    radius = _finite(f"{src}:meta.pusher_radius", _meta_value(src, meta, "pusher_radius"),
                     nonneg=True)
    if "id" in meta and meta["id"] != run_id:
        raise InvalidInputError(f"{src}:meta.id", f"= {meta['id']!r} disagrees with the "
                                f"summary id {run_id!r}")
    if row["model"] != model or row["n_points"] != n:
        raise InvalidInputError(
            f"{src}:meta", f"model/n_points = {model!r}/{n} disagree with "
            f"{where} = {row['model']!r}/{row['n_points']}")
    for k, v in meta.items():  # the goal columns (goal_deg, goal_x_mm, ...)
        if k.startswith("goal_") and _is_number(v) and k in row and not (
                _is_number(row[k]) and math.isclose(row[k], v)):
            raise InvalidInputError(f"{src}:meta.{k}", f"= {v!r} disagrees with "
                                    f"{where}.{k} = {row[k]!r}")

    states, controls, forces = (arrays[k] for k in _RUN_ARRAYS)
    if controls.ndim != 2 or controls.shape[0] < 1 or controls.shape[1] != 2 * n:
        raise InvalidInputError(f"{src}:controls", f"has shape {controls.shape}, expected "
                                f"(T, 2N) = (T, {2 * n}) with T >= 1")
    T = controls.shape[0]
    layout = None
    if isinstance(meta.get("layout"), Mapping):
        try:
            layout = StateLayout.from_dict(meta["layout"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInputError(f"{src}:meta.layout", f"is not a state layout ({exc})") \
                from None
    nx = layout.nx if layout is not None else (
        2 * (1 + 2 * n) if mode == "dynamic" else 1 + 2 * n)
    if states.shape != (T + 1, nx):
        raise InvalidInputError(f"{src}:states", f"has shape {states.shape}, expected "
                                f"(T+1, nx) = ({T + 1}, {nx}) for N = {n}, mode {mode!r}")
    if forces.shape != (T, n, 2):
        raise InvalidInputError(f"{src}:contact_forces", f"has shape {forces.shape}, "
                                f"expected (T, N, 2) = ({T}, {n}, 2)")
    for k, a in arrays.items():
        if not np.all(np.isfinite(a)):
            raise InvalidInputError(f"{src}:{k}", "contains NaN or infinite values")
    return RunData(id=run_id, model=model, n_points=n, goal_deg=goal, mode=mode,
                   time_step=h, box_side=side, pusher_radius=radius, states=states,
                   controls=controls, contact_forces=forces, row=dict(row), source=src,
                   layout=layout, goal_pose=pose)


def _pose_goal(src: str, meta: Mapping[str, Any]) -> tuple[float, float, float] | None:
    """``meta.goal`` of a pose-goal run as ``(x m, y m, yaw deg)``; None for yaw goals."""
    goal = meta.get("goal")
    if "goal_deg" in meta or not isinstance(goal, (list, tuple)):
        return None
    if len(goal) != 3 or not all(_is_number(v) and math.isfinite(v) for v in goal):
        raise InvalidInputError(f"{src}:meta.goal", f"a pose goal is [x m, y m, yaw deg], "
                                f"got {goal!r}")
    return (float(goal[0]), float(goal[1]), float(goal[2]))


def _series_order(key: tuple[str, int]) -> tuple[int, str, int]:
    rank = {"point": 0, "fdlc": 1}.get(key[0], 2)
    return (rank, key[0], key[1])


def _make_series(keys: Iterable[tuple[str, int]]) -> tuple[Series, ...]:
    out: list[Series] = []
    used: set[str] = set()
    extra = iter(_EXTRA_COLORS * 8)
    for model, n in sorted(set(keys), key=_series_order):
        color = _MODEL_COLORS.get(model)
        if color is None or color in used:
            color = next(c for c in extra if c not in used)
        used.add(color)
        out.append(Series(model, n, color))
    return tuple(out)


def load_study(results_dir: str | os.PathLike[str]) -> StudyData:
    """Load and validate every run of a results directory.

    Parameters
    ----------
    results_dir : path-like
        Directory with ``summary.json`` and ``runs/<id>.npz``.

    Returns
    -------
    StudyData
        The runs (order of ``summary.json``), the models present (point first, then fdlc,
        then others by name and N) with their colours, and the sorted goals.

    Raises
    ------
    InvalidInputError
        Missing directory or ``summary.json``, malformed summary or row, missing or
        unreadable run file, bad meta, wrong array shape, non-finite values, or a run whose
        meta disagrees with its summary row. The message names the file (and field).
    """
    root = Path(results_dir)
    summ = root / "summary.json"
    if not root.is_dir():
        raise InvalidInputError(str(root), "results directory not found")
    if not summ.is_file():
        raise InvalidInputError(str(summ), "summary.json not found in the results directory")
    try:
        summary = json.loads(summ.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidInputError(str(summ), f"not valid JSON ({exc})") from None
    rows = summary.get("runs") if isinstance(summary, dict) else None
    if not isinstance(rows, list) or not rows:
        raise InvalidInputError(f"{summ}:runs", "missing, empty or not a list of run objects")

    runs: list[RunData] = []
    seen_ids: set[str] = set()
    seen_cells: dict[tuple[str, int, float], str] = {}
    for i, row in enumerate(rows):
        where = f"{summ}:runs[{i}]"
        if not isinstance(row, dict):
            raise InvalidInputError(where, "must be a JSON object")
        run_id = row.get("id")
        if not isinstance(run_id, str) or not _SAFE_ID.match(run_id):
            raise InvalidInputError(f"{where}.id", "must be a non-empty string of letters, "
                                    f"digits and ._+- usable as a file name, got {run_id!r}")
        if run_id in seen_ids:
            raise InvalidInputError(f"{where}.id", f"duplicate run id {run_id!r}")
        seen_ids.add(run_id)
        if not isinstance(row.get("model"), str) or not row["model"]:
            raise InvalidInputError(f"{where}.model", f"must be a non-empty string, got "
                                    f"{row.get('model')!r}")
        _int(f"{where}.n_points", row.get("n_points"))
        if "goal_deg" in row:
            _finite(f"{where}.goal_deg", row.get("goal_deg"))
        run = _load_run(root, row, where)
        goal_cell = tuple(round(v, 9) for v in np.atleast_1d(run.goal))
        cell = (run.model, run.n_points, goal_cell)
        if cell in seen_cells:
            goal_text = _goal_text(run.goal, " deg")
            warnings.warn(f"runs {seen_cells[cell]!r} and {run_id!r} share model "
                          f"{run.model!r}, N = {run.n_points} and goal {goal_text}; "
                          f"the study figures show the first, snapshots show both",
                          stacklevel=2)
        else:
            seen_cells[cell] = run_id
        runs.append(run)

    series = _make_series(r.key for r in runs)
    goals: list[Any] = []
    for g in sorted((r.goal for r in runs), key=_goal_order):
        if not any(_same_goal(g, seen) for seen in goals):
            goals.append(g)
    return StudyData(root=root, runs=tuple(runs), series=series, goals=tuple(goals))


# ----------------------------------------------------------------------------- atomic writes


def _atomic_write(path: Path, write: Callable[[BinaryIO], None]) -> Path:
    """Call ``write(fh)`` on a temporary file next to ``path``, then move it over ``path``."""
    with atomic_open(path, "wb") as handle:
        write(handle)
    return path


def _save_png(fig: Figure, path: Path, dpi: int) -> Path:
    return _atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=dpi))


# ----------------------------------------------------------------------------- drawing


def _new_figure(width: float, height: float, dpi: int) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _grid(fig: Figure, nrows: int, ncols: int, **kw: Any) -> np.ndarray:
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return np.asarray(axes)


def _goal_text(goal: Any, degree: str = "°") -> str:
    """``10°`` or ``(100, 50) mm, 45°``."""
    if isinstance(goal, tuple):
        return f"({goal[0] * 1e3:g}, {goal[1] * 1e3:g}) mm, {goal[2]:g}{degree}"
    return f"{goal:g}{degree}"


def _goal_title(goal: Any) -> str:
    if isinstance(goal, tuple):
        return f"goal ({goal[0] * 1e3:g}, {goal[1] * 1e3:g}) mm, {goal[2]:g}°"
    return f"$\\theta_{{goal}}$ = {goal:g}°"


def _goal_tick(goal: Any) -> str:
    if isinstance(goal, tuple):
        return f"({goal[0] * 1e3:g}, {goal[1] * 1e3:g}) mm\n{goal[2]:g}°"
    return f"{goal:g}°"


def _goal_yaw(goal: Any) -> float:
    """The goal yaw in degrees."""
    return goal[2] if isinstance(goal, tuple) else goal


def _empty(ax: Axes, text: str = "no run") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.5")


def _stairs(ax: Axes, values: np.ndarray, h: float, **kw: Any) -> None:
    """Piecewise-constant plot of per-step values (held over ``[k h, (k+1) h)``)."""
    ax.stairs(values, np.arange(len(values) + 1) * h, baseline=None, **kw)


def _row_letter(i: int) -> str:
    return f"({chr(ord('a') + i)})" if i < 26 else f"({i + 1})"


def _control_inputs_figure(study: StudyData, dpi: int) -> Figure:
    S, G = len(study.series), len(study.goals)
    fig = _new_figure(max(6.4, 2.9 * G + 1.6), 2.4 * S + 0.7, dpi)
    axes = _grid(fig, S, G, sharex=True, sharey=True)
    for i, s in enumerate(study.series):
        for j, g in enumerate(study.goals):
            ax = axes[i, j]
            run = study.run(s, g)
            ax.grid(alpha=0.3)
            ax.axhline(0.0, color="k", lw=0.5)
            if i == 0 or S > 1:
                ax.set_title(f"{_row_letter(i)} {s.label}, {_goal_title(g)}", fontsize=9)
            if run is None:
                _empty(ax)
                continue
            for p in range(run.n_points):
                c = _POINT_COLORS[p % len(_POINT_COLORS)]
                _stairs(ax, run.controls[:, 2 * p], run.time_step, color=c, lw=1.4,
                        label=f"$u_{{x{p + 1}}}$")
                _stairs(ax, run.controls[:, 2 * p + 1], run.time_step, color=c, lw=1.4,
                        ls="--", label=f"$u_{{y{p + 1}}}$")
            if not run.converged:
                _empty(ax, "not converged")
        axes[i, 0].set_ylabel(f"{_row_letter(i)} {s.label}\nforce [N]", color=s.color)
        handles, labels = [], []
        for ax in axes[i]:
            handles, labels = ax.get_legend_handles_labels()
            if handles:
                break
        if handles:
            axes[i, -1].legend(handles, labels, fontsize=7, loc="upper right",
                               ncol=2 if len(handles) > 4 else 1)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle("Control inputs (solid: x, dashed: y; world frame)", fontsize=11)
    return fig


def _fmt(v: float) -> str:
    return f"{v:,.0f}" if abs(v) >= 100 else f"{v:.3g}"


def _control_effort_figure(study: StudyData, dpi: int) -> Figure:
    S, G = len(study.series), len(study.goals)
    fig = _new_figure(max(4.8, 0.75 * G * max(S, 2) + 1.8), 3.8, dpi)
    ax = fig.subplots()
    width = 0.8 / S
    x = np.arange(G, dtype=float)
    any_failed = False
    for i, s in enumerate(study.series):
        vals = np.full(G, np.nan)
        failed = np.zeros(G, dtype=bool)
        for j, g in enumerate(study.goals):
            run = study.run(s, g)
            if run is not None:
                vals[j] = run.control_effort
                failed[j] = not run.converged
        pos = x + (i - (S - 1) / 2) * width
        bars = ax.bar(pos, np.nan_to_num(vals), width * 0.92, color=s.color, label=s.label,
                      edgecolor="k", linewidth=0.5)
        for b, f in zip(bars, failed):
            if f:
                b.set_hatch("//")
                any_failed = True
        ax.bar_label(bars, labels=["" if np.isnan(v) else _fmt(v) for v in vals],
                     fontsize=7, padding=2)
    if any_failed:
        from matplotlib.patches import Patch

        handles, labels = ax.get_legend_handles_labels()
        handles.append(Patch(facecolor="white", edgecolor="k", hatch="//"))
        labels.append("not converged")
        ax.legend(handles, labels)
    else:
        ax.legend()
    ax.set_xticks(x, [_goal_tick(g) for g in study.goals])
    poses = any(isinstance(g, tuple) for g in study.goals)
    ax.set_xlabel("goal pose (x, y), yaw" if poses else "goal yaw $\\theta_{goal}$ [deg]")
    ax.set_ylabel("control effort $\\Sigma_t\\, u_t^\\top u_t$ [N$^2$]")
    ax.set_title("Accumulated control effort per goal")
    ax.margins(y=0.15)
    ax.grid(axis="y", alpha=0.3)
    return fig


def _travel_distance_figure(study: StudyData, dpi: int) -> Figure:
    G = len(study.goals)
    fig = _new_figure(max(6.4, 2.9 * G + 1.2), 3.4, dpi)
    axes = _grid(fig, 1, G, sharey=True)[0]
    for j, g in enumerate(study.goals):
        ax = axes[j]
        for s in study.series:
            run = study.run(s, g)
            if run is None:
                continue
            t, d = run.state_times, run.travel * 1e3
            ax.plot(t, d, color=s.color, lw=1.6, label=s.label)
            k = run.reached_step
            if k >= 0:
                ax.plot(t[k], d[k], "o", color=s.color, ms=7, mec="k", mew=0.8, zorder=5)
        ax.set_title(_goal_title(g), fontsize=10)
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("pusher travel distance [mm]")
    from matplotlib.lines import Line2D

    handles, labels = axes[0].get_legend_handles_labels()
    for ax in axes[1:]:
        for hd, lb in zip(*ax.get_legend_handles_labels()):
            if lb not in labels:
                handles.append(hd)
                labels.append(lb)
    handles.append(Line2D([], [], ls="none", marker="o", color="0.6", mec="k", ms=7))
    if any(isinstance(g, tuple) for g in study.goals):
        labels.append(f"goal reached (within {POSE_TOLERANCE_MM:g} mm, "
                      f"{POSE_TOLERANCE_DEG:g}°)")
    else:
        labels.append(f"goal reached (|θ − θ_goal| < {GOAL_TOLERANCE_DEG:g}°)")
    axes[0].legend(handles, labels, fontsize=7, loc="upper left")
    fig.suptitle("Travel distance of the pusher centre (mean of the points)", fontsize=11)
    return fig


def artefact_impulses(study: StudyData, series: Series) -> tuple[np.ndarray, np.ndarray]:
    """``(total, artefact)`` (G,) normal impulse [N s] of ``series`` per goal: the total
    :math:`h \\sum_t f_n` from the run file, the artefact from the summary row (nan where
    a run, or its ``artefact_impulse``, is missing)."""
    G = len(study.goals)
    total = np.full(G, np.nan)
    artefact = np.full(G, np.nan)
    for j, g in enumerate(study.goals):
        run = study.run(series, g)
        if run is not None and _is_number(run.row.get("artefact_impulse")):
            total[j] = run.time_step * float(run.contact_forces[..., 0].sum())
            artefact[j] = float(run.row["artefact_impulse"])
    return total, artefact


def _contact_artefact_figure(study: StudyData, dpi: int) -> Figure:
    """Normal impulse per run, split into what was delivered while the point separated from
    the face (the relaxed cone's artefact, hatched) and the rest."""
    S, G = len(study.series), len(study.goals)
    fig = _new_figure(max(4.8, 0.75 * G * max(S, 2) + 1.8), 3.8, dpi)
    ax = fig.subplots()
    width = 0.8 / S
    x = np.arange(G, dtype=float)
    for i, s in enumerate(study.series):
        total, artefact = artefact_impulses(study, s)
        pos = x + (i - (S - 1) / 2) * width
        honest = np.nan_to_num(total - artefact)
        ax.bar(pos, honest, width * 0.92, color=s.color, edgecolor="k", linewidth=0.5,
               label=f"{s.label}: in contact")
        bars = ax.bar(pos, np.nan_to_num(artefact), width * 0.92, bottom=honest,
                      color="white", edgecolor=s.color, hatch="//", linewidth=0.8,
                      label=f"{s.label}: while separating")
        labels = ["" if np.isnan(t) else f"{100 * a / t:.0f}%" if t > 0 else "0%"
                  for a, t in zip(artefact, total)]
        ax.bar_label(bars, labels=labels, fontsize=7, padding=2)
    ax.set_xticks(x, [_goal_tick(g) for g in study.goals])
    ax.set_xlabel("goal")
    ax.set_ylabel(r"normal impulse $h\,\Sigma_t f_n$ [N s]")
    ax.set_title("Normal impulse delivered while the point separates (relaxed-cone artefact)",
                 fontsize=10)
    ax.legend(fontsize=7, ncol=2, loc="upper left")
    ax.margins(y=0.35)
    ax.grid(axis="y", alpha=0.3)
    return fig


def _yaw_and_force_figure(study: StudyData, dpi: int) -> Figure:
    G = len(study.goals)
    fig = _new_figure(max(6.4, 2.9 * G + 1.4), 5.6, dpi)
    axes = _grid(fig, 2, G, sharex=True)
    for j, g in enumerate(study.goals):
        ax_y, ax_f = axes[0, j], axes[1, j]
        yaw, tol = _goal_yaw(g), (POSE_TOLERANCE_DEG if isinstance(g, tuple)
                                  else GOAL_TOLERANCE_DEG)
        ax_y.axhline(yaw, color="k", ls="--", lw=1.0, label="$\\theta_d$ (goal)")
        ax_y.axhspan(yaw - tol, yaw + tol, color="0.85", lw=0)
        for s in study.series:
            run = study.run(s, g)
            if run is None:
                continue
            ax_y.plot(run.state_times, run.yaw_deg, color=s.color, lw=1.6,
                      label=f"$\\theta$ {s.label}")
            _stairs(ax_f, run.normal_forces.sum(axis=1), run.time_step, color=s.color,
                    lw=1.6, label=s.label)
        ax_y.set_title(_goal_title(g), fontsize=10)
        ax_f.set_xlabel("time [s]")
        for ax in (ax_y, ax_f):
            ax.grid(alpha=0.3)
        ax_f.axhline(0.0, color="k", lw=0.5)
    axes[0, 0].set_ylabel("(a) box yaw $\\theta$ [deg]")
    axes[1, 0].set_ylabel("(b) total normal contact force [N]")
    axes[0, 0].legend(fontsize=7, loc="lower right")
    fig.suptitle("(a) Box yaw against the goal, (b) total normal contact force", fontsize=11)
    return fig


def _force_distribution_figure(study: StudyData, dpi: int) -> Figure:
    multi = study.multi_point_series
    S, G = len(multi), len(study.goals)
    fig = _new_figure(max(6.4, 2.9 * G + 1.8), 2.6 * S + 0.7, dpi)
    axes = _grid(fig, S, G, sharex=True, sharey=True)
    for i, s in enumerate(multi):
        for j, g in enumerate(study.goals):
            ax = axes[i, j]
            ax.grid(alpha=0.3)
            ax.set_title(f"{s.label}, {_goal_title(g)}", fontsize=9)
            run = study.run(s, g)
            if run is None:
                _empty(ax)
                continue
            fn = run.normal_forces
            edges = np.arange(run.horizon + 1) * run.time_step
            y0 = run.points[0, :, 1] * 1e3
            base = np.zeros(run.horizon)
            for p in range(run.n_points):
                top = base + fn[:, p]
                ax.stairs(top, edges, baseline=base, fill=True, alpha=0.55,
                          color=_POINT_COLORS[p % len(_POINT_COLORS)],
                          label=f"point {p + 1} ($y_0$ = {y0[p]:+.2f} mm)")
                base = top
            ax.stairs(base, edges, baseline=None, color="k", lw=1.0, label="total")
        axes[i, 0].set_ylabel(f"{s.label}\nnormal force [N] (stacked)", color=s.color)
        axes[i, -1].legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle("Force distribution: normal force per pusher point, stacked", fontsize=11)
    return fig


def _box_position_figure(study: StudyData, dpi: int) -> Figure:
    """Box x and y against the goal over time, one column per goal (translating runs)."""
    goals = [g for g in study.goals
             if any(r.translating and _same_goal(r.goal, g) for r in study.runs)]
    G = len(goals)
    fig = _new_figure(max(6.4, 2.9 * G + 1.4), 5.0, dpi)
    axes = _grid(fig, 2, G, sharex=True)
    for j, g in enumerate(goals):
        for i, ax in enumerate(axes[:, j]):
            if isinstance(g, tuple):
                ax.axhline(g[i] * 1e3, color="k", ls="--", lw=1.0, label="goal")
            ax.grid(alpha=0.3)
        for s in study.series:
            run = study.run(s, g)
            if run is None or not run.translating:
                continue
            for i, ax in enumerate(axes[:, j]):
                ax.plot(run.state_times, run.positions[:, i] * 1e3, color=s.color, lw=1.6,
                        label=s.label)
        axes[0, j].set_title(_goal_title(g), fontsize=10)
        axes[1, j].set_xlabel("time [s]")
    axes[0, 0].set_ylabel("(a) box x [mm]")
    axes[1, 0].set_ylabel("(b) box y [mm]")
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle("Box position against the goal (dashed)", fontsize=11)
    return fig


def _box_corners(theta: float, side: float, centre: Any = (0.0, 0.0)) -> np.ndarray:
    h = side / 2
    local = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    c, s = math.cos(theta), math.sin(theta)
    return np.asarray(centre) + local @ np.array([[c, s], [-s, c]])  # rows: c + R(theta) corner


def _goal_centre(run: RunData) -> np.ndarray:
    return np.zeros(2) if run.goal_pose is None else np.array(run.goal_pose[:2])


def _scene_limits(run: RunData) -> tuple[tuple[float, float], tuple[float, float]]:
    r = run.box_side / math.sqrt(2.0)
    pts = run.points.reshape(-1, 2)
    centres = np.vstack([run.positions, _goal_centre(run)])
    lo = np.minimum(pts.min(axis=0) - run.pusher_radius, centres.min(axis=0) - r)
    hi = np.maximum(pts.max(axis=0) + run.pusher_radius, centres.max(axis=0) + r)
    centre, half = (lo + hi) / 2, float(np.max(hi - lo)) / 2 * 1.12
    return ((centre[0] - half) * 1e3, (centre[0] + half) * 1e3), \
           ((centre[1] - half) * 1e3, (centre[1] + half) * 1e3)


class _Scene:
    """Artists of one frame (box, goal outline, pusher points, centre trace) of a run."""

    def __init__(self, ax: Axes, run: RunData, color: str,
                 limits: tuple[tuple[float, float], tuple[float, float]]):
        from matplotlib.patches import Circle, Polygon

        self.ax, self.run = ax, run
        goal = math.radians(run.goal_deg)
        ax.add_patch(Polygon(_box_corners(goal, run.box_side, _goal_centre(run)) * 1e3,
                             closed=True, fill=False, ls="--", ec="0.55", lw=0.9))
        self.box = Polygon(_box_corners(0.0, run.box_side) * 1e3, closed=True, fc="#f3e3c3",
                           ec="k", lw=1.2)
        ax.add_patch(self.box)
        (self.axis,) = ax.plot([], [], color="k", lw=0.8)  # box +x axis: shows the yaw
        self.centres = run.points.mean(axis=1) * 1e3
        (self.trace,) = ax.plot([], [], color=color, lw=0.8, alpha=0.6)
        (self.spring,) = ax.plot([], [], color=color, lw=1.0)
        r = max(run.pusher_radius * 1e3, 0.15)
        self.discs = [Circle((0.0, 0.0), r, fc=color, ec="k", lw=0.5, zorder=4)
                      for _ in range(run.n_points)]
        for d in self.discs:
            ax.add_patch(d)
        ax.set_xlim(*limits[0])
        ax.set_ylim(*limits[1])
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)

    def moving(self) -> list[Any]:
        """The artists that :meth:`update` changes, in the order a full draw draws them."""
        artists = [self.box, self.axis, self.trace, self.spring, *self.discs, self.ax.title]
        order = {id(a): i for i, a in enumerate(self.ax.get_children())}
        return sorted(artists, key=lambda a: (a.get_zorder(), order.get(id(a), len(order))))

    def update(self, k: int) -> None:
        run = self.run
        theta = float(run.state_layout.yaw_of(run.states[k]))
        centre = run.positions[k]
        self.box.set_xy(_box_corners(theta, run.box_side, centre) * 1e3)
        h = run.box_side / 2 * 1e3
        cx, cy = centre * 1e3
        self.axis.set_data([cx, cx + h * math.cos(theta)], [cy, cy + h * math.sin(theta)])
        self.trace.set_data(self.centres[: k + 1, 0], self.centres[: k + 1, 1])
        pts = run.points[k] * 1e3
        if run.n_points > 1:  # the virtual spring-damper joining the points
            self.spring.set_data(pts[:, 0], pts[:, 1])
        for d, p in zip(self.discs, pts):
            d.set_center((float(p[0]), float(p[1])))
        self.ax.set_title(f"t = {k * run.time_step:.2f} s\n$\\theta$ = "
                          f"{math.degrees(theta):.1f}°", fontsize=8)


def _label_of(study: StudyData, run: RunData) -> tuple[str, str]:
    for s in study.series:
        if s.key == run.key:
            return s.label, s.color
    return run.model, "tab:gray"  # pragma: no cover - every run has a series


def _snapshot_indices(T: int, n: int = N_SNAPSHOTS) -> np.ndarray:
    return np.unique(np.round(np.linspace(0, T, min(n, T + 1))).astype(int))


def _snapshots_figure(study: StudyData, run: RunData, dpi: int) -> Figure:
    label, color = _label_of(study, run)
    idx = _snapshot_indices(run.horizon)
    fig = _new_figure(1.9 * len(idx) + 0.6, 2.7, dpi)
    axes = _grid(fig, 1, len(idx), sharex=True, sharey=True)[0]
    limits = _scene_limits(run)
    for ax, k in zip(axes, idx):
        _Scene(ax, run, color, limits).update(int(k))
        ax.set_xlabel("x [mm]", fontsize=7)
    axes[0].set_ylabel("y [mm]", fontsize=7)
    fig.suptitle(f"{run.id}: {label} pusher, goal {_goal_text(run.goal)} (dashed outline)",
                 fontsize=10)
    return fig


def _gif_frames(study: StudyData, run: RunData, dpi: int, *, blit: bool = True) -> list[np.ndarray]:
    """RGB frames (every step) of a run's animation.

    The first frame is drawn in full and fixes the layout; with ``blit`` every later frame
    restores the static background (axes, ticks, goal outline) drawn once and redraws only
    the artists that move (:meth:`_Scene.moving`), in their drawing order. ``blit=False``
    redraws the whole figure per frame (the reference the test compares with).
    """
    label, color = _label_of(study, run)
    fig = _new_figure(3.2, 3.4, dpi)
    ax = fig.subplots()
    scene = _Scene(ax, run, color, _scene_limits(run))
    ax.set_xlabel("x [mm]", fontsize=7)
    ax.set_ylabel("y [mm]", fontsize=7)
    fig.suptitle(f"{label}, goal {_goal_text(run.goal)} (dashed)", fontsize=9)
    scene.update(0)
    fig.canvas.draw()
    fig.set_layout_engine("none")  # freeze the layout of the first frame
    frames = [np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()]
    moving = scene.moving()
    background = None
    if blit:
        for artist in moving:
            artist.set_animated(True)  # left out of full draws: the background alone
        fig.canvas.draw()
        background = fig.canvas.copy_from_bbox(fig.bbox)
    for k in range(1, run.horizon + 1):
        scene.update(k)
        if background is None:
            fig.canvas.draw()
        else:
            fig.canvas.restore_region(background)
            for artist in moving:
                fig.draw_artist(artist)
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    return frames


def _save_gif(study: StudyData, run: RunData, path: Path, dpi: int) -> Path:
    from PIL import Image

    frames = [Image.fromarray(rgb).convert("P", palette=Image.Palette.ADAPTIVE, colors=64)
              for rgb in _gif_frames(study, run, dpi)]
    durations = [max(20, round(run.time_step * 1000))] * len(frames)
    durations[-1] = 1200
    return _atomic_write(path, lambda fh: frames[0].save(
        fh, format="GIF", save_all=True, append_images=frames[1:], duration=durations,
        loop=0))


# ----------------------------------------------------------------------------- entry point


def plot_study(results_dir: str | os.PathLike[str],
               out_dir: str | os.PathLike[str] | None = None, *,
               animate: bool = True, dpi: int = 120, executor: Any = None) -> list[Path]:
    """Draw the study's figures from a results directory.

    Parameters
    ----------
    results_dir : path-like
        Directory with ``summary.json`` and ``runs/<id>.npz`` (see the module docstring).
        Only these files are read; nothing is solved.
    out_dir : path-like, optional
        Where to write the figures (created if missing); default ``results_dir/figures``.
    animate : bool, optional
        Also write an animated ``snapshots_<id>.gif`` (every step) per run.
    dpi : int, optional
        Resolution of the PNGs.
    executor : bilevel.executors.Executor, optional
        A :class:`~bilevel.executors.LocalExecutor` with more than one worker draws the
        figures in its processes (one job per study figure and one per run); the files are
        the same as drawn here. Any other executor (or None) draws them in this process.

    Returns
    -------
    list of pathlib.Path
        The files written: ``control_inputs.png``, ``control_effort.png``,
        ``travel_distance.png``, ``yaw_and_force.png``, ``force_distribution.png`` (only
        if a model with >= 2 points is present), ``box_position.png`` (only if a run's box
        translates), then ``snapshots_<id>.png`` (and
        ``.gif``) for every run in ``summary.json`` order.

    Raises
    ------
    InvalidInputError
        Bad or missing input (see :func:`load_study`); raised before anything is written.
    ImportError
        matplotlib (or Pillow, with ``animate``) is not installed.
    """
    study = load_study(results_dir)
    try:
        import matplotlib  # noqa: F401  (lazy: importing bilevel.plots stays cheap)
        from matplotlib.backends import backend_agg  # noqa: F401
    except ImportError as exc:  # pragma: no cover - matplotlib is installed in the tests
        raise ImportError("bilevel.plots needs matplotlib: pip install matplotlib") from exc
    if animate:
        try:
            import PIL  # noqa: F401
        except ImportError as exc:  # pragma: no cover
            raise ImportError("animated snapshots need Pillow: pip install pillow "
                              "(or pass animate=False)") from exc

    out = Path(out_dir) if out_dir is not None else study.root / "figures"
    out.mkdir(parents=True, exist_ok=True)
    groups = _figure_groups(study, animate)
    from bilevel.executors import LocalExecutor, TaskError

    # only local workers: the workers of a Dask cluster may not see out_dir
    if not isinstance(executor, LocalExecutor) or executor.workers < 2:
        return [path for names in groups for path in _draw_figures(study, names, out, dpi)]
    payload = {"root": str(study.root), "out": str(out), "dpi": dpi}
    jobs = [(f"figures-{i}", {**payload, "names": names}, None)
            for i, names in enumerate(groups)]
    drawn: dict[str, list[str]] = {}
    try:
        for key, paths in executor.run(_draw_task, jobs):
            drawn[key] = paths
    except TaskError as exc:  # the error a serial drawing would have raised
        raise (exc.__cause__ or exc) from None
    return [Path(p) for key, _, _ in jobs for p in drawn[key]]


def _figure_groups(study: StudyData, animate: bool) -> list[list[str]]:
    """The files to draw, in :func:`plot_study`'s order, grouped into independent jobs:
    each study figure alone, each run's snapshots (PNG and GIF) together."""
    optional = {"force_distribution.png": bool(study.multi_point_series),
                "contact_artefact.png": any(_is_number(run.row.get("artefact_impulse"))
                                            for run in study.runs),
                "box_position.png": bool(study.translating)}
    groups = [[name] for name in FIGURE_NAMES if optional.get(name, True)]
    for run in study.runs:
        groups.append([f"snapshots_{run.id}.png"]
                      + ([f"snapshots_{run.id}.gif"] if animate else []))
    return groups


_STUDY_FIGURES: dict[str, Callable[[StudyData, int], Figure]] = {
    "control_inputs.png": _control_inputs_figure,
    "control_effort.png": _control_effort_figure,
    "travel_distance.png": _travel_distance_figure,
    "yaw_and_force.png": _yaw_and_force_figure,
    "force_distribution.png": _force_distribution_figure,
    "contact_artefact.png": _contact_artefact_figure,
    "box_position.png": _box_position_figure,
}


def _draw_figures(study: StudyData, names: Sequence[str], out: Path, dpi: int) -> list[Path]:
    runs = {run.id: run for run in study.runs}
    written = []
    for name in names:
        if name in _STUDY_FIGURES:
            written.append(_save_png(_STUDY_FIGURES[name](study, dpi), out / name, dpi))
            continue
        run_id, suffix = name.removeprefix("snapshots_").rsplit(".", 1)
        run = runs[run_id]
        if suffix == "png":
            written.append(_save_png(_snapshots_figure(study, run, dpi), out / name, dpi))
        else:
            written.append(_save_gif(study, run, out / name, max(80, 2 * dpi // 3)))
    return written


def _draw_task(payload: dict[str, Any], seed: Any = None) -> list[str]:
    """Executor task of :func:`plot_study`: draw ``payload["names"]`` of a results
    directory (validated by the caller) into ``payload["out"]``; returns the paths."""
    study = load_study(payload["root"])
    return [str(p) for p in _draw_figures(study, payload["names"], Path(payload["out"]),
                                          payload["dpi"])]
