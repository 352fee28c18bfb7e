"""Tests of the model-predictive controller (bilevel.mpc) on analytic systems.

The linear-quadratic cases have known receding solutions, computed here by an independent
Riccati recursion: shrinking-horizon MPC on the exact model is the finite-horizon LQR
(open loop without disturbances, its feedback law with them), and receding-horizon MPC of
length N applies the horizon-N LQR gain.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from bilevel.costs import QuadraticCost
from bilevel.errors import InvalidInputError, SolverError
from bilevel.mpc import (
    MPC,
    OpenLoop,
    ReplanRecord,
    WindowCost,
    WindowDynamics,
    shift_controls,
    simulate,
    stage_budget,
    timing_summary,
    window_bounds,
)
from bilevel.optimizers import ContinuationStage, ilqr
from bilevel.optimizers.base import OptimizerResult

#: iLQR settings under which an LQ problem is solved to rounding (two Newton steps)
EXACT = dict(control_lower=-np.inf, control_upper=np.inf, gradient_tolerance=1e-12,
             cost_tolerance=1e-14, regularization_init=1e-14, regularization_min=1e-14)


# --------------------------------------------------------------------------------------
# Systems (step takes the time index t, as the dynamics protocol says)
# --------------------------------------------------------------------------------------


class LTI:
    """x+ = A x + B u (+ drift[t], a known time-varying term), recording the time indices."""

    def __init__(self, A, B, drift=None):
        self.A, self.B = np.asarray(A, float), np.asarray(B, float)
        self.nx, self.nu = self.B.shape
        self.drift = drift
        self.times: list[int | None] = []

    def step(self, x, u, t=None):
        self.times.append(t)
        x_next = self.A @ x + self.B @ u
        return x_next if self.drift is None else x_next + self.drift[t]

    def jacobians(self, x, u, t=None, kappa=None):
        return self.A.copy(), self.B.copy()


class WrongSignAtSmallKappa(LTI):
    """Jacobians with the sign of B flipped below kappa = 1e-3: iLQR stalls there."""

    def jacobians(self, x, u, t=None, kappa=None):
        sign = 1.0 if kappa is not None and kappa >= 1e-3 else -1.0
        return self.A.copy(), sign * self.B


class Pendulum:
    """Damped pendulum, semi-implicit Euler (theta = 0 hangs down), unit mass and length."""

    nx, nu = 2, 1

    def __init__(self, h=0.05, g=9.81, b=0.1):
        self.h, self.g, self.b = h, g, b

    def step(self, x, u, t=None):
        th, om = x
        om2 = om + self.h * (-self.g * np.sin(th) - self.b * om + u[0])
        return np.array([th + self.h * om2, om2])

    def jacobians(self, x, u, t=None, kappa=None):
        th, _ = x
        h = self.h
        dom = np.array([-h * self.g * np.cos(th), 1 - h * self.b])
        return np.array([[1 + h * dom[0], h * dom[1]], dom]), np.array([[h * h], [h]])


def pendulum_cost():
    return QuadraticCost(np.diag([0.1, 0.01]), np.array([[0.01]]), np.diag([100.0, 10.0]),
                         np.array([np.pi, 0.0]))


def lq_problem(seed=0, nx=3, nu=2, T=15):
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.1 * rng.standard_normal((nx, nx))
    B = 0.5 * rng.standard_normal((nx, nu))
    M = rng.standard_normal((nx, nx))
    Q = M @ M.T / nx + 0.1 * np.eye(nx)
    R = 0.1 * np.eye(nu)
    Q_T = 10.0 * np.eye(nx)
    x0 = rng.standard_normal(nx)
    goal = rng.standard_normal(nx)
    x_ref = rng.standard_normal((T, nx))  # a different reference row at every stage
    return A, B, Q, R, Q_T, x0, goal, x_ref


def riccati_tracking(A, B, Q, R, Q_T, goal, x_ref, T, drift=None):
    """Independent finite-horizon LQR for ``sum (x_t - r_t)'Q(x_t - r_t) + u'Ru +
    (x_T - g)'Q_T(x_T - g)`` (no 1/2), ``x+ = Ax + Bu + c_t``: ``u_t = -K_t x_t + k_t``.

    With ``V_t(x) = x'P_t x - 2 s_t'x + const``: ``P_T = Q_T``, ``s_T = Q_T g``; at ``t``,
    ``s~ = s_{t+1} - P_{t+1} c_t``, ``M = R + B'PB``, ``K_t = M^-1 B'PA``,
    ``k_t = M^-1 B's~``, ``P_t = Q + A'P(A - BK_t)``, ``s_t = Q r_t + (A - B K_t)'s~``.
    """
    P, s = Q_T, Q_T @ goal
    gains, offsets = [], []
    for t in range(T - 1, -1, -1):
        if drift is not None:
            s = s - P @ drift[t]
        M = R + B.T @ P @ B
        K = np.linalg.solve(M, B.T @ P @ A)
        k = np.linalg.solve(M, B.T @ s)
        gains.append(K)
        offsets.append(k)
        s = Q @ x_ref[t] + (A - B @ K).T @ s
        P = Q + A.T @ P @ (A - B @ K)
    return gains[::-1], offsets[::-1]


def lqr_gain(A, B, Q, R, Q_T, N):
    """First gain of the horizon-N regulator ``u_0 = -K x_0``."""
    P = Q_T
    for _ in range(N):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    return K


def rollout_policy(A, B, gains, offsets, x0, disturbance=None):
    """``u_t = -K_t x_t + k_t``, ``x+ = A x + B u + w_t`` (``w``: drift and disturbance)."""
    xs, us = [np.asarray(x0, float)], []
    for t in range(len(gains)):
        us.append(-gains[t] @ xs[-1] + offsets[t])
        w = 0.0 if disturbance is None else disturbance[t]
        xs.append(A @ xs[-1] + B @ us[-1] + w)
    return np.array(xs), np.array(us)


# --------------------------------------------------------------------------------------
# Linear-quadratic: the known receding solutions
# --------------------------------------------------------------------------------------


def test_shrinking_mpc_on_exact_model_is_the_open_loop_lqr_trajectory():
    # time-varying cost (a reference row per stage) and dynamics (a drift per step): both
    # must be seen in absolute time by every window
    A, B, Q, R, Q_T, x0, goal, x_ref = lq_problem()
    T = x_ref.shape[0]
    drift = 0.3 * np.random.default_rng(11).standard_normal((T, A.shape[0]))
    gains, offsets = riccati_tracking(A, B, Q, R, Q_T, goal, x_ref, T, drift=drift)
    xs_star, us_star = rollout_policy(A, B, gains, offsets, x0, disturbance=drift)
    cost = QuadraticCost(Q, R, Q_T, goal, x_ref=x_ref)
    model = LTI(A, B, drift)
    controller = MPC(model, cost, horizon=None, max_iterations=5, options=EXACT)
    loop = simulate(controller, model.step, x0, T, u_init=np.zeros((T, 2)))
    np.testing.assert_allclose(loop.states, xs_star, rtol=0, atol=1e-8)
    np.testing.assert_allclose(loop.controls, us_star, rtol=0, atol=1e-8)
    assert [(r.t, r.end) for r in loop.records] == [(t, T) for t in range(T)]
    # the optimizer called the model in absolute time: window s of the replan at t is t + s
    assert set(model.times) == set(range(T))
    # after the first replan the shifted plan is already optimal: replans do not change it
    # (iLQR may spend its budget on rejected rounding-level steps)
    for r in loop.records[1:]:
        assert r.predicted_cost == pytest.approx(r.initial_cost, rel=1e-12, abs=1e-12)


STAGES_CARRY_DYNAMICS = "dynamics" in {f.name for f in dataclasses.fields(ContinuationStage)}


@pytest.mark.skipif(not STAGES_CARRY_DYNAMICS,
                    reason="ContinuationStage has no forward model of its own here")
def test_a_stage_forward_model_sees_absolute_time_too():
    A, B, Q, R, Q_T, x0, goal, x_ref = lq_problem(seed=6)
    T = x_ref.shape[0]
    drift = 0.3 * np.random.default_rng(12).standard_normal((T, A.shape[0]))
    gains, offsets = riccati_tracking(A, B, Q, R, Q_T, goal, x_ref, T, drift=drift)
    xs_star, _ = rollout_policy(A, B, gains, offsets, x0, disturbance=drift)
    cost = QuadraticCost(Q, R, Q_T, goal, x_ref=x_ref)
    stage_model = LTI(A, B, drift)  # the stage optimizes on its own copy of the model
    controller = MPC(LTI(A, B, drift), cost, max_iterations=5, options=EXACT,
                     schedule=[ContinuationStage(kappa=0.0, dynamics=stage_model)])
    loop = simulate(controller, LTI(A, B, drift).step, x0, T, u_init=np.zeros((T, 2)))
    np.testing.assert_allclose(loop.states, xs_star, rtol=0, atol=1e-8)
    assert stage_model.times  # the stage's model was the one optimized on


def test_receding_mpc_applies_the_horizon_n_lqr_gain():
    A, B, Q, R, Q_T, x0, _, _ = lq_problem(seed=1)
    T, N = 20, 6
    rng = np.random.default_rng(7)
    w = 0.3 * rng.standard_normal((T, A.shape[0]))  # varied states along the loop
    cost = QuadraticCost(Q, R, Q_T, np.zeros(A.shape[0]))
    controller = MPC(LTI(A, B), cost, horizon=N, max_iterations=5, options=EXACT)
    loop = simulate(controller, lambda x, u, t: A @ x + B @ u + w[t], x0, T,
                    u_init=np.zeros((T, 2)))
    for t in range(T):
        n = min(N, T - t)  # the last windows shrink to the problem's end
        assert loop.records[t].end - loop.records[t].t == n
        expected = -lqr_gain(A, B, Q, R, Q_T, n) @ loop.states[t]
        np.testing.assert_allclose(loop.controls[t], expected, rtol=0, atol=1e-8)
    # the gain of horizon N differs from the full-horizon one: the window length matters
    assert np.abs(lqr_gain(A, B, Q, R, Q_T, N) - lqr_gain(A, B, Q, R, Q_T, T)).max() > 1e-3


def test_shrinking_mpc_under_disturbance_is_the_lqr_feedback_law_and_beats_open_loop():
    A, B, Q, R, Q_T, x0, goal, x_ref = lq_problem(seed=2)
    T = x_ref.shape[0]
    gains, offsets = riccati_tracking(A, B, Q, R, Q_T, goal, x_ref, T)
    w = 0.2 * np.random.default_rng(3).standard_normal((T, A.shape[0]))
    cost = QuadraticCost(Q, R, Q_T, goal, x_ref=x_ref)

    def plant(x, u, t):
        return A @ x + B @ u + w[t]

    controller = MPC(LTI(A, B), cost, max_iterations=5, options=EXACT)
    mpc = simulate(controller, plant, x0, T, u_init=np.zeros((T, 2)))
    xs_fb, us_fb = rollout_policy(A, B, gains, offsets, x0, disturbance=w)
    np.testing.assert_allclose(mpc.controls, us_fb, rtol=0, atol=1e-8)
    np.testing.assert_allclose(mpc.states, xs_fb, rtol=0, atol=1e-8)
    _, us_plan = rollout_policy(A, B, gains, offsets, x0)  # the open-loop optimal plan
    open_loop = simulate(OpenLoop(), plant, x0, T, u_init=us_plan, cost=cost)
    assert open_loop.timing is None and open_loop.records == []
    assert mpc.cost < open_loop.cost


def test_mpc_beats_open_loop_under_model_mismatch():
    # With a wrong model feedback is not better on every problem (the replans trust the
    # model), so the claim is over 20 seeded problems: a wrong A (+5 % noise) and B (x0.8).
    ratios = []
    for seed in range(20):
        A, B, Q, R, Q_T, x0, goal, x_ref = lq_problem(seed=seed)
        T = x_ref.shape[0]
        rng = np.random.default_rng(100 + seed)
        A_true, B_true = A + 0.05 * rng.standard_normal(A.shape), 0.8 * B

        def plant(x, u, t, A_true=A_true, B_true=B_true):
            return A_true @ x + B_true @ u

        cost = QuadraticCost(Q, R, Q_T, goal, x_ref=x_ref)
        plan = ilqr(LTI(A, B), cost, x0, np.zeros((T, 2)), options=EXACT)
        open_loop = simulate(OpenLoop(), plant, x0, T, u_init=plan.controls, cost=cost)
        controller = MPC(LTI(A, B), cost, max_iterations=3, options=EXACT)
        mpc = simulate(controller, plant, x0, T, u_init=plan.controls)
        # with the plan as warm start the first replan returns the plan itself
        np.testing.assert_allclose(mpc.controls[0], plan.controls[0], rtol=0, atol=1e-9)
        ratios.append(mpc.cost / open_loop.cost)
    assert sum(r < 1 for r in ratios) >= 18
    assert np.median(ratios) < 0.5


# --------------------------------------------------------------------------------------
# Nonlinear: warm start, budget, time limit
# --------------------------------------------------------------------------------------


def _pendulum_loop(**mpc_kwargs):
    T = 40
    model = Pendulum()
    w = 0.02 * np.random.default_rng(0).standard_normal((T, 2))
    controller = MPC(model, pendulum_cost(), options=dict(control_lower=-6, control_upper=6),
                     **mpc_kwargs)
    return simulate(controller, lambda x, u, t: model.step(x, u, t) + w[t], np.zeros(2), T,
                    u_init=np.zeros((T, 1)))


def test_warm_start_needs_fewer_iterations_than_cold_start():
    warm = _pendulum_loop(max_iterations=50, warm_start=True)
    cold = _pendulum_loop(max_iterations=50, warm_start=False)
    assert abs(warm.states[-1, 0] - np.pi) < 0.1  # the swing-up succeeds
    assert abs(cold.states[-1, 0] - np.pi) < 0.1
    its_warm = sum(r.iterations for r in warm.records)
    its_cold = sum(r.iterations for r in cold.records)
    assert its_warm < its_cold
    # identical first replans (both start from u_init)
    assert warm.records[0].iterations == cold.records[0].iterations


def test_iteration_budget_is_respected():
    loop = _pendulum_loop(max_iterations=2)
    its = [r.iterations for r in loop.records]
    assert max(its) == 2  # the limit binds ...
    assert all(r.iteration_limit == 2 for r in loop.records)  # ... and is never exceeded
    assert any(r.stop_reason == "max_iterations" for r in loop.records)


def test_budget_counts_every_stage():
    loop = _pendulum_loop(max_iterations=3, schedule=[ContinuationStage(kappa=0.0),
                                                      ContinuationStage(kappa=0.0)])
    assert max(r.iterations for r in loop.records) == 3


def test_budget_holds_when_the_optimizer_would_restart_a_stalled_stage():
    A, B = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]])
    cost = QuadraticCost(np.eye(2), 0.01 * np.eye(1), 10 * np.eye(2), np.zeros(2))
    model = WrongSignAtSmallKappa(A, B)
    x0, us = np.array([1.0, 0.0]), np.zeros((10, 1))
    stage = ContinuationStage(kappa=1e-5, max_iterations=2)
    # called directly, iLQR restarts the stalled stage at kappa 1e-4 and 1e-3: 4 iterations
    direct = ilqr(model, cost, x0, us, schedule=[stage])
    assert direct.iterations > 2
    controller = MPC(model, cost, max_iterations=2, schedule=[ContinuationStage(kappa=1e-5)])
    loop = simulate(controller, lambda x, u, t: A @ x + B @ u, x0, 10, u_init=us)
    assert all(r.iterations <= 2 for r in loop.records)


class FakeClock:
    """Seconds advanced by the model: 1 ms per step, nothing else takes time."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


class TimedPendulum(Pendulum):
    def __init__(self, clock):
        super().__init__()
        self.clock = clock

    def step(self, x, u, t=None):
        self.clock.now += 1e-3
        return super().step(x, u, t)


@pytest.mark.parametrize("limit, lowered", [(0.2, True), (100.0, False)])
def test_time_limit_lowers_the_iteration_budget_by_prediction(limit, lowered):
    T = 30
    clock = FakeClock()
    model = TimedPendulum(clock)
    w = 0.02 * np.random.default_rng(1).standard_normal((T, 2))
    controller = MPC(model, pendulum_cost(), max_iterations=20, time_limit=limit, clock=clock,
                     options=dict(control_lower=-6, control_upper=6))
    loop = simulate(controller, lambda x, u, t: Pendulum().step(x, u, t) + w[t], np.zeros(2),
                    T, u_init=np.zeros((T, 1)))
    first, rest = loop.records[0], loop.records[1:]
    assert first.iteration_limit == 1  # nothing to predict from yet
    assert all(r.iterations <= r.iteration_limit for r in loop.records)
    if lowered:
        assert any(1 < r.iteration_limit < 20 for r in rest)
        assert all(r.time_limited == (r.iteration_limit < 20) for r in loop.records)
        # the prediction keeps most replans inside the limit (it is not a hard guarantee)
        assert np.mean([r.wall_time_s <= limit for r in rest]) >= 0.8
    else:
        assert all(r.iteration_limit == 20 and not r.time_limited for r in rest)
    assert loop.timing["time_limited"] == sum(r.time_limited for r in loop.records)


# --------------------------------------------------------------------------------------
# Timing summary
# --------------------------------------------------------------------------------------


def test_timing_summary_fields_are_present_and_consistent():
    loop = _pendulum_loop(max_iterations=3, planner_step=0.05)
    s = loop.timing
    json.dumps(s)  # JSON-ready
    assert s["replans"] == 40 and s["planner_step_s"] == 0.05 and s["failures"] == 0
    for key in ("wall_time_s", "real_time_factor", "iterations", "lower_level_solves",
                "jacobian_calls"):
        st = s[key]
        assert st["median"] <= st["p95"] <= st["max"]
    walls = np.array([r.wall_time_s for r in loop.records])
    assert s["wall_time_s"]["max"] == walls.max()
    assert s["wall_time_s"]["total"] == pytest.approx(walls.sum())
    for stat in ("median", "p95", "max", "mean"):
        assert s["real_time_factor"][stat] == pytest.approx(s["wall_time_s"][stat] / 0.05)
    assert s["iterations"]["total"] == sum(r.iterations for r in loop.records)
    assert s["lower_level_solves"]["total"] == sum(r.lower_level_solves for r in loop.records)
    assert s["jacobian_calls"]["total"] == sum(r.jacobian_calls for r in loop.records) > 0
    assert sum(s["stop_reasons"].values()) == 40
    # the solves of a replan shrink with its window (shrinking horizon, fixed budget)
    assert loop.records[0].lower_level_solves > loop.records[-1].lower_level_solves


def test_timing_summary_without_replans_or_planner_step():
    empty = timing_summary([], 0.05)
    assert empty["replans"] == 0 and empty["wall_time_s"] is None
    rec = ReplanRecord(t=0, end=3, iteration_limit=2, time_limited=False, iterations=2,
                       lower_level_solves=9, jacobian_calls=None, wall_time_s=0.5,
                       predicted_cost=float("nan"), initial_cost=None, stop_reason="failed",
                       converged=False, failure="x")
    s = timing_summary([rec], None)
    assert s["real_time_factor"] is None and s["failures"] == 1
    assert s["jacobian_calls"] is None  # not reported by every replan
    assert rec.to_dict()["predicted_cost"] is None
    with pytest.raises(InvalidInputError, match="planner_step"):
        timing_summary([rec], 0.0)


# --------------------------------------------------------------------------------------
# Window pieces
# --------------------------------------------------------------------------------------


def test_window_bounds():
    assert window_bounds(0, 10, None) == (0, 10)
    assert window_bounds(7, 10, None) == (7, 10)
    assert window_bounds(2, 10, 4) == (2, 6)
    assert window_bounds(8, 10, 4) == (8, 10)
    for t in (-1, 10, 1.0):
        with pytest.raises(InvalidInputError, match="^t:"):
            window_bounds(t, 10, None)
    with pytest.raises(InvalidInputError, match="horizon"):
        window_bounds(0, 10, 0)


def test_shift_controls():
    us = np.arange(8.0).reshape(4, 2)
    np.testing.assert_array_equal(shift_controls(us, 1, 3), us[1:])
    np.testing.assert_array_equal(shift_controls(us, 2, 4), us[[2, 3, 3, 3]])
    fill = -np.ones((5, 2))
    np.testing.assert_array_equal(shift_controls(us, 3, 3, fill), np.vstack([us[3:], fill[:2]]))
    np.testing.assert_array_equal(shift_controls(us, 6, 2), us[[3, 3]])  # past the end
    with pytest.raises(InvalidInputError, match="fill"):
        shift_controls(us, 3, 4, fill[:1])


def test_stage_budget_splits_the_limit_over_the_stages():
    s = [ContinuationStage(kappa=1e-3), ContinuationStage(kappa=1e-5),
         ContinuationStage(kappa=1e-7)]
    assert [x.max_iterations for x in stage_budget(s, 3)] == [1, 1, 1]
    assert [x.max_iterations for x in stage_budget(s, 7)] == [2, 2, 3]
    own = [ContinuationStage(kappa=0.0, max_iterations=1), ContinuationStage(kappa=0.0)]
    assert [x.max_iterations for x in stage_budget(own, 6)] == [1, 3]
    assert [x.kappa for x in stage_budget(s, 3)] == [1e-3, 1e-5, 1e-7]
    with pytest.raises(InvalidInputError, match="max_iterations"):
        stage_budget(s, 2)


def test_window_cost_maps_window_time_to_absolute_time():
    T, nx = 6, 2
    x_ref = np.arange(T * nx, dtype=float).reshape(T, nx)
    cost = QuadraticCost(np.eye(nx), np.eye(1), 3 * np.eye(nx), np.ones(nx), x_ref=x_ref,
                         u_ref=np.arange(T, dtype=float).reshape(T, 1))
    view = WindowCost(cost, 2, 5)
    x, u = np.array([0.5, -1.0]), np.array([0.3])
    for s in range(3):
        assert view.stage(x, u, s) == cost.stage(x, u, 2 + s)
        d, e = view.stage_derivatives(x, u, s), cost.stage_derivatives(x, u, 2 + s)
        np.testing.assert_array_equal(d.lx, e.lx)
        np.testing.assert_array_equal(d.lu, e.lu)
    assert view.stage(x, u, 0) != cost.stage(x, u, 0)  # the offset matters
    assert view.terminal(x) == cost.terminal(x)
    np.testing.assert_array_equal(view.terminal_derivatives(x)[0], cost.terminal_derivatives(x)[0])
    assert view.nonnegative is True
    for s in (-1, 3):
        with pytest.raises(InvalidInputError, match="window stage"):
            view.stage(x, u, s)
    with pytest.raises(InvalidInputError, match="window"):
        WindowCost(cost, 3, 3)


def test_window_dynamics_maps_window_time_to_absolute_time():
    seen = []

    class TimeVarying:
        nx, nu, solve_count = 1, 1, 41

        def step(self, x, u, t=None):
            seen.append(("step", t))
            return x + (0.0 if t is None else t) * u

        def jacobians(self, x, u, t=None, kappa=None):
            seen.append(("jacobians", t, kappa))
            return np.eye(1), np.array([[float(t)]])

        def smoothed(self, eps):
            return self

    view = WindowDynamics(TimeVarying(), 5)
    assert view.step(np.zeros(1), np.ones(1), 2)[0] == 7.0
    assert view.jacobians(np.zeros(1), np.ones(1), 1, kappa=0.1)[1][0, 0] == 6.0
    assert view.step(np.zeros(1), np.ones(1))[0] == 0.0  # no time given: none passed on
    assert seen == [("step", 7), ("jacobians", 6, 0.1), ("step", None)]
    assert view.solve_count == 41
    smooth = view.smoothed(1e-3)
    assert isinstance(smooth, WindowDynamics) and smooth.start == 5
    with pytest.raises(AttributeError):
        view.contact_forces  # noqa: B018  (only smoothed is forwarded)
    assert not hasattr(WindowDynamics(LTI(np.eye(1), np.eye(1)), 0), "smoothed")


# --------------------------------------------------------------------------------------
# The controller's flow, against a recording optimizer
# --------------------------------------------------------------------------------------


class RecordingOptimizer:
    """Returns its warm start as the solution; records what it was given."""

    def __init__(self, fail_at=()):
        self.calls: list[dict] = []
        self.fail_at = set(fail_at)

    def __call__(self, dynamics, cost, x0, u_init, *, schedule=None, options=None,
                 progress=None):
        self.calls.append(dict(start=cost.start, end=cost.end, x0=np.array(x0),
                               u_init=np.array(u_init), schedule=list(schedule),
                               options=options))
        if cost.start in self.fail_at:
            raise SolverError("failed", "rollout failed")
        us = np.array(u_init) + 1.0  # a "solution" that differs from the warm start
        xs = np.zeros((us.shape[0] + 1, dynamics.nx))
        return OptimizerResult(states=xs, controls=us, cost=1.0, cost_history=[1.0],
                               stages=[], iterations=1, lower_level_solves=3, wall_time_s=0.0,
                               stop_reason="max_iterations", converged=False)


def test_warm_start_is_the_previous_plan_shifted():
    A = np.eye(1)
    opt = RecordingOptimizer()
    u_init = 10.0 * np.arange(8.0).reshape(8, 1)
    cost = QuadraticCost(np.eye(1), np.eye(1), np.eye(1), np.zeros(1))
    for tail, expected_last in (("repeat", None), ("initial", "u_init")):
        opt.calls.clear()
        c = MPC(LTI(A, A), cost, optimizer=opt, horizon=3, max_iterations=4, tail=tail)
        c.reset(np.zeros(1), u_init)
        u0 = c.control(np.zeros(1), 0)
        np.testing.assert_array_equal(u0, u_init[0] + 1)
        c.control(np.ones(1), 1)
        c.control(np.ones(1), 3)  # a skipped step shifts by two
        first, second, third = opt.calls
        np.testing.assert_array_equal(first["u_init"], u_init[0:3])
        plan1 = u_init[0:3] + 1
        tail_row = plan1[-1] if expected_last is None else u_init[3]
        np.testing.assert_array_equal(second["u_init"], np.vstack([plan1[1:], tail_row]))
        assert (second["start"], second["end"]) == (1, 4)
        np.testing.assert_array_equal(second["x0"], np.ones(1))
        plan2 = second["u_init"] + 1
        assert (third["start"], third["end"]) == (3, 6)
        rows = [plan2[2], plan2[2], plan2[2]] if expected_last is None else \
            [plan2[2], u_init[4], u_init[5]]
        np.testing.assert_array_equal(third["u_init"], np.vstack(rows))
        assert [s.max_iterations for s in first["schedule"]] == [4]
    # the registered iLQR has stall_retries: MPC turns restarts off; a recording optimizer
    # has no options type and gets the options unchanged
    assert opt.calls[0]["options"] is None
    assert MPC(LTI(A, A), cost, options={"max_iterations": 7}).options == {
        "max_iterations": 7, "stall_retries": 0}


def test_failed_replan_applies_the_warm_start_and_is_recorded():
    A = np.eye(1)
    cost = QuadraticCost(np.eye(1), np.eye(1), np.eye(1), np.zeros(1))
    opt = RecordingOptimizer(fail_at={1})
    c = MPC(LTI(A, A), cost, optimizer=opt, planner_step=0.1)
    loop = simulate(c, lambda x, u, t: x, np.zeros(1), 3, u_init=np.zeros((3, 1)))
    # t=0 solved (+1), t=1 failed: its warm start (the plan shifted) is applied, t=2 +1
    np.testing.assert_array_equal(loop.controls[:, 0], [1.0, 1.0, 2.0])
    failed = loop.records[1]
    assert failed.stop_reason == "failed" and "rollout failed" in failed.failure
    assert failed.iterations == 0 and np.isnan(failed.predicted_cost)
    assert loop.timing["failures"] == 1
    strict = MPC(LTI(A, A), cost, optimizer=RecordingOptimizer(fail_at={0}),
                 raise_on_failure=True)
    strict.reset(np.zeros(1), np.zeros((3, 1)))
    with pytest.raises(SolverError):
        strict.control(np.zeros(1), 0)


def test_bad_inputs_name_the_field():
    A = np.eye(2)
    cost = QuadraticCost(np.eye(2), np.eye(2), np.eye(2), np.zeros(2))
    model = LTI(A, A)
    for kwargs, field in [
        (dict(horizon=0), "horizon"), (dict(max_iterations=0), "max_iterations"),
        (dict(time_limit=-1.0), "time_limit"), (dict(tail="zero"), "tail"),
        (dict(schedule=[]), "schedule"), (dict(planner_step=0.0), "planner_step"),
        (dict(max_iterations=1, schedule=[ContinuationStage(kappa=0.0)] * 2),
         "max_iterations"),
    ]:
        with pytest.raises(InvalidInputError) as err:
            MPC(model, cost, **kwargs)
        assert err.value.field == field
    with pytest.raises(InvalidInputError, match="cost"):
        MPC(model, object())
    c = MPC(model, cost)
    with pytest.raises(InvalidInputError, match="reset"):
        c.control(np.zeros(2), 0)
    with pytest.raises(InvalidInputError, match="u_init"):
        c.reset(np.zeros(2), np.zeros((4, 3)))
    c.reset(np.zeros(2), np.zeros((4, 2)))
    with pytest.raises(InvalidInputError, match="x_measured"):
        c.control(np.zeros(3), 0)
    with pytest.raises(InvalidInputError, match="^t:"):
        c.control(np.zeros(2), 4)
    c.control(np.zeros(2), 1)
    with pytest.raises(InvalidInputError, match="must increase"):
        c.control(np.zeros(2), 1)
    with pytest.raises(InvalidInputError, match="plant_step"):
        simulate(c, lambda x, u, t: np.zeros(3), np.zeros(2), 2, u_init=np.zeros((4, 2)))
