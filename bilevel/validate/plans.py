"""Plan files written by the planner: loading with validation, and synthetic plans for tests.

A results directory holds ``summary.json`` (``{"runs": [{"id", "model", "n_points",
"goal_deg", ...}, ...]}``) and ``runs/<id>.npz`` with

* ``states`` (T+1, nx): the task's state, whose layout the plan's ``meta.layout`` gives
  (without one, the box-rotation layout): box rotation ``[theta_box, x_1, y_1, ..., x_N,
  y_N]`` (world frame, box centred at the origin, yaw about +z), planar pushing ``[x_box,
  y_box, theta_box, x_1, y_1, ...]``; in ``"dynamic"`` mode the velocities follow;
* ``controls`` (T, 2N): force on each pusher point ``[u_x1, u_y1, ...]`` in N, held over each
  planner step of ``h`` seconds;
* ``contact_forces`` (T, N, 2): per point ``[f_n, f_t]`` in N along the contact normal
  and tangent (box rotation: ``f_n`` along the box +x axis, into the left face, ``f_t``
  along the box +y axis);
* ``meta``: 0-d string array with JSON (``model``, ``n_points``, ``mode``, ``task``,
  ``contact_model`` and the goal: ``goal_deg`` for a yaw goal, or ``goal`` = ``[x m, y m,
  yaw deg]`` for a pose goal; optionally ``task_name`` and ``layout``).
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bilevel.errors import InvalidInputError
from bilevel.executors import atomic_write_bytes, atomic_write_text
from bilevel.tasks.base import StateLayout
from bilevel.tasks.box_rotation import BoxParameters

__all__ = [
    "ContactModelParams",
    "Plan",
    "PlanError",
    "TaskParams",
    "constant_push_plan",
    "initial_points",
    "load_plan",
    "load_results",
    "save_plan",
    "write_results_dir",
]

PLAN_KEYS = ("states", "controls", "contact_forces", "meta")
META_KEYS = ("model", "n_points", "mode", "task", "contact_model")  # and goal_deg or goal
TASK_KEYS = (
    "box_side", "box_mass", "mu_surface", "mu_pusher", "time_step", "gravity",
    "pusher_mass", "pusher_radius",
)
CONTACT_KEYS = ("name", "n_points", "width", "stiffness", "damping")


class PlanError(InvalidInputError):
    """A plan file or results directory that is missing or malformed.

    ``field`` is ``"<file>:<field>"``, e.g. ``"runs/fdlc2_goal20.npz:states"``.
    """


#: The task's physical parameters are the planner's own (one definition for both).
TaskParams = BoxParameters


@dataclass(frozen=True)
class ContactModelParams:
    """Pusher contact model of a plan: ``point`` (N = 1) or ``fdlc`` (N points over width)."""

    name: str = "point"
    n_points: int = 1
    width: float = 0.0
    stiffness: float = 0.0
    damping: float = 0.0


def box_rotation_layout(n_points: int, dynamic: bool) -> StateLayout:
    """The box-rotation state layout ``[theta, x_1, y_1, ...]`` (plans without a layout)."""
    nq = 1 + 2 * n_points
    return StateLayout(nq, n_points, (0, 1), (1, nq), 0, None, dynamic)


@dataclass(frozen=True, eq=False)
class Plan:
    """One planned trajectory (see the module docstring for the arrays).

    ``goal_deg`` is the goal yaw in degrees; ``goal_pose`` the goal pose ``(x m, y m, yaw
    deg)`` of a task whose box translates (planar pushing), else None. ``task_name`` selects
    the MuJoCo scene (:func:`bilevel.validate.scenes.scene_for`).
    """

    run_id: str
    model: str
    n_points: int
    goal_deg: float
    mode: str
    states: np.ndarray
    controls: np.ndarray
    contact_forces: np.ndarray
    task: TaskParams
    contact_model: ContactModelParams
    meta: Mapping[str, Any] = field(default_factory=dict)
    source: str = field(default="", metadata={"hash": False})
    task_name: str = "box_rotation"
    layout: StateLayout | None = None
    goal_pose: tuple[float, float, float] | None = None

    @property
    def state_layout(self) -> StateLayout:
        """Where the box and the points are in a state."""
        if self.layout is not None:
            return self.layout
        return box_rotation_layout(self.n_points, self.dynamic)

    @property
    def horizon(self) -> int:
        """Number of planner steps T."""
        return int(self.controls.shape[0])

    @property
    def dynamic(self) -> bool:
        """Whether the states carry velocities (``mode == "dynamic"``)."""
        return self.mode == "dynamic"

    @property
    def translating(self) -> bool:
        """Whether the box translates (its position is part of the state)."""
        return self.state_layout.position is not None

    @property
    def n_config(self) -> int:
        return self.state_layout.nq

    @property
    def yaw(self) -> np.ndarray:
        """Planned box yaw (T+1,) in rad."""
        return self.states[:, self.state_layout.yaw]

    @property
    def position(self) -> np.ndarray:
        """Planned box centre (T+1, 2) in m (zeros for a box that only yaws)."""
        return self.state_layout.position_of(self.states)

    @property
    def goal_position(self) -> np.ndarray:
        """Goal box centre (2,) in m (the origin for a yaw goal)."""
        return np.zeros(2) if self.goal_pose is None else np.array(self.goal_pose[:2])

    @property
    def points(self) -> np.ndarray:
        """Planned pusher points (T+1, N, 2) in m."""
        return self.state_layout.points_of(self.states[:, : self.n_config])

    @property
    def centroid(self) -> np.ndarray:
        """Mean of the pusher points (T+1, 2): the rigid pusher's reference position."""
        return self.points.mean(axis=1)

    def _velocity0(self) -> np.ndarray:
        """Initial generalized velocity (nq,): from the states in dynamic mode, else zero."""
        if not self.dynamic:
            return np.zeros(self.n_config)
        return self.states[0, self.n_config :]

    @property
    def centroid_velocity0(self) -> np.ndarray:
        """Initial pusher velocity (2,): from the states in dynamic mode, else zero."""
        if not self.dynamic:
            return np.zeros(2)
        return self.state_layout.points_of(self._velocity0()).mean(axis=0)

    @property
    def yaw_rate0(self) -> float:
        return float(self._velocity0()[self.state_layout.yaw]) if self.dynamic else 0.0

    @property
    def box_velocity0(self) -> np.ndarray:
        """Initial box velocity (2,) (zero in quasi-dynamic mode or for a yaw-only box)."""
        return self.state_layout.position_of(self._velocity0())

    @property
    def total_control(self) -> np.ndarray:
        """Net planned force on the pusher :math:`\\sum_i u_i` (T, 2), world frame."""
        return self.controls.reshape(self.horizon, self.n_points, 2).sum(axis=1)

    def contact_frames(self) -> tuple[np.ndarray, np.ndarray]:
        """Planned inward normal and tangent of every point's contact, (T, N, 2) each.

        Box rotation: the left face, :math:`\\hat n = (\\cos\\theta, \\sin\\theta)`,
        :math:`\\hat t = (-\\sin\\theta, \\cos\\theta)` at the planned yaw at the start of each
        step. A translating box: the planned contact geometry (the closest face or corner of
        the square, :func:`bilevel.tasks.geometry.square_geometry`), inward normal
        :math:`-n` and tangent :math:`-t` (the planner's ``f_n, f_t`` act on the point along
        ``n, t``).
        """
        T, N = self.horizon, self.n_points
        if not self.translating:
            th = self.yaw[:-1, None]
            c, s = np.cos(th) * np.ones((T, N)), np.sin(th) * np.ones((T, N))
            return np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)
        from bilevel.tasks.geometry import J90, square_geometry

        normal = np.empty((T, N, 2))
        cols = np.tile(np.arange(5), (N, 1))
        for t in range(T):
            g = square_geometry(self.position[t], float(self.yaw[t]), self.points[t],
                                self.task.box_side / 2, self.task.pusher_radius, cols,
                                translating=True, derivatives=False)
            normal[t] = -g.Jn[:, 3:5]  # Jn's point columns are the outward normal n
        return normal, normal @ J90.T

    @property
    def contact_force_world(self) -> np.ndarray:
        """Net planned force on the box (T, 2), world frame.

        :math:`F_t = \\sum_i f_{n,i} \\hat n_i + f_{t,i} \\hat t_i` with the inward normals
        and tangents of :meth:`contact_frames` (box rotation: the left face at the planned
        yaw :math:`\\theta_t` at the start of step t).
        """
        if not self.translating:  # the box-rotation formula, unchanged
            th = self.yaw[:-1]
            fn = self.contact_forces[:, :, 0].sum(axis=1)
            ft = self.contact_forces[:, :, 1].sum(axis=1)
            c, s = np.cos(th), np.sin(th)
            return np.stack([fn * c - ft * s, fn * s + ft * c], axis=1)
        n, t = self.contact_frames()
        f = self.contact_forces
        return np.sum(f[..., :1] * n + f[..., 1:] * t, axis=1)

    @property
    def contact_normal_world(self) -> np.ndarray:
        """Planned inward contact normal of the pad (T, 2): the normal-force-weighted mean
        of the points' (box rotation: the left face's, ``(cos theta, sin theta)``)."""
        if not self.translating:
            th = self.yaw[:-1]
            return np.stack([np.cos(th), np.sin(th)], axis=1)
        n, _ = self.contact_frames()
        w = np.maximum(self.contact_forces[..., 0], 0.0) + 1e-12
        mean = np.sum(w[..., None] * n, axis=1)
        return mean / np.linalg.norm(mean, axis=1, keepdims=True)

    @property
    def normal_force(self) -> np.ndarray:
        """Net planned normal force on the box (T,)."""
        return self.contact_forces[:, :, 0].sum(axis=1)

    def label(self) -> str:
        return f"{self.model}{self.n_points if self.model != 'point' else ''}"


# ----------------------------------------------------------------------------- loading


def _err(src: str, fld: str, msg: str) -> PlanError:
    return PlanError(f"{src}:{fld}" if fld else src, msg)


def _number(src: str, fld: str, value: Any, *, positive: bool = False,
            nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        if isinstance(value, (list, tuple)) and fld.endswith("gravity") and len(value) == 3:
            value = float(np.linalg.norm(np.asarray(value, dtype=float)))
        else:
            raise _err(src, fld, f"must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise _err(src, fld, f"must be finite, got {value!r}")
    if positive and value <= 0:
        raise _err(src, fld, f"must be > 0, got {value!r}")
    if nonneg and value < 0:
        raise _err(src, fld, f"must be >= 0, got {value!r}")
    return value


def _parse_meta(src: str, raw: Any) -> dict[str, Any]:
    arr = np.asarray(raw)
    if arr.shape != () or arr.dtype.kind not in "US":
        raise _err(src, "meta", f"must be a 0-d string array holding JSON, got dtype "
                   f"{arr.dtype} shape {arr.shape}")
    text = arr.item()
    if isinstance(text, bytes):
        text = text.decode("utf-8")
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise _err(src, "meta", f"is not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise _err(src, "meta", f"must be a JSON object, got {type(meta).__name__}")
    for k in META_KEYS:
        if k not in meta:
            raise _err(src, f"meta.{k}", f"missing; meta needs keys {', '.join(META_KEYS)}")
    for k, sub in (("task", TASK_KEYS), ("contact_model", CONTACT_KEYS)):
        if not isinstance(meta[k], dict):
            raise _err(src, f"meta.{k}", f"must be an object with keys {', '.join(sub)}")
        for kk in sub:
            if kk not in meta[k]:
                raise _err(src, f"meta.{k}.{kk}", f"missing; meta.{k} needs keys "
                           f"{', '.join(sub)}")
    return meta


def _array(src: str, data: Any, key: str) -> np.ndarray:
    arr = np.asarray(data[key])
    if arr.dtype.kind not in "fiu":
        raise _err(src, key, f"must be a numeric array, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise _err(src, key, "contains NaN or infinite values")
    return arr


def plan_from_arrays(
    states: np.ndarray,
    controls: np.ndarray,
    contact_forces: np.ndarray,
    meta: Mapping[str, Any],
    run_id: str = "plan",
    source: str = "<memory>",
) -> Plan:
    """Validate arrays and a meta mapping and build a :class:`Plan`."""
    src = source
    meta = _parse_meta(src, np.array(json.dumps(dict(meta))))
    model = meta["model"]
    if not isinstance(model, str) or not model:
        raise _err(src, "meta.model", f"must be a non-empty string, got {model!r}")
    n = meta["n_points"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise _err(src, "meta.n_points", f"must be a positive integer, got {n!r}")
    mode = meta["mode"]
    if not isinstance(mode, str):
        raise _err(src, "meta.mode", f"must be a string, got {mode!r}")
    goal_pose = _goal_pose(src, meta)
    goal = goal_pose[2] if goal_pose is not None else _number(src, "meta.goal_deg",
                                                              meta["goal_deg"])
    task_name = meta.get("task_name", "box_rotation")
    if not isinstance(task_name, str):
        raise _err(src, "meta.task_name", f"must be a string, got {task_name!r}")
    layout = None
    if meta.get("layout") is not None:
        try:
            layout = StateLayout.from_dict(meta["layout"]).with_velocity(mode == "dynamic")
        except (KeyError, TypeError, ValueError) as exc:
            raise _err(src, "meta.layout", f"is not a state layout ({exc})") from None
        if layout.n_points != n:
            raise _err(src, "meta.layout", f"has {layout.n_points} points, meta.n_points = {n}")
    t = meta["task"]
    task = TaskParams(
        box_side=_number(src, "meta.task.box_side", t["box_side"], positive=True),
        box_mass=_number(src, "meta.task.box_mass", t["box_mass"], positive=True),
        mu_surface=_number(src, "meta.task.mu_surface", t["mu_surface"], nonneg=True),
        mu_pusher=_number(src, "meta.task.mu_pusher", t["mu_pusher"], nonneg=True),
        time_step=_number(src, "meta.task.time_step", t["time_step"], positive=True),
        gravity=abs(_number(src, "meta.task.gravity", t["gravity"])),
        pusher_mass=_number(src, "meta.task.pusher_mass", t["pusher_mass"], positive=True),
        pusher_radius=_number(src, "meta.task.pusher_radius", t["pusher_radius"], nonneg=True),
    )
    c = meta["contact_model"]
    cn = c["n_points"]
    if model != "point" and cn != n:
        # a point plan's contact_model table may carry the (unused) FDLC point count
        raise _err(src, "meta.contact_model.n_points", f"= {cn!r} disagrees with "
                   f"meta.n_points = {n}")
    cm = ContactModelParams(
        name=str(c["name"]),
        n_points=n,
        width=_number(src, "meta.contact_model.width", c["width"] or 0.0, nonneg=True),
        stiffness=_number(src, "meta.contact_model.stiffness", c["stiffness"] or 0.0,
                          nonneg=True),
        damping=_number(src, "meta.contact_model.damping", c["damping"] or 0.0, nonneg=True),
    )
    nq = layout.nq if layout is not None else 1 + 2 * n
    nx = 2 * nq if mode == "dynamic" else nq
    states = np.asarray(states, dtype=np.float64)
    controls = np.asarray(controls, dtype=np.float64)
    contact_forces = np.asarray(contact_forces, dtype=np.float64)
    if controls.ndim != 2 or controls.shape[1] != 2 * n or controls.shape[0] < 1:
        raise _err(src, "controls", f"has shape {controls.shape}, expected (T, 2N) = "
                   f"(T, {2 * n}) with T >= 1")
    T = controls.shape[0]
    if states.shape != (T + 1, nx):
        extra = " (mode 'dynamic': positions then velocities)" if mode == "dynamic" else ""
        raise _err(src, "states", f"has shape {states.shape}, expected (T+1, nx) = "
                   f"({T + 1}, {nx}) for N = {n}, mode {mode!r}{extra}")
    if contact_forces.shape != (T, n, 2):
        raise _err(src, "contact_forces", f"has shape {contact_forces.shape}, expected "
                   f"(T, N, 2) = ({T}, {n}, 2)")
    for name, arr in (("states", states), ("controls", controls),
                      ("contact_forces", contact_forces)):
        if not np.all(np.isfinite(arr)):
            raise _err(src, name, "contains NaN or infinite values")
    return Plan(run_id=run_id, model=model, n_points=n, goal_deg=goal, mode=mode,
                states=states, controls=controls, contact_forces=contact_forces, task=task,
                contact_model=cm, meta=meta, source=source, task_name=task_name,
                layout=layout, goal_pose=goal_pose)


def _goal_pose(src: str, meta: Mapping[str, Any]) -> tuple[float, float, float] | None:
    """A pose goal ``(x m, y m, yaw deg)`` from ``meta.goal``; None with ``meta.goal_deg``."""
    if "goal_deg" in meta:
        return None
    goal = meta.get("goal")
    if not isinstance(goal, (list, tuple)) or len(goal) != 3:
        raise _err(src, "meta.goal_deg", "missing; meta needs goal_deg (a yaw goal) or goal "
                   "= [x m, y m, yaw deg] (a pose goal)")
    x, y, yaw = (_number(src, f"meta.goal[{i}]", v) for i, v in enumerate(goal))
    return (x, y, yaw)


def load_plan(path: str | os.PathLike[str], run_id: str | None = None) -> Plan:
    """Load and validate one plan file ``runs/<id>.npz``.

    Parameters
    ----------
    path : path-like
        The ``.npz`` file.
    run_id : str, optional
        Run id (default: the file stem).

    Raises
    ------
    PlanError
        Missing file, unreadable archive, missing key, bad meta, wrong shape or non-finite
        values; the message names the file and field.
    """
    p = Path(path)
    src = str(p)
    if not p.is_file():
        raise PlanError(src, "plan file not found")
    try:
        with np.load(p, allow_pickle=False) as npz:
            missing = [k for k in PLAN_KEYS if k not in npz.files]
            if missing:
                raise _err(src, missing[0], f"missing; a plan file needs arrays "
                           f"{', '.join(PLAN_KEYS)} (has {', '.join(npz.files) or 'none'})")
            meta = _parse_meta(src, npz["meta"])
            arrays = {k: _array(src, npz, k) for k in PLAN_KEYS[:3]}
    except PlanError:
        raise
    except (OSError, ValueError) as exc:
        raise PlanError(src, f"not a readable .npz plan file ({exc})") from None
    return plan_from_arrays(arrays["states"], arrays["controls"], arrays["contact_forces"],
                            meta, run_id=run_id or p.stem, source=src)


def load_results(results_dir: str | os.PathLike[str]) -> list[Plan]:
    """Load every run listed in ``RESULTS_DIR/summary.json``.

    Each entry's ``model``, ``n_points`` and ``goal_deg`` must agree with its plan's meta.

    Raises
    ------
    PlanError
        Missing directory or summary, malformed summary, or any bad plan.
    """
    root = Path(results_dir)
    if not root.is_dir():
        raise PlanError(str(root), "results directory not found")
    summ = root / "summary.json"
    if not summ.is_file():
        raise PlanError(str(summ), "summary.json not found in the results directory")
    try:
        summary = json.loads(summ.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise PlanError(str(summ), f"not valid JSON ({exc})") from None
    runs = summary.get("runs") if isinstance(summary, dict) else None
    if not isinstance(runs, list):
        raise PlanError(f"{summ}:runs", "missing or not a list of run objects")
    plans = []
    for i, run in enumerate(runs):
        if not isinstance(run, dict) or not isinstance(run.get("id"), str) or not run["id"]:
            raise PlanError(f"{summ}:runs[{i}].id", "each run needs a non-empty string 'id'")
        plan = load_plan(root / "runs" / f"{run['id']}.npz", run_id=run["id"])
        for k in ("model", "n_points", "goal_deg"):
            if k in run and k in plan.meta and run[k] != plan.meta[k]:
                raise PlanError(f"{summ}:runs[{i}].{k}", f"= {run[k]!r} disagrees with "
                                f"meta.{k} = {plan.meta[k]!r} in {plan.source}")
        plans.append(plan)
    return plans


# ----------------------------------------------------------------------------- writing


def plan_meta(plan: Plan) -> dict[str, Any]:
    meta = dict(plan.meta)
    meta.update(
        model=plan.model, n_points=plan.n_points, mode=plan.mode,
        task={**dict(meta.get("task") or {}), **dict(vars(plan.task))},
        contact_model=dict(vars(plan.contact_model)),
    )
    if plan.goal_pose is None:
        meta["goal_deg"] = plan.goal_deg
    else:
        meta["goal"] = list(plan.goal_pose)
    if plan.layout is not None:
        meta["layout"], meta["task_name"] = plan.layout.to_dict(), plan.task_name
    return meta


def save_plan(path: str | os.PathLike[str], plan: Plan) -> Path:
    """Write ``plan`` as a plan ``.npz`` (atomically)."""
    buf = io.BytesIO()
    np.savez(buf, states=plan.states, controls=plan.controls,
             contact_forces=plan.contact_forces, meta=np.array(json.dumps(plan_meta(plan))))
    return atomic_write_bytes(path, buf.getvalue())


def write_results_dir(results_dir: str | os.PathLike[str], plans: Iterable[Plan]) -> Path:
    """Write ``summary.json`` and ``runs/<id>.npz`` for ``plans`` (a planner-like layout)."""
    root = Path(results_dir)
    runs = []
    for plan in plans:
        save_plan(root / "runs" / f"{plan.run_id}.npz", plan)
        run = {"id": plan.run_id, "model": plan.model, "n_points": plan.n_points,
               "mode": plan.mode}
        if plan.goal_pose is None:
            run["goal_deg"] = plan.goal_deg
        runs.append(run)
    atomic_write_text(root / "summary.json", json.dumps({"runs": runs}, indent=2))
    return root


def initial_points(n_points: int, task: TaskParams, width: float) -> np.ndarray:
    """Initial pusher points (N, 2): touching the left face, evenly over ``width`` at y = 0.

    ``x = -a/2 - r`` for every point; ``y`` spans ``[-width/2, width/2]`` (one point at
    ``y = 0`` when N = 1).
    """
    x = -task.box_side / 2 - task.pusher_radius
    ys = np.zeros(1) if n_points == 1 else np.linspace(-width / 2, width / 2, n_points)
    return np.stack([np.full(n_points, x), ys], axis=1)


def constant_push_plan(
    model: str = "fdlc",
    n_points: int = 2,
    goal_deg: float = 20.0,
    horizon: int = 26,
    forces: Sequence[float] | float = 10.0,
    tangential: Sequence[float] | float = 0.0,
    y_offset: float = 0.0,
    task: TaskParams | None = None,
    width: float = 0.005,
    mode: str = "quasistatic",
    run_id: str | None = None,
    stiffness: float = 100.0,
    damping: float = 1.0,
) -> Plan:
    """A synthetic plan: constant per-point push, box yaw ramping linearly to the goal.

    The controls are constant, ``u_i = R(0) [f_n,i, f_t,i]``; the contact forces equal the
    controls expressed in the box frame at the planned yaw; the planned points stay on the
    rotating face (sticking). The arrays are shaped exactly like the planner's, which is
    all the executor relies on; the physics of the ramp is only indicative.

    Parameters
    ----------
    model : str
        ``"point"`` or ``"fdlc"`` (any name is accepted; ``"point"`` forces N = 1).
    n_points : int
        Pusher points N.
    goal_deg : float
        Goal yaw in degrees (the ramp's end point).
    horizon : int
        Planner steps T.
    forces, tangential : float or sequence of N floats
        Per-point normal (+x) and tangential (+y) force in N.
    y_offset : float
        Lateral shift of all points (m); 0 follows the planner's initial-state convention.
    task : TaskParams, optional
        Task parameters (default: the paper's).
    width : float
        FDLC pad width d over which the points are spread (m).
    mode : str
        ``meta["mode"]``; ``"dynamic"`` appends (zero-initial) velocities to the states.
    """
    task = task or TaskParams()
    if model == "point":
        n_points, width = 1, 0.0
    fn = np.broadcast_to(np.asarray(forces, dtype=float), (n_points,))
    ft = np.broadcast_to(np.asarray(tangential, dtype=float), (n_points,))
    T = int(horizon)
    theta = np.radians(goal_deg) * np.linspace(0.0, 1.0, T + 1)
    p0 = initial_points(n_points, task, width) + np.array([0.0, y_offset])
    c, s = np.cos(theta), np.sin(theta)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (T+1, 2, 2)
    pts = np.einsum("tij,nj->tni", rot, p0)
    q = np.concatenate([theta[:, None], pts.reshape(T + 1, -1)], axis=1)
    if mode == "dynamic":
        h = task.time_step
        v = np.zeros_like(q)
        v[1:] = np.diff(q, axis=0) / h
        states = np.concatenate([q, v], axis=1)
    else:
        states = q
    controls = np.tile(np.stack([fn, ft], axis=1).reshape(-1), (T, 1))
    cf = np.empty((T, n_points, 2))
    u = controls.reshape(T, n_points, 2)
    for t in range(T):
        ct, st = c[t], s[t]
        cf[t, :, 0] = u[t, :, 0] * ct + u[t, :, 1] * st
        cf[t, :, 1] = -u[t, :, 0] * st + u[t, :, 1] * ct
    meta = {
        "model": model, "n_points": n_points, "goal_deg": float(goal_deg), "mode": mode,
        "task": dict(vars(task)),
        "contact_model": {"name": model, "n_points": n_points, "width": float(width),
                          "stiffness": float(stiffness if n_points > 1 else 0.0),
                          "damping": float(damping if n_points > 1 else 0.0)},
        "synthetic": "constant_push_plan",
    }
    rid = run_id or f"{model}{n_points if model != 'point' else ''}_goal{goal_deg:g}"
    return plan_from_arrays(states, controls, cf, meta, run_id=rid)
