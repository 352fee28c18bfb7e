r"""The iLQR solver: one stage's iterations, and :func:`ilqr` over a continuation schedule.

Problem
-------
.. math::

    \min_{u_{0:T-1}}\; J = \sum_{t=0}^{T-1} l(x_t, u_t, t) + l_T(x_T)
    \quad\text{s.t.}\quad x_{t+1} = f(x_t, u_t, t),\; x_0 \text{ given},\;
    \underline u \le u_t \le \overline u .

One iteration (Tassa, Erez & Todorov 2012; Tassa, Mansard & Todorov 2014), as the methods
of :class:`StageSolver` (crocoddyl's ``SolverDDP`` layout):

1. :meth:`~StageSolver.compute_derivatives` of the accepted trajectory (once per accepted
   trajectory): ``A_t, B_t = jacobians(x_t, u_t, t, kappa)``, cost gradients and
   Gauss-Newton Hessians (:mod:`~bilevel.optimizers.ilqr.derivatives`).
2. :meth:`~StageSolver.backward_pass`: the LQR recursion of
   :mod:`~bilevel.optimizers.ilqr.lqr` at the current Levenberg-Marquardt ``mu``; a pass
   that fails (``Q_uu + mu I`` not positive definite) raises ``mu`` and is repeated.
3. :meth:`~StageSolver.line_search`: trials of step length ``alpha``, each a closed-loop
   rollout (:func:`~bilevel.optimizers.ilqr.line_search.rollout`) tried by
   :meth:`~StageSolver.try_step`: accepted on the Armijo test, and only if the derivatives
   of the new trajectory can be computed (else the search goes on). The first ``alpha``
   is 1, or twice the step accepted in the previous iteration
   (``line_search_first_step = "previous"``); after a rejection the next one is the
   minimizer of the parabola through ``J(0)``, ``J'(0) = dV[0]`` and the rejected trial's
   cost, kept in ``[0.1, 0.5] alpha`` (``line_search = "interpolating"``), or the next
   value of ``geomspace(1, line_search_min_step, line_search_steps)``
   (``"backtracking"``); at most ``line_search_steps`` trials.
4. **Regularization** (Tassa 2012, "quadratic" schedule, factor ``r``)::

       increase: delta = max(r, delta * r);   mu = max(mu_min, mu * delta)
       decrease: delta = min(1 / r, delta / r); mu = max(mu_min, mu * delta)
       keep:     delta = 1

   increase on a failed backward pass or a rejected line search; after an accepted step of
   length ``alpha`` with ``rho = actual / expected`` decrease, decrease if
   ``alpha >= regularization_decrease_step`` and ``rho >= regularization_decrease_ratio``,
   else keep (both 0: always decrease, Tassa's rule). Default ``r = 10`` (Tassa uses 1.6);
   with consecutive failures ``mu`` grows super-exponentially (x10, x100, x1000, ...).
   Unlike Tassa, ``mu`` is floored at ``regularization_min`` instead of dropping to 0.

Stopping (:meth:`~StageSolver.solve`, per stage; ``stop_reason``)
----------------------------------------------------------------
``tol`` is ``cost_tolerance`` in the last stage and ``intermediate_cost_tolerance`` in the
others; the first three count as converged (``"stagnation"`` stops a stage that makes no
progress, which is not a convergence test: the result says ``converged = False``).

- ``"cost_tolerance"``: an accepted step with ``(J - J_new) / |J| < tol``.
- ``"gradient_tolerance"``: the feedforward norm
  ``g = mean_t max_i |k_{t,i}| / (|u_{t,i}| + 1) < gradient_tolerance``, checked as in
  Tassa only while ``mu <= max(1e-5, regularization_min)`` (a step made short by
  regularization is not convergence); no step is taken.
- ``"expected_decrease"`` (``expected_decrease_stop``): the model's decrease of the full
  step ``Delta(1) < tol |J|``, under the same condition on ``mu``; no step is taken.
- ``"stagnation"`` (``stagnation_window = w > 0``): ``(J_{i-w} - J_i) / |J_{i-w}| < w tol``
  over the last ``w`` iterations (rejected ones included), once the stage accepted a step.
- ``"regularization_max"``: ``mu > regularization_max`` (after failed backward passes or a
  rejected line search).
- ``"max_iterations"``: the stage's iteration limit.

An *iteration* is one backward pass (with its regularization retries) plus one line search;
``cost_history`` gets the accepted cost after each. The stages run as described in
:mod:`~bilevel.optimizers.ilqr.continuation`; the result is a replay of the final controls
through the problem's ``dynamics`` (open loop).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bilevel.errors import BilevelError, InvalidInputError, SolverError
from bilevel.optimizers.base import ContinuationStage, Cost, OptimizerResult
from bilevel.optimizers.ilqr.continuation import (
    CountedModel,
    SolveCounter,
    StageOutcome,
    coerce_schedule,
    run_schedule,
)
from bilevel.optimizers.ilqr.derivatives import linearize, quadratize
from bilevel.optimizers.ilqr.line_search import (
    Feedback,
    Trial,
    accepts,
    interpolated_step,
    rejection_bound,
    rollout,
    trajectory_cost,
)
from bilevel.optimizers.ilqr.lqr import BackwardPass, CostDerivatives, backward_pass
from bilevel.optimizers.ilqr.options import ILQROptions, coerce_options

__all__ = ["GRADIENT_CHECK_MAX_REGULARIZATION", "Regularization", "StageSolver", "ilqr"]

#: ``mu`` above which the gradient stopping test is not trusted (Tassa's 1e-5).
GRADIENT_CHECK_MAX_REGULARIZATION = 1e-5

Progress = Callable[[int, int, float, float], None]


class Regularization:
    """Tassa's quadratic Levenberg-Marquardt schedule (floored at ``regularization_min``)."""

    def __init__(self, opts: ILQROptions):
        self.mu = opts.regularization_init
        self.delta = 1.0
        self.factor = opts.regularization_factor
        self.mu_min = opts.regularization_min
        self.mu_max = opts.regularization_max

    def increase(self) -> None:
        self.delta = max(self.factor, self.delta * self.factor)
        self.mu = max(self.mu_min, self.mu * self.delta)

    def decrease(self) -> None:
        self.delta = min(1.0 / self.factor, self.delta / self.factor)
        self.mu = max(self.mu_min, self.mu * self.delta)

    def keep(self) -> None:
        """Keep ``mu``; the next increase or decrease starts from one factor again."""
        self.delta = 1.0

    @property
    def exceeded(self) -> bool:
        return self.mu > self.mu_max


@dataclass
class RunLog:
    """Bookkeeping of one :func:`ilqr` call: the per-iteration log and the counters."""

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

    def failure(self, message: str) -> None:
        if len(self.failures) < 20:
            self.failures.append(message)


@dataclass
class _Accepted:
    trial: Trial
    As: np.ndarray
    Bs: np.ndarray
    d: CostDerivatives


class StageSolver:
    """iLQR on one forward model at one kappa, from the controls ``us``.

    ``xs_start`` is the rollout of ``us`` through ``model`` when already known;
    ``cost_tolerance`` overrides the options' (intermediate stages).
    """

    def __init__(self, model: CountedModel, cost: Cost, x0: np.ndarray, us: np.ndarray,
                 kappa: float, opts: ILQROptions, lower: np.ndarray, upper: np.ndarray,
                 run: RunLog, stage_index: int, attempt: int,
                 xs_start: np.ndarray | None = None, cost_tolerance: float | None = None):
        self.model, self.cost, self.x0, self.kappa = model, cost, x0, kappa
        self.opts, self.lower, self.upper = opts, lower, upper
        self.run, self.stage_index, self.attempt = run, stage_index, attempt
        self.cost_tolerance = opts.cost_tolerance if cost_tolerance is None else cost_tolerance
        self.nonnegative = bool(getattr(cost, "nonnegative", False))
        self.alphas = opts.alphas()
        self.reg = Regularization(opts)
        self.k_warm: np.ndarray | None = None
        # the step length accepted in the last iteration (None at the start and after a
        # rejected iteration): the next line search starts from it
        self.last_alpha: float | None = None
        if xs_start is None:
            start = rollout(model, x0, us, cost=cost)
            if not start.completed:
                raise SolverError(
                    start.status or "failed",
                    f"stage {stage_index}: the rollout of the warm-start controls failed: "
                    f"{start.failure}",
                )
            xs, J = start.xs, start.cost
        else:
            xs, J = xs_start, trajectory_cost(cost, xs_start, us)
            if not math.isfinite(J):
                raise SolverError("nonfinite", f"stage {stage_index}: initial cost is not finite")
        self.xs, self.us, self.J = xs, us, J
        self.initial_cost = J
        self.history = [J]  # the cost before each iteration of this attempt, and now
        self.As, self.Bs, self.d = self.compute_derivatives(xs, us)

    # -------------------------------------------------------------- the pieces
    def compute_derivatives(self, xs: np.ndarray, us: np.ndarray):
        """``(As, Bs, d)`` along ``(xs, us)`` (dynamics Jacobians, cost derivatives)."""
        As, Bs = linearize(self.model, xs, us, self.kappa)
        return As, Bs, quadratize(self.cost, xs, us)

    def backward_pass(self) -> tuple[BackwardPass, int]:
        """The LQR pass at the current ``mu``, raising ``mu`` until it succeeds or exceeds
        ``regularization_max``; returns the pass and the number of failed attempts."""
        failures = 0
        while True:
            bp = backward_pass(self.As, self.Bs, self.d, self.us, self.lower, self.upper,
                               self.reg.mu, self.k_warm)
            if bp.ok:
                return bp, failures
            failures += 1
            self.reg.increase()
            if self.reg.exceeded:
                return bp, failures

    def forward_pass(self, bp: BackwardPass, alpha: float, reject_above: float) -> Trial:
        """The closed-loop rollout of step length ``alpha``."""
        return rollout(self.model, self.x0, self.us, cost=self.cost,
                       feedback=Feedback(self.xs, bp.k, bp.K, alpha),
                       lower=self.lower, upper=self.upper, reject_above=reject_above)

    def try_step(self, bp: BackwardPass, alpha: float, it: int) -> tuple[_Accepted | None, Trial]:
        """Roll ``alpha`` out and test it; returns ``(accepted or None, trial)``."""
        expected = bp.expected_decrease(alpha)
        bound = rejection_bound(self.J, expected, self.opts.line_search_armijo, self.nonnegative)
        trial = self.forward_pass(bp, alpha, bound)
        if trial.failure is not None:
            self.run.failure(f"stage {self.stage_index} it {it} alpha {alpha:.3g} "
                             f"t={trial.failed_at}: {trial.failure}")
            return None, trial
        if not accepts(self.J, trial.cost, expected, self.opts.line_search_armijo):
            return None, trial
        try:
            As, Bs, d = self.compute_derivatives(trial.xs, trial.us)
        except BilevelError as exc:
            if isinstance(exc, InvalidInputError) and exc.field in ("dynamics", "cost"):
                raise
            self.run.jacobian_failures += 1
            self.run.failure(f"stage {self.stage_index} it {it} alpha {alpha:.3g}: "
                             f"derivatives failed: {exc}")
            return None, trial
        return _Accepted(trial, As, Bs, d), trial

    def first_step(self) -> float:
        """The first step length of a line search (see :class:`ILQROptions`)."""
        if (self.opts.line_search == "interpolating" and self.last_alpha is not None
                and self.opts.line_search_first_step == "previous"):
            return min(1.0, self.opts.line_search_growth * self.last_alpha)
        return float(self.alphas[0])

    def next_step(self, bp: BackwardPass, alpha: float, trial: Trial,
                  trials: int) -> float | None:
        """The step length after a rejected ``trial`` of length ``alpha`` (None: give up).

        ``backtracking``: the next value of the grid. ``interpolating``:
        :func:`~bilevel.optimizers.ilqr.line_search.interpolated_step` from the trial's cost
        (its partial cost when it was rejected early).
        """
        opts = self.opts
        if opts.line_search == "backtracking":
            return float(self.alphas[trials]) if trials < self.alphas.size else None
        if trials >= opts.line_search_steps:
            return None
        J_trial = trial.cost if trial.completed else trial.partial_cost
        alpha = interpolated_step(alpha, self.J, float(bp.dV[0]), J_trial)
        return alpha if alpha >= opts.line_search_min_step * (1.0 - 1e-12) else None

    def line_search(self, bp: BackwardPass, it: int) -> tuple[_Accepted | None, int, int]:
        """Step lengths until one is accepted: ``(accepted, trials, failed rollouts)``."""
        trials = failed = 0
        alpha = self.first_step()
        while True:
            trials += 1
            accepted, trial = self.try_step(bp, alpha, it)
            failed += trial.failure is not None
            if accepted is not None:
                return accepted, trials, failed
            next_alpha = self.next_step(bp, alpha, trial, trials)
            if next_alpha is None:
                return None, trials, failed
            alpha = next_alpha

    def update_regularization(self, alpha: float, actual: float, expected: float) -> None:
        """After an accepted step: decrease ``mu`` only when the model was trusted, i.e. the
        step length is at least ``regularization_decrease_step`` and the ratio of actual to
        expected decrease at least ``regularization_decrease_ratio``; else keep it."""
        opts = self.opts
        ratio = actual / expected if expected > 0 else math.inf
        if (alpha >= opts.regularization_decrease_step
                and ratio >= opts.regularization_decrease_ratio):
            self.reg.decrease()
        else:
            self.reg.keep()

    def stagnated(self) -> bool:
        """Record the current cost; True when it fell by less than ``w * cost_tolerance``
        (relative) over the last ``w = stagnation_window`` iterations of this attempt
        (rejected iterations count with no decrease), once the attempt has accepted a step:
        an attempt that never moved ends on ``regularization_max``, not converged."""
        w = self.opts.stagnation_window
        self.history.append(self.J)
        if w <= 0 or len(self.history) <= w or self.history[-1] == self.history[0]:
            return False
        J_then = self.history[-1 - w]
        return (J_then - self.J) < w * self.cost_tolerance * max(abs(J_then),
                                                                  np.finfo(float).tiny)

    # -------------------------------------------------------------- the iterations
    def solve(self, max_iterations: int, abort_on_stall: bool) -> StageOutcome:
        """Iterate until a stopping criterion (module docstring); with ``abort_on_stall`` a
        first iteration that accepts nothing ends the attempt as ``stalled``."""
        opts, reg, run, si = self.opts, self.reg, self.run, self.stage_index
        mu_check = max(GRADIENT_CHECK_MAX_REGULARIZATION, opts.regularization_min)
        tiny = np.finfo(float).tiny
        stop = "max_iterations"
        it = 0
        for it in range(1, max_iterations + 1):
            bp, bp_failures = self.backward_pass()
            run.backward_pass_failures += bp_failures
            entry: dict[str, Any] = dict(
                attempt=self.attempt, kappa=self.kappa, backward_pass_failures=bp_failures,
                gradient_norm=bp.gradient_norm if bp.ok else None,
                clamped=int(bp.clamped.sum()) if bp.ok else None,
            )
            if not bp.ok:
                run.record(si, it, self.J, accepted=False, alpha=None, regularization=reg.mu,
                           **entry)
                stop = "regularization_max"
                break
            self.k_warm = bp.k
            if bp.gradient_norm < opts.gradient_tolerance and reg.mu <= mu_check:
                run.record(si, it, self.J, accepted=False, alpha=None, regularization=reg.mu,
                           **entry)
                stop = "gradient_tolerance"
                break
            full_step = bp.expected_decrease(1.0)
            if (opts.expected_decrease_stop and reg.mu <= mu_check
                    and full_step < self.cost_tolerance * max(abs(self.J), tiny)):
                run.record(si, it, self.J, accepted=False, alpha=None, regularization=reg.mu,
                           expected_decrease=full_step, **entry)
                stop = "expected_decrease"
                break
            steps_before = self.model.steps
            first = self.first_step()
            accepted, trials, failed = self.line_search(bp, it)
            entry.update(first_alpha=first, steps=self.model.steps - steps_before)
            run.failed_trials += failed
            run.rejected_trials += trials - (accepted is not None)
            if accepted is not None:
                J_old = self.J
                trial = accepted.trial
                self.xs, self.us, self.J = trial.xs, trial.us, trial.cost
                self.As, self.Bs, self.d = accepted.As, accepted.Bs, accepted.d
                self.last_alpha = trial.alpha
                expected = bp.expected_decrease(trial.alpha)
                self.update_regularization(trial.alpha, J_old - self.J, expected)
                run.record(si, it, self.J, accepted=True, alpha=trial.alpha,
                           regularization=reg.mu, trials=trials, failed_trials=failed,
                           expected_decrease=expected, actual_decrease=J_old - self.J, **entry)
                if (J_old - self.J) < self.cost_tolerance * max(abs(J_old), tiny):
                    stop = "cost_tolerance"
                    break
                if self.stagnated():
                    stop = "stagnation"
                    break
            else:
                self.last_alpha = None
                reg.increase()
                run.record(si, it, self.J, accepted=False, alpha=None, regularization=reg.mu,
                           trials=trials, failed_trials=failed, **entry)
                if it == 1 and abort_on_stall:
                    return self._outcome(it, "stalled", True)
                if self.stagnated():
                    stop = "stagnation"
                    break
                if reg.exceeded:
                    stop = "regularization_max"
                    break
        else:
            stop = "max_iterations"
        stalled = stop == "regularization_max" and it == 1
        if stalled and abort_on_stall:
            return self._outcome(it, "stalled", True)
        return self._outcome(it, stop, False)

    def _outcome(self, iterations: int, stop: str, stalled: bool) -> StageOutcome:
        return StageOutcome(self.us, self.xs, self.J, iterations, stop, stalled,
                            self.initial_cost)


# ------------------------------------------------------------------------------ ilqr()


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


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
        ``nx``, ``nu``, ``step(x, u, t) -> (nx,)``, ``jacobians(x, u, t, kappa=None) ->
        (A, B)`` and optionally an integer ``solve_count``.
    cost : Cost
    x0 : array_like, (nx,)
    u_init : array_like, (T, nu)
        Initial controls, clipped into the control box (``info["u_init_clipped"]``).
    schedule : sequence of ContinuationStage (or mappings with its fields), optional
        Default: one stage on ``dynamics`` with ``kappa = 0``. A stage's own ``dynamics``
        (e.g. a smoothed copy) is its forward model for that stage only.
    options : ILQROptions or mapping, optional
    progress : callable, optional
        ``progress(stage_index, iteration, cost, elapsed_s)`` after every iteration.

    Returns
    -------
    OptimizerResult
        ``states`` and ``cost`` from an open-loop replay of ``controls`` through
        ``dynamics`` itself; ``cost_history`` the accepted cost after every iteration
        (of the stage's forward model); ``lower_level_solves`` from ``solve_count`` deltas
        (else ``step`` calls); ``converged`` when the last stage stopped on a tolerance.
        ``info`` holds ``log`` (one dict per iteration), ``initial_cost`` (exact model),
        trial and failure counts, ``final_stage_cost`` and the options used.

    Raises
    ------
    InvalidInputError
        Bad options, schedule or shapes.
    SolverError
        When the rollout of a stage's warm-start controls (or the final replay) fails:
        there is no accepted trajectory to fall back on.
    """
    t0 = time.perf_counter()
    opts = coerce_options(options)
    nx, nu, x0, us = _check_inputs(dynamics, cost, x0, u_init)
    stages = coerce_schedule(schedule, nx, nu)
    lower, upper = opts.control_bounds(nu)
    clipped = np.clip(us, lower, upper)
    u_init_clipped = bool(np.any(clipped != us))
    us = clipped

    exact = CountedModel(dynamics)
    counted: dict[int, CountedModel] = {id(dynamics): exact}
    for st in stages:
        if st.dynamics is not None and id(st.dynamics) not in counted:
            counted[id(st.dynamics)] = CountedModel(st.dynamics)
    models = [counted[id(dynamics if st.dynamics is None else st.dynamics)] for st in stages]
    solves = SolveCounter()
    run = RunLog(t0=t0, progress=progress)

    def solve_stage(model, us, xs_start, kappa, max_it, si, attempt, can_retry):
        last = si == len(stages) - 1
        tolerance = None if last else opts.intermediate_cost_tolerance
        solver = StageSolver(model, cost, x0, us, kappa, opts, lower, upper, run, si, attempt,
                             xs_start, tolerance)
        return solver.solve(max_it, can_retry)

    sched = run_schedule(stages, models, us, solve_stage, solves,
                         max_iterations=opts.max_iterations, stall_retries=opts.stall_retries,
                         stall_kappa_factor=opts.stall_kappa_factor)
    us = sched.us

    window = solves.window(exact)
    try:
        replay = rollout(exact, x0, us, cost=cost)
    finally:
        solves.close(exact, window)
    if not replay.completed:
        raise SolverError(replay.status or "failed",
                          f"the replay of the final controls through the exact model failed: "
                          f"{replay.failure}")

    stop_reason = sched.reports[-1].stop_reason
    info: dict[str, Any] = dict(
        log=run.log,
        stages=sched.stage_info,
        initial_cost=sched.first_initial_cost if stages[0].dynamics is None else None,
        first_stage_initial_cost=sched.first_initial_cost,
        final_stage_cost=sched.outcome.cost,
        step_calls=sum(m.steps for m in counted.values()),
        jacobian_calls=sum(m.jacobian_calls for m in counted.values()),
        rejected_trials=run.rejected_trials,
        failed_trials=run.failed_trials,
        trial_failures=run.failures,
        backward_pass_failures=run.backward_pass_failures,
        jacobian_failures=run.jacobian_failures,
        u_init_clipped=u_init_clipped,
        options=opts.model_dump(),
    )
    return OptimizerResult(
        states=replay.xs,
        controls=us.copy(),
        cost=replay.cost,
        cost_history=run.cost_history,
        stages=sched.reports,
        iterations=run.iterations,
        lower_level_solves=int(solves.total),
        wall_time_s=time.perf_counter() - t0,
        stop_reason=stop_reason,
        converged=stop_reason in ("cost_tolerance", "gradient_tolerance", "expected_decrease"),
        info=info,
    )
