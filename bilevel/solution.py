"""The result of a lower-level solve, whichever backend produced it."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np


class Status(str, Enum):
    """Solve status, normalised across backends."""

    SOLVED = "solved"
    INACCURATE = "inaccurate"  # the backend stopped early or refinement missed tolerance
    PRIMAL_INFEASIBLE = "primal_infeasible"
    DUAL_INFEASIBLE = "dual_infeasible"  # the primal is unbounded
    MAX_ITERATIONS = "max_iterations"
    MAX_TIME = "max_time"
    NUMERICAL_ERROR = "numerical_error"

    def __str__(self) -> str:
        return self.value


@dataclass
class Solution:
    """Primal ``x``, dual ``z`` and slack ``s`` of ``min 1/2 x'Px + q'x, Ax + s = b, s in K``.

    ``x, z, s`` are finite arrays always; they are the optimal point only when ``solved``
    (for infeasible/unbounded statuses they hold the backend's certificate, or zeros).

    Attributes
    ----------
    status : Status
    solved : bool
        ``status == Status.SOLVED``: the refined point meets the KKT tolerance.
    kkt_residual : float
        Relative KKT residual of the returned point (see
        :func:`bilevel.sensitivity.kkt_residual`); ``inf`` when not solved.
    iterations : int
        Backend iterations (refinement Newton steps are in ``refine_steps``).
    timings : dict
        Seconds: ``setup``, ``solve`` (backend), ``refine``, ``total``.
    """

    x: np.ndarray
    z: np.ndarray
    s: np.ndarray
    status: Status
    solver: str
    iterations: int = 0
    objective: float = float("inf")
    kkt_residual: float = float("inf")
    refine_steps: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    backend_status: str = ""

    @property
    def solved(self) -> bool:
        return self.status is Status.SOLVED

    def __repr__(self) -> str:
        return (
            f"Solution(status={self.status.value}, solver={self.solver!r}, "
            f"iterations={self.iterations}, kkt_residual={self.kkt_residual:.2e})"
        )
