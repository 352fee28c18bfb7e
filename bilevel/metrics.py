r"""Per-run metrics of the pushing studies (formulation section 5).

For states ``x_0..x_T`` (where the yaw and the pusher points are comes from the task's
:class:`~bilevel.tasks.StateLayout`), controls ``u_0..u_{T-1}``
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
- ``final_error_deg`` :math:`= \theta_T - \theta_{goal}` in degrees;
- the contact-relaxation artefact (:func:`relaxation_artefact`): ``artefact_impulse``
  [N s], ``artefact_impulse_fraction`` and ``max_relaxation_gap`` [m].
"""

from __future__ import annotations

import numpy as np

from bilevel.errors import InvalidInputError
from bilevel.tasks.base import StateLayout

GOAL_TOLERANCE_DEG = 0.5
#: a pose goal (planar pushing) is reached within these
POSE_TOLERANCE_MM, POSE_TOLERANCE_DEG = 2.0, 1.0
ZERO_FORCE_N = 1e-3
#: A point separates from the face when the gap opens faster than this [m/s]. On the
#: default study's plans every step with a normal impulse separates either at most 1e-9
#: (sticking, or Coulomb sliding) or more than 1e-6 m/s (Anitescu sliding), so any value in
#: between counts the same steps.
SEPARATION_SPEED = 1e-7
SEPARATED, STICKING, SLIDING = 0, 1, 2


def cumulative_travel(path: np.ndarray) -> np.ndarray:
    """Cumulative path length along a polyline.

    Parameters
    ----------
    path : ndarray, shape (K, d)
        Positions at K instants (K >= 1), e.g. the pusher centre in m.

    Returns
    -------
    ndarray, shape (K,)
        ``out[k] = sum_{j < k} |path[j+1] - path[j]|``; ``out[0] = 0``.

    Raises
    ------
    InvalidInputError
        If ``path`` is not a finite 2-D array with at least one row.
    """
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] < 1:
        raise InvalidInputError("path", f"must have shape (K, d) with K >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InvalidInputError("path", "contains NaN or infinite values")
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def goal_reached_step(yaw_rad: np.ndarray, goal_deg: float,
                      tol_deg: float = GOAL_TOLERANCE_DEG) -> int:
    """First state index at which the yaw is within ``tol_deg`` of the goal.

    Parameters
    ----------
    yaw_rad : ndarray, shape (K,)
        Box yaw at every state, in radians.
    goal_deg : float
        Goal yaw in degrees.
    tol_deg : float, optional
        Strict tolerance: reached when ``|yaw - goal| < tol_deg`` (degrees).

    Returns
    -------
    int
        The first index ``k`` that satisfies the tolerance, or ``-1`` if none does. The
        goal is "first reached" there even if the yaw leaves the band afterwards.
    """
    err = np.abs(np.degrees(np.asarray(yaw_rad, dtype=np.float64)) - float(goal_deg))
    hit = np.flatnonzero(err < tol_deg)
    return int(hit[0]) if hit.size else -1


def pusher_centre(states: np.ndarray, n_points: int, start: int = 1) -> np.ndarray:
    """Pusher centre (mean of the N points) at every state.

    Parameters
    ----------
    states : ndarray, shape (K, nx)
        States whose columns ``start .. start + 2N`` are ``x_1, y_1, ..., x_N, y_N``
        (the box-rotation layout ``[theta, x_1, y_1, ...]`` has ``start = 1``).
    n_points : int
        Number of pusher points N.
    start : int
        Column of ``x_1`` (a task's ``layout.pusher[0]``).

    Returns
    -------
    ndarray, shape (K, 2)
    """
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] < start + 2 * n_points:
        raise InvalidInputError("states", f"shape {s.shape} holds fewer than {start} + 2N = "
                                f"{start + 2 * n_points} columns")
    return s[:, start : start + 2 * n_points].reshape(len(s), n_points, 2).mean(axis=1)


def contact_modes(forces: np.ndarray, mu: float) -> np.ndarray:
    """(T, N) mode per step and point: 0 separated, 1 sticking, 2 sliding."""
    normal, tangential = forces[..., 0], np.abs(forces[..., 1])
    modes = np.where(tangential >= (1 - 1e-6) * mu * normal, SLIDING, STICKING)
    return np.where(normal < ZERO_FORCE_N, SEPARATED, modes)


def relaxation_artefact(forces: np.ndarray, normal_velocity: np.ndarray, gap: np.ndarray,
                        h: float, tol: float = SEPARATION_SPEED) -> dict[str, float]:
    r"""How much of a plan's contact relies on Anitescu's relaxed cone.

    In the relaxed cone a point that slides along the face at zero gap separates at
    :math:`\mu_p |v_t|` while it delivers a normal impulse; a real contact delivers a
    normal impulse only while the gap stays closed. Per step ``t`` and point ``i`` with
    normal impulse :math:`\lambda_{ti} = h f_{n,ti}`, gap :math:`\phi_{ti}` at the start of
    the step and normal velocity :math:`w_{ti} = J_n v`, the point separates at
    :math:`s_{ti} = \phi_{ti}/h + w_{ti}`, the rate at which the (linearized) gap at the end
    of the step opens (a point that only backs out of a penetration, ``w = -phi/h``, does not
    separate):

    - ``artefact_impulse`` :math:`= \sum \lambda_{ti}` over ``s_ti > tol`` [N s];
    - ``artefact_impulse_fraction``: that over :math:`\sum \lambda_{ti}` (0 without contact);
    - ``max_relaxation_gap`` :math:`= \max h\, s_{ti}` over the steps with a normal impulse:
      the gap at the end of a step that pushed [m].

    Parameters
    ----------
    forces : (T, N, 2) normal and tangential force [N].
    normal_velocity : (T, N) ``J_n v`` over each step [m/s].
    gap : (T, N) signed distance at the start of each step [m].
    h : time step [s].
    """
    impulse = h * np.asarray(forces, dtype=float)[..., 0]
    separation = np.asarray(gap, dtype=float) / h + np.asarray(normal_velocity, dtype=float)
    pushing = impulse > ZERO_FORCE_N * h
    artefact = float(impulse[pushing & (separation > tol)].sum())
    total = float(impulse[pushing].sum())
    opened = float(np.max(h * separation[pushing], initial=0.0))
    return {"artefact_impulse": artefact,
            "artefact_impulse_fraction": artefact / total if total > 0 else 0.0,
            "max_relaxation_gap": max(opened, 0.0)}


def run_metrics(
    states: np.ndarray,
    controls: np.ndarray,
    forces: np.ndarray,
    *,
    goal: float,
    layout: StateLayout,
    mu_pusher: float,
    control_weight: float,
    normal_velocity: np.ndarray | None = None,
    gap: np.ndarray | None = None,
    time_step: float | None = None,
) -> dict[str, float | int]:
    """The metric row of one run (see the module docstring). ``goal`` is the goal yaw in
    radians; ``layout`` says where the yaw and the pusher points are in a state; the
    artefact metrics need ``normal_velocity``, ``gap`` (T, N) and ``time_step``."""
    yaw = layout.yaw_of(states)
    reached = goal_reached_step(yaw, np.degrees(goal))
    horizon = len(controls)
    before = reached if reached >= 0 else horizon
    total_normal = forces[..., 0].sum(axis=1)
    modes = contact_modes(forces, mu_pusher)
    centre = pusher_centre(states, layout.n_points, layout.pusher[0])
    return {
        "final_error_deg": float(np.degrees(yaw[-1] - goal)),
        "control_effort": float(np.sum(controls * controls)),
        "weighted_control_effort": float(control_weight * np.sum(controls * controls)),
        "travel_distance": float(cumulative_travel(centre)[-1]),
        "goal_reached_step": reached,
        "zero_force_steps": int(np.sum(total_normal[:before] < ZERO_FORCE_N)),
        "mode_switches": int(np.sum(modes[1:] != modes[:-1])),
        **({} if normal_velocity is None else
           relaxation_artefact(forces, normal_velocity, gap, float(time_step))),
    }


def pose_goal_reached_step(states: np.ndarray, goal_pose: np.ndarray, layout: StateLayout,
                           position_tolerance: float, yaw_tolerance: float) -> int:
    """First state index whose box position and yaw are within the tolerances of the goal
    pose ``[x, y, yaw]`` (``|p - p_goal| < position_tolerance`` [m] and
    ``|yaw - yaw_goal| < yaw_tolerance`` [rad]), or -1 if none is."""
    position_error = np.linalg.norm(layout.position_of(states) - goal_pose[:2], axis=-1)
    yaw_error = np.abs(layout.yaw_of(states) - goal_pose[2])
    hit = np.flatnonzero((position_error < position_tolerance) & (yaw_error < yaw_tolerance))
    return int(hit[0]) if hit.size else -1


def pose_metrics(
    states: np.ndarray,
    controls: np.ndarray,
    forces: np.ndarray,
    *,
    goal_pose: np.ndarray,
    layout: StateLayout,
    mu_pusher: float,
    control_weight: float,
    position_tolerance: float,
    yaw_tolerance: float,
) -> dict[str, float | int]:
    """The metric row of a run whose goal is a pose ``[x, y, yaw]`` (m, m, rad).

    ``final_position_error_mm`` :math:`= |p_T - p_{goal}|` in mm and
    ``final_yaw_error_deg`` :math:`= \\theta_T - \\theta_{goal}` in degrees;
    ``goal_reached_step`` is :func:`pose_goal_reached_step`; effort, travel, zero-force
    steps and mode switches are defined as in :func:`run_metrics`.
    """
    goal_pose = np.asarray(goal_pose, dtype=float)
    final = states[-1]
    reached = pose_goal_reached_step(states, goal_pose, layout, position_tolerance,
                                     yaw_tolerance)
    horizon = len(controls)
    before = reached if reached >= 0 else horizon
    total_normal = forces[..., 0].sum(axis=1)
    modes = contact_modes(forces, mu_pusher)
    centre = pusher_centre(states, layout.n_points, layout.pusher[0])
    return {
        "final_position_error_mm": float(1e3 * np.linalg.norm(layout.position_of(final)
                                                              - goal_pose[:2])),
        "final_yaw_error_deg": float(np.degrees(layout.yaw_of(final) - goal_pose[2])),
        "control_effort": float(np.sum(controls * controls)),
        "weighted_control_effort": float(control_weight * np.sum(controls * controls)),
        "travel_distance": float(cumulative_travel(centre)[-1]),
        "goal_reached_step": reached,
        "zero_force_steps": int(np.sum(total_normal[:before] < ZERO_FORCE_N)),
        "mode_switches": int(np.sum(modes[1:] != modes[:-1])),
    }
