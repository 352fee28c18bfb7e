"""Interfaces between the upper-level optimizer, the dynamics and the cost.

The optimizer sees only these protocols: nothing about cones, solvers or contact.

Shapes: ``x`` is (nx,), ``u`` is (nu,), a trajectory of states is (T+1, nx) and of
controls (T, nu). Time index ``t`` runs over 0..T-1 for stages; the terminal cost is at T.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Dynamics(Protocol):
    """Discrete dynamics ``x_{t+1} = f(x_t, u_t)`` with Jacobians.

    ``step`` raises :class:`bilevel.errors.SolverError` when the lower level fails; the
    optimizer treats that (and any non-finite output) as a rejected line-search trial.
    """

    nx: int
    nu: int

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...

    def jacobians(
        self, x: np.ndarray, u: np.ndarray, kappa: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)`` with ``A = df/dx`` (nx, nx) and ``B = df/du`` (nx, nu)."""
        ...


class SmoothableDynamics(Dynamics, Protocol):
    """Dynamics that can return a copy whose forward model is smoothed (continuation)."""

    def smoothed(self, friction_smoothing: float) -> Dynamics: ...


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
    """Trajectory cost ``sum_t l(x_t, u_t, t) + l_T(x_T)``."""

    def stage(self, x: np.ndarray, u: np.ndarray, t: int) -> float: ...

    def stage_derivatives(self, x: np.ndarray, u: np.ndarray, t: int) -> StageDerivatives: ...

    def terminal(self, x: np.ndarray) -> float: ...

    def terminal_derivatives(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(lx, lxx)`` of the terminal cost."""
        ...


@dataclass(frozen=True)
class ContinuationStage:
    """One stage of the smoothing continuation.

    ``kappa`` is the complementarity at which Jacobians are taken (0 = exact);
    ``friction_smoothing`` > 0 asks the dynamics for a smoothed forward model
    (``Dynamics.smoothed``); 0 uses the exact forward model.
    """

    kappa: float
    friction_smoothing: float = 0.0
    max_iterations: int | None = None


@dataclass
class StageReport:
    kappa: float
    friction_smoothing: float
    iterations: int
    cost: float
    stop_reason: str
    retries: int = 0


@dataclass
class OptimizerResult:
    """What an upper-level solve returns.

    Every number here comes from replaying ``controls`` through the exact model (the
    dynamics passed in, not a smoothed copy).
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
    contact_forces: np.ndarray | None = None  # (T, n_points, 2) normal, tangential [N]
    info: dict[str, Any] = field(default_factory=dict)
