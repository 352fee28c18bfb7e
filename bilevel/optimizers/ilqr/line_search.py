r"""Rollouts and the line search of iLQR.

One function, :func:`rollout`, runs every trajectory the optimizer needs:

- the **open-loop rollout** of given controls (a stage's warm start), ``u_t = u_bar_t``;
- the **closed-loop line-search rollout** of a step length ``alpha`` (``feedback`` given):

  .. math::

      u_t = \mathrm{clip}\big(\bar u_t + \alpha k_t + K_t (x_t - \bar x_t),\,
            \underline u, \overline u\big),\qquad x_{t+1} = f(x_t, u_t, t);

- the **final replay** of the result's controls through the exact model (open loop).

``x_{t+1} = dynamics.step(x_t, u_t, t)``: the time index is always passed. With a cost the
rollout also returns ``J = sum_t l(x_t, u_t, t) + l_T(x_T)`` (summed in time order). A step
that raises a :class:`~bilevel.errors.BilevelError` (e.g. a failed lower-level solve) or
returns a non-finite state, or a non-finite cost, ends the rollout as *failed*
(:attr:`Trial.failure`, :attr:`Trial.status`): callers decide whether that rejects a trial
or is an error. An ``InvalidInputError`` with field ``dynamics`` (a wrong shape: a bug in
the dynamics, not a failed solve) and every other exception propagate.

Early rejection: for a cost whose values are all >= 0 (``cost.nonnegative``) the partial
cost only grows along the rollout, so once it exceeds ``reject_above`` the trial cannot be
accepted and the rollout stops there (cost ``inf``, no failure).

Acceptance (Armijo on the model's expected decrease ``Delta(alpha)``): a trial is accepted
when the actual decrease ``J - J_new`` is positive and, if ``Delta(alpha) > 0``, at least
``armijo * Delta(alpha)``.

Next step after a rejection (:func:`interpolated_step`, Nocedal & Wright, Sec. 3.5): the
minimizer of the parabola ``phi(a) = J + J'(0) a + c a^2`` through the rejected trial's
cost ``phi(alpha)``, where ``J'(0) = dV[0] = sum_t k_t' Q_u`` is the model's slope, kept in
``[0.1, 0.5] alpha``. An early-rejected trial gives only a lower bound of its cost (its
partial cost), so the step computed from it is an upper bound of the parabola's; a failed
rollout gives ``0.1 alpha``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bilevel._checks import all_finite
from bilevel.errors import BilevelError, InvalidInputError
from bilevel.optimizers.base import Cost

__all__ = [
    "Feedback",
    "Trial",
    "accepts",
    "interpolated_step",
    "rejection_bound",
    "rollout",
    "trajectory_cost",
]


@dataclass(frozen=True)
class Feedback:
    """The closed-loop policy of a line-search trial around ``(xs, us)``.

    ``u_t = clip(us[t] + alpha k[t] + K[t] (x_t - xs[t]), lower, upper)`` with ``xs``
    (T+1, nx) the nominal states, ``k`` (T, nu), ``K`` (T, nu, nx).
    """

    xs: np.ndarray
    k: np.ndarray
    K: np.ndarray
    alpha: float


@dataclass
class Trial:
    """One rollout. ``failure`` is None when it ran to the end (or was rejected early, then
    ``cost`` is inf and ``xs``, ``us`` are None); otherwise a message, with ``status`` the
    lower level's status (``"nonfinite"`` for a non-finite state or cost) and ``failed_at``
    the time index."""

    alpha: float
    xs: np.ndarray | None
    us: np.ndarray | None
    cost: float
    failure: str | None = None
    failed_at: int | None = None
    status: str | None = None
    #: for a trial rejected early, the partial cost at the stop (a lower bound of its cost)
    partial_cost: float | None = None

    @property
    def completed(self) -> bool:
        """Ran to the end with a finite cost (a candidate for acceptance)."""
        return self.failure is None and self.xs is not None


def rollout(
    dynamics,
    x0: np.ndarray,
    us: np.ndarray,
    *,
    cost: Cost | None = None,
    feedback: Feedback | None = None,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
    reject_above: float = math.inf,
) -> Trial:
    """Roll ``us`` (open loop) or the policy ``feedback`` around ``us`` out from ``x0``.

    Parameters
    ----------
    dynamics : Dynamics
        Only ``step(x, u, t)`` is called.
    x0 : ndarray, (nx,)
    us : ndarray, (T, nu)
        The controls (open loop) or the nominal controls of ``feedback``.
    cost : Cost, optional
        Evaluated along the way (``Trial.cost``; 0 without a cost).
    feedback : Feedback, optional
        Closed loop; the controls are clipped into ``[lower, upper]`` (required then).
    reject_above : float
        Stop once the partial cost exceeds this (only meaningful for a nonnegative cost).

    Returns
    -------
    Trial
        ``xs`` (T+1, nx), ``us`` (T, nu) the controls applied, ``cost``; see the module
        docstring for failures and early rejection.
    """
    T = us.shape[0]
    alpha = 1.0 if feedback is None else feedback.alpha
    xs_new = np.empty((T + 1, x0.size))
    us_new = np.empty_like(us) if feedback is not None else us
    xs_new[0] = x = x0
    J = 0.0
    step, stage = dynamics.step, (None if cost is None else cost.stage)
    if feedback is not None:
        xs_bar, K = feedback.xs, feedback.K
        feedforward = us + alpha * feedback.k  # u_bar_t + alpha k_t, all t at once
    maximum, minimum = np.maximum, np.minimum

    def failed(message: str, t: int, status: str) -> Trial:
        return Trial(alpha, None, None, math.inf, message, t, status)

    for t in range(T):
        if feedback is None:
            u = us[t]
        else:  # clip(u_bar + alpha k + K (x - x_bar), lower, upper)
            u = minimum(maximum(feedforward[t] + K[t] @ (x - xs_bar[t]), lower), upper)
            us_new[t] = u
        if stage is not None:
            J += stage(x, u, t)
            if J > reject_above:
                return Trial(alpha, None, None, math.inf, None, t, partial_cost=float(J))
        try:
            x_next = step(x, u, t)
        except InvalidInputError as exc:
            if exc.field == "dynamics":
                raise
            return failed(f"{type(exc).__name__}: {exc}", t, "invalid_input")
        except BilevelError as exc:
            return failed(f"{type(exc).__name__}: {exc}", t, getattr(exc, "status", "failed"))
        if type(x_next) is not np.ndarray or x_next.dtype != np.float64:
            x_next = np.asarray(x_next, dtype=float)
        if x_next.shape != x.shape:
            raise InvalidInputError(
                "dynamics", f"step returned shape {x_next.shape}, expected {x.shape}"
            )
        x = x_next
        if not all_finite(x):
            return failed(f"non-finite state at t={t}", t, "nonfinite")
        xs_new[t + 1] = x
    if cost is not None:
        J += cost.terminal(x)
        if not math.isfinite(J):
            return failed("non-finite cost", T, "nonfinite")
    return Trial(alpha, xs_new, us_new, float(J))


def trajectory_cost(cost: Cost, xs: np.ndarray, us: np.ndarray) -> float:
    """``J = sum_{t<T} cost.stage(x_t, u_t, t) + cost.terminal(x_T)`` (time order, as
    :func:`rollout` sums it)."""
    J = 0.0
    for t in range(us.shape[0]):
        J += cost.stage(xs[t], us[t], t)
    return float(J + cost.terminal(xs[us.shape[0]]))


def rejection_bound(J: float, expected: float, armijo: float, nonnegative: bool) -> float:
    """The cost above which a trial cannot be accepted (``inf`` unless the cost is
    nonnegative, see the module docstring); a small slack keeps it conservative."""
    if not nonnegative:
        return math.inf
    bound = J - armijo * expected if expected > 0 else J
    return bound + 1e-9 * max(1.0, abs(J))


def interpolated_step(alpha: float, J: float, slope: float, J_trial: float | None) -> float:
    """The step after a rejected trial of length ``alpha`` and cost ``J_trial`` (None: the
    rollout failed), from ``J = J(0)`` and the slope ``J'(0)`` (module docstring)."""
    if J_trial is None or not math.isfinite(J_trial):
        return 0.1 * alpha
    curvature = (J_trial - J - slope * alpha) / (alpha * alpha)
    if slope < 0 and curvature > 0:
        return alpha * min(max(-slope / (2.0 * curvature * alpha), 0.1), 0.5)
    return 0.5 * alpha


def accepts(J: float, J_new: float, expected: float, armijo: float) -> bool:
    """Armijo acceptance: ``J - J_new > 0`` and ``>= armijo * expected`` when ``expected > 0``."""
    actual = J - J_new
    return actual > 0 and (expected <= 0 or actual >= armijo * expected)
