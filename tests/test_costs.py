"""Cost values and derivatives against finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from bilevel.costs import (
    QuadraticCost,
    SignedDistancePenalty,
    SumCost,
    box_rotation_cost,
    yaw_ramp_reference,
)
from bilevel.errors import InvalidInputError
from bilevel.optimizers.base import Cost


def fd_grad(f, z, h=1e-6):
    g = np.zeros(z.size)
    for i in range(z.size):
        e = np.zeros(z.size)
        e[i] = h
        g[i] = (f(z + e) - f(z - e)) / (2 * h)
    return g


def fd_jac(f, z, h=1e-6):
    return np.column_stack([fd_grad(lambda zz, i=i: f(zz)[i], z, h) for i in range(f(z).size)]).T


def random_psd(rng, n):
    M = rng.standard_normal((n, n))
    return M @ M.T + 0.1 * np.eye(n)


def check_stage(cost, x, u, t, hess_exact=True, rtol=1e-6, atol=1e-6):
    nx = x.size
    d = cost.stage_derivatives(x, u, t)

    def f(z):
        return cost.stage(z[:nx], z[nx:], t)

    z = np.concatenate([x, u])
    g = fd_grad(f, z)
    np.testing.assert_allclose(d.lx, g[:nx], rtol=rtol, atol=atol)
    np.testing.assert_allclose(d.lu, g[nx:], rtol=rtol, atol=atol)
    if hess_exact:
        def grad(zz):
            dd = cost.stage_derivatives(zz[:nx], zz[nx:], t)
            return np.concatenate([dd.lx, dd.lu])

        H = fd_jac(grad, z)
        np.testing.assert_allclose(d.lxx, H[:nx, :nx], rtol=rtol, atol=atol)
        np.testing.assert_allclose(d.luu, H[nx:, nx:], rtol=rtol, atol=atol)
        np.testing.assert_allclose(d.lux, H[nx:, :nx], rtol=rtol, atol=atol)
    assert d.lux.shape == (u.size, nx)


def check_terminal(cost, x, hess_exact=True):
    lx, lxx = cost.terminal_derivatives(x)
    np.testing.assert_allclose(lx, fd_grad(cost.terminal, x), rtol=1e-6, atol=1e-6)
    if hess_exact:
        H = fd_jac(lambda z: cost.terminal_derivatives(z)[0], x)
        np.testing.assert_allclose(lxx, H, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("seed", range(3))
def test_quadratic_cost_derivatives(seed):
    rng = np.random.default_rng(seed)
    nx, nu, T = 5, 3, 4
    Q, R, QT = random_psd(rng, nx), random_psd(rng, nu), random_psd(rng, nx)
    xg = rng.standard_normal(nx)
    x_ref = rng.standard_normal((T, nx))
    u_ref = rng.standard_normal(nu)
    cost = QuadraticCost(Q, R, QT, xg, u_ref=u_ref, x_ref=x_ref)
    assert isinstance(cost, Cost)
    x, u = rng.standard_normal(nx), rng.standard_normal(nu)
    for t in range(T):
        check_stage(cost, x, u, t)
    check_terminal(cost, x)
    # the paper's convention: no 1/2
    dx, du = x - x_ref[2], u - u_ref
    assert cost.stage(x, u, 2) == pytest.approx(dx @ Q @ dx + du @ R @ du)
    assert cost.terminal(x) == pytest.approx((x - xg) @ QT @ (x - xg))
    np.testing.assert_allclose(cost.stage_derivatives(x, u, 0).lxx, 2 * Q)


def test_quadratic_cost_defaults_and_validation():
    cost = QuadraticCost([1.0, 2.0], [3.0], np.eye(2), [1.0, 0.0])  # vectors are diagonals
    assert cost.stage(np.array([1.0, 1.0]), np.array([2.0]), 7) == pytest.approx(2 + 12)
    per_stage = QuadraticCost(np.eye(1), np.eye(1), np.eye(1), [0.0], u_ref=[[1.0], [2.0]])
    assert per_stage.stage(np.zeros(1), np.zeros(1), 1) == pytest.approx(4.0)
    for kw, field in [
        (dict(Q=np.ones((2, 3))), "Q"),
        (dict(Q=[[1.0, 1.0], [0.0, 1.0]]), "Q"),
        (dict(Q_T=-np.eye(2)), "Q_T"),
        (dict(R=[[np.nan]]), "R"),
        (dict(x_ref=np.zeros((3, 3))), "x_ref"),
        (dict(u_ref=np.zeros(2)), "u_ref"),
    ]:
        args = dict(Q=np.eye(2), R=np.eye(1), Q_T=np.eye(2), x_goal=np.zeros(2))
        args.update(kw)
        with pytest.raises(InvalidInputError) as info:
            QuadraticCost(**args)
        assert info.value.field == field
    short = QuadraticCost(np.eye(2), np.eye(1), np.eye(2), np.zeros(2), x_ref=np.zeros((2, 2)))
    with pytest.raises(InvalidInputError, match="x_ref"):
        short.stage(np.zeros(2), np.zeros(1), 2)


def nonlinear_phi(x):
    # two "points" with a nonlinear signed distance of a 3-state system
    return np.array([np.sin(x[0]) + x[1] ** 2 - 0.3, x[2] * x[0] + 0.1])


def nonlinear_phi_jac(x):
    return np.array([[np.cos(x[0]), 2 * x[1], 0.0], [x[2], 0.0, x[0]]])


def test_signed_distance_penalty_derivatives():
    rng = np.random.default_rng(3)
    w = 7.0
    pen = SignedDistancePenalty(nonlinear_phi, nonlinear_phi_jac, w)
    x, u = rng.standard_normal(3), rng.standard_normal(2)
    phi = nonlinear_phi(x)
    assert pen.stage(x, u, 0) == pytest.approx(0.5 * w * phi @ phi)
    check_stage(pen, x, u, 0, hess_exact=False)
    d = pen.stage_derivatives(x, u, 0)
    J = nonlinear_phi_jac(x)
    np.testing.assert_allclose(d.lxx, w * J.T @ J)  # Gauss-Newton
    np.testing.assert_array_equal(d.lu, 0.0)
    assert d.luu.shape == (2, 2) and d.lux.shape == (2, 3)
    assert pen.terminal(x) == 0.0  # stages only, as in the paper
    term = SignedDistancePenalty(nonlinear_phi, nonlinear_phi_jac, w, terminal=True)
    assert term.terminal(x) == pytest.approx(0.5 * w * phi @ phi)
    check_terminal(term, x, hess_exact=False)


def test_signed_distance_gauss_newton_is_exact_for_affine_phi():
    G = np.array([[1.0, -2.0, 0.5], [0.3, 0.0, 1.0]])

    pen = SignedDistancePenalty(lambda x: G @ x + [0.1, -0.2], lambda x: G, 3.0, terminal=True)
    x = np.array([0.2, -0.4, 1.1])
    check_stage(pen, x, np.zeros(1), 0, hess_exact=True)
    check_terminal(pen, x, hess_exact=True)


def test_signed_distance_validation():
    with pytest.raises(InvalidInputError) as info:
        SignedDistancePenalty(nonlinear_phi, nonlinear_phi_jac, -1.0)
    assert info.value.field == "weight"
    with pytest.raises(InvalidInputError) as info:
        SignedDistancePenalty(None, nonlinear_phi_jac, 1.0)
    assert info.value.field == "phi"
    bad = SignedDistancePenalty(nonlinear_phi, lambda x: np.zeros((3, 3)), 1.0)
    with pytest.raises(InvalidInputError) as info:
        bad.stage_derivatives(np.zeros(3), np.zeros(1), 0)
    assert info.value.field == "phi_jacobian"


def test_sum_cost_derivatives():
    rng = np.random.default_rng(4)
    quad = QuadraticCost(random_psd(rng, 3), random_psd(rng, 2), random_psd(rng, 3),
                         rng.standard_normal(3))
    G = rng.standard_normal((2, 3))
    pen = SignedDistancePenalty(lambda x: G @ x, lambda x: G, 2.0, terminal=True)
    total = SumCost(quad, pen)
    assert isinstance(total, Cost)
    x, u = rng.standard_normal(3), rng.standard_normal(2)
    assert total.stage(x, u, 1) == pytest.approx(quad.stage(x, u, 1) + pen.stage(x, u, 1))
    assert total.terminal(x) == pytest.approx(quad.terminal(x) + pen.terminal(x))
    check_stage(total, x, u, 1)
    check_terminal(total, x)
    a, b, s = quad.stage_derivatives(x, u, 1), pen.stage_derivatives(x, u, 1), \
        total.stage_derivatives(x, u, 1)
    for k in ("lx", "lu", "lxx", "luu", "lux"):
        np.testing.assert_allclose(getattr(s, k), getattr(a, k) + getattr(b, k))
    with pytest.raises(InvalidInputError):
        SumCost()
    with pytest.raises(InvalidInputError):
        SumCost(quad, object())


def test_yaw_ramp_reference():
    xg = np.array([0.35, 1.0, 2.0])
    x0 = np.array([0.0, 1.0, 2.0])
    ref = yaw_ramp_reference(xg, x0, 26)
    assert ref.shape == (26, 3)
    assert ref[0, 0] == 0.0
    assert np.all(np.diff(ref[:, 0]) > 0)
    assert ref[-1, 0] < 0.35
    np.testing.assert_array_equal(ref[:, 1:], np.tile(xg[1:], (26, 1)))
    # smooth: zero slope at both ends (smoothstep)
    assert ref[1, 0] - ref[0, 0] < (ref[13, 0] - ref[12, 0]) / 10
    short = yaw_ramp_reference(xg, x0, 26, ramp_steps=10)
    np.testing.assert_allclose(short[10:, 0], 0.35)
    with pytest.raises(InvalidInputError) as info:
        yaw_ramp_reference(xg, x0, 26, ramp_steps=0)
    assert info.value.field == "ramp_steps"


class FakeBoxDynamics:
    """Only the attributes box_rotation_cost may use."""

    def __init__(self, n_points, mode="quasi_dynamic"):
        nq = 1 + 2 * n_points
        self.mode = mode
        self.nx = nq if mode == "quasi_dynamic" else 2 * nq
        self.nu = 2 * n_points
        self.x0 = np.zeros(self.nx)
        self.x0[1:nq] = np.arange(1, nq) * 0.01

    def signed_distance(self, x):
        return x[1:1 + self.nu:2] - 0.0101

    def signed_distance_jacobian(self, x):
        J = np.zeros((self.nu // 2, self.nx))
        for i in range(self.nu // 2):
            J[i, 1 + 2 * i] = 1.0
        return J


@pytest.mark.parametrize("n_points, mode", [(1, "quasi_dynamic"), (2, "quasi_dynamic"),
                                            (2, "dynamic")])
def test_box_rotation_cost(n_points, mode):
    dyn = FakeBoxDynamics(n_points, mode)
    goal = np.deg2rad(20)
    cost = box_rotation_cost(dyn, goal, horizon=26)
    quad, sdf = cost.costs
    xg = dyn.x0.copy()
    xg[0] = goal
    np.testing.assert_array_equal(quad.x_goal, xg)
    q = np.full(dyn.nx, 0.1)
    q[0] = 1.0
    qT = np.full(dyn.nx, 1.0)
    qT[0] = 1e4
    np.testing.assert_array_equal(np.diag(quad.Q), q)
    np.testing.assert_array_equal(np.diag(quad.Q_T), qT)
    np.testing.assert_array_equal(quad.R, 1e-4 * np.eye(dyn.nu))
    assert sdf.weight == 1e5
    rng = np.random.default_rng(0)
    x, u = dyn.x0 + 0.01 * rng.standard_normal(dyn.nx), rng.standard_normal(dyn.nu)
    check_stage(cost, x, u, 3, rtol=1e-5, atol=1e-4)
    ramp = box_rotation_cost(dyn, goal, horizon=26, yaw_reference=True)
    assert ramp.costs[0].x_ref.shape == (26, dyn.nx)
    assert ramp.costs[0].x_ref[0, 0] == 0.0
    with pytest.raises(InvalidInputError) as info:
        box_rotation_cost(dyn, goal, horizon=26, sdf_weight=-1.0)
    assert info.value.field == "sdf_weight"


class PerStepOnly:
    """A third party's cost: the per-step protocol only (no batched methods)."""

    nonnegative = True

    def __init__(self, nx, nu, rng):
        self.W = random_psd(rng, nx)
        self.c = rng.standard_normal(nx)

    def stage(self, x, u, t):
        dx = x - (1 + t) * self.c
        return float(np.sin(t) ** 2 * dx @ self.W @ dx + u @ u)

    def stage_derivatives(self, x, u, t):
        from bilevel.optimizers.base import StageDerivatives

        dx = x - (1 + t) * self.c
        s = np.sin(t) ** 2
        return StageDerivatives(lx=2 * s * self.W @ dx, lu=2 * u, lxx=2 * s * self.W,
                                luu=2 * np.eye(u.size), lux=np.zeros((u.size, x.size)))

    def terminal(self, x):
        return 0.0

    def terminal_derivatives(self, x):
        return np.zeros(x.size), np.zeros((x.size, x.size))


@pytest.mark.parametrize("seed", range(3))
def test_batched_costs_equal_the_per_step_costs(seed):
    from bilevel.costs import stage_batch, stage_derivatives_batch

    rng = np.random.default_rng(seed)
    nx, nu, T = 3, 2, 7
    xs, us = rng.standard_normal((T, nx)), rng.standard_normal((T, nu))
    quad = QuadraticCost(random_psd(rng, nx), random_psd(rng, nu), random_psd(rng, nx),
                         rng.standard_normal(nx), u_ref=rng.standard_normal((T, nu)),
                         x_ref=rng.standard_normal((T + 1, nx)))
    quad_const_ref = QuadraticCost(random_psd(rng, nx), random_psd(rng, nu),
                                   random_psd(rng, nx), rng.standard_normal(nx),
                                   u_ref=rng.standard_normal(nu))
    pen = SignedDistancePenalty(nonlinear_phi, nonlinear_phi_jac, 7.0)
    third = PerStepOnly(nx, nu, rng)
    total = SumCost(quad, pen, third)
    for cost in (quad, quad_const_ref, pen, third, total):
        values = stage_batch(cost, xs, us)
        per_step = [cost.stage(xs[t], us[t], t) for t in range(T)]
        np.testing.assert_allclose(values, per_step, rtol=1e-12, atol=1e-12)
        batch = stage_derivatives_batch(cost, xs, us)
        for k in ("lx", "lu", "lxx", "luu", "lux"):
            ref = np.stack([getattr(cost.stage_derivatives(xs[t], us[t], t), k)
                            for t in range(T)])
            np.testing.assert_allclose(getattr(batch, k), ref, rtol=1e-12, atol=1e-12,
                                       err_msg=f"{type(cost).__name__}.{k}")
    assert not hasattr(third, "stage_derivatives_batch")  # the fallback was exercised
    with pytest.raises(InvalidInputError) as info:  # fewer reference rows than stages
        stage_derivatives_batch(quad, rng.standard_normal((T + 2, nx)),
                                rng.standard_normal((T + 2, nu)))
    assert info.value.field == "x_ref"


def test_batches_from_a_later_stage_equal_the_per_step_costs():
    """``start``: the rows are the stages ``start..``; a third party's batch without the
    keyword serves ``start = 0`` only, later rows are evaluated step by step."""
    from bilevel.costs import stage_batch, stage_derivatives_batch

    rng = np.random.default_rng(5)
    nx, nu, T, start = 3, 2, 4, 3
    xs, us = rng.standard_normal((T, nx)), rng.standard_normal((T, nu))
    quad = QuadraticCost(random_psd(rng, nx), random_psd(rng, nu), random_psd(rng, nx),
                         rng.standard_normal(nx), u_ref=rng.standard_normal((T + start, nu)),
                         x_ref=rng.standard_normal((T + start, nx)))
    third = PerStepOnly(nx, nu, rng)
    calls = []

    class OldBatch(PerStepOnly):  # a batch method written before ``start`` existed
        def stage_batch(self, xs, us):
            calls.append(len(us))
            return np.array([self.stage(xs[t], us[t], t) for t in range(len(us))])

    old = OldBatch(nx, nu, np.random.default_rng(5))
    for cost in (quad, third, SumCost(quad, third), old):
        np.testing.assert_allclose(
            stage_batch(cost, xs, us, start),
            [cost.stage(xs[s], us[s], start + s) for s in range(T)], rtol=1e-12, atol=1e-12)
        batch = stage_derivatives_batch(cost, xs, us, start)
        for k in ("lx", "lu", "lxx", "luu", "lux"):
            ref = np.stack([getattr(cost.stage_derivatives(xs[s], us[s], start + s), k)
                            for s in range(T)])
            np.testing.assert_allclose(getattr(batch, k), ref, rtol=1e-12, atol=1e-12)
    assert calls == []  # start = 3: the old batch, which would read t = 0.., was not used
    stage_batch(old, xs, us)
    assert calls == [T]
    with pytest.raises(InvalidInputError) as info:  # the reference rows end at start + T
        stage_batch(quad, xs, us, start + 1)
    assert info.value.field == "x_ref"


@pytest.mark.parametrize("n_points", [1, 2])
def test_box_cost_batch_is_bit_identical_to_the_per_step_path(n_points):
    """The optimizer's quadratize takes the batched path; on the box task it gives the
    per-step numbers exactly, so the study's iterates do not change."""
    from bilevel.dynamics import make_dynamics
    from bilevel.optimizers.ilqr import quadratize

    model = {"name": "point"} if n_points == 1 else {"name": "fdlc", "n_points": 2}
    dyn = make_dynamics({"contact_model": model})
    T = 200
    cost = box_rotation_cost(dyn, np.radians(20.0), horizon=T)
    rng = np.random.default_rng(5)
    xs = dyn.x0 + 2e-3 * rng.standard_normal((T + 1, dyn.nx))
    xs[:, 0] = rng.uniform(-0.5, 0.5, T + 1)
    us = rng.uniform(-10, 10, (T, dyn.nu))

    class Opaque:  # the same cost without its batched methods
        def __getattr__(self, name):
            if name.endswith("_batch"):
                raise AttributeError(name)
            return getattr(cost, name)

    a, b = quadratize(cost, xs, us), quadratize(Opaque(), xs, us)
    for k in ("lx", "lu", "lxx", "luu", "lux"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
