r"""Per-run metrics of the box-rotation study (formulation section 5).

For states ``x_0..x_T`` (yaw first, then the pusher points), controls ``u_0..u_{T-1}``
and per-point contact forces ``f_t`` (N, 2) (normal, tangential):

- ``control_effort`` :math:`= \sum_t u_t^\top u_t` [N^2] and
  ``weighted_control_effort`` :math:`= \sum_t u_t^\top R u_t`;
- ``travel_distance``: path length of the pusher centre (mean of the points) [m];
- ``goal_reached_step``: first ``t`` with :math:`|\theta_t - \theta_{goal}| < 0.5°`
  (-1 if never);
- ``zero_force_steps``: steps before the goal is reached (all steps if never) whose total
  normal force is below 1e-3 N;
- ``mode_switches``: changes of any point's contact mode between consecutive steps, the
  mode being ``separated`` (normal force < 1e-3 N), ``sticking`` or ``sliding``
  (:math:`|f_t| \ge (1 - 10^{-6})\,\mu_p f_n`);
- ``final_error_deg`` :math:`= \theta_T - \theta_{goal}` in degrees.
"""

from __future__ import annotations

import numpy as np

GOAL_TOLERANCE_DEG = 0.5
ZERO_FORCE_N = 1e-3
SEPARATED, STICKING, SLIDING = 0, 1, 2


def pusher_centres(states: np.ndarray, n_points: int) -> np.ndarray:
    """(T+1, 2) mean position of the pusher points."""
    pts = states[:, 1 : 1 + 2 * n_points].reshape(len(states), n_points, 2)
    return pts.mean(axis=1)


def cumulative_travel(states: np.ndarray, n_points: int) -> np.ndarray:
    """(T+1,) path length of the pusher centre up to each step [m]."""
    steps = np.linalg.norm(np.diff(pusher_centres(states, n_points), axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def goal_reached_step(yaw: np.ndarray, goal: float, tol_deg: float = GOAL_TOLERANCE_DEG) -> int:
    """First index with ``|yaw - goal| < tol`` (radians in, degrees tolerance), -1 if never."""
    hit = np.flatnonzero(np.abs(yaw - goal) < np.radians(tol_deg))
    return int(hit[0]) if hit.size else -1


def contact_modes(forces: np.ndarray, mu: float) -> np.ndarray:
    """(T, N) mode per step and point: 0 separated, 1 sticking, 2 sliding."""
    normal, tangential = forces[..., 0], np.abs(forces[..., 1])
    modes = np.where(tangential >= (1 - 1e-6) * mu * normal, SLIDING, STICKING)
    return np.where(normal < ZERO_FORCE_N, SEPARATED, modes)


def run_metrics(
    states: np.ndarray,
    controls: np.ndarray,
    forces: np.ndarray,
    *,
    goal: float,
    n_points: int,
    mu_pusher: float,
    control_weight: float,
) -> dict[str, float | int]:
    """The metric row of one run (see the module docstring). ``goal`` in radians."""
    yaw = states[:, 0]
    reached = goal_reached_step(yaw, goal)
    horizon = len(controls)
    before = reached if reached >= 0 else horizon
    total_normal = forces[..., 0].sum(axis=1)
    modes = contact_modes(forces, mu_pusher)
    return {
        "final_error_deg": float(np.degrees(yaw[-1] - goal)),
        "control_effort": float(np.sum(controls * controls)),
        "weighted_control_effort": float(control_weight * np.sum(controls * controls)),
        "travel_distance": float(cumulative_travel(states, n_points)[-1]),
        "goal_reached_step": reached,
        "zero_force_steps": int(np.sum(total_normal[:before] < ZERO_FORCE_N)),
        "mode_switches": int(np.sum(modes[1:] != modes[:-1])),
    }
