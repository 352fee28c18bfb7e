r"""Model-predictive control: receding-horizon re-solves of a registered optimizer.

The task is a finite-horizon optimal control problem in absolute time ``t = 0..T-1``
(``T = len(u_init)``), with any dynamics and cost of :mod:`bilevel.optimizers.base`:

.. math::

    \min_{u_{0:T-1}} \sum_{t=0}^{T-1} l(x_t, u_t, t) + l_T(x_T)
    \quad\text{s.t.}\quad x_{t+1} = f(x_t, u_t, t).

At planner step ``t`` the controller measures :math:`\hat x_t`, solves the *window* problem
over ``[t, e)``

.. math::

    \min_{u_{t:e-1}} \sum_{s=t}^{e-1} l(x_s, u_s, s) + l_T(x_e)
    \quad\text{s.t.}\quad x_t = \hat x_t,\; x_{s+1} = f(x_s, u_s, s),

with a bounded budget, and applies the first control ``u_t``.

Window (``horizon``)
--------------------
- ``horizon=None``, **shrinking** (the default): ``e = T``. Each replan re-solves exactly
  the tail of the original problem, so with an exact model and converged solves the closed
  loop reproduces the open-loop optimum (Bellman's principle), and the warm start (the
  previous plan's tail) is a point of the new problem with no invented controls. This
  fits a fixed-duration manoeuvre whose goal is the terminal cost at ``T`` (the box
  rotation). The window, hence the replan time, shrinks towards the end.
- ``horizon=N``, **receding** with a fixed length: ``e = min(t + N, T)``. The replan cost
  is bounded independently of ``T``. The problem's terminal cost ``l_T`` is the window's
  terminal cost at ``e < T`` (the usual value approximation; for LQR the first control is
  then the horizon-``N`` LQR gain). The cost defines no stages past ``T``, so the last
  ``N`` windows shrink to ``e = T``.

Time indexing. The optimizer sees window time ``s' = 0..e-t-1``; :class:`WindowCost` and
:class:`WindowDynamics` add the offset ``t`` so that ``l(x, u, s)`` (e.g. the reference
rows ``x_ref[s]`` of :class:`~bilevel.costs.QuadraticCost`) and ``f(x, u, s)`` see the
absolute time ``s = t + s'``.

Warm start. The previous window's controls shifted by the elapsed steps
(:func:`shift_controls`); rows past the previous window's end (receding windows only) get
the previous window's last control repeated (``tail="repeat"``, the default) or the rows of
``u_init`` (``tail="initial"``). The first replan starts from ``u_init``. ``warm_start=False``
starts every replan from the rows of ``u_init`` instead (the cold start, for comparison).

Budget. ``max_iterations`` bounds the iterations of a replan (``OptimizerResult.iterations``),
spread over the replan schedule's stages through ``ContinuationStage.max_iterations``
(:func:`stage_budget`). iLQR's stall restarts would run iterations beyond their stage's
limit, so for an optimizer whose options have ``stall_retries`` the controller sets it to 0:
a replan that stalls returns its warm start and the next replan tries again. ``time_limit``
(seconds, optional) lowers the iteration limit to what the recent replans say fits:

.. math::

    c = \max_{\text{last 5 replans}} \frac{w}{(i + 1)\,L},\qquad
    i_{\max} = \mathrm{clip}\Big(\Big\lfloor \frac{\tau}{c\,L_{new}} \Big\rfloor - 1,\;
    n_{stages},\; \text{max\_iterations}\Big),

with ``w`` the wall time of a replan, ``i`` its iterations, ``L`` its window length (the
``+1`` is the warm-start rollout and the final replay) and ``tau`` the limit. It is a
prediction at the granularity of one iteration (the optimizer is not interrupted); the
first replan, with nothing to predict from, gets ``n_stages`` iterations. Records say
whether the limit lowered the budget.

Failure. If the optimizer raises :class:`~bilevel.errors.SolverError` (e.g. the warm start's
rollout from the measured state fails), the controller applies the warm start's first
control, keeps the warm start as its plan and records the failure (``raise_on_failure``
re-raises instead).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from bilevel.errors import InvalidInputError, SolverError
from bilevel.optimizers import get_optimizer
from bilevel.optimizers.base import (
    ContinuationStage,
    Cost,
    OptimizerResult,
    StageDerivatives,
    stage_batch,
    stage_derivatives_batch,
)

__all__ = [
    "MPC",
    "ClosedLoop",
    "Controller",
    "OpenLoop",
    "ReplanRecord",
    "WindowCost",
    "WindowDynamics",
    "WindowPlan",
    "shift_controls",
    "simulate",
    "stage_budget",
    "timing_summary",
    "window_bounds",
]

#: Tail rules of the warm start (module docstring).
TAILS = ("repeat", "initial")
#: Replans whose per-iteration time the wall-time prediction reads.
TIME_ESTIMATE_REPLANS = 5

PlantStep = Callable[[np.ndarray, np.ndarray, int], np.ndarray]


# --------------------------------------------------------------------------------------
# Small pure pieces
# --------------------------------------------------------------------------------------


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def window_bounds(t: int, T: int, horizon: int | None) -> tuple[int, int]:
    """Absolute ``[start, end)`` of the window solved at planner step ``t``.

    ``(t, T)`` for a shrinking horizon (``horizon=None``), ``(t, min(t + horizon, T))``
    for a receding one.
    """
    if not _is_int(t) or not 0 <= t < T:
        raise InvalidInputError("t", f"must be an integer in [0, {T}), got {t!r}")
    if horizon is not None and (not _is_int(horizon) or horizon < 1):
        raise InvalidInputError("horizon", f"must be None or an integer >= 1, got {horizon!r}")
    return int(t), T if horizon is None else min(int(t) + int(horizon), T)


def shift_controls(
    controls: np.ndarray, shift: int, length: int, fill: np.ndarray | None = None
) -> np.ndarray:
    """A warm start of ``length`` rows from a plan ``controls`` (L, nu) shifted by ``shift``.

    Row ``i`` is ``controls[shift + i]`` while that exists; the rows after the plan's end
    are ``fill``'s rows in order (``fill`` must have at least that many) or, without
    ``fill``, the plan's last row repeated.
    """
    controls = np.asarray(controls, dtype=float)
    if controls.ndim != 2 or controls.shape[0] < 1:
        raise InvalidInputError("controls", f"must be (L, nu) with L >= 1, got {controls.shape}")
    if not _is_int(shift) or shift < 0:
        raise InvalidInputError("shift", f"must be an integer >= 0, got {shift!r}")
    if not _is_int(length) or length < 1:
        raise InvalidInputError("length", f"must be an integer >= 1, got {length!r}")
    kept = controls[shift : shift + length]
    missing = length - kept.shape[0]
    if missing == 0:
        return kept.copy()
    if fill is None:
        tail = np.repeat(controls[-1:], missing, axis=0)
    else:
        fill = np.asarray(fill, dtype=float)
        if fill.ndim != 2 or fill.shape[0] < missing or fill.shape[1] != controls.shape[1]:
            raise InvalidInputError(
                "fill", f"must have at least {missing} rows of {controls.shape[1]} controls, "
                        f"got shape {fill.shape}"
            )
        tail = fill[:missing]
    return np.concatenate([kept, tail])


def stage_budget(
    schedule: Sequence[ContinuationStage], max_iterations: int
) -> list[ContinuationStage]:
    """The replan schedule with per-stage iteration limits summing to at most
    ``max_iterations``.

    The budget is split evenly, the remainder going to the last stages (the exact end of a
    continuation); a stage whose own ``max_iterations`` is smaller keeps it.
    """
    n = len(schedule)
    if n == 0:
        raise InvalidInputError("schedule", "must contain at least one stage")
    if not _is_int(max_iterations) or max_iterations < n:
        raise InvalidInputError(
            "max_iterations", f"must be an integer >= the number of replan stages ({n}), "
                              f"got {max_iterations!r}"
        )
    base, extra = divmod(int(max_iterations), n)
    out = []
    for i, stage in enumerate(schedule):
        share = base + (1 if i >= n - extra else 0)
        own = stage.max_iterations
        out.append(dataclasses.replace(stage, max_iterations=share if own is None
                                       else min(int(own), share)))
    return out


class WindowCost:
    """The cost of the window ``[start, end)`` in window time (module docstring).

    ``stage(x, u, s)`` is ``cost.stage(x, u, start + s)`` for ``s = 0..end-start-1``;
    the terminal cost is the problem's ``l_T`` (at ``x_end``). Implements the
    :class:`~bilevel.optimizers.base.Cost` protocol; ``nonnegative`` is the wrapped cost's.
    """

    def __init__(self, cost: Cost, start: int, end: int):
        if not isinstance(cost, Cost):
            raise InvalidInputError(
                "cost", f"{type(cost).__name__} does not implement the Cost protocol"
            )
        if not (_is_int(start) and _is_int(end) and 0 <= start < end):
            raise InvalidInputError("window", f"must satisfy 0 <= start < end, got "
                                              f"[{start!r}, {end!r})")
        self.cost, self.start, self.end = cost, int(start), int(end)
        self.nonnegative = bool(getattr(cost, "nonnegative", False))

    @property
    def length(self) -> int:
        return self.end - self.start

    def absolute(self, s: int) -> int:
        """The absolute time of window stage ``s``."""
        if not _is_int(s) or not 0 <= s < self.length:
            raise InvalidInputError(
                "t", f"window stage must be an integer in [0, {self.length}), got {s!r}"
            )
        return self.start + int(s)

    def stage(self, x: np.ndarray, u: np.ndarray, t: int) -> float:
        return self.cost.stage(x, u, self.absolute(t))

    def stage_derivatives(self, x: np.ndarray, u: np.ndarray, t: int) -> StageDerivatives:
        return self.cost.stage_derivatives(x, u, self.absolute(t))

    def _rows(self, T: int, start: int) -> int:
        """The absolute time of window stage ``start``, after checking that the ``T``
        stages from it lie in the window."""
        if not (_is_int(start) and 0 <= start and start + T <= self.length):
            raise InvalidInputError(
                "t", f"window stages {start!r}..{start + T - 1!r} are not all in "
                     f"[0, {self.length})"
            )
        return self.start + int(start)

    def stage_batch(self, xs: np.ndarray, us: np.ndarray, start: int = 0) -> np.ndarray:
        """(T,) :meth:`stage` at the window stages ``start..start+T-1``."""
        return stage_batch(self.cost, xs, us, self._rows(us.shape[0], start))

    def stage_derivatives_batch(self, xs: np.ndarray, us: np.ndarray,
                                start: int = 0) -> StageDerivatives:
        """Stacked :meth:`stage_derivatives` at the window stages ``start..start+T-1``."""
        return stage_derivatives_batch(self.cost, xs, us, self._rows(us.shape[0], start))

    def terminal(self, x: np.ndarray) -> float:
        return self.cost.terminal(x)

    def terminal_derivatives(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.cost.terminal_derivatives(x)


class WindowDynamics:
    """The dynamics in window time: ``step(x, u, s)`` is ``dynamics.step(x, u, start + s)``
    and likewise ``jacobians`` (``s=None``, a caller that passes no time, stays ``None``).

    ``solve_count`` is the wrapped model's (so lower-level solves are counted through the
    view); ``smoothed(eps)`` (a continuation's forward model) is wrapped the same way.
    """

    def __init__(self, dynamics: Any, start: int):
        for attr in ("nx", "nu", "step", "jacobians"):
            if not hasattr(dynamics, attr):
                raise InvalidInputError("dynamics", f"{type(dynamics).__name__} has no {attr!r}")
        if not _is_int(start) or start < 0:
            raise InvalidInputError("start", f"must be an integer >= 0, got {start!r}")
        self.dynamics, self.start = dynamics, int(start)
        self.nx, self.nu = int(dynamics.nx), int(dynamics.nu)

    def _absolute(self, t: int | None) -> int | None:
        return None if t is None else self.start + int(t)

    def step(self, x: np.ndarray, u: np.ndarray, t: int | None = None) -> np.ndarray:
        return self.dynamics.step(x, u, self._absolute(t))

    def jacobians(self, x: np.ndarray, u: np.ndarray, t: int | None = None,
                  kappa: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        return self.dynamics.jacobians(x, u, self._absolute(t), kappa=kappa)

    @property
    def solve_count(self) -> int | None:
        return getattr(self.dynamics, "solve_count", None)

    def __getattr__(self, name: str) -> Any:
        # only ``smoothed`` is forwarded, wrapped; any other attribute is not the view's
        if name == "smoothed" and hasattr(self.__dict__.get("dynamics"), "smoothed"):
            return lambda eps: WindowDynamics(self.dynamics.smoothed(eps), self.start)
        raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")


# --------------------------------------------------------------------------------------
# Records and timing
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplanRecord:
    """One replan of :class:`MPC`.

    Attributes
    ----------
    t, end : the planner step (absolute) and the window ``[t, end)``.
    iteration_limit : iterations allowed (``max_iterations``, or lower from ``time_limit``).
    time_limited : the wall-time prediction lowered ``iteration_limit``.
    iterations, lower_level_solves : what the optimizer reports (0 on failure).
    jacobian_calls : Jacobian evaluations, when the optimizer reports them in
        ``info["jacobian_calls"]`` (else None).
    wall_time_s : the whole replan (warm start, optimizer call, bookkeeping).
    predicted_cost : the optimizer's cost of the window from the measured state (NaN on
        failure); ``initial_cost`` that of the warm start, when the optimizer reports it.
    stop_reason : the optimizer's, or ``"failed"``.
    converged : the optimizer stopped on a tolerance.
    failure : the error message when the optimizer raised, else None.
    """

    t: int
    end: int
    iteration_limit: int
    time_limited: bool
    iterations: int
    lower_level_solves: int
    jacobian_calls: int | None
    wall_time_s: float
    predicted_cost: float
    initial_cost: float | None
    stop_reason: str
    converged: bool
    failure: str | None = None

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if not math.isfinite(d["predicted_cost"]):
            d["predicted_cost"] = None  # JSON has no NaN
        return d


def _stats(values: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95)),
            "max": float(np.max(values)), "mean": float(np.mean(values))}


def timing_summary(records: Sequence[ReplanRecord], planner_step: float | None) -> dict[str, Any]:
    r"""Replan timing and effort, as a JSON-ready dict.

    ``wall_time_s`` and ``real_time_factor`` (replan time over the planner step ``h``,
    ``w / h``: below 1 the controller could run in real time) have ``median``, ``p95``
    (95th percentile, linear interpolation), ``max`` and ``mean``; ``real_time_factor`` is
    None without ``planner_step``. ``iterations``, ``lower_level_solves`` and
    ``jacobian_calls`` (None unless every replan reports it) have the same statistics and a
    ``total``. Also ``replans``, ``failures``, ``time_limited`` (replans
    whose budget the wall-time limit lowered) and ``stop_reasons`` (counts). With no
    replans every statistic is None.
    """
    if planner_step is not None and not (planner_step > 0 and math.isfinite(planner_step)):
        raise InvalidInputError("planner_step", f"must be a finite number > 0 or None, got "
                                                f"{planner_step!r}")
    out: dict[str, Any] = {
        "replans": len(records),
        "planner_step_s": None if planner_step is None else float(planner_step),
        "failures": sum(r.failure is not None for r in records),
        "time_limited": sum(r.time_limited for r in records),
        "stop_reasons": dict(sorted(Counter(r.stop_reason for r in records).items())),
    }
    if not records:
        out.update(wall_time_s=None, real_time_factor=None, iterations=None,
                   lower_level_solves=None, jacobian_calls=None)
        return out
    wall = np.array([r.wall_time_s for r in records], dtype=float)
    out["wall_time_s"] = {**_stats(wall), "total": float(wall.sum())}
    out["real_time_factor"] = None if planner_step is None else _stats(wall / planner_step)
    for name in ("iterations", "lower_level_solves", "jacobian_calls"):
        values = [getattr(r, name) for r in records]
        if any(v is None for v in values):
            out[name] = None
            continue
        v = np.array(values, dtype=float)
        out[name] = {**_stats(v), "total": int(v.sum())}
    return out


# --------------------------------------------------------------------------------------
# Controllers
# --------------------------------------------------------------------------------------


class Controller(Protocol):
    """What :func:`simulate` drives."""

    def reset(self, x0: np.ndarray, u_init: np.ndarray) -> None: ...

    def control(self, x_measured: np.ndarray, t: int) -> np.ndarray: ...


@dataclass(frozen=True)
class WindowPlan:
    """The current plan: ``controls`` (L, nu) and predicted ``states`` (L+1, nx, None after
    a failed replan) of the window starting at absolute step ``start``."""

    start: int
    controls: np.ndarray
    states: np.ndarray | None


def _controls_array(u_init: Any, nu: int) -> np.ndarray:
    try:
        us = np.array(u_init, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError("u_init", f"must be a numeric array ({exc})") from None
    if us.ndim != 2 or us.shape[1] != nu or us.shape[0] < 1 or not np.all(np.isfinite(us)):
        raise InvalidInputError(
            "u_init", f"must be a finite array of shape (T, {nu}) with T >= 1, got {us.shape}"
        )
    return us


def _state_array(x: Any, nx: int, name: str) -> np.ndarray:
    try:
        a = np.array(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(name, f"must be a numeric array ({exc})") from None
    if a.shape != (nx,) or not np.all(np.isfinite(a)):
        raise InvalidInputError(name, f"must be a finite array of shape ({nx},), got {a.shape}")
    return a


def _option_fields(options_type: Any) -> set[str]:
    if options_type is None:
        return set()
    pydantic_fields = getattr(options_type, "model_fields", None)
    if isinstance(pydantic_fields, Mapping):
        return set(pydantic_fields)
    if dataclasses.is_dataclass(options_type):
        return {f.name for f in dataclasses.fields(options_type)}
    return set()


def _restarts_off(optimizer: Any, options: Any) -> Any:
    """``options`` with ``stall_retries = 0`` when the optimizer's options have that field
    (module docstring, Budget); otherwise unchanged."""
    if "stall_retries" not in _option_fields(getattr(optimizer, "options_type", None)):
        return options
    if options is None:
        return {"stall_retries": 0}
    if isinstance(options, Mapping):
        return {**options, "stall_retries": 0}
    return options.replace(stall_retries=0)


class MPC:
    """Receding-horizon controller on a registered optimizer (module docstring).

    Parameters
    ----------
    dynamics
        The model: ``nx``, ``nu``, ``step(x, u, t)``, ``jacobians(x, u, t, kappa=None)``,
        optionally ``solve_count`` and ``h`` (the planner step).
    cost : Cost
        The problem's cost in absolute time, with stages ``0..T-1``.
    optimizer : str or callable, default ``"ilqr"``
        A registered name or a callable ``optimizer(dynamics, cost, x0, u_init, *,
        schedule, options, progress) -> OptimizerResult``.
    horizon : int or None
        None: shrinking window to ``T``; an int ``N >= 1``: receding window of ``N`` steps.
    max_iterations : int, default 3
        Iteration limit of every replan (over all its stages).
    time_limit : float, optional
        Wall-time budget of a replan in seconds, enforced by prediction (module docstring).
    schedule : sequence of ContinuationStage, optional
        The stages of every replan (default one stage at ``kappa = 0``, iLQR's default).
        For contact tasks kappa matters: on the box task (experiments/mpc_replan_timing.py)
        replans at the study's last kappa (1e-7) from a state where the box sticks accept
        no step (the exact Jacobians vanish in stiction), while ``kappa = 1e-5`` lets them
        correct a friction error.
    options
        Passed to the optimizer (``stall_retries`` forced to 0 where it exists).
    tail : ``"repeat"`` or ``"initial"``
        Warm-start rows past the previous window's end: last control repeated, or ``u_init``.
    warm_start : bool, default True
        False starts every replan from ``u_init`` (cold start).
    planner_step : float, optional
        ``h`` for the real-time factor; default ``dynamics.h`` if present.
    raise_on_failure : bool, default False
        Re-raise a replan's SolverError instead of applying the warm start.
    clock : callable, default ``time.perf_counter``
        Seconds; replaceable for deterministic tests of the time limit.

    Attributes
    ----------
    records : list of ReplanRecord (since the last ``reset``).
    plan : WindowPlan or None; ``last_result``: the last OptimizerResult (None on failure).
    """

    def __init__(
        self,
        dynamics: Any,
        cost: Cost,
        *,
        optimizer: str | Callable[..., OptimizerResult] = "ilqr",
        horizon: int | None = None,
        max_iterations: int = 3,
        time_limit: float | None = None,
        schedule: Sequence[ContinuationStage] | None = None,
        options: Any = None,
        tail: str = "repeat",
        warm_start: bool = True,
        planner_step: float | None = None,
        raise_on_failure: bool = False,
        clock: Callable[[], float] = time.perf_counter,
    ):
        for attr in ("nx", "nu", "step", "jacobians"):
            if not hasattr(dynamics, attr):
                raise InvalidInputError("dynamics", f"{type(dynamics).__name__} has no {attr!r}")
        if not isinstance(cost, Cost):
            raise InvalidInputError(
                "cost", f"{type(cost).__name__} does not implement the Cost protocol"
            )
        self.optimizer = get_optimizer(optimizer) if isinstance(optimizer, str) else optimizer
        if not callable(self.optimizer):
            raise InvalidInputError("optimizer", "must be a registered name or a callable")
        if horizon is not None and (not _is_int(horizon) or horizon < 1):
            raise InvalidInputError("horizon", f"must be None or an integer >= 1, got {horizon!r}")
        stages = [ContinuationStage(kappa=0.0)] if schedule is None else list(schedule)
        if not stages or not all(isinstance(s, ContinuationStage) for s in stages):
            raise InvalidInputError("schedule", "must be a non-empty sequence of "
                                                "ContinuationStage")
        if not _is_int(max_iterations) or max_iterations < len(stages):
            raise InvalidInputError(
                "max_iterations", f"must be an integer >= the number of replan stages "
                                  f"({len(stages)}), got {max_iterations!r}"
            )
        if time_limit is not None and not (
            isinstance(time_limit, (int, float)) and math.isfinite(time_limit) and time_limit > 0
        ):
            raise InvalidInputError("time_limit", f"must be None or a finite number > 0 (s), "
                                                  f"got {time_limit!r}")
        if tail not in TAILS:
            raise InvalidInputError("tail", f"must be one of {', '.join(TAILS)}, got {tail!r}")
        h = getattr(dynamics, "h", None) if planner_step is None else planner_step
        if h is not None and not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0):
            raise InvalidInputError("planner_step", f"must be a finite number > 0, got {h!r}")
        self.dynamics, self.cost = dynamics, cost
        self.nx, self.nu = int(dynamics.nx), int(dynamics.nu)
        self.horizon = None if horizon is None else int(horizon)
        self.max_iterations = int(max_iterations)
        self.time_limit = None if time_limit is None else float(time_limit)
        self.schedule = stages
        self.options = _restarts_off(self.optimizer, options)
        self.tail, self.warm_start = tail, bool(warm_start)
        self.planner_step = None if h is None else float(h)
        self.raise_on_failure = bool(raise_on_failure)
        self.clock = clock
        self.records: list[ReplanRecord] = []
        self.plan: WindowPlan | None = None
        self.last_result: OptimizerResult | None = None
        self.u_init: np.ndarray | None = None
        self.x0: np.ndarray | None = None
        self._t_last: int | None = None

    @property
    def T(self) -> int:
        """The problem's horizon (``len(u_init)`` of the last ``reset``)."""
        if self.u_init is None:
            raise InvalidInputError("controller", "call reset(x0, u_init) first")
        return self.u_init.shape[0]

    def reset(self, x0: Any, u_init: Any) -> None:
        """Start a new episode from ``x0`` with the initial plan ``u_init`` (T, nu), e.g. the
        open-loop solution; clears the records."""
        self.x0 = _state_array(x0, self.nx, "x0")
        self.u_init = _controls_array(u_init, self.nu)
        self.records = []
        self.plan = None
        self.last_result = None
        self._t_last = None

    # ------------------------------------------------------------------ pieces
    def _warm_start(self, start: int, end: int) -> np.ndarray:
        assert self.u_init is not None
        if not self.warm_start or self.plan is None:
            return self.u_init[start:end].copy()
        prev = self.plan
        fill = None
        if self.tail == "initial":
            fill = self.u_init[prev.start + prev.controls.shape[0] : end]
        return shift_controls(prev.controls, start - prev.start, end - start, fill)

    def iteration_limit(self, length: int) -> tuple[int, bool]:
        """``(limit, time_limited)`` for the next replan over a window of ``length`` steps."""
        n_stages = len(self.schedule)
        if self.time_limit is None:
            return self.max_iterations, False
        recent = [r for r in self.records[-TIME_ESTIMATE_REPLANS:]
                  if r.failure is None and r.iterations > 0]
        if not recent:
            return n_stages, n_stages < self.max_iterations
        per_unit = max(r.wall_time_s / ((r.iterations + 1) * (r.end - r.t)) for r in recent)
        if per_unit <= 0:
            return self.max_iterations, False
        fit = math.floor(self.time_limit / (per_unit * length)) - 1
        limit = min(self.max_iterations, max(n_stages, fit))
        return limit, limit < self.max_iterations

    def _window_schedule(self, start: int, limit: int) -> list[ContinuationStage]:
        stages = stage_budget(self.schedule, limit)
        # stages that carry their own forward model see window time too
        return [dataclasses.replace(s, dynamics=WindowDynamics(s.dynamics, start))
                if getattr(s, "dynamics", None) is not None else s for s in stages]

    # ------------------------------------------------------------------ control
    def control(self, x_measured: Any, t: int) -> np.ndarray:
        """Re-solve the window at planner step ``t`` from ``x_measured``; return ``u_t`` (nu,).

        ``t`` must increase from call to call (after ``reset``); steps may be skipped.

        Raises
        ------
        InvalidInputError
            Not reset, ``t`` out of ``[0, T)`` or not increasing, or a bad state.
        SolverError
            Only with ``raise_on_failure``.
        """
        began = self.clock()
        T = self.T
        start, end = window_bounds(t, T, self.horizon)
        if self._t_last is not None and start <= self._t_last:
            raise InvalidInputError("t", f"must increase; got {t} after {self._t_last}")
        x = _state_array(x_measured, self.nx, "x_measured")
        u_warm = self._warm_start(start, end)
        limit, limited = self.iteration_limit(end - start)
        try:
            result = self.optimizer(
                WindowDynamics(self.dynamics, start), WindowCost(self.cost, start, end), x,
                u_warm, schedule=self._window_schedule(start, limit), options=self.options,
                progress=None,
            )
        except SolverError as exc:
            if self.raise_on_failure:
                raise
            result, failure = None, f"{type(exc).__name__}: {exc}"
        else:
            failure = None
        self._t_last = start
        self.last_result = result
        if result is None:
            self.plan = WindowPlan(start, u_warm, None)
            u = u_warm[0].copy()
            record = dict(iterations=0, lower_level_solves=0, jacobian_calls=None,
                          predicted_cost=math.nan,
                          initial_cost=None, stop_reason="failed", converged=False)
        else:
            controls = np.asarray(result.controls, dtype=float)
            self.plan = WindowPlan(start, controls, np.asarray(result.states, dtype=float))
            u = controls[0].copy()
            info = result.info if isinstance(result.info, dict) else {}
            initial, jacobian_calls = info.get("initial_cost"), info.get("jacobian_calls")
            record = dict(iterations=int(result.iterations),
                          lower_level_solves=int(result.lower_level_solves),
                          jacobian_calls=None if jacobian_calls is None else int(jacobian_calls),
                          predicted_cost=float(result.cost),
                          initial_cost=None if initial is None else float(initial),
                          stop_reason=str(result.stop_reason), converged=bool(result.converged))
        self.records.append(ReplanRecord(
            t=start, end=end, iteration_limit=limit, time_limited=limited,
            wall_time_s=float(self.clock() - began), failure=failure, **record,
        ))
        return u

    def timing(self) -> dict[str, Any]:
        """:func:`timing_summary` of the records since the last ``reset``."""
        return timing_summary(self.records, self.planner_step)


class OpenLoop:
    """Plays ``u_init`` back: ``control(x, t) = u_init[t]`` whatever ``x`` (the baseline)."""

    def __init__(self) -> None:
        self.u_init: np.ndarray | None = None
        self.records: list[ReplanRecord] = []

    def reset(self, x0: Any, u_init: Any) -> None:
        us = np.array(u_init, dtype=float)
        if us.ndim != 2 or us.shape[0] < 1 or not np.all(np.isfinite(us)):
            raise InvalidInputError("u_init", f"must be a finite (T, nu) array with T >= 1, "
                                              f"got shape {us.shape}")
        self.u_init = us

    def control(self, x_measured: Any, t: int) -> np.ndarray:
        if self.u_init is None:
            raise InvalidInputError("controller", "call reset(x0, u_init) first")
        if not _is_int(t) or not 0 <= t < self.u_init.shape[0]:
            raise InvalidInputError("t", f"must be an integer in [0, {self.u_init.shape[0]}), "
                                         f"got {t!r}")
        return self.u_init[t].copy()


# --------------------------------------------------------------------------------------
# Closed loop
# --------------------------------------------------------------------------------------


@dataclass
class ClosedLoop:
    """Result of :func:`simulate`.

    ``states`` (T+1, nx) of the plant, ``controls`` (T, nu) applied, ``cost`` the cost of
    that trajectory (stages ``0..T-1`` and the terminal cost at ``x_T``; None without a
    cost), ``records`` the controller's replans and ``timing`` their
    :func:`timing_summary` (None for a controller without ``timing``).
    """

    states: np.ndarray
    controls: np.ndarray
    cost: float | None
    records: list[ReplanRecord] = field(default_factory=list)
    timing: dict[str, Any] | None = None


def simulate(
    controller: Controller,
    plant_step: PlantStep,
    x0: Any,
    T: int,
    *,
    u_init: Any = None,
    cost: Cost | None = None,
) -> ClosedLoop:
    r"""Run ``controller`` in closed loop on a plant for ``T`` steps.

    .. math:: u_t = \mathrm{controller.control}(x_t, t),\qquad
              x_{t+1} = \mathrm{plant\_step}(x_t, u_t, t).

    The plant may differ from the controller's model: that is how model error and
    disturbances are injected (e.g. a closure adding seeded noise).

    Parameters
    ----------
    controller
        ``reset(x0, u_init)`` and ``control(x, t)``; reset here when ``u_init`` is given,
        otherwise it must have been reset by the caller.
    plant_step : callable
        ``plant_step(x, u, t) -> x_next`` (nx,).
    x0 : array_like (nx,)
    T : int
        Number of steps (at most the controller's horizon).
    cost : Cost, optional
        Evaluated on the closed-loop trajectory; default ``controller.cost`` if present.
    """
    x = np.array(x0, dtype=float)
    if x.ndim != 1 or not np.all(np.isfinite(x)):
        raise InvalidInputError("x0", f"must be a finite 1-D array, got shape {x.shape}")
    if not _is_int(T) or T < 1:
        raise InvalidInputError("T", f"must be an integer >= 1, got {T!r}")
    if u_init is not None:
        controller.reset(x, u_init)
    cost = getattr(controller, "cost", None) if cost is None else cost
    xs = [x]
    us = []
    for t in range(int(T)):
        u = np.asarray(controller.control(x, t), dtype=float)
        x_next = np.asarray(plant_step(x, u, t), dtype=float)
        if x_next.shape != x.shape or not np.all(np.isfinite(x_next)):
            raise InvalidInputError(
                "plant_step", f"must return a finite array of shape {x.shape}, got "
                              f"{x_next.shape} at t={t}"
            )
        us.append(u)
        xs.append(x_next)
        x = x_next
    states, controls = np.stack(xs), np.stack(us)
    J = None
    if cost is not None:
        J = float(sum(cost.stage(states[t], controls[t], t) for t in range(int(T)))
                  + cost.terminal(states[-1]))
    timing = controller.timing() if callable(getattr(controller, "timing", None)) else None
    return ClosedLoop(states, controls, J, list(getattr(controller, "records", [])), timing)
