r"""Fit physical parameters of the optimization-based dynamics to recorded trajectories.

**Problem.** Recorded trajectories give states :math:`x_t` (``t = 0..T``) and the controls
:math:`u_t` applied over each planner step. For parameters :math:`\theta` (declared by the
task and its contact model, see :class:`bilevel.tasks.Task`), the dynamics predicts
:math:`\hat x_{t+1} = f(x_t, u_t; \theta)` by solving the step's cone program. The fit
minimizes the weighted prediction error over windows of ``K`` steps (``K = 1``, the
default, is the one-step error; the model is rolled from the recorded :math:`x_t` with the
recorded controls)

.. math::

    L(\theta) = \tfrac12 \sum_{\text{windows } t} \sum_{k=1}^{K}
    \| W (\hat x_{t+k}(\theta) - x_{t+k}) \|^2,
    \qquad \theta_{lo} \le \theta \le \theta_{hi},

with :math:`W` diagonal: ``1/sigma_g`` for the coordinates of group ``g`` (the object yaw,
the other configuration coordinates, and the same two for velocities in ``dynamic``
mode), ``sigma_g`` the RMS one-step change of that group in the data (at least 1e-3 of the
largest group's), so that every group counts in units of its typical motion (``weights=``
overrides it).

**Derivatives.** Every step's prediction is differentiated through its KKT conditions,
never by finite differences: ``Task.parameter_derivatives`` gives the program's data
derivatives with respect to :math:`\theta` (:class:`bilevel.SparseDirections`). The
gradient of :math:`L` comes from the adjoint of each step (:meth:`bilevel.KKTSystem.adjoint`
with :math:`g_x = h\,W^\top r` on the velocity; for ``K > 1`` the adjoint is carried
backwards through the window with the state data derivatives), and the Gauss-Newton
Jacobian :math:`J = \partial r/\partial\theta` from the forward derivative
(:meth:`bilevel.KKTSystem.jacobian` on the parameter directions, chained through the window
with the state Jacobians); the tests check that :math:`J^\top r` equals the adjoint
gradient and central differences of :math:`L`. A step whose lower-level solve misses the
KKT tolerance but stays below ``ACCEPT_KKT`` (1e-6) is used and counted; an unsolved step
at a trial point of the outer loop rejects that point. With ``kappa > 0`` each step is predicted
*and* differentiated at its central-path point :math:`s \circ z = \kappa e` (the smoothed
dynamics): stick/slip makes :math:`L` kinked in :math:`\theta`, the central path smooths
it. A list of kappas is a continuation, each stage started from the last.

**Outer loop.** ``method="gauss_newton"`` (default): scipy's bounded trust-region
least squares (``least_squares(method="trf")``) on :math:`r, J`; ``method="lbfgsb"``:
L-BFGS-B on :math:`L` and its adjoint gradient. Parameters are scaled by their initial
values :math:`\theta_0`, and a pull :math:`\tfrac12 \epsilon^2 \|(\theta - \theta_0)/
\theta_0\|^2`, :math:`\epsilon = 10^{-6}` (``PRIOR``), keeps the directions the data do not
determine where they started (a trust-region step would otherwise wander along them); its
bias on a determined parameter is :math:`\epsilon^2/\lambda` relative, below ``1e-9`` for the
eigenvalues :math:`\lambda` seen here.

**Identifiability.** At the fit, with :math:`J_{rel} = J\,\mathrm{diag}(\theta_0)` (the
sensitivity to changes relative to the start values), the Gauss-Newton Hessian
:math:`H = J_{rel}^\top J_{rel}` is reported (eigenvalues, eigenvectors, condition
number), with standard errors :math:`\sqrt{\mathrm{diag}(\hat\sigma^2 (J^\top J)^{-1})}`,
:math:`\hat\sigma^2 = \|r\|^2 / (n_r - p)`, and 95 % ranges :math:`\pm 1.96` of them. A
parameter is *not determined* when the predictions do not depend on it on these data
(its column of :math:`J_{rel}` is below ``1e-8`` of the largest) or when it takes part
(eigenvector component above 0.1) in a direction whose eigenvalue is below ``1e-10`` of
the largest (only a combination is determined); *poorly determined* when its relative
standard error exceeds 10 %; *at bound* when the fit ends on a bound (the data push it
past the physical range: the value is the bound, not an estimate); *identified*
otherwise. The standard errors assume independent residuals (for ``K > 1`` windows
overlap and they are optimistic).

Data formats
------------
Every file gives whole trajectories; several files can be fitted together if they come
from the same model (task, mode, contact model, point count).

``bilevel validate`` trial files (``OUT/trials/<run id>__<controller>__<pad>.npz``): the
recorded box yaw ``yaw_deg`` (trials, K), pusher position ``pusher`` (trials, K, 2) and,
for a box that translates (planar pushing), box centre ``position`` (trials, K, 2) at the
times ``time`` (K,) are sampled at the planner steps ``t h``; the controls are the plan's
(open loop; the force noise of the trial is not recorded and stays in the residual). The
plan is read from ``RESULTS/runs/<run id>.npz`` (``RESULTS`` is found as ``OUT/..`` or
given by ``plans=``/``--plans``), and the states take its task's layout: the box yaw and
(planar pushing) centre as recorded, the points at the pusher position plus the planner's
point offsets along the pad, turned by the pad yaw (``pad_yaw_deg`` if the file has it,
else the planned line angle); ``dynamic`` mode velocities are ``(q_t - q_{t-1}) / h`` (the
model's own definition), ``v_0`` the plan's.

Plain NPZ (a plan file ``runs/<id>.npz`` is one):

==========  ============================  =============================================
array       shape                         meaning
==========  ============================  =============================================
states      (T+1, nx) or (B, T+1, nx)     state at every planner step, the task's layout
controls    (T, nu) or (B, T, nu)         control applied from step t to t+1
meta        0-d string (optional)         JSON object with ``config`` (a nested config:
                                          ``task``, ``contact_model`` tables) or the
                                          ``task`` and ``contact_model`` tables directly
==========  ============================  =============================================

CSV: a header row, then one row per planner step: an optional ``trajectory`` column (rows
with the same value, in file order, form one trajectory; without it the file is one
trajectory), the state ``x0 .. x{nx-1}`` and the control ``u0 .. u{nu-1}`` applied from
this step to the next (left empty on a trajectory's last row).

Layouts (N points): box_rotation ``x = [theta, x_1, y_1, ..., x_N, y_N]`` (rad, m),
planar_push ``x = [x_box, y_box, theta, x_1, y_1, ..., x_N, y_N]`` (m, rad, m), followed
by the velocities of the same coordinates in ``dynamic`` mode; ``u = [u_x1, u_y1, ...,
u_xN, u_yN]`` (N, world frame). The model comes from the files'
meta (trial files: the plan's config), else the defaults; a ``config`` mapping (``bilevel
identify --config FILE --set KEY=VALUE``, ``--task``, ``--contact-model``) overrides it.

Outputs (:func:`write_outputs`, atomic)
---------------------------------------
``identified.toml`` (the fitted model's ``[task]`` and ``[contact_model]`` tables with the
identified values, and ``[study]`` naming that contact model: ``bilevel run identified.toml``
re-plans with it), ``identify.json`` (values, standard errors, ranges, identifiability,
prediction error before and after, iterations, time) and ``identify.png`` (recorded
against one-step predicted trajectories, before and after).
"""

from __future__ import annotations

import copy
import csv
import io
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from bilevel import io as bio
from bilevel.config import resolve
from bilevel.dynamics import DynamicsOptions, OptimizationDynamics, make_dynamics
from bilevel.errors import InvalidInputError, SolverError
from bilevel.parameters import Parameter, adjoint_gradient, concatenate_directions
from bilevel.tasks import Task

__all__ = [
    "FORMAT_HELP",
    "DataError",
    "Dataset",
    "Evaluation",
    "IdentifyResult",
    "PredictionProblem",
    "Trajectory",
    "identify",
    "load_dataset",
    "write_outputs",
]

#: the data formats, for ``bilevel identify --help``
FORMAT_HELP = """\
data formats:
  bilevel validate trial files (RESULTS/validation/trials/*.npz): yaw_deg (trials, K),
    pusher (trials, K, 2), time (K,) [, pad_yaw_deg (trials, K)], meta (run_id), and for
    planar_push plans the box centre position (trials, K, 2); sampled at the planner steps;
    the controls are the plan's, read from RESULTS/runs/<run_id>.npz (--plans RESULTS when
    the trials are not under RESULTS/validation).
  plain .npz: states (T+1, nx) or (B, T+1, nx); controls (T, nu) or (B, T, nu);
    optional meta: 0-d string with a JSON object {"config": {"task": {...},
    "contact_model": {...}}} or {"task": {...}, "contact_model": {...}}. A plan file
    runs/<id>.npz is one.
  .csv: header, one row per planner step: [trajectory,] x0..x{nx-1}, u0..u{nu-1}; rows
    with the same trajectory value form one trajectory; the controls of a trajectory's last
    row are left empty.
  layout (N points): box_rotation x = [theta, x_1, y_1, ..., x_N, y_N] (rad, m);
    planar_push x = [x_box, y_box, theta, x_1, y_1, ..., x_N, y_N] (m, rad, m); then the
    same coordinates' velocities in dynamic mode; u = [u_x1, u_y1, ...] (N).

outputs in --out: identified.toml (the fitted [task] and [contact_model] tables:
  `bilevel run identified.toml` re-plans with them), identify.json (values, standard
  errors, 95% ranges, identifiability, prediction error before and after, iterations,
  time), identify.png (recorded against one-step predicted trajectories).
"""

#: KKT residual up to which an inaccurate lower-level solution is used (prediction errors
#: are orders of magnitude larger); the count is reported
ACCEPT_KKT = 1e-6
#: weight of the pull towards the start values (in units of the start values)
PRIOR = 1e-6
#: relative column norm of J_rel below which a parameter does not affect the predictions
ZERO_SENSITIVITY = 1e-8
#: eigenvalue ratio of H below which a direction is not determined
NULL_EIGENVALUE = 1e-10
#: eigenvector component above which a parameter takes part in a direction
PARTICIPATION = 0.1
#: relative standard error above which a parameter is poorly determined
POOR_RELATIVE_SE = 0.1


class DataError(InvalidInputError):
    """A data file that is missing or malformed; ``field`` is ``"<file>:<array>"``."""


# ============================================================================ data


@dataclass
class Trajectory:
    """One recorded trajectory: ``states`` (T+1, nx), ``controls`` (T, nu)."""

    states: np.ndarray
    controls: np.ndarray
    label: str = ""

    @property
    def horizon(self) -> int:
        return int(self.controls.shape[0])


@dataclass
class Dataset:
    """Trajectories of one model, and the nested config of that model.

    ``config`` holds at least the ``task`` and ``contact_model`` tables (it is resolved by
    :func:`bilevel.config.resolve`); ``notes`` say how the states were built.
    """

    trajectories: list[Trajectory]
    config: dict[str, Any]
    sources: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def n_transitions(self) -> int:
        return sum(t.horizon for t in self.trajectories)


def _check_array(arr: Any, src: str, name: str, ndim: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(arr)
    if a.dtype.kind not in "fiu":
        raise DataError(f"{src}:{name}", f"must be a numeric array, got dtype {a.dtype}")
    a = a.astype(float)
    if a.ndim not in ndim:
        raise DataError(f"{src}:{name}", f"must have {' or '.join(map(str, ndim))} "
                        f"dimensions, got shape {a.shape}")
    return a


def _check_finite(a: np.ndarray, src: str, name: str) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise DataError(f"{src}:{name}", f"contains NaN or infinite values (first at index "
                        f"{idx})")


def _meta_json(raw: Any, src: str) -> dict[str, Any]:
    arr = np.asarray(raw)
    if arr.shape != () or arr.dtype.kind not in "US":
        raise DataError(f"{src}:meta", "must be a 0-d string array holding a JSON object")
    text = arr.item()
    try:
        meta = json.loads(text.decode() if isinstance(text, bytes) else text)
    except json.JSONDecodeError as exc:
        raise DataError(f"{src}:meta", f"is not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise DataError(f"{src}:meta", "must be a JSON object")
    return meta


def _model_tables(meta: Mapping[str, Any]) -> dict[str, Any]:
    """The model's config tables from a file's meta (``config`` or direct tables)."""
    cfg = meta.get("config")
    source = cfg if isinstance(cfg, Mapping) else meta
    out: dict[str, Any] = {}
    for table in ("task", "contact_model", "solver"):
        value = source.get(table)
        if isinstance(value, Mapping):
            out[table] = dict(value)
    if "contact_model" in out and "name" not in out["contact_model"] and "model" in meta:
        out["contact_model"]["name"] = meta["model"]
    return out


def _split_batch(states: np.ndarray, controls: np.ndarray, src: str, label: str
                 ) -> list[Trajectory]:
    if states.ndim == 2:
        states, controls = states[None], controls[None] if controls.ndim == 2 else controls
    if states.ndim != 3 or controls.ndim != 3:
        raise DataError(f"{src}:controls", f"states {states.shape} and controls "
                        f"{controls.shape} must both be one trajectory (T+1, nx), (T, nu) or "
                        "a batch (B, T+1, nx), (B, T, nu)")
    B, T1, _ = states.shape
    if controls.shape[0] != B or controls.shape[1] != T1 - 1 or T1 < 2:
        raise DataError(f"{src}:controls", f"has shape {controls.shape}; with states "
                        f"{states.shape} it must be ({B}, {T1 - 1}, nu) (one control per "
                        "step, at least one step)")
    return [Trajectory(states[b], controls[b], f"{label}[{b}]" if B > 1 else label)
            for b in range(B)]


def _load_plain_npz(path: Path, npz: Any) -> tuple[list[Trajectory], dict[str, Any]]:
    src = str(path)
    states = _check_array(npz["states"], src, "states", (2, 3))
    controls = _check_array(npz["controls"], src, "controls", (2, 3))
    _check_finite(states, src, "states")
    _check_finite(controls, src, "controls")
    tables = _model_tables(_meta_json(npz["meta"], src)) if "meta" in npz.files else {}
    return _split_batch(states, controls, src, path.stem), tables


def _find_plan(trial_path: Path, run_id: str, plans: Path | None) -> Path:
    candidates = ([plans / "runs" / f"{run_id}.npz"] if plans is not None else
                  [trial_path.parent.parent.parent / "runs" / f"{run_id}.npz",
                   trial_path.parent.parent / "runs" / f"{run_id}.npz"])
    for c in candidates:
        if c.is_file():
            return c
    raise DataError(f"{trial_path}:meta.run_id", f"the plan {run_id!r} was not found at "
                    f"{', '.join(map(str, candidates))}; pass the results directory of "
                    "`bilevel run` (plans=, --plans)")


def _load_trials(path: Path, npz: Any, plans: Path | None
                 ) -> tuple[list[Trajectory], dict[str, Any], list[str]]:
    from bilevel.validate.execute import planned_line_angle
    from bilevel.validate.plans import load_plan

    src = str(path)
    meta = _meta_json(npz["meta"], src) if "meta" in npz.files else {}
    run_id = meta.get("run_id")
    if not isinstance(run_id, str):
        raise DataError(f"{src}:meta.run_id", "missing: a trial file names its plan's run id")
    plan_path = _find_plan(path, run_id, plans)
    plan = load_plan(plan_path, run_id)
    with np.load(plan_path, allow_pickle=False) as plan_npz:
        tables = _model_tables(_meta_json(plan_npz["meta"], str(plan_path)))
    t = _check_array(npz["time"], src, "time", (1,))
    yaw = _check_array(npz["yaw_deg"], src, "yaw_deg", (2,))
    pusher = _check_array(npz["pusher"], src, "pusher", (3,))
    n_trials, K = yaw.shape
    if t.shape != (K,) or pusher.shape != (n_trials, K, 2):
        raise DataError(f"{src}:pusher", f"time {t.shape}, yaw_deg {yaw.shape} and pusher "
                        f"{pusher.shape} must be (K,), (trials, K), (trials, K, 2)")
    pad_yaw = None
    if "pad_yaw_deg" in npz.files:
        pad_yaw = _check_array(npz["pad_yaw_deg"], src, "pad_yaw_deg", (2,))
        if pad_yaw.shape != yaw.shape:
            raise DataError(f"{src}:pad_yaw_deg", f"has shape {pad_yaw.shape}, expected "
                            f"{yaw.shape} like yaw_deg")
    h, T, N = plan.task.time_step, plan.horizon, plan.n_points
    idx = np.array([int(np.argmin(np.abs(t - k * h))) for k in range(T + 1)])
    off = np.abs(t[idx] - np.arange(T + 1) * h)
    if off.max() > 1e-6:
        k = int(np.argmax(off))
        raise DataError(f"{src}:time", f"has no sample at the planner step t = {k * h:g} s "
                        f"(nearest {t[idx[k]]:g} s); the recording must include every "
                        "planner step")
    layout = plan.state_layout
    position = None
    if layout.position is not None:  # a box that translates: its recorded centre
        if "position" not in npz.files:
            raise DataError(f"{src}:position", f"missing; the plan's task "
                            f"{plan.task_name!r} moves the box, whose centre (trials, K, 2) "
                            "a trial file of it records")
        position = _check_array(npz["position"], src, "position", (3,))
        if position.shape != (n_trials, K, 2):
            raise DataError(f"{src}:position", f"has shape {position.shape}, expected "
                            f"{(n_trials, K, 2)} like pusher")
    known = {layout.yaw} | (set(range(*layout.position)) if layout.position else set())
    if set(range(*layout.object)) - known:
        raise DataError(f"{src}:meta.run_id", f"the plan's task {plan.task_name!r} has object "
                        f"coordinates {list(range(*layout.object))} beyond the yaw and the "
                        "position a trial file records")
    # the planner's point offsets along the pad (pad frame), turned by the pad yaw
    offsets = plan.points[0] - plan.centroid[0]
    line0 = planned_line_angle(plan)[0]
    notes = []
    if N > 1:
        if pad_yaw is None:
            psi = np.broadcast_to(planned_line_angle(plan), (n_trials, T + 1))
            notes.append(f"{path.name}: no pad_yaw_deg recorded; the points are placed "
                         "along the planned line angle")
        else:
            psi = np.radians(pad_yaw[:, idx])
            psi = psi - psi[:, :1] + line0
    trajectories = []
    nq = layout.nq
    a, b = layout.pusher
    for i in range(n_trials):
        q = np.empty((T + 1, nq))
        q[:, layout.yaw] = np.radians(yaw[i, idx])
        if position is not None:
            q[:, layout.position[0] : layout.position[1]] = position[i, idx]
        c = pusher[i, idx]
        if N == 1:
            q[:, a:b] = c
        else:
            cs, sn = np.cos(psi[i] - line0), np.sin(psi[i] - line0)
            rx = cs[:, None] * offsets[None, :, 0] - sn[:, None] * offsets[None, :, 1]
            ry = sn[:, None] * offsets[None, :, 0] + cs[:, None] * offsets[None, :, 1]
            pts = np.stack([c[:, None, 0] + rx, c[:, None, 1] + ry], axis=-1)
            q[:, a:b] = pts.reshape(T + 1, 2 * N)
        for name, arr in (("yaw_deg", yaw), ("pusher", pusher), ("position", position),
                          ("pad_yaw_deg", pad_yaw if N > 1 else None)):
            if arr is not None and not np.all(np.isfinite(arr[i, idx])):
                raise DataError(f"{src}:{name}", f"trial {i} has non-finite samples at the "
                                "planner steps")
        if plan.dynamic:
            v = np.empty_like(q)
            v[0] = plan.states[0, nq:]
            v[1:] = np.diff(q, axis=0) / h
            states = np.concatenate([q, v], axis=1)
        else:
            states = q
        trajectories.append(Trajectory(states, plan.controls.copy(), f"{run_id}#{i}"))
    return trajectories, tables, notes


def _load_csv(path: Path) -> tuple[list[Trajectory], dict[str, Any]]:
    src = str(path)
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        header = reader.fieldnames or []
        rows = list(reader)
    xs = sorted((c for c in header if c.startswith("x") and c[1:].isdigit()),
                key=lambda c: int(c[1:]))
    us = sorted((c for c in header if c.startswith("u") and c[1:].isdigit()),
                key=lambda c: int(c[1:]))
    if not xs or not us:
        raise DataError(f"{src}:header", f"needs state columns x0.. and control columns "
                        f"u0.. (and optionally 'trajectory'); got {', '.join(header)}")
    for cols, name in ((xs, "x"), (us, "u")):
        if [int(c[1:]) for c in cols] != list(range(len(cols))):
            raise DataError(f"{src}:header", f"{name} columns must be {name}0..{name}"
                            f"{len(cols) - 1} without gaps, got {', '.join(cols)}")
    groups: dict[str, list[tuple[int, dict[str, str]]]] = {}
    for line, row in enumerate(rows, start=2):
        groups.setdefault(row.get("trajectory", "") or "", []).append((line, row))

    def number(text: str | None, line: int, col: str) -> float:
        try:
            value = float(text)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise DataError(f"{src}:{col}", f"line {line}: not a number: {text!r}") from None
        if not math.isfinite(value):
            raise DataError(f"{src}:{col}", f"line {line}: non-finite value {text!r}")
        return value

    trajectories = []
    for name, items in groups.items():
        if len(items) < 2:
            raise DataError(f"{src}:trajectory", f"trajectory {name!r} has {len(items)} row; "
                            "a trajectory needs at least two (one step)")
        states = np.array([[number(r[c], line, c) for c in xs] for line, r in items])
        controls = np.array([[number(r[c], line, c) for c in us] for line, r in items[:-1]])
        trajectories.append(Trajectory(states, controls, f"{path.stem}:{name}" if name
                                       else path.stem))
    return trajectories, {}


def _structure(tables: Mapping[str, Any]) -> tuple[Any, ...]:
    task = tables.get("task", {})
    cm = tables.get("contact_model", {})
    return (task.get("name", "box_rotation"), task.get("mode", "quasi_dynamic"),
            cm.get("name", "point"), cm.get("n_points") if cm.get("name") != "point" else 1)


def _merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(dict(base))
    for table, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(table), Mapping):
            out[table] = {**out[table], **value}
        else:
            out[table] = copy.deepcopy(value)
    return out


def simulated_dataset(
    config: Mapping[str, Any],
    true: Mapping[str, float],
    *,
    trajectories: int,
    steps: int,
    noise: float,
    seed: int,
    start_spread: float,
    gap: float = 0.0,
    normal: tuple[float, float] = (5.0, 25.0),
    tangential: float = 8.0,
    spread: float = 3.0,
    yaw_noise_factor: float = 10.0,
) -> Dataset:
    r"""Synthetic data from the planner's own model at known parameters (tests, experiments).

    The model of ``config`` (``[task]`` and ``[contact_model]``) with ``true`` parameter
    values is rolled out ``trajectories`` times for ``steps`` steps from its ``x0`` with the
    pusher points moved ``gap`` off the face and a random distance
    :math:`U(-s, s)`, ``s = start_spread`` [m], along it; every step pushes with
    :math:`u_i = (U(\text{normal}), U(-\text{tangential}, \text{tangential})) +
    \mathcal N(0, \text{spread}^2)` per point [N]. The recorded states carry Gaussian noise
    ``noise`` on every coordinate (m) and ``yaw_noise_factor * noise`` on the yaw (rad).
    Seeded by ``seed``: the same arguments give the same data.
    """
    base = make_dynamics(dict(config))
    dyn = OptimizationDynamics(base.task.with_parameters(dict(true)), base.options)
    rng = np.random.default_rng(seed)
    a, b = dyn.layout.pusher
    n_points = dyn.n_points
    out = []
    for k in range(trajectories):
        x = np.array(dyn.x0, dtype=float)
        x[a:b:2] -= gap
        x[a + 1:b:2] += rng.uniform(-start_spread, start_spread)
        xs, us = [x], []
        for _ in range(steps):
            u = np.tile([rng.uniform(*normal), rng.uniform(-tangential, tangential)], n_points)
            u += rng.normal(0, spread, 2 * n_points)
            x = dyn.step(x, u)
            xs.append(x)
            us.append(u)
        states = np.array(xs)
        scale = np.full(states.shape[1], noise)
        scale[dyn.layout.yaw] *= yaw_noise_factor
        out.append(Trajectory(states + rng.normal(0, 1, states.shape) * scale, np.array(us),
                              f"sim{k}"))
    return Dataset(out, dict(config))


def load_dataset(
    paths: Sequence[str | Path] | str | Path,
    *,
    config: Mapping[str, Any] | None = None,
    plans: str | Path | None = None,
) -> Dataset:
    """Read trajectories from trial files, plain NPZ or CSV files (module docstring).

    Parameters
    ----------
    paths : path or paths
        Data files (``.npz``: trial file or plain; ``.csv``).
    config : mapping, optional
        Nested config tables that override the files' model (``task``, ``contact_model``,
        ``solver``).
    plans : path, optional
        The ``bilevel run`` results directory of the trial files' plans.

    Raises
    ------
    DataError
        Missing file, unknown format, missing array, wrong shape, non-finite value, or files
        of different models; the message names the file and the array.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise DataError("data", "no data files given")
    trajectories: list[Trajectory] = []
    notes: list[str] = []
    tables: dict[str, Any] | None = None
    first = ""
    plans_dir = Path(plans) if plans is not None else None
    for path in paths:
        src = str(path)
        if not path.is_file():
            raise DataError(src, "data file not found")
        if path.suffix.lower() == ".csv":
            trajs, tab = _load_csv(path)
        elif path.suffix.lower() == ".npz":
            try:
                npz = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise DataError(src, f"not a readable .npz file ({exc})") from None
            with npz:
                files = set(npz.files)
                if {"time", "yaw_deg", "pusher"} <= files:
                    trajs, tab, more = _load_trials(path, npz, plans_dir)
                    notes.extend(more)
                elif {"states", "controls"} <= files:
                    trajs, tab = _load_plain_npz(path, npz)
                else:
                    missing = sorted({"states", "controls"} - files)
                    raise DataError(f"{src}:{missing[0]}", "missing; a data file holds "
                                    "'states' and 'controls' (plain NPZ) or 'time', "
                                    "'yaw_deg' and 'pusher' (a bilevel validate trial file); "
                                    f"this one has {', '.join(sorted(files)) or 'nothing'}")
        else:
            raise DataError(src, f"unknown data format {path.suffix!r}; allowed: .npz, .csv")
        if tables is None:
            tables, first = tab, src
        elif tab and _structure(tab) != _structure(tables):
            raise DataError(src, f"its model {_structure(tab)} (task, mode, contact model, "
                            f"points) differs from {_structure(tables)} of {first}; fit one "
                            "model at a time")
        trajectories.extend(trajs)
    merged = _merge(tables or {}, config or {})
    return Dataset(trajectories, merged, [str(p) for p in paths], notes)


# ============================================================================ the problem


@dataclass
class Evaluation:
    """Residuals (and derivatives) of the prediction error at one parameter point."""

    theta: np.ndarray
    residuals: np.ndarray  # (R,)
    jacobian: np.ndarray | None  # (R, p) d r / d theta (physical units)
    gradient: np.ndarray | None  # (p,) d L / d theta from the adjoint
    solves: int
    degenerate: int  # steps whose KKT matrix was singular (least-squares derivatives)
    predictions: list[np.ndarray] = field(default_factory=list)  # one-step, K = 1 only

    @property
    def cost(self) -> float:
        """``L = 1/2 ||r||^2``."""
        return 0.5 * float(self.residuals @ self.residuals)


def model_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """The tables of ``config`` that define the model (``task``, ``contact_model`` with the
    keys its model declares, ``solver``, ``gradient``)."""
    from contact_models import get_contact_model_class

    out = {k: copy.deepcopy(dict(v)) for k, v in config.items()
           if k in ("task", "contact_model", "solver", "gradient") and isinstance(v, Mapping)}
    cm = out.get("contact_model")
    if cm is not None:
        cls = get_contact_model_class(cm.get("name", "point"))
        out["contact_model"] = {k: v for k, v in cm.items()
                                if k == "name" or k in cls.parameters}
    return out


def default_weights(dataset: Dataset, layout: Any) -> np.ndarray:
    """``1/sigma_g`` per state coordinate (module docstring).

    A group that (nearly) never moves gets ``sigma_g`` = 1e-3 of the largest group's, so
    that rounding-level steps do not become huge weights; nothing moves at all: weights 1.
    """
    steps = np.concatenate([np.diff(t.states, axis=0) for t in dataset.trajectories])
    nx = steps.shape[1]
    nq = layout.nq
    groups = np.zeros(nx, dtype=int)
    groups[:nq] = 1
    groups[layout.yaw] = 0
    if nx > nq:
        groups[nq:] = 3
        groups[nq + layout.yaw] = 2
    rms = {g: float(np.sqrt(np.mean(steps[:, groups == g] ** 2))) for g in np.unique(groups)}
    floor = 1e-3 * max(rms.values())
    weights = np.ones(nx)
    if floor > 0:
        for g, value in rms.items():
            weights[groups == g] = 1.0 / max(value, floor)
    return weights


class _CoulombChain:
    r"""Derivatives of the predicted velocity through Coulomb's fixed point.

    The step's shift ``c`` is fixed at the exact solution ``v*``: ``c = c(theta, v*)``,
    ``v* = S_0(theta, c)``; the prediction is ``y = S_k(theta, c)``, the solution
    (``kappa = 0``) or its central-path point. With ``S_c`` the derivatives along the
    shifted rows (of both systems), ``M_0 = I - S_{0,c} c_v``:

    .. math::

        \frac{dv^*}{d\theta} = M_0^{-1} (S_{0,\theta} + S_{0,c} c_\theta), \qquad
        \frac{dy}{d\theta} = S_{k,\theta} + S_{k,c}\Big(c_\theta + c_v
        \frac{dv^*}{d\theta}\Big),

    which is exact for ``kappa > 0`` too (the planner's Jacobians use the smoothed system
    for both, a smooth approximation).
    """

    @classmethod
    def at(cls, dyn: OptimizationDynamics, step: Any, system: Any, kappa: float
           ) -> _CoulombChain | None:
        """The chain at a solved step, or None when the shift has no derivative there."""
        exact_system = system if kappa == 0 else dyn.kkt_system(step, 0.0)
        exact = dyn.fixed_point_chain(step, exact_system)
        return None if exact is None else cls(step, system, exact_system, exact)

    def __init__(self, step: Any, system: Any, exact_system: Any, exact: Any):
        self.system = system
        self.exact_system = exact_system
        self.exact = exact
        self.rows = self.exact.shift.rows
        self.nq = self.exact.lhs.shape[0]
        if self.exact_system is system:
            self.dv_shift = self.exact.dv_shift
        else:
            db = np.zeros((step.program.m, self.rows.size))
            db[self.rows, np.arange(self.rows.size)] = 1.0
            self.dv_shift = system.jacobian(db=db)[0][: self.nq]

    def forward(self, directions: Any, c_theta: np.ndarray) -> np.ndarray:
        """``dy/dtheta`` (nq, p) along ``directions`` whose shift derivative is ``c_theta``."""
        d_exact = self.exact.forward(self.exact_system, directions, c_theta)
        if self.exact_system is self.system:
            return d_exact
        nq = self.nq
        return (self.system.jacobian(directions)[0][:nq]
                + self.dv_shift @ (c_theta + self.exact.shift.d_velocity @ d_exact))

    def adjoint(self, g: np.ndarray, directions: Any, c_theta: np.ndarray) -> np.ndarray:
        """``g' dy/dtheta`` (p,) by adjoints (one per system), without ``dy/dtheta``."""
        n = self.system.program.n
        c_v = self.exact.shift.d_velocity
        if self.exact_system is self.system:
            b = self.exact.adjoint_weights(g)
            a = None
        else:
            gx = np.zeros(n)
            gx[: self.nq] = g
            adj_k = self.system.adjoint(gx)
            a = adj_k.db[self.rows]  # g' S_{k,c}
            b = self.exact.adjoint_weights(c_v.T @ a)
        gx = np.zeros(n)
        gx[: self.nq] = b
        adj_0 = self.exact_system.adjoint(gx)
        out = adjoint_gradient(adj_0, directions) + adj_0.db[self.rows] @ c_theta
        if a is not None:
            out = out + adjoint_gradient(adj_k, directions) + a @ c_theta
        return out


class PredictionProblem:
    """The prediction error of a dataset as a function of the named parameters.

    Parameters
    ----------
    dataset : Dataset
    names : sequence of str
        Parameters to fit (plain or dotted names of ``Task.parameters()``); the others stay
        at the dataset config's values.
    multi_step : int
        Window length K (1: one-step prediction error).
    weights : (nx,) array, optional
        Residual weights ``W`` (default :func:`default_weights`).
    kappa : float
        Complementarity of the predictions and derivatives (0: exact).
    """

    def __init__(self, dataset: Dataset, names: Sequence[str], *, multi_step: int = 1,
                 weights: np.ndarray | None = None, kappa: float = 0.0):
        cfg = resolve(model_config(dataset.config))
        dynamics = make_dynamics(cfg)
        self.config = cfg
        self.task: Task = dynamics.task
        self.options: DynamicsOptions = dynamics.options
        self.velocity = dynamics.velocity
        self.nx, self.nu, self.nq, self.h = dynamics.nx, dynamics.nu, dynamics.nq, dynamics.h
        self.layout = dynamics.layout
        if isinstance(names, str) or not names:
            raise InvalidInputError("params", "give at least one parameter to fit")
        keys = [self.task.parameter(n)[0] for n in names]
        dup = sorted({k for k in keys if keys.count(k) > 1})
        if dup:
            raise InvalidInputError("params", f"listed twice: {', '.join(dup)}")
        self.names = keys
        self.parameters: list[Parameter] = [self.task.parameter(n)[1] for n in keys]
        self.initial = np.array([self.task.parameter_values(keys)[k] for k in keys])
        if isinstance(multi_step, bool) or not isinstance(multi_step, (int, np.integer)) \
                or multi_step < 1:
            raise InvalidInputError("multi_step", f"must be an integer >= 1, got {multi_step!r}")
        self.multi_step = int(multi_step)
        if not (math.isfinite(kappa) and kappa >= 0):
            raise InvalidInputError("kappa", f"must be finite and >= 0, got {kappa!r}")
        self.kappa = float(kappa)
        self.dataset = dataset
        for i, traj in enumerate(dataset.trajectories):
            if traj.states.ndim != 2 or traj.states.shape[1] != self.nx:
                raise DataError(f"{traj.label or i}:states", f"has shape {traj.states.shape}; "
                                f"the model ({self.task.name}, {cfg.task.mode}, "
                                f"{self.task.contact_model.name} with N = "
                                f"{self.task.n_points}) needs (T+1, {self.nx})")
            if traj.controls.shape != (traj.horizon, self.nu):
                raise DataError(f"{traj.label or i}:controls", f"has shape "
                                f"{traj.controls.shape}, expected ({traj.horizon}, {self.nu})")
            _check_finite(traj.states, traj.label or str(i), "states")
            _check_finite(traj.controls, traj.label or str(i), "controls")
        self.windows = [(i, t) for i, traj in enumerate(dataset.trajectories)
                        for t in range(traj.horizon - self.multi_step + 1)]
        if not self.windows:
            raise InvalidInputError("multi_step", f"K = {self.multi_step} is longer than "
                                    "every trajectory")
        if weights is None:
            weights = default_weights(dataset, self.layout)
        weights = np.asarray(weights, dtype=float)
        if weights.shape != (self.nx,) or not np.all(np.isfinite(weights)) \
                or np.any(weights < 0):
            raise InvalidInputError("weights", f"must be {self.nx} finite values >= 0, got "
                                    f"{weights.tolist()}")
        self.weights = weights
        self._dynamics: dict[bytes, OptimizationDynamics] = {}
        self.inaccurate = 0  # steps accepted with a KKT residual in (tolerance, ACCEPT_KKT]

    @property
    def n_residuals(self) -> int:
        return len(self.windows) * self.multi_step * self.nx

    def task_at(self, theta: np.ndarray) -> Task:
        """The task rebuilt at ``theta`` (the last few are kept)."""
        return self.dynamics_at(theta).task

    def dynamics_at(self, theta: np.ndarray) -> OptimizationDynamics:
        """The planner's dynamics (its time stepping and pusher contact law, Coulomb's fixed
        point by default) on the task rebuilt at ``theta`` (the last few are kept). Steps
        whose refined KKT residual stays below ``ACCEPT_KKT`` are used (and counted)."""
        key = np.asarray(theta, dtype=float).tobytes()
        dyn = self._dynamics.get(key)
        if dyn is None:
            task = self.task.with_parameters(dict(zip(self.names, map(float, theta))))
            options = replace(self.options,
                              kkt_tolerance=max(self.options.kkt_tolerance, ACCEPT_KKT))
            dyn = OptimizationDynamics(task, options)
            if len(self._dynamics) >= 8:
                self._dynamics.pop(next(iter(self._dynamics)))
            self._dynamics[key] = dyn
        return dyn

    def _step(self, dyn: OptimizationDynamics, x: np.ndarray, u: np.ndarray, where: str,
              theta: np.ndarray) -> Any:
        """The solved step at ``(x, u)``; a failed solve names the trajectory and step."""
        try:
            step = dyn.solved_step(x, u)
        except SolverError as exc:
            raise SolverError(exc.status, f"lower-level solve failed ({exc.status}) on {where} "
                              f"at {dict(zip(self.names, theta.tolist()))}") from exc
        if step.solution.kkt_residual > self.options.kkt_tolerance:
            self.inaccurate += 1
        return step

    def _shift_parameter_derivative(self, task: Task, step: Any, chain: Any) -> np.ndarray:
        """``dc/dparams`` (r, p) of the Coulomb correction: only ``mu_pusher`` enters it
        explicitly (``c = mu |J_t v|``, linear in mu)."""
        out = np.zeros((chain.shift.rows.size, len(self.names)))
        for j, name in enumerate(self.names):
            if name.split(".")[-1] == "mu_pusher" and self.parameters[j].table == "task":
                geometry = task.contact_geometry(step.data.q)
                out[:, j] = task.contact_model.coulomb_shift(
                    geometry, step.solution.x[: self.nq], 1.0).shift
        return out

    def _split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nq = self.nq
        return (x[:nq], x[nq:]) if self.velocity else (x, np.zeros(nq))

    def _next(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        q = x[: self.nq] + self.h * v
        return np.concatenate([q, v]) if self.velocity else q

    def evaluate(self, theta: Sequence[float], *, jacobian: bool = False,
                 gradient: bool = False, predictions: bool = False) -> Evaluation:
        """Residuals ``r = W (x_hat - x)`` of every window; ``J`` and the adjoint gradient on
        request; ``predictions`` keeps the one-step predicted states (``K = 1``).

        Raises
        ------
        SolverError
            A step's program was not solved (the message names the trajectory and step).
        """
        theta = np.asarray(theta, dtype=float)
        dyn = self.dynamics_at(theta)
        task = dyn.task
        nx, nq, h, K, p = self.nx, self.nq, self.h, self.multi_step, len(self.names)
        w = self.weights
        res = np.empty((len(self.windows), K, nx))
        J = np.zeros((len(self.windows), K, nx, p)) if jacobian else None
        grad = np.zeros(p) if gradient else None
        solves_before, degenerate = dyn.solve_count, 0
        preds: dict[int, np.ndarray] = {}
        n_state = 2 * nq if self.velocity else nq  # state columns of the data derivatives
        for wi, (i, t0) in enumerate(self.windows):
            traj = self.dataset.trajectories[i]
            x = traj.states[t0]
            S = np.zeros((nx, p))  # d x_hat / d theta
            tape = []
            for k in range(K):
                u = traj.controls[t0 + k]
                step = self._step(dyn, x, u, f"{traj.label or i} step {t0 + k}", theta)
                system = dyn.kkt_system(step, self.kappa)
                y = system.x  # the central-path point when kappa > 0
                x_next = self._next(x, y[:nq])
                res[wi, k] = w * (x_next - traj.states[t0 + k + 1])
                if K == 1 and predictions:
                    preds.setdefault(i, np.full_like(traj.states, np.nan))[t0 + 1] = x_next
                if jacobian or gradient:
                    degenerate += bool(system.degenerate)
                    data = step.data
                    pdirs = task.parameter_derivatives(data, self.names)
                    # through Coulomb's fixed point (see _CoulombChain)
                    chain = (_CoulombChain.at(dyn, step, system, self.kappa) if step.coulomb
                             else None)
                    c_param = (self._shift_parameter_derivative(task, step, chain.exact)
                               if chain is not None else None)
                    chained = k > 0
                    if jacobian:
                        if chained:
                            sdirs = task.data_derivatives(data, self.velocity)
                            dirs = concatenate_directions([sdirs, pdirs], step.program.n,
                                                          step.program.m)
                            c_all = (None if chain is None else
                                     np.hstack([chain.exact.shift.d_theta, c_param]))
                            dy = (system.jacobian(dirs)[0][:nq] if chain is None
                                  else chain.forward(dirs, c_all))
                            dv = dy[:, :n_state] @ S[:n_state] + dy[:, sdirs.p:]
                        else:
                            dv = (system.jacobian(pdirs)[0][:nq] if chain is None
                                  else chain.forward(pdirs, c_param))
                        S_next = np.empty((nx, p))
                        S_next[:nq] = S[:nq] + h * dv
                        if self.velocity:
                            S_next[nq:] = dv
                        J[wi, k] = w[:, None] * S_next
                        S = S_next
                    if gradient:
                        tape.append((system, data, pdirs, step.program.n, chain, c_param))
                x = x_next
            if gradient:
                carry = np.zeros(nx)
                for k in range(K - 1, -1, -1):
                    system, data, pdirs, n, chain, c_param = tape[k]
                    lam = w * res[wi, k] + carry  # dL / d x_hat_{k+1}
                    g_v = h * lam[:nq] + (lam[nq:] if self.velocity else 0.0)  # dL / dv
                    sdirs = task.data_derivatives(data, self.velocity) if k > 0 else None
                    if chain is None:
                        gx = np.zeros(n)
                        gx[:nq] = g_v
                        adjoint = system.adjoint(gx)
                        grad += adjoint_gradient(adjoint, pdirs)
                        g_state = None if sdirs is None else adjoint_gradient(adjoint, sdirs)
                    else:
                        grad += chain.adjoint(g_v, pdirs, c_param)
                        g_state = (None if sdirs is None else
                                   chain.adjoint(g_v, sdirs, chain.exact.shift.d_theta))
                    if k > 0:
                        carry = np.zeros(nx)
                        carry[:nq] = lam[:nq] + g_state[:nq]
                        if self.velocity:
                            carry[nq:] = g_state[nq : 2 * nq]
        solves = dyn.solve_count - solves_before
        out = Evaluation(theta, res.ravel(), None if J is None else J.reshape(-1, p), grad,
                         solves, degenerate)
        if predictions:
            out.predictions = [preds.get(i, np.full_like(tr.states, np.nan))
                               for i, tr in enumerate(self.dataset.trajectories)]
        return out

    def error_summary(self, ev: Evaluation) -> dict[str, Any]:
        """Prediction error of an evaluation: weighted RMS, RMS of the yaw [deg], of the
        other configuration coordinates [mm] (``position_rms_mm``), of the box centre [mm]
        (``box_position_rms_mm``, a box that translates) and per coordinate (SI)."""
        res = ev.residuals.reshape(-1, self.nx)
        w = np.where(self.weights > 0, self.weights, 1.0)
        raw = res / w  # x_hat - x in physical units
        names = list(self.layout.names) or [f"q{j}" for j in range(self.nq)]
        if self.velocity:
            names = names + [f"v_{n}" for n in names]
        yaw = [self.layout.yaw] + ([self.nq + self.layout.yaw] if self.velocity else [])
        others = [j for j in range(self.nq) if j not in yaw]
        out = {
            "weighted_rms": float(np.sqrt(np.mean(res**2))),
            "cost": ev.cost,
            "yaw_rms_deg": float(np.degrees(np.sqrt(np.mean(raw[:, self.layout.yaw] ** 2)))),
            "position_rms_mm": float(1e3 * np.sqrt(np.mean(raw[:, others] ** 2)))
            if others else 0.0,
            **({"box_position_rms_mm": float(1e3 * np.sqrt(np.mean(
                raw[:, self.layout.position[0] : self.layout.position[1]] ** 2)))}
               if self.layout.position is not None else {}),
            "per_coordinate_rms": {n: float(np.sqrt(np.mean(raw[:, j] ** 2)))
                                   for j, n in enumerate(names)},
        }
        return out


# ============================================================================ the fit


@dataclass
class IdentifyResult:
    """Outcome of :func:`identify` (see :meth:`to_dict` for the JSON layout)."""

    names: list[str]
    parameters: list[Parameter]
    initial: np.ndarray
    values: np.ndarray
    bounds: list[tuple[float, float]]
    standard_errors: np.ndarray
    status: list[str]
    reasons: list[str]
    hessian: np.ndarray  # relative (J_rel' J_rel)
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray  # columns
    before: dict[str, Any]
    after: dict[str, Any]
    before_one_step: dict[str, Any]
    after_one_step: dict[str, Any]
    iterations: int
    function_evaluations: int
    solves: int
    wall_time_s: float
    settings: dict[str, Any]
    data: dict[str, Any]
    config: dict[str, Any]
    stages: list[dict[str, Any]]
    degenerate_steps: int
    inaccurate_solves: int = 0
    predictions_before: list[np.ndarray] = field(default_factory=list)
    predictions_after: list[np.ndarray] = field(default_factory=list)
    dataset: Dataset | None = None

    @property
    def identified(self) -> dict[str, float]:
        return dict(zip(self.names, map(float, self.values)))

    def to_dict(self) -> dict[str, Any]:
        def num(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        params = {}
        for j, (name, par) in enumerate(zip(self.names, self.parameters)):
            se = float(self.standard_errors[j])
            value = float(self.values[j])
            lo, hi = self.bounds[j]
            params[name] = {
                "key": par.key, "unit": par.unit, "initial": float(self.initial[j]),
                "value": value, "standard_error": num(se),
                "relative_standard_error": num(se / abs(value)) if value != 0 else None,
                "range_95": [num(value - 1.96 * se), num(value + 1.96 * se)],
                "bounds": [num(lo), num(hi)],
                "at_bound": _at_bound(value, lo, hi, self.initial[j] or 1.0),
                "status": self.status[j], "reason": self.reasons[j],
            }
        lam = self.eigenvalues
        cond = float(lam[-1] / lam[0]) if lam.size and lam[0] > 0 else None
        return {
            "parameters": params,
            "identifiability": {
                "hessian_relative": self.hessian.tolist(),
                "eigenvalues": [float(x) for x in lam],
                "eigenvectors": [dict(zip(self.names, map(float, self.eigenvectors[:, k])))
                                 for k in range(lam.size)],
                "condition_number": cond,
                "not_determined": [n for n, s in zip(self.names, self.status)
                                   if s == "not determined"],
                "poorly_determined": [n for n, s in zip(self.names, self.status)
                                      if s == "poorly determined"],
                "at_bound": [n for n, s in zip(self.names, self.status) if s == "at bound"],
                "rules": {"zero_sensitivity": ZERO_SENSITIVITY,
                          "null_eigenvalue": NULL_EIGENVALUE,
                          "participation": PARTICIPATION,
                          "poor_relative_standard_error": POOR_RELATIVE_SE},
            },
            "prediction_error": {"before": self.before, "after": self.after,
                                 "one_step_before": self.before_one_step,
                                 "one_step_after": self.after_one_step},
            "iterations": self.iterations,
            "function_evaluations": self.function_evaluations,
            "lower_level_solves": self.solves,
            "degenerate_steps": self.degenerate_steps,
            "inaccurate_solves_accepted": self.inaccurate_solves,
            "wall_time_s": self.wall_time_s,
            "stages": self.stages,
            "settings": self.settings,
            "data": self.data,
        }


def _identifiability(problem: PredictionProblem, ev: Evaluation, values: np.ndarray,
                     lo: np.ndarray, hi: np.ndarray
                     ) -> tuple[np.ndarray, list[str], list[str], np.ndarray, np.ndarray,
                                np.ndarray]:
    J = ev.jacobian
    p = J.shape[1]
    dof = max(J.shape[0] - p, 1)
    sigma2 = float(ev.residuals @ ev.residuals) / dof
    # sensitivities to changes of the size of the start values (the optimizer's scaling):
    # the fitted value may sit at a bound of 0
    scale = np.where(problem.initial != 0, np.abs(problem.initial), 1.0)
    J_rel = J * scale
    H = J_rel.T @ J_rel
    lam, V = np.linalg.eigh(H)
    col = np.linalg.norm(J_rel, axis=0)
    top = max(float(col.max()), 1e-300)
    null = lam <= NULL_EIGENVALUE * max(float(lam[-1]), 1e-300)
    # covariance on the determined subspace (pseudo-inverse), relative units
    inv = np.zeros_like(H)
    for k in range(p):
        if not null[k]:
            inv += np.outer(V[:, k], V[:, k]) / lam[k]
    se = np.sqrt(np.maximum(np.diag(inv), 0.0) * sigma2) * scale
    status, reasons = [], []
    for j in range(p):
        partners = [problem.names[i] for k in np.flatnonzero(null)
                    if abs(V[j, k]) > PARTICIPATION
                    for i in np.flatnonzero(np.abs(V[:, k]) > PARTICIPATION) if i != j]
        if col[j] <= ZERO_SENSITIVITY * top:
            status.append("not determined")
            reasons.append("the predictions do not depend on it on these data")
            se[j] = math.inf
        elif any(abs(V[j, k]) > PARTICIPATION for k in np.flatnonzero(null)):
            status.append("not determined")
            partners = sorted(set(partners))
            reasons.append("only a combination with " + ", ".join(partners) + " is determined"
                           if partners else "it lies in a direction the data do not determine")
            se[j] = math.inf
        elif _at_bound(values[j], lo[j], hi[j], scale[j]):
            status.append("at bound")
            bound = lo[j] if _at_bound(values[j], lo[j], lo[j], scale[j]) else hi[j]
            reasons.append(f"the data push it past its bound {bound:g}: the value is the "
                           "bound, not an estimate")
        elif values[j] != 0 and se[j] / abs(values[j]) > POOR_RELATIVE_SE:
            status.append("poorly determined")
            reasons.append(f"relative standard error {100 * se[j] / abs(values[j]):.0f}%")
        else:
            status.append("identified")
            reasons.append("")
    return se, status, reasons, H, lam, V


def _at_bound(value: float, lo: float, hi: float, scale: float = 1.0) -> bool:
    """Whether ``value`` ends on a bound, to 1e-9 of the parameter's scale (its start value:
    a damping fitted from 10 N s/m to 7e-11 is on its bound 0)."""
    atol = 1e-9 * max(abs(float(scale)), 1e-3)
    return bool(np.isclose(value, lo, rtol=1e-9, atol=atol)
                or np.isclose(value, hi, rtol=1e-9, atol=atol))


def _kappas(kappa: float | Sequence[float]) -> list[float]:
    values = [kappa] if isinstance(kappa, (int, float)) else list(kappa)
    if not values:
        raise InvalidInputError("kappa", "give at least one value")
    for k in values:
        if isinstance(k, bool) or not isinstance(k, (int, float)) or not math.isfinite(k) \
                or k < 0:
            raise InvalidInputError("kappa", f"values must be finite numbers >= 0, got {k!r}")
    return [float(k) for k in values]


def identify(
    dataset: Dataset,
    params: Sequence[str],
    *,
    kappa: float | Sequence[float] = 0.0,
    multi_step: int = 1,
    method: str = "gauss_newton",
    weights: np.ndarray | None = None,
    initial: Mapping[str, float] | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    max_iterations: int = 50,
    tolerance: float = 1e-10,
) -> IdentifyResult:
    """Fit ``params`` to ``dataset`` (module docstring).

    Parameters
    ----------
    dataset : Dataset
    params : sequence of str
        Names from ``Task.parameters()`` (e.g. ``mu_surface``, ``stiffness``).
    kappa : float or sequence
        Complementarity of the smoothed predictions; a sequence is a continuation (e.g.
        ``[1e-4, 0]``). The last stage gives the values and the identifiability.
    multi_step : int
        Window length K of the prediction error.
    method : {"gauss_newton", "lbfgsb"}
    weights : (nx,) array, optional
    initial : mapping, optional
        Start values (default: the dataset config's).
    bounds : mapping name -> (lower, upper), optional
        Overrides the declared bounds.
    max_iterations : int
        Per stage (Jacobian evaluations for Gauss-Newton, iterations for L-BFGS-B);
        0 evaluates the initial values only.
    tolerance : float
        Relative tolerance on the cost and the step.

    Returns
    -------
    IdentifyResult
    """
    from scipy.optimize import least_squares, minimize

    if method not in ("gauss_newton", "lbfgsb"):
        raise InvalidInputError("method", f"unknown method {method!r}; allowed: gauss_newton, "
                                "lbfgsb")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int) \
            or max_iterations < 0:
        raise InvalidInputError("max_iterations", f"must be an integer >= 0, got "
                                f"{max_iterations!r}")
    kappas = _kappas(kappa)
    started = time.perf_counter()
    problems = [PredictionProblem(dataset, params, multi_step=multi_step, weights=weights,
                                  kappa=k) for k in kappas]
    base = problems[-1]
    names = base.names
    theta0 = base.initial.copy()
    for name, value in (initial or {}).items():
        key = base.task.parameter(name)[0]
        if key not in names:
            raise InvalidInputError("initial", f"{name!r} is not among the fitted parameters "
                                    f"{', '.join(names)}")
        theta0[names.index(key)] = float(value)
    lo = np.array([p.lower for p in base.parameters], dtype=float)
    hi = np.array([p.upper for p in base.parameters], dtype=float)
    for name, (a, b) in (bounds or {}).items():
        key = base.task.parameter(name)[0]
        if key not in names:
            raise InvalidInputError("bounds", f"{name!r} is not among the fitted parameters "
                                    f"{', '.join(names)}")
        j = names.index(key)
        lo[j], hi[j] = float(a), float(b)
    for j, name in enumerate(names):
        if not (lo[j] <= theta0[j] <= hi[j]) or not lo[j] < hi[j]:
            raise InvalidInputError(f"bounds.{name}", f"initial value {theta0[j]:g} must lie "
                                    f"in [{lo[j]:g}, {hi[j]:g}] with lower < upper")
    scale = np.where(theta0 != 0, np.abs(theta0), 1.0)
    # one-step and K-step errors at the start (K = 1 problem also for the figure)
    one_step = (base if multi_step == 1 else
                PredictionProblem(dataset, names, multi_step=1, weights=base.weights,
                                  kappa=kappas[-1]))
    ev0 = one_step.evaluate(theta0, predictions=True)
    before_one = one_step.error_summary(ev0)
    before = before_one if multi_step == 1 else base.error_summary(base.evaluate(theta0))
    solves = ev0.solves
    iterations = nfev = rejected = 0
    stages = []
    theta = theta0.copy()
    anchor = theta0 / scale
    prior_jac = PRIOR * np.eye(len(names))
    for problem in problems:
        cache: dict[bytes, Evaluation] = {}
        s0 = np.clip(theta / scale, lo / scale, hi / scale)
        start = s0.tobytes()

        def evaluate(s: np.ndarray, problem=problem, cache=cache, start_key=start
                     ) -> Evaluation:
            nonlocal solves, rejected
            key = s.tobytes()
            if key not in cache:
                cache.clear()
                try:
                    ev = problem.evaluate(s * scale, jacobian=method == "gauss_newton",
                                          gradient=method == "lbfgsb")
                except SolverError:
                    if key == start_key:
                        raise
                    # a trial point where a step's program is not solved: a rejected step
                    # (trf shrinks its trust region on non-finite residuals)
                    rejected += 1
                    nan = np.full(problem.n_residuals, np.nan)
                    ev = Evaluation(s * scale, nan, np.full((nan.size, len(names)), np.nan),
                                    np.full(len(names), np.nan), 0, 0)
                solves += ev.solves
                cache[key] = ev
            return cache[key]

        if max_iterations == 0:
            stages.append({"kappa": problem.kappa, "iterations": 0, "message": "evaluated only"})
            continue
        if method == "gauss_newton":
            sol = least_squares(
                lambda s, ev=evaluate: np.concatenate([ev(s).residuals, PRIOR * (s - anchor)]),
                s0, jac=lambda s, ev=evaluate: np.vstack([ev(s).jacobian * scale, prior_jac]),
                bounds=(lo / scale, hi / scale), method="trf", x_scale=1.0,
                ftol=tolerance, xtol=tolerance, gtol=tolerance,
                max_nfev=max(2, 2 * max_iterations))
            it, fe = int(sol.njev), int(sol.nfev)
        else:
            def cost(s: np.ndarray, ev_at=evaluate) -> tuple[float, np.ndarray]:
                ev = ev_at(s)
                d = s - anchor
                if not np.isfinite(ev.cost):  # rejected: L-BFGS-B's line search backs off
                    return math.inf, np.zeros_like(s)
                return (ev.cost + 0.5 * PRIOR**2 * float(d @ d),
                        ev.gradient * scale + PRIOR**2 * d)

            sol = minimize(cost, s0, jac=True, method="L-BFGS-B",
                           bounds=list(zip(lo / scale, hi / scale)),
                           options={"maxiter": max_iterations, "ftol": tolerance,
                                    "gtol": tolerance})
            it, fe = int(sol.nit), int(sol.nfev)
        theta = np.clip(sol.x * scale, lo, hi)
        iterations += it
        nfev += fe
        stages.append({"kappa": problem.kappa, "iterations": it, "function_evaluations": fe,
                       "rejected_unsolved": rejected,
                       "cost": float(sol.cost if method == "gauss_newton" else sol.fun),
                       "message": str(sol.message)})
    final = base.evaluate(theta, jacobian=True)
    solves += final.solves
    se, status, reasons, H, lam, V = _identifiability(base, final, theta, lo, hi)
    ev1 = one_step.evaluate(theta, predictions=True) if one_step is not base else None
    if ev1 is None:
        ev1 = base.evaluate(theta, predictions=True)
    solves += ev1.solves
    after_one = one_step.error_summary(ev1)
    after = after_one if multi_step == 1 else base.error_summary(final)
    cfg = base.task.with_parameters(dict(zip(names, map(float, theta))))
    fitted_config = {"task": cfg.table.model_dump(),
                     "contact_model": {"name": cfg.contact_model.name,
                                       **cfg.contact_model.config()}}
    return IdentifyResult(
        names=names, parameters=base.parameters, initial=theta0, values=theta,
        bounds=list(zip(lo.tolist(), hi.tolist())), standard_errors=se, status=status,
        reasons=reasons, hessian=H, eigenvalues=lam, eigenvectors=V, before=before,
        after=after, before_one_step=before_one, after_one_step=after_one,
        iterations=iterations, function_evaluations=nfev, solves=solves,
        wall_time_s=time.perf_counter() - started,
        settings={"kappa": kappas, "multi_step": multi_step, "method": method,
                  "weights": base.weights.tolist(), "max_iterations": max_iterations,
                  "tolerance": tolerance},
        data={"trajectories": len(dataset.trajectories),
              "transitions": dataset.n_transitions, "residuals": base.n_residuals,
              "sources": dataset.sources, "notes": dataset.notes,
              "model": {"task": base.task.name, "mode": base.config.task.mode,
                        "contact_model": base.task.contact_model.name,
                        "n_points": base.task.n_points}},
        config=fitted_config, stages=stages, degenerate_steps=final.degenerate,
        inaccurate_solves=sum(pr.inaccurate for pr in problems)
        + (one_step.inaccurate if one_step is not base else 0),
        predictions_before=ev0.predictions, predictions_after=ev1.predictions,
        dataset=dataset,
    )


# ============================================================================ outputs


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} to TOML")


def identified_toml(result: IdentifyResult) -> str:
    """The config fragment of the fitted model (module docstring)."""
    task = result.config["task"]
    model = result.config["contact_model"]
    fitted = {p.key for p in result.parameters}
    lines = [
        "# Written by `bilevel identify`: the fitted model's [task] and [contact_model]",
        "# tables, identified values marked. `bilevel run identified.toml` re-plans with it;",
        "# copy the tables into another study to use them there.",
        f"# data: {', '.join(result.data['sources'])}",
        "",
        "[study]",
        f"name = {_toml_value(str(task.get('name', 'task')) + '_identified')}",
        f"contact_models = [{_toml_value(model['name'])}]",
        "",
    ]
    for table, values in (("task", task), ("contact_model", model)):
        lines.append(f"[{table}]")
        for key, value in values.items():
            if value is None:
                continue
            mark = ""
            if f"{table}.{key}" in fitted:
                j = [p.key for p in result.parameters].index(f"{table}.{key}")
                mark = f"  # fitted: {result.status[j]}"
            lines.append(f"{key} = {_toml_value(value)}{mark}")
        lines.append("")
    return "\n".join(lines)


def _figure(result: IdentifyResult, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ds = result.dataset
    show = list(range(min(3, len(ds.trajectories))))
    layout = make_dynamics(resolve(model_config(ds.config))).layout

    def mm(v: np.ndarray) -> np.ndarray:
        return 1e3 * v

    if layout.position is not None:  # a box that translates: its pose
        a = layout.position[0]
        rows = [(a, "box x [mm]", mm), (a + 1, "box y [mm]", mm),
                (layout.yaw, "yaw [deg]", np.degrees)]
    else:
        a = layout.pusher[0]
        rows = [(layout.yaw, "yaw [deg]", np.degrees), (a, "pusher x_1 [mm]", mm),
                (a + 1, "pusher y_1 [mm]", mm)]
    fig = Figure(figsize=(4.2 * len(show), 7.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(rows), len(show), squeeze=False, sharex="col")
    for c, i in enumerate(show):
        traj = ds.trajectories[i]
        steps = np.arange(traj.states.shape[0])
        for r, (j, label, conv) in enumerate(rows):
            ax = axes[r, c]
            ax.plot(steps, conv(traj.states[:, j]), "k-", lw=1.2, label="recorded")
            ax.plot(steps, conv(result.predictions_before[i][:, j]), "x", color="tab:red",
                    ms=5, label="predicted, initial parameters")
            ax.plot(steps, conv(result.predictions_after[i][:, j]), "o", color="tab:blue",
                    ms=4, mfc="none", label="predicted, identified")
            if c == 0:
                ax.set_ylabel(label)
            if r == 0:
                ax.set_title(traj.label or f"trajectory {i}", fontsize=9)
            if r == len(rows) - 1:
                ax.set_xlabel("planner step")
    axes[0, 0].legend(fontsize=8)
    b, f = result.before_one_step, result.after_one_step
    fig.suptitle("one-step predictions from the recorded states; weighted RMS error "
                 f"{b['weighted_rms']:.3g} -> {f['weighted_rms']:.3g}", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return bio.write_bytes(path, buf.getvalue())


def write_outputs(result: IdentifyResult, out: str | Path, *, figure: bool = True
                  ) -> list[Path]:
    """Write ``identified.toml``, ``identify.json`` and ``identify.png`` to ``out``."""
    out = Path(out)
    files = [bio.write_text(out / "identified.toml", identified_toml(result)),
             bio.write_json(out / "identify.json", result.to_dict())]
    if figure:
        files.append(_figure(result, out / "identify.png"))
    return files
