"""Interfaces between the upper-level optimizer, the dynamics and the cost.

The optimizer sees only these protocols: nothing about cones, solvers or contact.

Shapes: ``x`` is (nx,), ``u`` is (nu,), a trajectory of states is (T+1, nx) and of
controls (T, nu). Time index ``t`` runs over 0..T-1 for stages; the terminal cost is at T.
"""

from __future__ import annotations

import functools
import inspect
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Dynamics(Protocol):
    """Discrete dynamics ``x_{t+1} = f(x_t, u_t, t)`` with Jacobians (docs/architecture.md).

    The optimizer always passes the time index ``t`` (0..T-1), positionally. ``step``
    raises :class:`bilevel.errors.SolverError` when the lower level fails; the optimizer
    treats that (and any non-finite output) as a rejected line-search trial. An optional
    integer ``solve_count`` (lower-level solves so far) is what the optimizer reports as
    ``lower_level_solves``; without it every ``step`` call counts as one.
    """

    nx: int
    nu: int

    def step(self, x: np.ndarray, u: np.ndarray, t: int | None) -> np.ndarray: ...

    def jacobians(
        self, x: np.ndarray, u: np.ndarray, t: int | None, kappa: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)`` with ``A = df/dx`` (nx, nx) and ``B = df/du`` (nx, nu)."""
        ...


@dataclass(frozen=True)
class StageDerivatives:
    """Gradient and Gauss-Newton Hessian blocks of a stage cost ``l(x, u, t)``."""

    lx: np.ndarray  # (nx,)
    lu: np.ndarray  # (nu,)
    lxx: np.ndarray  # (nx, nx)
    luu: np.ndarray  # (nu, nu)
    lux: np.ndarray  # (nu, nx)


@runtime_checkable
class Cost(Protocol):
    """Trajectory cost ``sum_t l(x_t, u_t, t) + l_T(x_T)``.

    Optional, for speed: ``stage_batch(xs, us, start=0) -> (T,)`` and
    ``stage_derivatives_batch(xs, us, start=0) -> StageDerivatives`` with a leading time
    axis on every field, for the stage states ``xs`` (T, nx) and controls ``us`` (T, nu) of
    ``t = start..start+T-1`` (see :func:`stage_derivatives_batch`, which falls back to
    per-step calls; a batch method without the ``start`` keyword is used for ``start = 0``
    only). An optional ``nonnegative = True`` promises every value is >= 0 (early rejection
    of rollouts).
    """

    def stage(self, x: np.ndarray, u: np.ndarray, t: int) -> float: ...

    def stage_derivatives(self, x: np.ndarray, u: np.ndarray, t: int) -> StageDerivatives: ...

    def terminal(self, x: np.ndarray) -> float: ...

    def terminal_derivatives(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(lx, lxx)`` of the terminal cost."""
        ...


@dataclass(frozen=True)
class ContinuationStage:
    """One stage of a continuation schedule.

    ``kappa`` is the complementarity at which Jacobians are taken (0 = exact).
    ``dynamics`` is the stage's forward model (e.g. a smoothed copy of the problem's
    dynamics, built by the caller); ``None`` means the problem's own dynamics. Its
    Jacobians are those of the same forward model. ``max_iterations`` overrides the
    optimizer's limit for this stage; ``label`` (free text, e.g. ``"eps=1e-3"``) is copied
    into the stage's report.
    """

    kappa: float
    dynamics: Dynamics | None = None
    max_iterations: int | None = None
    label: str | None = None


@dataclass
class StageReport:
    """How one continuation stage ended. ``kappa`` is the value finally used (after
    ``retries`` stall restarts, each multiplying it by ``stall_kappa_factor``)."""

    kappa: float
    iterations: int
    cost: float
    stop_reason: str
    retries: int = 0
    label: str | None = None


@dataclass
class OptimizerResult:
    """What an upper-level solve returns.

    Every number here comes from replaying ``controls`` through the exact model (the
    dynamics passed in, not a stage's own forward model).
    """

    states: np.ndarray  # (T+1, nx)
    controls: np.ndarray  # (T, nu)
    cost: float
    cost_history: list[float]  # accepted cost after every iteration, all stages
    stages: list[StageReport]
    iterations: int
    lower_level_solves: int
    wall_time_s: float
    stop_reason: str
    converged: bool
    info: dict[str, Any] = field(default_factory=dict)


_DERIV_FIELDS = ("lx", "lu", "lxx", "luu", "lux")


_TAKES_START: dict[Any, bool] = {}


def _batch_method(cost: Cost, name: str, start: int) -> Any:
    """``cost.<name>`` if it can evaluate the rows ``start..``: any batch method for
    ``start = 0``, else only one that takes the ``start`` keyword (checked once per type)."""
    batch = getattr(cost, name, None)
    if not callable(batch):
        return None
    if start == 0:
        return batch
    key = (type(cost), name)
    if key not in _TAKES_START:
        try:
            _TAKES_START[key] = "start" in inspect.signature(batch).parameters
        except (TypeError, ValueError):  # no signature to read (a builtin, a C extension)
            _TAKES_START[key] = False
    return functools.partial(batch, start=start) if _TAKES_START[key] else None


def stage_batch(cost: Cost, xs: np.ndarray, us: np.ndarray, start: int = 0) -> np.ndarray:
    """(T,) stage values ``cost.stage(xs[s], us[s], start + s)``, batched when the cost can."""
    batch = _batch_method(cost, "stage_batch", start)
    if batch is not None:
        return np.asarray(batch(xs, us), dtype=float)
    return np.array([cost.stage(xs[s], us[s], start + s) for s in range(us.shape[0])],
                    dtype=float)


def stage_derivatives_batch(cost: Cost, xs: np.ndarray, us: np.ndarray,
                            start: int = 0) -> StageDerivatives:
    """Stacked ``cost.stage_derivatives(xs[s], us[s], start + s)`` for ``s < T`` (module
    docstring): the cost's own ``stage_derivatives_batch`` if it has one, else step by step."""
    batch = _batch_method(cost, "stage_derivatives_batch", start)
    if batch is not None:
        return batch(xs, us)
    T, nx = xs.shape
    nu = us.shape[1]
    out = {"lx": np.empty((T, nx)), "lu": np.empty((T, nu)), "lxx": np.empty((T, nx, nx)),
           "luu": np.empty((T, nu, nu)), "lux": np.empty((T, nu, nx))}
    for s in range(T):
        d = cost.stage_derivatives(xs[s], us[s], start + s)
        for k in _DERIV_FIELDS:
            out[k][s] = getattr(d, k)
    return StageDerivatives(**out)
