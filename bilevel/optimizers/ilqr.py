r"""Iterative LQR with control limits, a Levenberg-Marquardt schedule and smoothing continuation.

The solver is a handful of small functions over ``dynamics`` (anything with ``nx``, ``nu``,
``step(x, u)`` and ``jacobians(x, u, kappa=None)``) and a :class:`~bilevel.optimizers.base.Cost`;
it knows nothing about cones or contact and runs on a plain analytic system.

Problem
-------
.. math::

    \min_{u_{0:T-1}}\; J = \sum_{t=0}^{T-1} l(x_t, u_t, t) + l_T(x_T)
    \quad\text{s.t.}\quad x_{t+1} = f(x_t, u_t),\; x_0 \text{ given},\;
    \underline u \le u_t \le \overline u .

One iteration (Tassa, Erez & Todorov 2012; Tassa, Mansard & Todorov 2014)
-------------------------------------------------------------------------
1. **Derivatives** of the accepted trajectory ``(x_bar, u_bar)`` (once per accepted
   trajectory): ``A_t, B_t = jacobians(x_t, u_t, kappa)``, cost gradients and Gauss-Newton
   Hessians.
2. **Backward pass** (Gauss-Newton: no second derivatives of f), from
   ``V_x = l_{T,x}``, ``V_xx = l_{T,xx}``:

   .. math::

       Q_x = l_x + A^\top V_x,\quad Q_u = l_u + B^\top V_x,\quad
       Q_{xx} = l_{xx} + A^\top V_{xx} A,\quad Q_{uu} = l_{uu} + B^\top V_{xx} B,\quad
       Q_{ux} = l_{ux} + B^\top V_{xx} A .

   With the control-space Levenberg-Marquardt term ``\tilde Q_{uu} = Q_{uu} + \mu I``, the
   feedforward ``k_t`` solves the box QP

   .. math::

       k_t = \arg\min_{\underline u - \bar u_t \le k \le \overline u - \bar u_t}
             \tfrac12 k^\top \tilde Q_{uu} k + Q_u^\top k

   by projected Newton (:func:`box_qp`); on the free set ``f`` the feedback is
   ``K_f = -\tilde Q_{uu,ff}^{-1} Q_{ux,f}`` and clamped rows of ``K`` are zero. Without
   active bounds this is the plain ``k = -\tilde Q_{uu}^{-1} Q_u``,
   ``K = -\tilde Q_{uu}^{-1} Q_{ux}``. The value function uses the unregularized ``Q``:

   .. math::

       V_x = Q_x + K^\top Q_{uu} k + K^\top Q_u + Q_{ux}^\top k,\quad
       V_{xx} = Q_{xx} + K^\top Q_{uu} K + K^\top Q_{ux} + Q_{ux}^\top K,

   and the expected decrease of a step ``alpha`` is
   ``\Delta(\alpha) = -\alpha \sum_t k_t^\top Q_u
   - \tfrac{\alpha^2}{2} \sum_t k_t^\top Q_{uu} k_t``.
   If ``\tilde Q_{uu}`` (or its free block) is not positive definite the pass fails,
   ``mu`` is increased and the pass is repeated.
3. **Line search on the true nonlinear closed-loop rollout**, for
   ``alpha`` in ``geomspace(1, line_search_min_step, line_search_steps)``:

   .. math::

       u_t = \mathrm{clip}\big(\bar u_t + \alpha k_t + K_t (x_t - \bar x_t),\,
             \underline u, \overline u\big),\qquad x_{t+1} = f(x_t, u_t).

   Only ``step`` is called. A trial whose ``step`` raises a
   :class:`~bilevel.errors.BilevelError` (e.g. :class:`~bilevel.errors.SolverError`) or returns
   a non-finite state, or whose cost is non-finite, is rejected. A trial is accepted when the
   actual decrease ``J - J_new`` is positive and, if ``Delta(alpha) > 0``, at least
   ``line_search_armijo * Delta(alpha)``. Jacobians of the accepted trajectory are then
   computed (if they fail, the trial is rejected and the search goes on).
4. **Regularization** (Tassa 2012, "quadratic" schedule, factor ``r``)::

       increase: delta = max(r, delta * r);   mu = max(mu_min, mu * delta)
       decrease: delta = min(1 / r, delta / r); mu = max(mu_min, mu * delta)

   increase on a failed backward pass or a rejected line search, decrease on acceptance.
   Default ``r = 10`` (Tassa uses 1.6); with consecutive failures ``mu`` grows
   super-exponentially (x10, x100, x1000, ...). On the box-rotation task (20 degrees, kappa
   1e-3 -> 1e-5 -> 1e-7) r = 10 needed about half the lower-level solves of r = 1.6 (fewer
   fully rejected line searches); it is also the config table's default.
   Unlike Tassa, ``mu`` is floored at ``regularization_min`` instead of dropping to 0.

Stopping (per continuation stage; ``stop_reason``)
---------------------------------------------------
- ``"cost_tolerance"``: an accepted step with ``(J - J_new) / |J| < cost_tolerance``.
- ``"gradient_tolerance"``: the feedforward norm
  ``g = mean_t max_i |k_{t,i}| / (|u_{t,i}| + 1) < gradient_tolerance`` (checked, as in Tassa,
  only while ``mu <= max(1e-5, regularization_min)`` so that a step made short by
  regularization is not mistaken for convergence); no step is taken.
- ``"regularization_max"``: ``mu > regularization_max`` (after failed backward passes or a
  rejected line search).
- ``"max_iterations"``: the stage's iteration limit.

An *iteration* is one backward pass (with its regularization retries) plus one line search;
``cost_history`` gets the accepted cost after each.

Continuation
------------
A schedule of :class:`~bilevel.optimizers.base.ContinuationStage`. Stage ``s`` optimizes the
forward model ``dynamics`` (or ``dynamics.smoothed(friction_smoothing)`` if
``friction_smoothing > 0``) with Jacobians ``model.jacobians(x, u, kappa=stage.kappa)`` of
that same forward model, warm-started from the previous stage's controls. If the first
iteration of a stage accepts no step (and did not stop on the gradient test), the stage is
restarted from its warm start with ``kappa *= stall_kappa_factor``, up to ``stall_retries``
times (only when ``kappa > 0``); the last attempt runs normally. ``StageReport.kappa`` is the
kappa finally used and ``StageReport.retries`` the number of restarts (so the scheduled value
is ``kappa / stall_kappa_factor**retries``).

The result is a replay of the final controls through the exact ``dynamics`` (open loop).
"""

from __future__ import annotations

import inspect
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np
from scipy.linalg import cho_solve

from bilevel.errors import BilevelError, ConfigError, InvalidInputError, SolverError
from bilevel.optimizers.base import (
    ContinuationStage,
    Cost,
    OptimizerResult,
    StageReport,
)

__all__ = [
    "BackwardPass",
    "BoxQPResult",
    "ILQROptions",
    "Trial",
    "backward_pass",
    "box_qp",
    "closed_loop_rollout",
    "ilqr",
    "linearize",
    "quadratize",
    "rollout",
    "trajectory_cost",
]

#: ``mu`` above which the gradient stopping test is not trusted (Tassa's 1e-5).
GRADIENT_CHECK_MAX_REGULARIZATION = 1e-5

Progress = Callable[[int, int, float, float], None]


# --------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_real(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(
        v, (bool, np.bool_)
    )


def _bound_value(name: str, v: Any) -> float | tuple[float, ...]:
    if _is_real(v):
        if math.isnan(float(v)):
            raise InvalidInputError(name, "must not be NaN")
        return float(v)
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise InvalidInputError(name, f"must be a number or a 1-D array of numbers, got {v!r}") \
            from None
    if a.ndim != 1 or a.size == 0:
        raise InvalidInputError(name, f"must be a number or a non-empty 1-D array, got shape "
                                      f"{a.shape}")
    if np.any(np.isnan(a)):
        raise InvalidInputError(name, "must not contain NaN")
    return tuple(float(e) for e in a)


@dataclass(frozen=True)
class ILQROptions:
    """Settings of :func:`ilqr`; a config table ``[optimizer]`` maps onto them 1:1.

    Attributes
    ----------
    max_iterations : int, default 100
        Iteration limit per continuation stage (a stage's ``max_iterations`` overrides it).
    cost_tolerance : float, default 1e-6
        Stop when an accepted step decreases the cost by less than this fraction of it.
    gradient_tolerance : float, default 1e-6
        Stop when ``mean_t max_i |k_{t,i}| / (|u_{t,i}| + 1)`` is below this.
    regularization_init, regularization_min, regularization_max : float
        Levenberg-Marquardt ``mu`` on ``Q_uu``: start (1e-6), floor (1e-9), and the value
        above which the solve gives up (1e10).
    regularization_factor : float, default 10.0
        Tassa's ``delta_0`` of the quadratic schedule (see the module docstring; Tassa's own
        value is 1.6).
    line_search_steps : int, default 10
        Number of step lengths, ``geomspace(1, line_search_min_step, line_search_steps)``
        (1, 0.46, 0.22, 0.1, ..., 1e-3 by default, Tassa's).
    line_search_min_step : float, default 1e-3
        Smallest step length tried.
    line_search_armijo : float, default 1e-4
        Accept when ``J - J_new >= line_search_armijo * expected`` (and ``J_new < J``).
    control_lower, control_upper : float or sequence of float, default -50 / +50
        Box on every ``u_t`` (broadcast to ``nu``; +-inf allowed), enforced in the backward
        pass and clipped in every rollout.
    stall_retries : int, default 2
        Restarts of a continuation stage that accepts no step in its first iteration.
    stall_kappa_factor : float, default 10.0
        Factor applied to ``kappa`` at each such restart.
    """

    max_iterations: int = 100
    cost_tolerance: float = 1e-6
    gradient_tolerance: float = 1e-6
    regularization_init: float = 1e-6
    regularization_min: float = 1e-9
    regularization_max: float = 1e10
    regularization_factor: float = 10.0
    line_search_steps: int = 10
    line_search_min_step: float = 1e-3
    line_search_armijo: float = 1e-4
    control_lower: float | tuple[float, ...] = -50.0
    control_upper: float | tuple[float, ...] = 50.0
    stall_retries: int = 2
    stall_kappa_factor: float = 10.0

    def __post_init__(self) -> None:
        def positive_int(name: str, minimum: int) -> None:
            v = getattr(self, name)
            if not _is_int(v) or v < minimum:
                raise InvalidInputError(name, f"must be an integer >= {minimum}, got {v!r}")
            object.__setattr__(self, name, int(v))

        def real(name: str, ok: Callable[[float], bool], what: str) -> float:
            v = getattr(self, name)
            if not _is_real(v) or not math.isfinite(float(v)) or not ok(float(v)):
                raise InvalidInputError(name, f"must be {what}, got {v!r}")
            object.__setattr__(self, name, float(v))
            return float(v)

        positive_int("max_iterations", 1)
        positive_int("line_search_steps", 1)
        positive_int("stall_retries", 0)
        real("cost_tolerance", lambda v: v > 0, "a finite number > 0")
        real("gradient_tolerance", lambda v: v > 0, "a finite number > 0")
        mu_min = real("regularization_min", lambda v: v > 0, "a finite number > 0")
        mu_max = real("regularization_max", lambda v: v > mu_min,
                      f"a finite number > regularization_min ({mu_min:g})")
        real("regularization_init", lambda v: mu_min <= v <= mu_max,
             f"a finite number in [regularization_min, regularization_max] = "
             f"[{mu_min:g}, {mu_max:g}]")
        real("regularization_factor", lambda v: v > 1, "a finite number > 1")
        real("line_search_min_step", lambda v: 0 < v <= 1, "a number in (0, 1]")
        real("line_search_armijo", lambda v: 0 <= v < 1, "a number in [0, 1)")
        real("stall_kappa_factor", lambda v: v > 1, "a finite number > 1")
        lo = _bound_value("control_lower", self.control_lower)
        hi = _bound_value("control_upper", self.control_upper)
        object.__setattr__(self, "control_lower", lo)
        object.__setattr__(self, "control_upper", hi)
        la, ha = np.atleast_1d(lo), np.atleast_1d(hi)
        if la.size != ha.size and 1 not in (la.size, ha.size):
            raise InvalidInputError(
                "control_upper", f"has {ha.size} entries but control_lower has {la.size}"
            )
        if not np.all(la < ha):
            raise InvalidInputError(
                "control_upper", f"must be > control_lower elementwise, got lower={lo!r}, "
                                 f"upper={hi!r}"
            )
        if np.any(la == np.inf):
            raise InvalidInputError("control_lower", "must not be +inf")
        if np.any(ha == -np.inf):
            raise InvalidInputError("control_upper", "must not be -inf")

    @classmethod
    def from_mapping(
        cls, mapping: Mapping[str, Any], *, ignore: Sequence[str] = ()
    ) -> ILQROptions:
        """Build from a config table; unknown keys raise :class:`~bilevel.errors.ConfigError`.

        ``ignore`` lists keys of the table handled elsewhere (e.g. ``name``,
        ``kappa_schedule``), which are skipped.
        """
        if not isinstance(mapping, Mapping):
            raise ConfigError("optimizer", f"must be a table, got {type(mapping).__name__}")
        known = {f.name for f in fields(cls)}
        mapping = {k: v for k, v in mapping.items() if k not in set(ignore)}
        for key in mapping:
            if key not in known:
                raise ConfigError(
                    str(key), f"unknown iLQR option; known: {', '.join(sorted(known))}"
                )
        return cls(**dict(mapping))

    def replace(self, **changes: Any) -> ILQROptions:
        return replace(self, **changes)

    def control_bounds(self, nu: int) -> tuple[np.ndarray, np.ndarray]:
        """``(lower, upper)`` broadcast to ``(nu,)``."""
        out = []
        for name in ("control_lower", "control_upper"):
            a = np.atleast_1d(np.asarray(getattr(self, name), dtype=float))
            if a.size not in (1, nu):
                raise InvalidInputError(name, f"has {a.size} entries; must be 1 or nu={nu}")
            out.append(np.broadcast_to(a, (nu,)).copy())
        return out[0], out[1]

    def alphas(self) -> np.ndarray:
        """Line-search step lengths, largest first."""
        if self.line_search_steps == 1:
            return np.ones(1)
        return np.geomspace(1.0, self.line_search_min_step, self.line_search_steps)


def _coerce_options(options: Any) -> ILQROptions:
    if options is None:
        return ILQROptions()
    if isinstance(options, ILQROptions):
        return options
    if isinstance(options, Mapping):
        return ILQROptions.from_mapping(options)
    raise InvalidInputError(
        "options", f"must be ILQROptions, a mapping or None, got {type(options).__name__}"
    )


def _coerce_schedule(schedule: Any) -> list[ContinuationStage]:
    if schedule is None:
        return [ContinuationStage(kappa=0.0)]
    if isinstance(schedule, (ContinuationStage, Mapping)) or not isinstance(schedule, Sequence):
        raise InvalidInputError(
            "schedule", "must be a sequence of ContinuationStage (or mappings) or None"
        )
    if len(schedule) == 0:
        raise InvalidInputError("schedule", "must contain at least one stage")
    out = []
    for i, st in enumerate(schedule):
        name = f"schedule[{i}]"
        if isinstance(st, Mapping):
            unknown = set(st) - {"kappa", "friction_smoothing", "max_iterations"}
            if unknown:
                raise InvalidInputError(f"{name}.{sorted(unknown)[0]}", "unknown stage field")
            if "kappa" not in st:
                raise InvalidInputError(f"{name}.kappa", "is required")
            st = ContinuationStage(**st)
        if not isinstance(st, ContinuationStage):
            raise InvalidInputError(name, f"must be a ContinuationStage, got {type(st).__name__}")
        for attr in ("kappa", "friction_smoothing"):
            v = getattr(st, attr)
            if not _is_real(v) or not math.isfinite(float(v)) or float(v) < 0:
                raise InvalidInputError(
                    f"{name}.{attr}", f"must be a finite number >= 0, got {v!r}"
                )
        mi = st.max_iterations
        if mi is not None and (not _is_int(mi) or mi < 1):
            raise InvalidInputError(
                f"{name}.max_iterations", f"must be an integer >= 1, got {mi!r}"
            )
        out.append(
            ContinuationStage(
                kappa=float(st.kappa),
                friction_smoothing=float(st.friction_smoothing),
                max_iterations=None if mi is None else int(mi),
            )
        )
    return out


# --------------------------------------------------------------------------------------
# Pure building blocks
# --------------------------------------------------------------------------------------


def rollout(dynamics, x0: np.ndarray, us: np.ndarray) -> np.ndarray:
    """Open-loop rollout.

    Parameters
    ----------
    dynamics : Dynamics
    x0 : ndarray, (nx,)
    us : ndarray, (T, nu)

    Returns
    -------
    xs : ndarray, (T+1, nx)
        ``xs[0] = x0``, ``xs[t+1] = dynamics.step(xs[t], us[t])``. Exceptions from ``step``
        propagate; a non-finite state raises :class:`~bilevel.errors.SolverError`
        (status ``"nonfinite"``).
    """
    T = us.shape[0]
    xs = np.empty((T + 1, x0.size))
    xs[0] = x0
    step = _stepper(dynamics)
    for t in range(T):
        xs[t + 1] = _checked_step(step, xs[t], us[t], t)
        if not np.all(np.isfinite(xs[t + 1])):
            raise SolverError("nonfinite", f"step returned a non-finite state at t={t}")
    return xs


def _takes_time(fn) -> bool:
    """Does ``fn`` accept a ``t`` keyword (the time index, e.g. for per-step warm starts)?"""
    try:
        return "t" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def _stepper(dynamics) -> Callable[[np.ndarray, np.ndarray, int], Any]:
    """``step(x, u, t)`` for ``dynamics``: the time index is passed only to a ``step`` that
    takes ``t``; decided once per rollout, not per step."""
    takes = getattr(dynamics, "takes_time", None)
    if takes is None:
        takes = _takes_time(dynamics.step)
    if takes:
        return lambda x, u, t: dynamics.step(x, u, t=t)
    return lambda x, u, t: dynamics.step(x, u)


def _checked_step(step, x, u, t: int) -> np.ndarray:
    x_next = np.asarray(step(x, u, t), dtype=float)
    if x_next.shape != x.shape:
        raise InvalidInputError(
            "dynamics", f"step returned shape {x_next.shape}, expected {x.shape}"
        )
    return x_next


def trajectory_cost(cost: Cost, xs: np.ndarray, us: np.ndarray) -> float:
    """``J = sum_{t<T} cost.stage(x_t, u_t, t) + cost.terminal(x_T)``."""
    T = us.shape[0]
    return float(sum(cost.stage(xs[t], us[t], t) for t in range(T)) + cost.terminal(xs[T]))


def linearize(
    dynamics, xs: np.ndarray, us: np.ndarray, kappa: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians along a trajectory.

    Returns
    -------
    As : ndarray, (T, nx, nx)
    Bs : ndarray, (T, nx, nu)
        ``As[t], Bs[t] = dynamics.jacobians(xs[t], us[t], kappa=kappa)``. Raises
        :class:`~bilevel.errors.SolverError` (status ``"nonfinite"``) on non-finite output.
    """
    T, nu = us.shape
    nx = xs.shape[1]
    As = np.empty((T, nx, nx))
    Bs = np.empty((T, nx, nu))
    # last step first: a dynamics that caches its last solve has it for (x_{T-1}, u_{T-1})
    for t in range(T - 1, -1, -1):
        A, B = dynamics.jacobians(xs[t], us[t], kappa=kappa)
        A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
        if A.shape != (nx, nx) or B.shape != (nx, nu):
            raise InvalidInputError(
                "dynamics", f"jacobians returned shapes {A.shape}, {B.shape}; expected "
                            f"{(nx, nx)}, {(nx, nu)}"
            )
        As[t], Bs[t] = A, B
    if not (np.all(np.isfinite(As)) and np.all(np.isfinite(Bs))):
        raise SolverError("nonfinite", "jacobians returned non-finite values")
    return As, Bs


@dataclass
class CostDerivatives:
    """Stacked cost derivatives along a trajectory (Gauss-Newton Hessians).

    Shapes: ``lx`` (T+1, nx) (row T terminal), ``lxx`` (T+1, nx, nx), ``lu`` (T, nu),
    ``luu`` (T, nu, nu), ``lux`` (T, nu, nx).
    """

    lx: np.ndarray
    lu: np.ndarray
    lxx: np.ndarray
    luu: np.ndarray
    lux: np.ndarray


def quadratize(cost: Cost, xs: np.ndarray, us: np.ndarray) -> CostDerivatives:
    """Stack ``cost.stage_derivatives`` and ``cost.terminal_derivatives`` (see CostDerivatives).

    Raises :class:`~bilevel.errors.InvalidInputError` (field ``cost``) on a wrong shape and
    :class:`~bilevel.errors.SolverError` (``"nonfinite"``) on non-finite values.
    """
    T, nu = us.shape
    nx = xs.shape[1]
    d = CostDerivatives(
        lx=np.empty((T + 1, nx)), lu=np.empty((T, nu)), lxx=np.empty((T + 1, nx, nx)),
        luu=np.empty((T, nu, nu)), lux=np.empty((T, nu, nx)),
    )
    try:
        for t in range(T):
            s = cost.stage_derivatives(xs[t], us[t], t)
            d.lx[t], d.lu[t], d.lxx[t], d.luu[t], d.lux[t] = s.lx, s.lu, s.lxx, s.luu, s.lux
        d.lx[T], d.lxx[T] = cost.terminal_derivatives(xs[T])
    except ValueError as exc:
        if isinstance(exc, BilevelError):
            raise
        raise InvalidInputError("cost", f"derivatives have the wrong shape: {exc}") from None
    for a in (d.lx, d.lu, d.lxx, d.luu, d.lux):
        if not np.all(np.isfinite(a)):
            raise SolverError("nonfinite", "cost derivatives are not finite")
    return d


@dataclass
class BoxQPResult:
    """Result of :func:`box_qp`.

    ``x`` (n,) the solution; ``status`` one of ``"newton"`` (unconstrained optimum feasible),
    ``"small_gradient"``, ``"small_improvement"``, ``"no_descent"`` (Newton direction no longer
    a descent direction: converged to rounding), ``"all_clamped"``, ``"max_iterations"``,
    ``"line_search_failed"``, ``"not_pd"`` (free block of H not positive definite: failure);
    ``chol`` the lower Cholesky factor of ``H[free][:, free]`` (or None); ``free`` (n,) bool.
    """

    x: np.ndarray
    status: str
    chol: np.ndarray | None
    free: np.ndarray

    @property
    def ok(self) -> bool:
        return self.status != "not_pd"


def box_qp(
    H: np.ndarray,
    g: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    x0: np.ndarray | None = None,
    *,
    max_iterations: int = 100,
    min_gradient: float = 1e-8,
    min_relative_improvement: float = 1e-8,
    step_decrease: float = 0.6,
    min_step: float = 1e-22,
    armijo: float = 0.1,
) -> BoxQPResult:
    r"""Projected-Newton solution of ``min 1/2 x'Hx + g'x  s.t.  lower <= x <= upper``.

    Tassa, Mansard & Todorov (2014), Algorithm 1 (``boxQP.m``). At each iteration the
    *clamped* set is ``{i : x_i = lower_i, grad_i > 0} U {i : x_i = upper_i, grad_i < 0}``
    with ``grad = g + H x``; on the free set ``f`` a Newton step
    ``x_f <- -H_ff^{-1} (g + H x_c)_f`` is taken with an Armijo backtracking search on the
    projection ``clip(x + s d)``.

    Parameters
    ----------
    H : ndarray, (n, n)
        Symmetric; only its free block needs to be positive definite.
    g, lower, upper : ndarray, (n,)
        ``lower <= upper``, +-inf allowed.
    x0 : ndarray, (n,), optional
        Warm start (clipped into the box); default 0 clipped.

    Returns
    -------
    BoxQPResult
    """
    n = g.size
    x = np.clip(np.zeros(n) if x0 is None else np.asarray(x0, dtype=float), lower, upper)
    x = np.where(np.isfinite(x), x, 0.0)  # x0 may be nan/inf; clip keeps finite bounds
    x = np.clip(x, lower, upper)

    def value(z):
        return float(z @ g + 0.5 * z @ H @ z)

    val = value(x)
    old_val = np.inf
    chol: np.ndarray | None = None
    clamped_prev: np.ndarray | None = None
    free = np.ones(n, dtype=bool)
    status = "max_iterations"
    for it in range(max_iterations):
        if it > 0 and (old_val - val) < min_relative_improvement * abs(old_val):
            status = "small_improvement"
            break
        old_val = val
        grad = g + H @ x
        clamped = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
        free = ~clamped
        if clamped.all():
            status = "all_clamped"
            break
        if chol is None or clamped_prev is None or np.any(clamped != clamped_prev):
            try:
                chol = np.linalg.cholesky(H[np.ix_(free, free)])
            except np.linalg.LinAlgError:
                return BoxQPResult(x, "not_pd", None, free)
            clamped_prev = clamped
        if np.linalg.norm(grad[free]) < min_gradient:
            status = "small_gradient"
            break
        grad_clamped = g + H @ (x * clamped)
        search = np.zeros(n)
        search[free] = -cho_solve((chol, True), grad_clamped[free]) - x[free]
        sdotg = float(search @ grad)
        if sdotg >= 0:
            # With H_ff positive definite, sdotg = -grad_f' H_ff^{-1} grad_f, so this means
            # grad_f == 0 to rounding: converged (Tassa's code reports it as a failure).
            status = "no_descent"
            break
        step = 1.0
        xc = np.clip(x + step * search, lower, upper)
        vc = value(xc)
        failed = False
        while (vc - val) / (step * sdotg) < armijo:
            step *= step_decrease
            if step < min_step:
                failed = True
                break
            xc = np.clip(x + step * search, lower, upper)
            vc = value(xc)
        if failed:
            status = "line_search_failed"
            break
        x, val = xc, vc
    return BoxQPResult(x, status, chol, free)


@dataclass
class BackwardPass:
    """Result of :func:`backward_pass`.

    ``k`` (T, nu) feedforward, ``K`` (T, nu, nx) feedback, ``dV`` (2,) with the expected
    decrease ``Delta(alpha) = -(alpha dV[0] + alpha^2 dV[1])``, ``ok`` False when a
    regularized ``Q_uu`` (free block) was not positive definite at time ``failed_at``,
    ``gradient_norm`` = ``mean_t max_i |k_ti| / (|u_ti| + 1)``, ``clamped`` (T, nu) bool.
    """

    k: np.ndarray
    K: np.ndarray
    dV: np.ndarray
    ok: bool
    failed_at: int | None
    gradient_norm: float
    clamped: np.ndarray

    def expected_decrease(self, alpha: float) -> float:
        return float(-(alpha * self.dV[0] + alpha * alpha * self.dV[1]))


def backward_pass(
    As: np.ndarray,
    Bs: np.ndarray,
    d: CostDerivatives,
    us: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    mu: float,
    k_warm: np.ndarray | None = None,
) -> BackwardPass:
    """Gauss-Newton backward pass with control-space regularization and a box on u.

    Parameters
    ----------
    As : ndarray, (T, nx, nx)
    Bs : ndarray, (T, nx, nu)
    d : CostDerivatives
    us : ndarray, (T, nu)
        Nominal controls (inside the box).
    lower, upper : ndarray, (nu,)
    mu : float
        Levenberg-Marquardt term added to ``Q_uu``.
    k_warm : ndarray, (T, nu), optional
        Warm start of the box QPs (previous feedforward).

    Returns
    -------
    BackwardPass
        See the module docstring for the recursion.
    """
    T, nu = us.shape
    nx = As.shape[1]
    k = np.zeros((T, nu))
    K = np.zeros((T, nu, nx))
    clamped = np.zeros((T, nu), dtype=bool)
    dV = np.zeros(2)
    bounded = bool(np.any(np.isfinite(lower)) or np.any(np.isfinite(upper)))
    eye = np.eye(nu)
    Vx = d.lx[T].copy()
    Vxx = d.lxx[T].copy()

    def fail(t):
        return BackwardPass(k, K, dV, False, t, np.inf, clamped)

    for t in range(T - 1, -1, -1):
        A, B = As[t], Bs[t]
        VxxA = Vxx @ A
        Qx = d.lx[t] + A.T @ Vx
        Qu = d.lu[t] + B.T @ Vx
        Qxx = d.lxx[t] + A.T @ VxxA
        Quu = d.luu[t] + B.T @ Vxx @ B
        Qux = d.lux[t] + B.T @ VxxA
        Quu = 0.5 * (Quu + Quu.T)
        Quu_reg = Quu + mu * eye
        kt = Kt = None
        try:
            L = np.linalg.cholesky(Quu_reg)
        except np.linalg.LinAlgError:
            L = None
        if L is not None:
            sol = -cho_solve((L, True), np.column_stack([Qu, Qux]))
            kt, Kt = sol[:, 0], sol[:, 1:]
            if bounded:
                lo, hi = lower - us[t], upper - us[t]
                if not (np.all(kt >= lo) and np.all(kt <= hi)):
                    kt = Kt = None
        elif not bounded:
            return fail(t)
        if kt is None:
            lo, hi = lower - us[t], upper - us[t]
            res = box_qp(Quu_reg, Qu, lo, hi, None if k_warm is None else k_warm[t])
            if not res.ok:
                return fail(t)
            kt = res.x
            Kt = np.zeros((nu, nx))
            if res.free.any() and res.chol is not None:
                Kt[res.free] = -cho_solve((res.chol, True), Qux[res.free])
            clamped[t] = ~res.free
        k[t], K[t] = kt, Kt
        dV += (kt @ Qu, 0.5 * kt @ Quu @ kt)
        KtQuu = Kt.T @ Quu
        Vx = Qx + KtQuu @ kt + Kt.T @ Qu + Qux.T @ kt
        Vxx = Qxx + KtQuu @ Kt + Kt.T @ Qux + Qux.T @ Kt
        Vxx = 0.5 * (Vxx + Vxx.T)
    gnorm = float(np.mean(np.max(np.abs(k) / (np.abs(us) + 1.0), axis=1)))
    return BackwardPass(k, K, dV, True, None, gnorm, clamped)


@dataclass
class Trial:
    """One closed-loop line-search rollout. ``failure`` is None when it succeeded."""

    alpha: float
    xs: np.ndarray | None
    us: np.ndarray | None
    cost: float
    failure: str | None = None
    failed_at: int | None = None


def closed_loop_rollout(
    dynamics,
    cost: Cost,
    x0: np.ndarray,
    xs: np.ndarray,
    us: np.ndarray,
    k: np.ndarray,
    K: np.ndarray,
    alpha: float,
    lower: np.ndarray,
    upper: np.ndarray,
    reject_above: float = math.inf,
) -> Trial:
    """Rollout ``u_t = clip(u_bar_t + alpha k_t + K_t (x_t - x_bar_t))``, ``x_{t+1} = step``.

    Calls only ``dynamics.step``. A :class:`~bilevel.errors.BilevelError` from ``step``, a
    non-finite state or a non-finite cost gives a failed :class:`Trial` (never raises them).
    For a cost whose values are all >= 0, the partial cost only grows along the rollout: once
    it exceeds ``reject_above`` the trial cannot be accepted, and it stops there with cost
    ``inf`` and no failure (an early rejection, not a failed solve).
    """
    T, nu = us.shape
    xs_new = np.empty_like(xs)
    us_new = np.empty_like(us)
    xs_new[0] = x = x0
    J = 0.0
    step = _stepper(dynamics)
    for t in range(T):
        u = np.clip(us[t] + alpha * k[t] + K[t] @ (x - xs[t]), lower, upper)
        us_new[t] = u
        J += cost.stage(x, u, t)
        if J > reject_above:
            return Trial(alpha, None, None, math.inf, None, t)
        try:
            x = _checked_step(step, x, u, t)
        except InvalidInputError as exc:
            if exc.field == "dynamics":
                raise
            return Trial(alpha, None, None, np.inf, f"{type(exc).__name__}: {exc}", t)
        except BilevelError as exc:
            return Trial(alpha, None, None, np.inf, f"{type(exc).__name__}: {exc}", t)
        if not np.all(np.isfinite(x)):
            return Trial(alpha, None, None, np.inf, "non-finite state", t)
        xs_new[t + 1] = x
    J += cost.terminal(x)
    if not math.isfinite(J):
        return Trial(alpha, None, None, np.inf, "non-finite cost", T)
    return Trial(alpha, xs_new, us_new, float(J))


# --------------------------------------------------------------------------------------
# Orchestration
# --------------------------------------------------------------------------------------


class _Regularization:
    """Tassa's quadratic Levenberg-Marquardt schedule (floored at ``regularization_min``)."""

    def __init__(self, opts: ILQROptions):
        self.mu = opts.regularization_init
        self.delta = 1.0
        self.factor = opts.regularization_factor
        self.mu_min = opts.regularization_min
        self.mu_max = opts.regularization_max
        self.increases = 0

    def increase(self) -> None:
        self.delta = max(self.factor, self.delta * self.factor)
        self.mu = max(self.mu_min, self.mu * self.delta)
        self.increases += 1

    def decrease(self) -> None:
        self.delta = min(1.0 / self.factor, self.delta / self.factor)
        self.mu = max(self.mu_min, self.mu * self.delta)

    @property
    def exceeded(self) -> bool:
        return self.mu > self.mu_max


class _Counted:
    """Proxy that counts ``step`` and ``jacobians`` calls of one forward model."""

    def __init__(self, obj):
        self.obj = obj
        self.nx, self.nu = int(obj.nx), int(obj.nu)
        self.steps = 0
        self.jacobian_calls = 0
        self.takes_time = _takes_time(obj.step)

    def step(self, x, u, t=None):
        self.steps += 1
        if t is not None and self.takes_time:
            return self.obj.step(x, u, t=t)
        return self.obj.step(x, u)

    def jacobians(self, x, u, kappa=None):
        self.jacobian_calls += 1
        return self.obj.jacobians(x, u, kappa=kappa)


def _solve_count(obj) -> int | None:
    v = getattr(obj, "solve_count", None)
    return int(v) if _is_int(v) else None


class _SolveCounter:
    """Lower-level solves, measured per window in which only one model is called.

    Reading ``solve_count`` of a model only over the windows in which that model alone is
    called makes the total correct whether or not smoothed copies share the counter.
    """

    def __init__(self):
        self.total = 0

    def window(self, counted: _Counted):
        return (_solve_count(counted.obj), counted.steps)

    def close(self, counted: _Counted, start) -> None:
        before, steps_before = start
        after = _solve_count(counted.obj)
        if before is not None and after is not None:
            self.total += after - before
        else:
            self.total += counted.steps - steps_before


@dataclass
class _Run:
    """Mutable bookkeeping of one :func:`ilqr` call."""

    t0: float
    progress: Progress | None
    cost_history: list[float] = field(default_factory=list)
    log: list[dict[str, Any]] = field(default_factory=list)
    iterations: int = 0
    failed_trials: int = 0
    rejected_trials: int = 0
    backward_pass_failures: int = 0
    jacobian_failures: int = 0
    failures: list[str] = field(default_factory=list)

    def record(self, stage: int, iteration: int, cost: float, **entry: Any) -> None:
        self.iterations += 1
        self.cost_history.append(float(cost))
        elapsed = time.perf_counter() - self.t0
        self.log.append(dict(stage=stage, iteration=iteration, cost=float(cost),
                             elapsed_s=elapsed, **entry))
        if self.progress is not None:
            self.progress(stage, iteration, float(cost), elapsed)


@dataclass
class _StageOutcome:
    us: np.ndarray
    xs: np.ndarray
    cost: float
    iterations: int
    stop_reason: str
    stalled: bool
    initial_cost: float


def _run_stage(
    model: _Counted,
    cost: Cost,
    x0: np.ndarray,
    us: np.ndarray,
    kappa: float,
    max_iterations: int,
    opts: ILQROptions,
    lower: np.ndarray,
    upper: np.ndarray,
    run: _Run,
    stage_index: int,
    attempt: int,
    abort_on_stall: bool,
    xs_init: np.ndarray | None = None,
) -> _StageOutcome:
    alphas = opts.alphas()
    try:
        # xs_init: the rollout of ``us`` through this same model, when already known
        xs = rollout(model, x0, us) if xs_init is None else xs_init
    except BilevelError as exc:
        raise SolverError(
            getattr(exc, "status", "failed"),
            f"stage {stage_index}: the rollout of the warm-start controls failed: {exc}",
        ) from exc
    J = trajectory_cost(cost, xs, us)
    if not math.isfinite(J):
        raise SolverError("nonfinite", f"stage {stage_index}: initial cost is not finite")
    J_init = J
    As, Bs = linearize(model, xs, us, kappa)
    d = quadratize(cost, xs, us)
    reg = _Regularization(opts)
    k_warm: np.ndarray | None = None
    mu_check = max(GRADIENT_CHECK_MAX_REGULARIZATION, opts.regularization_min)
    stop = "max_iterations"
    it = 0
    for it in range(1, max_iterations + 1):
        bp_failures = 0
        while True:
            bp = backward_pass(As, Bs, d, us, lower, upper, reg.mu, k_warm)
            if bp.ok:
                break
            bp_failures += 1
            reg.increase()
            if reg.exceeded:
                break
        run.backward_pass_failures += bp_failures
        entry: dict[str, Any] = dict(
            attempt=attempt, kappa=kappa, backward_pass_failures=bp_failures,
            gradient_norm=bp.gradient_norm if bp.ok else None,
            clamped=int(bp.clamped.sum()) if bp.ok else None,
        )
        if not bp.ok:
            run.record(stage_index, it, J, accepted=False, alpha=None,
                       regularization=reg.mu, **entry)
            stop = "regularization_max"
            break
        k_warm = bp.k
        if bp.gradient_norm < opts.gradient_tolerance and reg.mu <= mu_check:
            run.record(stage_index, it, J, accepted=False, alpha=None,
                       regularization=reg.mu, **entry)
            stop = "gradient_tolerance"
            break
        accepted: Trial | None = None
        trials = failed = 0
        for alpha in alphas:
            trials += 1
            expected = bp.expected_decrease(alpha)
            bound = math.inf
            if getattr(cost, "nonnegative", False):
                # acceptance needs cost < J and, when a decrease is expected, the Armijo
                # margin; the small slack keeps the early rejection conservative
                bound = (J - opts.line_search_armijo * expected if expected > 0 else J)
                bound += 1e-9 * max(1.0, abs(J))
            trial = closed_loop_rollout(model, cost, x0, xs, us, bp.k, bp.K, alpha, lower,
                                        upper, reject_above=bound)
            if trial.failure is not None:
                failed += 1
                if len(run.failures) < 20:
                    run.failures.append(
                        f"stage {stage_index} it {it} alpha {alpha:.3g} t={trial.failed_at}: "
                        f"{trial.failure}"
                    )
                continue
            actual = J - trial.cost
            if not (actual > 0 and (expected <= 0 or actual >= opts.line_search_armijo * expected)):
                continue
            try:
                As_new, Bs_new = linearize(model, trial.xs, trial.us, kappa)
                d_new = quadratize(cost, trial.xs, trial.us)
            except BilevelError as exc:
                if isinstance(exc, InvalidInputError) and exc.field in ("dynamics", "cost"):
                    raise
                run.jacobian_failures += 1
                if len(run.failures) < 20:
                    run.failures.append(f"stage {stage_index} it {it} alpha {alpha:.3g}: "
                                        f"derivatives failed: {exc}")
                continue
            accepted = trial
            break
        run.failed_trials += failed
        run.rejected_trials += trials - (accepted is not None)
        if accepted is not None:
            J_old = J
            xs, us, J = accepted.xs, accepted.us, accepted.cost
            As, Bs, d = As_new, Bs_new, d_new
            reg.decrease()
            run.record(stage_index, it, J, accepted=True, alpha=accepted.alpha,
                       regularization=reg.mu, trials=trials, failed_trials=failed,
                       expected_decrease=bp.expected_decrease(accepted.alpha),
                       actual_decrease=J_old - J, **entry)
            if (J_old - J) < opts.cost_tolerance * max(abs(J_old), np.finfo(float).tiny):
                stop = "cost_tolerance"
                break
        else:
            reg.increase()
            run.record(stage_index, it, J, accepted=False, alpha=None, regularization=reg.mu,
                       trials=trials, failed_trials=failed, **entry)
            if it == 1 and abort_on_stall:
                return _StageOutcome(us, xs, J, it, "stalled", True, J_init)
            if reg.exceeded:
                stop = "regularization_max"
                break
    else:
        stop = "max_iterations"
    stalled = stop == "regularization_max" and it == 1
    if stalled and abort_on_stall:
        return _StageOutcome(us, xs, J, it, "stalled", True, J_init)
    return _StageOutcome(us, xs, J, it, stop, False, J_init)


def _replay(exact: _Counted, dynamics, x0: np.ndarray, us: np.ndarray):
    """Open-loop replay through the exact model, with ``contact_forces`` right after each
    ``step`` on the same ``(x_t, u_t)`` (so a dynamics that caches its last solve reuses it).
    """
    T = us.shape[0]
    get_forces = getattr(dynamics, "contact_forces", None)
    get_forces = get_forces if callable(get_forces) else None
    xs = np.empty((T + 1, x0.size))
    xs[0] = x0
    fs = []
    step = _stepper(exact)
    try:
        for t in range(T):
            xs[t + 1] = _checked_step(step, xs[t], us[t], t)
            if not np.all(np.isfinite(xs[t + 1])):
                raise SolverError("nonfinite", f"step returned a non-finite state at t={t}")
            if get_forces is not None:
                fs.append(np.asarray(get_forces(xs[t], us[t]), dtype=float))
    except BilevelError as exc:
        if isinstance(exc, InvalidInputError) and exc.field == "dynamics":
            raise
        raise SolverError(
            getattr(exc, "status", "failed"),
            f"the replay of the final controls through the exact model failed: {exc}",
        ) from exc
    forces = None
    if get_forces is not None:
        forces = np.stack(fs)
        if forces.ndim == 2 and forces.shape[1] % 2 == 0:  # (T, 2 n_points) -> (T, n_points, 2)
            forces = forces.reshape(T, -1, 2)
    return xs, forces


def _check_inputs(dynamics, cost, x0, u_init) -> tuple[int, int, np.ndarray, np.ndarray]:
    for attr in ("nx", "nu", "step", "jacobians"):
        if not hasattr(dynamics, attr):
            raise InvalidInputError("dynamics", f"{type(dynamics).__name__} has no {attr!r}")
    nx, nu = dynamics.nx, dynamics.nu
    if not (_is_int(nx) and _is_int(nu) and nx >= 1 and nu >= 1):
        raise InvalidInputError("dynamics", f"nx and nu must be integers >= 1, got {nx!r}, {nu!r}")
    if not isinstance(cost, Cost):
        raise InvalidInputError(
            "cost", f"{type(cost).__name__} does not implement the Cost protocol"
        )
    try:
        x0 = np.array(x0, dtype=float)
        us = np.array(u_init, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError("x0", f"x0 and u_init must be numeric arrays ({exc})") from None
    if x0.shape != (nx,) or not np.all(np.isfinite(x0)):
        raise InvalidInputError("x0", f"must be a finite array of shape ({nx},), got {x0.shape}")
    if us.ndim != 2 or us.shape[1] != nu or us.shape[0] < 1 or not np.all(np.isfinite(us)):
        raise InvalidInputError(
            "u_init", f"must be a finite array of shape (T, {nu}) with T >= 1, got {us.shape}"
        )
    return int(nx), int(nu), x0, us


def ilqr(
    dynamics,
    cost: Cost,
    x0,
    u_init,
    *,
    schedule: Sequence[ContinuationStage] | None = None,
    options: ILQROptions | Mapping[str, Any] | None = None,
    progress: Progress | None = None,
) -> OptimizerResult:
    """Optimize the controls of ``dynamics`` for ``cost`` from ``x0`` and ``u_init``.

    Parameters
    ----------
    dynamics : Dynamics
        ``nx``, ``nu``, ``step(x, u) -> (nx,)``, ``jacobians(x, u, kappa=None) -> (A, B)``;
        optional ``smoothed(eps)`` (needed by stages with ``friction_smoothing > 0``),
        ``contact_forces(x, u) -> (n_points, 2)`` and an integer ``solve_count``.
    cost : Cost
    x0 : array_like, (nx,)
    u_init : array_like, (T, nu)
        Initial controls, clipped into the control box (``info["u_init_clipped"]``).
    schedule : sequence of ContinuationStage (or mappings with its fields), optional
        Default: one exact stage, ``kappa = 0``.
    options : ILQROptions or mapping, optional
    progress : callable, optional
        ``progress(stage_index, iteration, cost, elapsed_s)`` after every iteration.

    Returns
    -------
    OptimizerResult
        ``states``, ``cost`` and ``contact_forces`` from an open-loop replay of ``controls``
        through ``dynamics`` itself; ``cost_history`` the accepted cost after every iteration
        (of the stage's forward model); ``lower_level_solves`` from ``solve_count`` deltas
        (else ``step`` calls); ``converged`` when the last stage stopped on a tolerance.
        ``info`` holds ``log`` (one dict per iteration), ``initial_cost`` (exact model),
        trial and failure counts, ``final_stage_cost`` and the options used.

    Raises
    ------
    InvalidInputError
        Bad options, schedule, shapes, or ``friction_smoothing > 0`` without ``smoothed``.
    SolverError
        When the rollout of a stage's warm-start controls (or the final replay) fails:
        there is no accepted trajectory to fall back on.
    """
    t0 = time.perf_counter()
    opts = _coerce_options(options)
    stages = _coerce_schedule(schedule)
    nx, nu, x0, us = _check_inputs(dynamics, cost, x0, u_init)
    lower, upper = opts.control_bounds(nu)
    clipped = np.clip(us, lower, upper)
    u_init_clipped = bool(np.any(clipped != us))
    us = clipped
    if any(st.friction_smoothing > 0 for st in stages) and not callable(
        getattr(dynamics, "smoothed", None)
    ):
        raise InvalidInputError(
            "schedule",
            f"a stage has friction_smoothing > 0 but {type(dynamics).__name__} has no "
            "smoothed(friction_smoothing) method; use friction_smoothing = 0 (kappa only)",
        )

    exact = _Counted(dynamics)
    models: dict[float, _Counted] = {0.0: exact}
    solves = _SolveCounter()
    run = _Run(t0=t0, progress=progress)
    reports: list[StageReport] = []
    stage_info: list[dict[str, Any]] = []
    initial_cost: float | None = None
    outcome: _StageOutcome | None = None
    prev_model: _Counted | None = None

    for si, st in enumerate(stages):
        eps = st.friction_smoothing
        if eps not in models:
            smoothed = dynamics.smoothed(eps)
            for attr in ("step", "jacobians"):
                if not callable(getattr(smoothed, attr, None)):
                    raise InvalidInputError(
                        "dynamics", f"smoothed({eps:g}) returned an object without {attr}()"
                    )
            models[eps] = _Counted(smoothed)
        model = models[eps]
        max_it = st.max_iterations if st.max_iterations is not None else opts.max_iterations
        kappa = st.kappa
        retries = 0
        iterations = 0
        # the previous stage's final trajectory is this stage's start if the model is the same
        xs_start = outcome.xs if outcome is not None and model is prev_model else None
        window = solves.window(model)
        try:
            while True:
                can_retry = retries < opts.stall_retries and kappa > 0
                outcome = _run_stage(model, cost, x0, us, kappa, max_it, opts, lower, upper,
                                     run, si, retries, can_retry, xs_start)
                iterations += outcome.iterations
                if initial_cost is None:
                    initial_cost = outcome.initial_cost
                if not outcome.stalled:
                    break
                retries += 1
                kappa *= opts.stall_kappa_factor
                xs_start = outcome.xs  # nothing was accepted: still the rollout of ``us``
        finally:
            solves.close(model, window)
        prev_model = model
        us = outcome.us
        reports.append(StageReport(kappa=kappa, friction_smoothing=eps, iterations=iterations,
                                   cost=outcome.cost, stop_reason=outcome.stop_reason,
                                   retries=retries))
        stage_info.append(dict(scheduled_kappa=st.kappa, kappa=kappa, friction_smoothing=eps,
                               initial_cost=outcome.initial_cost, cost=outcome.cost,
                               iterations=iterations, retries=retries,
                               stop_reason=outcome.stop_reason))

    assert outcome is not None
    window = solves.window(exact)
    try:
        xs, forces = _replay(exact, dynamics, x0, us)
        J = trajectory_cost(cost, xs, us)
    finally:
        solves.close(exact, window)

    if stages[0].friction_smoothing == 0.0 and initial_cost is not None:
        exact_initial = initial_cost
    else:
        exact_initial = None
    stop_reason = reports[-1].stop_reason
    info: dict[str, Any] = dict(
        log=run.log,
        stages=stage_info,
        initial_cost=exact_initial,
        first_stage_initial_cost=initial_cost,
        final_stage_cost=outcome.cost,
        step_calls=sum(m.steps for m in models.values()),
        jacobian_calls=sum(m.jacobian_calls for m in models.values()),
        rejected_trials=run.rejected_trials,
        failed_trials=run.failed_trials,
        trial_failures=run.failures,
        backward_pass_failures=run.backward_pass_failures,
        jacobian_failures=run.jacobian_failures,
        u_init_clipped=u_init_clipped,
        options=asdict(opts),
    )
    return OptimizerResult(
        states=xs,
        controls=us.copy(),
        cost=J,
        cost_history=run.cost_history,
        stages=reports,
        iterations=run.iterations,
        lower_level_solves=int(solves.total),
        wall_time_s=time.perf_counter() - t0,
        stop_reason=stop_reason,
        converged=stop_reason in ("cost_tolerance", "gradient_tolerance"),
        contact_forces=forces,
        info=info,
    )
