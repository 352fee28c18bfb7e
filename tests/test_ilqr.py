"""Tests of the upper-level iLQR on analytic systems (no cone program involved)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.special import expit

from bilevel.costs import QuadraticCost
from bilevel.errors import ConfigError, InvalidInputError, PluginNotFound, SolverError
from bilevel.optimizers import ContinuationStage, ILQROptions, get_optimizer, ilqr, optimizers
from bilevel.optimizers.base import OptimizerResult, StageDerivatives
from bilevel.optimizers.ilqr import (
    CostDerivatives,
    Feedback,
    backward_pass,
    box_qp,
    linearize,
    quadratize,
    rollout,
)

UNBOUNDED = dict(control_lower=-np.inf, control_upper=np.inf)


# --------------------------------------------------------------------------------------
# Analytic systems
# --------------------------------------------------------------------------------------


class LTI:
    """x+ = A x + B u, recording every call."""

    def __init__(self, A, B):
        self.A, self.B = np.asarray(A, float), np.asarray(B, float)
        self.nx, self.nu = self.B.shape
        self.step_us: list[np.ndarray] = []
        self.jacobian_kappas: list[float | None] = []

    def step(self, x, u, t=None):
        self.step_us.append(np.array(u))
        return self.A @ x + self.B @ u

    def jacobians(self, x, u, t=None, kappa=None):
        self.jacobian_kappas.append(kappa)
        return self.A.copy(), self.B.copy()


class Pendulum:
    """Damped pendulum, semi-implicit Euler; theta = 0 hangs down."""

    nx, nu = 2, 1

    def __init__(self, h=0.05, g=9.81, length=1.0, m=1.0, b=0.1):
        self.h, self.g, self.l, self.m, self.b = h, g, length, m, b
        self.step_us: list[np.ndarray] = []

    def step(self, x, u, t=None):
        self.step_us.append(np.array(u))
        th, om = x
        acc = -self.g / self.l * np.sin(th) - self.b * om + u[0] / (self.m * self.l**2)
        om2 = om + self.h * acc
        return np.array([th + self.h * om2, om2])

    def jacobians(self, x, u, t=None, kappa=None):
        th, _ = x
        h = self.h
        dom = np.array([-h * self.g / self.l * np.cos(th), 1 - h * self.b])
        A = np.array([[1 + h * dom[0], h * dom[1]], dom])
        bv = h / (self.m * self.l**2)
        return A, np.array([[h * bv], [bv]])


def riccati_lqr(A, B, Q, R, Q_T, x0, T):
    """Independent finite-horizon LQR: P_T = Q_T, K_t = (R + B'PB)^-1 B'PA, u_t = -K_t x_t."""
    P = Q_T
    gains = []
    for _ in range(T):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        gains.append(K)
        P = Q + A.T @ P @ A - A.T @ P @ B @ K
    gains.reverse()
    xs, us = [np.asarray(x0, float)], []
    for t in range(T):
        us.append(-gains[t] @ xs[-1])
        xs.append(A @ xs[-1] + B @ us[-1])
    return np.array(xs), np.array(us), float(x0 @ P @ x0)


def lti_problem(seed=0, nx=4, nu=2, T=20):
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.1 * rng.standard_normal((nx, nx))
    B = 0.5 * rng.standard_normal((nx, nu))
    M = rng.standard_normal((nx, nx))
    Q = M @ M.T / nx + 0.1 * np.eye(nx)
    R = 0.1 * np.eye(nu) + 0.05 * np.diag(rng.random(nu))
    Q_T = 10.0 * np.eye(nx)
    x0 = rng.standard_normal(nx)
    u_init = rng.standard_normal((T, nu))
    return A, B, Q, R, Q_T, x0, u_init


# --------------------------------------------------------------------------------------
# LQR
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bounds, zero_start",
    [(UNBOUNDED, False), ({}, True)],
    ids=["unbounded-random-start", "default-box-inactive-zero-start"],
)
def test_lti_reaches_riccati_solution_in_two_iterations(bounds, zero_start):
    A, B, Q, R, Q_T, x0, u_init = lti_problem()
    T = u_init.shape[0]
    if zero_start:
        u_init = np.zeros_like(u_init)
    xs_star, us_star, J_star = riccati_lqr(A, B, Q, R, Q_T, x0, T)
    assert np.abs(us_star).max() < 10  # the default box (+-50) is not active at the optimum
    cost = QuadraticCost(Q, R, Q_T, np.zeros(A.shape[0]))
    # the stop comes after the second (regularization-corrected) Newton step, not before
    # it: the gradient test is tightened and the expected-decrease test (which stops after
    # the first step, at the cost tolerance) is off
    opts = ILQROptions(gradient_tolerance=1e-12, expected_decrease_stop=False, **bounds)
    res = ilqr(LTI(A, B), cost, x0, u_init, options=opts)
    assert isinstance(res, OptimizerResult)
    assert sum(e["accepted"] for e in res.info["log"]) <= 2
    assert res.converged
    np.testing.assert_allclose(res.controls, us_star, rtol=0, atol=1e-8)
    np.testing.assert_allclose(res.states, xs_star, rtol=0, atol=1e-8)
    # paper convention x'Qx (no 1/2): the Riccati value x0' P0 x0 is the optimal cost
    assert res.cost == pytest.approx(J_star, rel=1e-10)
    assert all(e["clamped"] == 0 for e in res.info["log"])


def test_lti_jacobians_only_for_accepted_trajectories():
    A, B, Q, R, Q_T, x0, u_init = lti_problem(seed=1)
    T = u_init.shape[0]
    dyn = LTI(A, B)
    res = ilqr(dyn, QuadraticCost(Q, R, Q_T, np.zeros(4)), x0, u_init, options=UNBOUNDED)
    accepted = sum(e["accepted"] for e in res.info["log"])
    assert len(dyn.jacobian_kappas) == T * (1 + accepted)
    assert set(dyn.jacobian_kappas) == {0.0}  # default schedule: one exact stage
    # steps: initial rollout + one per line-search trial + final replay
    trials = sum(e.get("trials", 0) for e in res.info["log"])
    assert len(dyn.step_us) == T * (1 + trials + 1)
    assert res.lower_level_solves == len(dyn.step_us)  # no solve_count: step calls


def test_stages_on_the_same_model_reuse_the_rollout():
    A, B, Q, R, Q_T, x0, u_init = lti_problem(seed=2)
    T = u_init.shape[0]
    dyn = LTI(A, B)
    schedule = [ContinuationStage(1e-2, max_iterations=1), ContinuationStage(0.0)]
    res = ilqr(dyn, QuadraticCost(Q, R, Q_T, np.zeros(4)), x0, u_init, schedule=schedule,
               options=dict(gradient_tolerance=1e-12, expected_decrease_stop=False,
                            **UNBOUNDED))
    trials = sum(e.get("trials", 0) for e in res.info["log"])
    assert len(dyn.step_us) == T * (1 + trials + 1)  # one initial rollout for both stages
    accepted = sum(e["accepted"] for e in res.info["log"])
    assert len(dyn.jacobian_kappas) == T * (2 + accepted)  # each stage linearizes its start
    assert dyn.jacobian_kappas[:T] == [1e-2] * T and dyn.jacobian_kappas[-1] == 0.0
    xs_star, us_star, _ = riccati_lqr(A, B, Q, R, Q_T, x0, T)
    np.testing.assert_allclose(res.controls, us_star, atol=1e-8)


# --------------------------------------------------------------------------------------
# Pendulum: monotone cost, bounds, regularization
# --------------------------------------------------------------------------------------


def pendulum_cost():
    return QuadraticCost(
        np.diag([0.1, 0.01]), np.array([[0.01]]), np.diag([100.0, 10.0]), np.array([np.pi, 0.0])
    )


def test_pendulum_swing_up_torque_limited():
    T, umax = 100, 3.0
    dyn = Pendulum()
    res = ilqr(dyn, pendulum_cost(), np.zeros(2), np.zeros((T, 1)),
               options=dict(control_lower=-umax, control_upper=umax))
    hist = np.array(res.cost_history)
    assert len(hist) == res.iterations
    assert np.all(np.diff(hist) <= 0)
    assert hist[-1] < 0.5 * hist[0]
    assert res.cost == pytest.approx(hist[-1], rel=1e-12)  # exact model = stage model
    # every control ever passed to step (line-search trials included) is inside the box
    assert np.abs(np.array(dyn.step_us)).max() <= umax
    # the limit is active (gravity needs ~9.8 N m to hold the pendulum horizontal)
    assert np.sum(np.isclose(np.abs(res.controls[:, 0]), umax)) >= 5
    assert any(e["clamped"] > 0 for e in res.info["log"])  # the box QP did clamp
    assert abs(res.states[-1, 0] - np.pi) < 0.1
    assert res.converged


class DoubleWellControl:
    """``QuadraticCost`` plus ``r * sum_i (u_i^2 - 1)^2``; Hessian ``r (12 u^2 - 4)`` < 0 at u=0."""

    def __init__(self, base, r):
        self.base, self.r = base, r

    def stage(self, x, u, t):
        return self.base.stage(x, u, t) + self.r * float(np.sum((u**2 - 1) ** 2))

    def stage_derivatives(self, x, u, t):
        d = self.base.stage_derivatives(x, u, t)
        return StageDerivatives(
            lx=d.lx, lu=d.lu + self.r * 4 * u * (u**2 - 1),
            lxx=d.lxx, luu=d.luu + np.diag(self.r * (12 * u**2 - 4)), lux=d.lux,
        )

    def terminal(self, x):
        return self.base.terminal(x)

    def terminal_derivatives(self, x):
        return self.base.terminal_derivatives(x)


def test_regularization_recovers_from_indefinite_quu():
    T, umax = 60, 3.0
    cost = DoubleWellControl(pendulum_cost(), r=1.0)
    x0, u0 = np.zeros(2), np.zeros((T, 1))
    # precondition: Q_uu is indefinite at the start (check at the last stage, t = T-1)
    dyn = Pendulum()
    xs = rollout(dyn, x0, u0).xs
    As, Bs = linearize(dyn, xs, u0, 0.0)
    d = quadratize(cost, xs, u0)
    Quu = d.luu[-1] + Bs[-1].T @ d.lxx[-1] @ Bs[-1]
    assert np.linalg.eigvalsh(Quu).min() < 0

    opts = ILQROptions(control_lower=-umax, control_upper=umax)
    res = ilqr(dyn, cost, x0, u0, options=opts)
    first = res.info["log"][0]
    assert first["backward_pass_failures"] > 0
    assert first["regularization"] > opts.regularization_init
    assert res.info["backward_pass_failures"] >= first["backward_pass_failures"]
    assert first["accepted"]  # the regularized pass still produced an accepted step
    hist = np.array(res.cost_history)
    assert np.all(np.diff(hist) <= 0)
    J0 = res.info["initial_cost"]
    assert res.cost < 0.9 * J0
    assert np.abs(res.controls).max() <= umax


# --------------------------------------------------------------------------------------
# Failing lower level
# --------------------------------------------------------------------------------------


class FailingAbove(LTI):
    """``step`` fails (SolverError or NaN) whenever some |u_i| exceeds a threshold."""

    def __init__(self, A, B, threshold, mode):
        super().__init__(A, B)
        self.threshold, self.mode, self.failures = threshold, mode, 0

    def step(self, x, u, t=None):
        if np.abs(u).max() > self.threshold:
            self.failures += 1
            if self.mode == "raise":
                raise SolverError("dual_infeasible", "pretend the cone program failed")
            return np.full(self.nx, np.nan)
        return super().step(x, u, t)


@pytest.mark.parametrize("mode", ["raise", "nan"])
def test_failed_trials_are_rejected_not_propagated(mode):
    # double integrator pushed from rest to x = 1 in 2 s: the LQR (full Newton) step from
    # u = 0 needs |u| up to 1.4, the lower level "fails" above 0.8
    h, T = 0.1, 20
    A = np.array([[1.0, h], [0.0, 1.0]])
    B = np.array([[0.5 * h * h], [h]])
    Q, R, Q_T, goal = np.zeros((2, 2)), [[1e-2]], np.diag([1e2, 1e2]), [1.0, 0.0]
    cost = QuadraticCost(Q, R, Q_T, goal)
    x0, u0 = np.zeros(2), np.zeros((T, 1))
    _, us_star, _ = riccati_lqr(A, B, 2 * Q, 2 * np.array(R), 2 * Q_T, x0 - goal, T)
    assert np.abs(us_star).max() > 1.2  # a full step crosses the threshold
    dyn = FailingAbove(A, B, threshold=0.8, mode=mode)
    res = ilqr(dyn, cost, x0, u0, options=UNBOUNDED)
    assert dyn.failures > 0
    assert res.info["failed_trials"] == dyn.failures  # each failure ended one trial
    assert res.info["trial_failures"]  # messages recorded
    if mode == "raise":
        assert "SolverError" in res.info["trial_failures"][0]
    else:
        assert "non-finite" in res.info["trial_failures"][0]
    assert res.cost < 0.5 * res.info["initial_cost"]
    assert np.all(np.diff(res.cost_history) <= 0)
    assert np.abs(res.controls).max() <= 0.8
    assert np.all(np.isfinite(res.states))


def test_other_exceptions_propagate():
    class Buggy(LTI):
        def step(self, x, u, t=None):
            if np.abs(u).max() > 0.5:
                raise ZeroDivisionError("a bug, not a lower-level failure")
            return super().step(x, u, t)

    A, B, Q, R, Q_T, x0, _ = lti_problem()
    with pytest.raises(ZeroDivisionError):
        ilqr(Buggy(A, B), QuadraticCost(Q, R, Q_T, np.zeros(4)), x0, np.zeros((20, 2)))


def test_failing_initial_rollout_raises_solver_error():
    A, B, Q, R, Q_T, x0, _ = lti_problem()
    dyn = FailingAbove(A, B, threshold=0.1, mode="raise")
    with pytest.raises(SolverError, match="warm-start"):
        ilqr(dyn, QuadraticCost(Q, R, Q_T, np.zeros(4)), x0, np.ones((20, 2)))


# --------------------------------------------------------------------------------------
# Continuation
# --------------------------------------------------------------------------------------


def dead_zone(u, f, eps):
    """Exact (eps = 0) or softplus-smoothed dead zone ``sign(u) max(|u| - f, 0)``."""
    if eps == 0:
        return np.sign(u) * np.maximum(np.abs(u) - f, 0.0), (np.abs(u) > f).astype(float)
    a, b = (u - f) / eps, (-u - f) / eps
    val = eps * (np.logaddexp(0, a) - np.logaddexp(0, b))
    der = expit(a) + expit(b)
    return val, der


class Stiction:
    """Point mass with a dead zone ("stiction") on the force: x+ = x + h g(u), x = [p1, p2].

    ``smoothed(eps)`` returns a *different* object with a softplus dead zone. ``jacobians``
    of either model smooths its derivative with ``kappa`` (0 = exact derivative, which is
    zero inside the dead zone: the exact model alone cannot leave u = 0).
    """

    nx = nu = 2

    def __init__(self, friction=1.0, h=0.1, eps=0.0, log=None, counter=None):
        self.f, self.h, self.eps = friction, h, eps
        self.log = [] if log is None else log
        self.counter = counter  # shared dict {"n": int} or None (own counter)
        self._own = 0

    @property
    def solve_count(self):
        return self.counter["n"] if self.counter is not None else self._own

    def _count(self):
        if self.counter is not None:
            self.counter["n"] += 1
        else:
            self._own += 1

    def step(self, x, u, t=None):
        self._count()
        self.log.append(("step", self.eps, None))
        return x + self.h * dead_zone(u, self.f, self.eps)[0]

    def jacobians(self, x, u, t=None, kappa=None):
        self.log.append(("jacobians", self.eps, kappa))
        smooth = max(self.eps, kappa or 0.0)
        return np.eye(2), self.h * np.diag(dead_zone(u, self.f, smooth)[1])

    def smoothed(self, eps):
        return Stiction(self.f, self.h, eps, self.log, self.counter)


def stiction_cost(goal=(1.0, -0.5)):
    return QuadraticCost(np.diag([0.1, 0.1]), 1e-3 * np.eye(2), 1e3 * np.eye(2), np.array(goal))


def test_continuation_uses_stage_models_and_replays_exact():
    T = 15
    dyn = Stiction()
    schedule = [
        ContinuationStage(kappa=1e-1, dynamics=dyn.smoothed(0.3), max_iterations=30,
                          label="eps=0.3"),
        ContinuationStage(kappa=1e-3),
    ]
    res = ilqr(dyn, stiction_cost(), np.zeros(2), np.zeros((T, 2)), schedule=schedule)
    log = dyn.log
    # the first stage stepped and linearized the smoothed copy, with its kappa
    n1 = sum(1 for e in res.info["log"] if e["stage"] == 0)
    assert n1 >= 1
    assert {e[2] for e in log if e[0] == "jacobians" and e[1] == 0.3} == {1e-1}
    assert {e[2] for e in log if e[0] == "jacobians" and e[1] == 0.0} == {1e-3}
    stage_of_call = [e[1] for e in log]
    first_exact = stage_of_call.index(0.0)
    assert all(s == 0.3 for s in stage_of_call[:first_exact])  # stage 0 only used the copy
    assert all(s == 0.0 for s in stage_of_call[first_exact:])  # then only the exact model
    # the final T calls are the replay of the final controls through the exact model
    assert [e[:2] for e in log[-T:]] == [("step", 0.0)] * T
    xs = rollout(Stiction(), np.zeros(2), res.controls).xs
    np.testing.assert_array_equal(res.states, xs)
    assert res.cost == pytest.approx(stiction_cost().terminal(xs[-1]) + sum(
        stiction_cost().stage(xs[t], res.controls[t], t) for t in range(T)))
    assert [s.kappa for s in res.stages] == [1e-1, 1e-3]
    assert [s.label for s in res.stages] == ["eps=0.3", None]
    assert res.stages[0].iterations == n1 <= 30
    np.testing.assert_allclose(res.states[-1], [1.0, -0.5], atol=2e-2)
    # independent counters on the two objects: every step of both is one solve
    assert res.lower_level_solves == sum(1 for e in log if e[0] == "step")


def test_shared_solve_counter_is_not_double_counted():
    shared = {"n": 0}
    dyn = Stiction(counter=shared)
    schedule = [ContinuationStage(1e-1, dyn.smoothed(0.3), 10), ContinuationStage(1e-3, None, 10)]
    res = ilqr(dyn, stiction_cost(), np.zeros(2), np.zeros((10, 2)), schedule=schedule)
    assert res.lower_level_solves == shared["n"] == res.info["step_calls"]


def test_exact_model_alone_is_stuck_at_zero():
    # the reason for continuation: exact derivative 0 inside the dead zone
    res = ilqr(Stiction(), stiction_cost(), np.zeros(2), np.zeros((10, 2)))
    assert res.stop_reason == "gradient_tolerance"
    np.testing.assert_array_equal(res.controls, 0.0)


@pytest.mark.parametrize("model, message", [
    (object(), "no step"),
    (LTI(np.eye(3), np.ones((3, 2))), "nx=3"),
])
def test_a_stage_model_that_does_not_fit_is_a_clear_error(model, message):
    A, B, Q, R, Q_T, x0, u0 = lti_problem()
    with pytest.raises(InvalidInputError, match=message) as info:
        ilqr(LTI(A, B), QuadraticCost(Q, R, Q_T, np.zeros(4)), x0, u0,
             schedule=[ContinuationStage(kappa=0.0), ContinuationStage(0.0, dynamics=model)])
    assert info.value.field == "schedule[1].dynamics"


class WrongSignBelow(LTI):
    """Jacobians with the wrong sign of B when kappa < threshold (so every step is uphill)."""

    def __init__(self, threshold):
        super().__init__(np.eye(1), np.eye(1))
        self.threshold = threshold

    def jacobians(self, x, u, t=None, kappa=None):
        A, B = super().jacobians(x, u, t, kappa)
        return (A, -B) if (kappa or 0.0) < self.threshold else (A, B)


def test_stalled_stage_retries_with_more_smoothing():
    cost = QuadraticCost([[1.0]], [[1e-3]], [[10.0]], [1.0])
    dyn = WrongSignBelow(threshold=5e-3)
    res = ilqr(dyn, cost, np.zeros(1), np.zeros((5, 1)),
               schedule=[ContinuationStage(kappa=1e-3)],
               options=dict(stall_retries=2, stall_kappa_factor=10.0))
    st = res.stages[0]
    assert st.retries == 1
    assert st.kappa == pytest.approx(1e-2)
    assert res.info["stages"][0]["scheduled_kappa"] == 1e-3
    assert sorted(set(dyn.jacobian_kappas)) == pytest.approx([1e-3, 1e-2])
    assert res.info["log"][0]["attempt"] == 0 and not res.info["log"][0]["accepted"]
    assert res.cost < 0.1 * res.info["initial_cost"]
    assert st.iterations == sum(1 for e in res.info["log"] if e["stage"] == 0)


def test_no_retry_when_disabled():
    cost = QuadraticCost([[1.0]], [[1e-3]], [[10.0]], [1.0])
    dyn = WrongSignBelow(threshold=5e-3)
    res = ilqr(dyn, cost, np.zeros(1), np.zeros((5, 1)),
               schedule=[ContinuationStage(kappa=1e-3, max_iterations=5)],
               options=dict(stall_retries=0))
    assert res.stages[0].retries == 0 and res.stages[0].kappa == 1e-3
    assert set(dyn.jacobian_kappas) == {1e-3}


# --------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------


def brute_force_box_qp(H, g, lo, hi):
    """Enumerate every (free / at lower / at upper) pattern; exact for a convex QP."""
    n = g.size
    best, best_x = np.inf, None
    for pattern in itertools.product(range(3), repeat=n):
        p = np.array(pattern)
        x = np.where(p == 1, lo, np.where(p == 2, hi, 0.0))
        f = p == 0
        if f.any():
            x[f] = np.linalg.solve(H[np.ix_(f, f)], -(g[f] + H[np.ix_(f, ~f)] @ x[~f]))
        if np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12):
            v = x @ g + 0.5 * x @ H @ x
            if v < best:
                best, best_x = v, x
    return best_x


@pytest.mark.parametrize("seed", range(6))
def test_box_qp_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = 4
    M = rng.standard_normal((n, n))
    H = M @ M.T + 0.1 * np.eye(n)
    g = 3 * rng.standard_normal(n)
    lo, hi = -rng.random(n), rng.random(n)
    res = box_qp(H, g, lo, hi, x0=rng.standard_normal(n))
    assert res.ok
    np.testing.assert_allclose(res.x, brute_force_box_qp(H, g, lo, hi), atol=1e-7)
    assert np.all(res.x >= lo) and np.all(res.x <= hi)


def test_box_qp_reports_indefinite_free_block():
    res = box_qp(np.diag([1.0, -1.0]), np.array([0.1, 0.0]), -np.ones(2), np.ones(2),
                 x0=np.array([0.5, 0.2]))
    assert res.status == "not_pd" and not res.ok


def test_backward_pass_clamped_dimensions_get_zero_feedback():
    # nu = 2; u_bar[:, 0] sits at the upper bound and the cost pushes it further up
    T, nx, nu = 3, 2, 2
    As = np.tile(np.eye(nx), (T, 1, 1))
    Bs = np.tile(np.eye(nx, nu), (T, 1, 1))
    us = np.zeros((T, nu))
    us[:, 0] = 1.0
    d = CostDerivatives(
        lx=np.zeros((T + 1, nx)), lu=np.tile([-5.0, 0.3], (T, 1)),
        lxx=np.tile(np.eye(nx), (T + 1, 1, 1)), luu=np.tile(np.eye(nu), (T, 1, 1)),
        lux=np.zeros((T, nu, nx)),
    )
    lower, upper = -np.ones(nu), np.ones(nu)
    bp = backward_pass(As, Bs, d, us, lower, upper, 1e-6)
    assert bp.ok
    assert np.all(bp.clamped[:, 0]) and not np.any(bp.clamped[:, 1])
    np.testing.assert_array_equal(bp.k[:, 0], 0.0)
    np.testing.assert_array_equal(bp.K[:, 0, :], 0.0)
    assert np.all(np.abs(bp.K[:, 1, :]).sum(axis=1) > 0)
    assert np.all(us + bp.k <= upper) and np.all(us + bp.k >= lower)


def _random_lqr(seed, T=12, nx=5, nu=4):
    rng = np.random.default_rng(seed)
    As = np.eye(nx) + 0.2 * rng.standard_normal((T, nx, nx))
    Bs = 0.3 * rng.standard_normal((T, nx, nu))

    def spd(n, k):
        M = rng.standard_normal((k, n, n))
        return M @ M.transpose(0, 2, 1) + 0.1 * np.eye(n)

    d = CostDerivatives(lx=rng.standard_normal((T + 1, nx)), lu=rng.standard_normal((T, nu)),
                        lxx=spd(nx, T + 1), luu=spd(nu, T),
                        lux=0.3 * rng.standard_normal((T, nu, nx)))
    return As, Bs, d, rng.standard_normal((T, nu))


def _passes(As, Bs, d, us, lower, upper, mu):
    from bilevel import sensitivity
    from bilevel.optimizers.ilqr.lqr import plain_backward_pass

    with sensitivity.use_compiled(True):
        compiled = backward_pass(As, Bs, d, us, lower, upper, mu)
    return compiled, plain_backward_pass(As, Bs, d, us, lower, upper, mu)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("bounds", ["none", "wide", "active"])
def test_compiled_backward_pass_agrees_with_plain(seed, bounds):
    """The compiled pass (every feedforward inside the box) and the numpy pass agree to
    1e-12; where the box is active the compiled pass hands over to the numpy one (box QP)."""
    As, Bs, d, us = _random_lqr(seed)
    nu = us.shape[1]
    limit = {"none": np.inf, "wide": 1e3, "active": 0.6}[bounds]
    lower, upper = -limit * np.ones(nu), limit * np.ones(nu)
    us = np.clip(us, lower, upper)
    compiled, plain = _passes(As, Bs, d, us, lower, upper, 1e-6)
    assert compiled.ok and plain.ok
    for field in ("k", "K", "dV"):
        want = getattr(plain, field)
        np.testing.assert_allclose(getattr(compiled, field), want, rtol=0,
                                   atol=1e-12 * max(1.0, np.abs(want).max()))
    assert compiled.gradient_norm == pytest.approx(plain.gradient_norm, rel=1e-12)
    np.testing.assert_array_equal(compiled.clamped, plain.clamped)
    assert compiled.clamped.any() == (bounds == "active")


def test_compiled_backward_pass_fails_where_the_plain_pass_fails():
    """An indefinite Q_uu without a box: both fail at the same time step."""
    As, Bs, d, us = _random_lqr(0)
    d.luu[7] = -10.0 * np.eye(us.shape[1])
    unbounded = np.full(us.shape[1], np.inf)
    compiled, plain = _passes(As, Bs, d, us, -unbounded, unbounded, 1e-6)
    assert not compiled.ok and not plain.ok
    assert compiled.failed_at == plain.failed_at


def test_progress_callback_every_iteration():
    A, B, Q, R, Q_T, x0, u0 = lti_problem()
    calls = []
    res = ilqr(LTI(A, B), QuadraticCost(Q, R, Q_T, np.zeros(4)), x0, u0,
               progress=lambda *a: calls.append(a))
    assert len(calls) == res.iterations
    assert [c[1] for c in calls] == list(range(1, res.iterations + 1))
    assert all(c[0] == 0 for c in calls)
    assert [c[2] for c in calls] == res.cost_history
    assert all(c[3] >= 0 for c in calls)


def test_registry():
    assert get_optimizer("ilqr") is ilqr
    assert "ilqr" in optimizers
    assert optimizers.kind == "optimizer" and optimizers.group == "bilevel.optimizers"
    with pytest.raises(PluginNotFound, match="ilqr"):
        get_optimizer("nope")


def test_u_init_is_clipped_into_the_box():
    A, B, Q, R, Q_T, x0, u0 = lti_problem()
    dyn = LTI(A, B)
    res = ilqr(dyn, QuadraticCost(Q, R, Q_T, np.zeros(4)), x0, 100 * np.ones_like(u0))
    assert res.info["u_init_clipped"]
    assert np.abs(np.array(dyn.step_us)).max() <= 50


# --------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(max_iterations=0), "max_iterations"),
        (dict(max_iterations=2.5), "max_iterations"),
        (dict(max_iterations=True), "max_iterations"),
        (dict(cost_tolerance=0.0), "cost_tolerance"),
        (dict(cost_tolerance=float("nan")), "cost_tolerance"),
        (dict(gradient_tolerance=-1e-6), "gradient_tolerance"),
        (dict(regularization_min=0.0), "regularization_min"),
        (dict(regularization_max=1e-10), "regularization_max"),
        (dict(regularization_init=1e11), "regularization_init"),
        (dict(regularization_factor=1.0), "regularization_factor"),
        (dict(line_search_steps=0), "line_search_steps"),
        (dict(line_search_min_step=2.0), "line_search_min_step"),
        (dict(line_search_armijo=1.0), "line_search_armijo"),
        (dict(control_lower=5.0, control_upper=1.0), "control_upper"),
        (dict(control_lower=[0.0, float("nan")]), "control_lower"),
        (dict(control_lower=[-1.0, -1.0], control_upper=[1.0, 1.0, 1.0]), "control_upper"),
        (dict(control_lower="low"), "control_lower"),
        (dict(stall_retries=-1), "stall_retries"),
        (dict(stall_kappa_factor=0.5), "stall_kappa_factor"),
    ],
)
def test_bad_options_name_the_field(kwargs, field):
    with pytest.raises(InvalidInputError) as info:
        ILQROptions(**kwargs)
    assert info.value.field == field
    assert field in str(info.value)
    with pytest.raises(InvalidInputError) as info:  # the same through a config mapping
        ILQROptions.from_mapping(kwargs)
    assert info.value.field == field


def test_unknown_option_key():
    with pytest.raises(ConfigError) as info:
        ILQROptions.from_mapping({"max_iter": 3})
    assert info.value.field == "max_iter"
    table = {"name": "ilqr", "kappa_schedule": [1e-3], "max_iterations": 3}
    assert ILQROptions.from_mapping(table, ignore=("name", "kappa_schedule")).max_iterations == 3


def test_option_defaults_and_alphas():
    o = ILQROptions()
    assert (o.max_iterations, o.cost_tolerance, o.gradient_tolerance) == (100, 1e-6, 1e-6)
    assert (o.regularization_init, o.regularization_min, o.regularization_max) == (
        1e-6, 1e-9, 1e10)
    assert (o.line_search_steps, o.stall_retries, o.stall_kappa_factor) == (4, 2, 10.0)
    assert (o.line_search, o.line_search_first_step, o.line_search_growth) == (
        "interpolating", "previous", 2.0)
    assert (o.regularization_decrease_step, o.regularization_decrease_ratio) == (0.5, 0.5)
    assert (o.expected_decrease_stop, o.intermediate_cost_tolerance, o.stagnation_window) == (
        True, 1e-4, 5)
    a = ILQROptions(line_search_steps=10).alphas()
    assert a[0] == 1.0 and a[-1] == pytest.approx(1e-3) and a.size == 10
    assert np.all(np.diff(a) < 0)
    lo, hi = ILQROptions(control_lower=[-1, -2], control_upper=3).control_bounds(2)
    np.testing.assert_array_equal(lo, [-1, -2])
    np.testing.assert_array_equal(hi, [3, 3])


def test_bad_inputs_name_the_field():
    A, B, Q, R, Q_T, x0, u0 = lti_problem()
    cost = QuadraticCost(Q, R, Q_T, np.zeros(4))
    cases = [
        (dict(x0=np.zeros(3)), "x0"),
        (dict(u_init=np.zeros((20, 3))), "u_init"),
        (dict(u_init=np.zeros((0, 2))), "u_init"),
        (dict(options=ILQROptions(control_lower=[-1, -1, -1])), "control_lower"),
        (dict(options=42), "options"),
        (dict(schedule=[]), "schedule"),
        (dict(schedule=[ContinuationStage(kappa=-1.0)]), "schedule[0].kappa"),
        (dict(schedule=[ContinuationStage(kappa=0.0, max_iterations=0)]),
         "schedule[0].max_iterations"),
        (dict(cost=object()), "cost"),
    ]
    for change, field in cases:
        args = dict(x0=x0, u_init=u0, cost=cost)
        kw = {}
        for k, v in change.items():
            (args if k in args else kw)[k] = v
        with pytest.raises(InvalidInputError) as info:
            ilqr(LTI(A, B), args["cost"], args["x0"], args["u_init"], **kw)
        assert info.value.field == field, change


# --------------------------------------------------------------------------------------
# Box rotation (the real lower level): a short smoke run, not a convergence study
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("contact_model", ["point", "fdlc"])
def test_box_rotation_smoke(contact_model):
    from bilevel.costs import box_rotation_cost
    from bilevel.dynamics import make_dynamics

    cfg = {} if contact_model == "point" else {"contact_model": {"name": "fdlc", "n_points": 2}}
    # Anitescu's cone: one lower-level program per step, which the solve count below uses
    dyn = make_dynamics({**cfg, "task": {"contact_friction": "anitescu"}})
    T, N = 26, dyn.n_points
    u0 = np.zeros((T, dyn.nu))
    u0[:, 0::2] = 1.0 / N  # the paper's initial guess: equal force along +x on each point
    cost = box_rotation_cost(dyn, np.deg2rad(20.0), horizon=T)
    schedule = [ContinuationStage(1e-3, dynamics=dyn.smoothed(1e-3), max_iterations=3),
                ContinuationStage(1e-7, max_iterations=2)]
    exact_before = dyn.solve_count
    res = ilqr(dyn, cost, dyn.x0, u0, schedule=schedule)
    exact_solves = dyn.solve_count - exact_before
    assert res.info["stages"][0]["cost"] < res.info["stages"][0]["initial_cost"]
    assert res.states[-1, 0] > 0.01  # the box turned (toward the goal)
    # the result is a replay through the exact model
    np.testing.assert_allclose(res.states, rollout(dyn, dyn.x0, res.controls).xs, atol=1e-12)
    assert np.abs(res.controls).max() <= 50.0
    # solves of the exact model are part of the total; the smoothed copy's add to it
    assert 0 < exact_solves < res.lower_level_solves
    # every solve comes from a step or Jacobian call; the dynamics' cache of recent
    # steps answers some of them without a new solve
    assert 0 < res.lower_level_solves <= res.info["step_calls"] + res.info["jacobian_calls"]


def test_early_rejection_keeps_the_same_solution():
    """With a nonnegative cost a trial is stopped once its partial cost exceeds the bound;
    the accepted iterates, and so the result, are those of full rollouts."""
    from bilevel.costs import QuadraticCost

    class Pendulum:
        nx, nu, h = 2, 1, 0.1

        def step(self, x, u, t=None):
            return np.array([x[0] + self.h * x[1], x[1] + self.h * (-9.81 * np.sin(x[0]) + u[0])])

        def jacobians(self, x, u, t=None, kappa=None):
            A = np.array([[1.0, self.h], [-self.h * 9.81 * np.cos(x[0]), 1.0]])
            return A, np.array([[0.0], [self.h]])

    cost = QuadraticCost(np.diag([1.0, 0.1]), np.eye(1) * 1e-2, np.diag([100.0, 10.0]),
                         np.array([np.pi, 0.0]))
    assert cost.nonnegative

    class Opaque:  # the same cost without the nonnegativity promise
        def __getattr__(self, name):
            if name == "nonnegative":
                raise AttributeError(name)
            return getattr(cost, name)

    # the fixed grid: the next step length does not depend on the rejected trial's cost
    kwargs = dict(options={"control_lower": -5.0, "control_upper": 5.0, "max_iterations": 60,
                           "line_search": "backtracking", "line_search_steps": 10})
    fast = ilqr(Pendulum(), cost, np.zeros(2), np.zeros((30, 1)), **kwargs)
    full = ilqr(Pendulum(), Opaque(), np.zeros(2), np.zeros((30, 1)), **kwargs)
    np.testing.assert_array_equal(fast.controls, full.controls)
    assert fast.cost_history == full.cost_history
    assert fast.info["step_calls"] < full.info["step_calls"]


# --------------------------------------------------------------------------------------
# The interface: one rollout function, the time index, stage models
# --------------------------------------------------------------------------------------


class TimeVarying:
    """x+ = A x + (1 + 0.5 t) B u: the step depends on t, and every call is recorded."""

    def __init__(self, A, B, name="tv", events=None):
        self.A, self.B = np.asarray(A, float), np.asarray(B, float)
        self.nx, self.nu = self.B.shape
        self.name = name
        self.events = [] if events is None else events

    def B_t(self, t):
        return (1.0 + 0.5 * t) * self.B

    def step(self, x, u, t=None):
        self.events.append((self.name, "step", t, np.array(x), np.array(u)))
        return self.A @ x + self.B_t(t) @ u

    def jacobians(self, x, u, t=None, kappa=None):
        self.events.append((self.name, "jacobians", t, np.array(x), np.array(u)))
        return self.A.copy(), self.B_t(t)


def time_varying_riccati(A, Bt, Q, R, Q_T, x0, T):
    P, gains = Q_T, []
    for t in reversed(range(T)):
        B = Bt(t)
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        gains.append(K)
        P = Q + A.T @ P @ A - A.T @ P @ B @ K
    gains.reverse()
    xs, us = [np.asarray(x0, float)], []
    for t in range(T):
        us.append(-gains[t] @ xs[-1])
        xs.append(A @ xs[-1] + Bt(t) @ us[-1])
    return np.array(xs), np.array(us)


def test_the_time_index_reaches_every_step_and_jacobian():
    A, B, Q, R, Q_T, x0, u_init = lti_problem(seed=3, T=12)
    T = u_init.shape[0]
    dyn = TimeVarying(A, B)
    res = ilqr(dyn, QuadraticCost(Q, R, Q_T, np.zeros(4)), x0, u_init,
               options=dict(gradient_tolerance=1e-12, expected_decrease_stop=False,
                            **UNBOUNDED))
    steps = [e for e in dyn.events if e[1] == "step"]
    jacs = [e for e in dyn.events if e[1] == "jacobians"]
    # every rollout (initial, trials, replay) runs t = 0..T-1 in order; a trial may stop
    # early only for a partial cost above its bound, and then restarts at t = 0
    ts = [e[2] for e in steps]
    assert all(isinstance(t, int) for t in ts)
    for prev, t in zip(ts, ts[1:]):
        assert t == prev + 1 or t == 0
    assert ts[:T] == list(range(T)) and ts[-T:] == list(range(T))
    # each step's t is the index of its state: the state passed at t=0 is x0
    assert all(np.array_equal(e[3], x0) for e in steps if e[2] == 0)
    # linearizations go from T-1 down to 0, at the states of an accepted trajectory
    assert [e[2] for e in jacs] == list(range(T - 1, -1, -1)) * (len(jacs) // T)
    # the optimum is the time-varying LQR solution, which a wrong t would miss
    xs_star, us_star = time_varying_riccati(A, dyn.B_t, 2 * Q, 2 * R, 2 * Q_T, x0, T)
    np.testing.assert_allclose(res.controls, us_star, atol=1e-7)
    np.testing.assert_allclose(res.states, xs_star, atol=1e-7)


def test_the_rollouts_agree_open_loop_closed_loop_and_replay():
    dyn = Pendulum()
    cost = pendulum_cost()
    T = 40
    rng = np.random.default_rng(4)
    x0 = np.array([0.1, 0.0])
    us = rng.uniform(-2, 2, (T, 1))
    lower, upper = -np.full(1, 3.0), np.full(1, 3.0)
    nominal = rollout(dyn, x0, us, cost=cost)
    assert nominal.completed
    assert nominal.cost == pytest.approx(
        sum(cost.stage(nominal.xs[t], us[t], t) for t in range(T)) + cost.terminal(nominal.xs[T]),
        rel=1e-14)
    # alpha = 0 around the nominal trajectory is the open-loop rollout, bit for bit
    k = rng.standard_normal((T, 1))
    K = rng.standard_normal((T, 1, 2))
    same = rollout(dyn, x0, us, cost=cost, feedback=Feedback(nominal.xs, k, K, 0.0),
                   lower=lower, upper=upper)
    np.testing.assert_array_equal(same.xs, nominal.xs)
    np.testing.assert_array_equal(same.us, us)
    assert same.cost == nominal.cost
    # a closed-loop trial is the open-loop rollout of the controls it applied
    trial = rollout(dyn, x0, us, cost=cost, feedback=Feedback(nominal.xs, k, 0.1 * K, 0.5),
                    lower=lower, upper=upper)
    assert not np.array_equal(trial.us, us) and np.abs(trial.us).max() <= 3.0
    again = rollout(dyn, x0, trial.us, cost=cost)
    np.testing.assert_array_equal(again.xs, trial.xs)
    assert again.cost == trial.cost
    # the result is the replay of its controls: the last accepted trial, through the same
    # (only) model, with the same cost
    res = ilqr(Pendulum(), cost, x0, us, options=dict(control_lower=-3.0, control_upper=3.0))
    replay = rollout(Pendulum(), x0, res.controls, cost=cost)
    np.testing.assert_array_equal(res.states, replay.xs)
    assert res.cost == replay.cost == res.cost_history[-1]
    # early rejection: a bound below the first stage cost stops at t = 0 with cost inf
    stopped = rollout(dyn, x0, us, cost=cost, reject_above=0.5 * cost.stage(x0, us[0], 0))
    assert stopped.xs is None and stopped.cost == np.inf and stopped.failure is None


def test_a_stage_model_is_used_for_its_stages_only():
    A, B, Q, R, Q_T, x0, u_init = lti_problem(seed=5, T=8)
    T = u_init.shape[0]
    events: list = []
    problem = TimeVarying(A, B, "problem", events)
    other = TimeVarying(A, 0.9 * B, "other", events)
    schedule = [ContinuationStage(1e-2, dynamics=other, max_iterations=2, label="other"),
                ContinuationStage(0.0, max_iterations=2),
                ContinuationStage(1e-3, dynamics=other, max_iterations=2)]
    res = ilqr(problem, QuadraticCost(Q, R, Q_T, np.zeros(4)), x0, u_init, schedule=schedule,
               options=UNBOUNDED)
    names = [e[0] for e in events]
    # three contiguous blocks (other, problem, other) and the replay through the problem
    blocks = [n for i, n in enumerate(names) if i == 0 or names[i - 1] != n]
    assert blocks == ["other", "problem", "other", "problem"]
    assert names[-T:] == ["problem"] * T and all(e[1] == "step" for e in events[-T:])
    assert [s.label for s in res.stages] == ["other", None, None]
    assert [s["own_dynamics"] for s in res.info["stages"]] == [True, False, True]
    # the result is the problem's replay although the last stage optimized `other`
    np.testing.assert_array_equal(res.states, rollout(TimeVarying(A, B), x0, res.controls).xs)
    assert res.info["final_stage_cost"] != res.cost



def test_linear_quadratic_converges_in_one_full_newton_step():
    A, B, Q, R, Q_T, x0, u_init = lti_problem(seed=6)
    T = u_init.shape[0]
    dyn = LTI(A, B)
    res = ilqr(dyn, QuadraticCost(Q, R, Q_T, np.zeros(4)), x0, u_init, options=UNBOUNDED)
    accepted = [e for e in res.info["log"] if e["accepted"]]
    assert len(accepted) == 1
    assert accepted[0]["alpha"] == 1.0 and accepted[0]["trials"] == 1
    assert res.info["rejected_trials"] == 0
    # the exact model predicts the decrease of a linear-quadratic step
    assert accepted[0]["actual_decrease"] == pytest.approx(accepted[0]["expected_decrease"],
                                                           rel=1e-9)
    # then the model promises less than the cost tolerance: stop without another rollout
    assert res.converged and res.stop_reason == "expected_decrease"
    assert len(dyn.step_us) == 3 * T  # initial rollout, the one trial, the replay
    _, us_star, J_star = riccati_lqr(A, B, 2 * Q, 2 * R, 2 * Q_T, x0, T)
    assert res.cost == pytest.approx(0.5 * J_star, rel=1e-6)
    np.testing.assert_allclose(res.controls, us_star, atol=1e-4)


class Cubic:
    """x+ = x + u + b u^3 (one state, one control): the Gauss-Newton step from u = 0 is
    far too long, by a factor 5 for b = 100 and a unit goal."""

    nx = nu = 1

    def __init__(self, b):
        self.b = b

    def step(self, x, u, t=None):
        return x + u + self.b * u**3

    def jacobians(self, x, u, t=None, kappa=None):
        return np.eye(1), np.array([[1.0 + 3.0 * self.b * u[0] ** 2]])


@pytest.mark.parametrize("b", [100.0, 1e3, 1e4])
def test_interpolating_line_search_needs_fewer_trials_than_the_grid(b):
    # J(u) = 1e3 (u + b u^3 - 1)^2 + a small control cost. From u = 0 the Gauss-Newton
    # model's minimizer is alpha = 1; the true one is the root of alpha + b alpha^3 = 1
    # (0.2 for b = 100): the full step overshoots by a factor 5 to 20.
    cost = QuadraticCost([[0.0]], [[1e-6]], [[1e3]], [1.0])
    common = dict(control_lower=-10.0, control_upper=10.0, line_search_steps=10,
                  cost_tolerance=1e-10, max_iterations=50)
    grid = ilqr(Cubic(b), cost, np.zeros(1), np.zeros((1, 1)),
                options=dict(line_search="backtracking", **common))
    interp = ilqr(Cubic(b), cost, np.zeros(1), np.zeros((1, 1)),
                  options=dict(line_search="interpolating", **common))
    first_grid, first_interp = grid.info["log"][0], interp.info["log"][0]
    assert first_interp["trials"] < first_grid["trials"]
    if b == 100.0:
        # the grid rejects 1 and 0.46 (J = 1e7 and 9e4 against J(0) = 1e3) and accepts 0.22;
        # the parabola through J(0), J'(0) and J(1) has its minimum near 1e-4, clamped to
        # 0.1 alpha: J(0.1) = 640, accepted
        assert (first_grid["trials"], first_grid["alpha"]) == (3, pytest.approx(0.2154,
                                                                                abs=1e-4))
        assert (first_interp["trials"], first_interp["alpha"]) == (2, pytest.approx(0.1))
    # both reach the same optimum (the root of u + b u^3 = 1, moved < 1e-6 by R)
    root = np.roots([b, 0.0, 1.0, -1.0])
    u_star = float(root[np.argmin(np.abs(root.imag))].real)
    for res in (grid, interp):
        assert res.converged
        assert res.controls[0, 0] == pytest.approx(u_star, abs=1e-5)


def test_stagnation_is_the_average_decrease_over_a_window():
    from bilevel.optimizers.ilqr.continuation import CountedModel
    from bilevel.optimizers.ilqr.solver import RunLog, StageSolver

    A, B, Q, R, Q_T, x0, u_init = lti_problem(seed=7, T=5)
    opts = ILQROptions(stagnation_window=3, cost_tolerance=1e-3, **UNBOUNDED)
    lower, upper = opts.control_bounds(2)

    def solver():
        return StageSolver(CountedModel(LTI(A, B)), QuadraticCost(Q, R, Q_T, np.zeros(4)), x0,
                           u_init, 0.0, opts, lower, upper, RunLog(0.0, None), 0, 0)

    s = solver()
    J0 = s.J
    # accepted, rejected, rejected: a decrease of 0.5% over 3 iterations, above 3 * 1e-3
    for _ in range(3):
        s.J = 0.995 * J0
        assert not s.stagnated()
    s.J = 0.995 * J0 * (1 - 4e-4)  # the last 3 iterations: 4e-4 < 3e-3 relative
    assert s.stagnated()
    # an attempt that never moved does not stagnate (it ends on regularization_max)
    s = solver()
    assert not any(s.stagnated() for _ in range(10))


def test_a_run_that_never_moves_is_not_converged():
    cost = QuadraticCost([[1.0]], [[1e-3]], [[10.0]], [1.0])
    res = ilqr(WrongSignBelow(threshold=5e-3), cost, np.zeros(1), np.zeros((5, 1)),
               schedule=[ContinuationStage(kappa=1e-3)], options=dict(stall_retries=0))
    assert res.stop_reason == "regularization_max" and not res.converged
    assert not any(e["accepted"] for e in res.info["log"])


def test_interpolated_step_is_the_parabola_minimizer_within_its_safeguards():
    from bilevel.optimizers.ilqr.line_search import interpolated_step

    # phi(a) = 1 - 2 a + 4 a^2: minimum at 0.25; a trial at 1 costs 3, at 0.8 costs 1.96
    assert interpolated_step(1.0, 1.0, -2.0, 3.0) == pytest.approx(0.25)
    assert interpolated_step(0.8, 1.0, -2.0, 1.96) == pytest.approx(0.25)
    assert interpolated_step(1.0, 1.0, -2.0, 1e6) == pytest.approx(0.1)  # at most / 10
    assert interpolated_step(1.0, 1.0, -2.0, 0.9) == pytest.approx(0.5)  # at least / 2
    assert interpolated_step(1.0, 1.0, -2.0, None) == pytest.approx(0.1)  # failed rollout
    assert interpolated_step(1.0, 1.0, 0.0, 3.0) == pytest.approx(0.5)  # no descent slope
