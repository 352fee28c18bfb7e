"""The planar-pushing task: its step against cvxpy, derivatives, physics, kernels, iLQR."""

import math

import numpy as np
import pytest

from bilevel import ConfigError
from bilevel.config import resolve
from bilevel.dynamics import make_dynamics
from bilevel.sensitivity import KKTSystem, central_point, use_compiled
from bilevel.tasks import kernels
from bilevel.tasks.geometry import square_geometry
from bilevel.tasks.planar_push import PlanarPush, uniform_pressure_radius

A_SIDE, M_BOX, MU_S, MU_P, H, G = 0.09, 1.05, 0.35, 0.5, 0.05, 9.81
M_PUSHER, R_P = 10.0, 0.001
F_MAX = MU_S * M_BOX * G  # 3.605 N
FRICTIONS = ("ellipsoid", "corners")
MODELS = {"point": {"name": "point"}, "fdlc2": {"name": "fdlc", "n_points": 2}}


def planar(friction="ellipsoid", model="point", mode="quasi_dynamic", **task):
    """The planar-push dynamics with Anitescu's relaxed pusher cone, which the independent
    cvxpy model and most checks here are written for (``contact_friction="coulomb"``, the
    default, is checked by the tests that pass it)."""
    task = {"contact_friction": "anitescu", **task}
    return make_dynamics({"task": {"name": "planar_push", "support_friction": friction,
                                   "mode": mode, **task},
                          "contact_model": MODELS[model]})


def rotation(theta):
    return np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])


def place(dyn, pose, local_points):
    """State with the box at ``pose`` and the points at box-frame ``local_points`` (N, 2)."""
    x = np.zeros(dyn.nx)
    x[:3] = pose
    x[3 : dyn.nq] = (pose[:2] + np.asarray(local_points) @ rotation(pose[2]).T).ravel()
    return x


def on_left_face(dyn, shift=0.0):
    """(N, 2) box-frame points touching the left face, moved ``shift`` along it."""
    offsets = dyn.contact_model.offsets()
    return np.column_stack([np.full(dyn.n_points, -A_SIDE / 2 - R_P), offsets + shift])


def scenario(dyn, kind):
    """(x, u): ``slide`` (an off-centre push that slides and turns a turned box), ``stick``
    (a push below the friction limit), ``corner`` (a point in the corner region) -- with
    velocities carried in dynamic mode."""
    N = dyn.n_points
    pose = np.array([0.01, -0.02, 0.3])
    if kind == "corner":
        pts = np.array([[-A_SIDE / 2 - 0.0007, -A_SIDE / 2 - 0.0007]])
        if N > 1:
            pts = np.vstack([pts, [-A_SIDE / 2 - R_P, -A_SIDE / 2 + 0.004]])
        x = place(dyn, pose, pts)
        u = np.tile(rotation(pose[2]) @ [14.0, 12.0] / N, N)
    else:
        x = place(dyn, pose, on_left_face(dyn, -0.02))
        force = [25.0, 3.0] if kind == "slide" else [1.2, 0.3]
        u = np.tile(rotation(pose[2]) @ force / N, N)
    if dyn.mode == "dynamic" and kind != "stick":
        x[dyn.nq : dyn.nq + 3] = [0.01, 0.02, 0.1]
        x[dyn.nq + 3 :: 2] = 0.012
    return x, u


def fd_jacobians(dyn, x, u, eps=1e-7):
    A = np.column_stack([(dyn.step(x + e, u) - dyn.step(x - e, u)) / (2 * eps)
                         for e in eps * np.eye(dyn.nx)])
    B = np.column_stack([(dyn.step(x, u + e) - dyn.step(x, u - e)) / (2 * eps)
                         for e in eps * np.eye(dyn.nu)])
    return A, B


def degenerate(dyn, x, u):
    sol = dyn.solve(x, u)
    return KKTSystem(dyn.program(x, u), sol.x, sol.s, sol.z).degenerate


# --------------------------------------------------------------------------- cvxpy reference
def closest_point(pb, half):
    """Closest point of the square to an outside point ``pb`` (box frame), by clipping."""
    return np.clip(pb, -half, half)


def cvxpy_step(dyn, x, u, friction, eps=0.0):
    """One step written from the physics with cvxpy, independent of the task's code.

    The pusher's Anitescu cone uses the closest point of the square (clipping) and the
    relative velocity of the point against the box's material point there; the springs are
    FDLC's eqs. (1)-(3); the support friction is the four corner norms or the limit
    surface's norm, each with the smoothing speed ``eps`` appended. Contact forces and the
    friction wrench come from the stationarity rows, not from any dual convention.
    """
    cp = pytest.importorskip("cvxpy")
    N, nq = dyn.n_points, dyn.nq
    q, v_prev = x[:nq], (x[nq:] if dyn.mode == "dynamic" else np.zeros(nq))
    centre, theta, pts = q[:2], q[2], q[3:].reshape(N, 2)
    Rm = rotation(theta)
    zx = lambda w: np.array([-w[1], w[0]])  # noqa: E731
    inertia = M_BOX * A_SIDE**2 / 6
    M = np.diag([M_BOX, M_BOX, inertia] + [M_PUSHER / N] * (2 * N))
    H_mat = M.copy()
    f_spring = np.zeros(nq)
    if N > 1:
        k, c, d = 1000.0, 10.0, 0.005
        for i in range(N - 1):
            r = pts[i + 1] - pts[i]
            ns = r / np.linalg.norm(r)
            D = np.zeros(nq)
            D[3 + 2 * (i + 1) : 5 + 2 * (i + 1)] = ns
            D[3 + 2 * i : 5 + 2 * i] = -ns
            H_mat += (k * H * H + c * H) * np.outer(D, D)
            f_spring += -k * (np.linalg.norm(r) - d / (N - 1)) * D
    Bu = np.concatenate([[0.0, 0.0, 0.0], u])
    # the variable holds c * omega instead of omega: the yaw inertia (1.4e-3 kg m^2) next
    # to masses of 1-10 kg would leave cvxpy's solve ill-conditioned in omega
    c = (np.sqrt(2) + np.log(1 + np.sqrt(2))) / 6 * A_SIDE
    scale = np.ones(nq)
    scale[2] = 1.0 / c
    v_scaled = cp.Variable(nq)
    v = cp.multiply(scale, v_scaled)
    cons, normals, materials = [], [], []
    for i in range(N):
        pb = Rm.T @ (pts[i] - centre)
        cb = closest_point(pb, A_SIDE / 2)
        n = Rm @ (pb - cb) / np.linalg.norm(pb - cb)
        t = zx(n)
        phi = np.linalg.norm(pb - cb) - R_P
        w_mat = centre + Rm @ cb  # material point of the box under the pusher point
        rel = v[3 + 2 * i : 5 + 2 * i] - v[:2] - v[2] * zx(w_mat - centre)
        cons.append(cp.SOC(phi / H + n @ rel, cp.reshape(MU_P * (t @ rel), (1,), order="C")))
        normals.append((n, t))
        materials.append(w_mat)
    if friction == "corners":
        half = A_SIDE / 2
        terms = []
        for cj in half * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]):
            vc = v[:2] + v[2] * zx(Rm @ cj)
            terms.append(cp.norm(cp.hstack([vc, eps]) if eps > 0 else vc))
        dissipation = MU_S * M_BOX * G / 4 * sum(terms)
    else:
        twist = [v[0], v[1], c * v[2]] + ([eps] if eps > 0 else [])
        dissipation = F_MAX * cp.norm(cp.hstack(twist))
    obj = 0.5 * cp.quad_form(v, H_mat) - v @ (M @ v_prev + H * Bu + H * f_spring) \
        + H * dissipation
    # scaled by 1/h^2 so that the objective is O(1) and Clarabel's tolerances bite
    problem = cp.Problem(cp.Minimize(obj / H**2), cons)
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    vv = scale * v_scaled.value
    optimum = problem.value

    def evaluate(velocity):
        """(objective - cvxpy's optimum, largest constraint violation) at ``velocity``."""
        v_scaled.value = velocity / scale
        worst = max(float(np.max(con.violation())) for con in cons)
        return float(problem.objective.value) - optimum, worst

    impulse = H_mat @ vv - M @ v_prev - H * Bu - H * f_spring  # contact impulse per coordinate
    forces, wrench_contact = [], np.zeros(3)
    for i, (n, t) in enumerate(normals):
        on_point = impulse[3 + 2 * i : 5 + 2 * i] / H  # force of the box on the point
        forces.append([on_point @ n, on_point @ t])
        arm = materials[i] - centre
        wrench_contact += np.array([-on_point[0], -on_point[1],
                                    -(arm[0] * on_point[1] - arm[1] * on_point[0])])
    box_rate = (M[:3, :3] @ (vv[:3] - v_prev[:3])) / H
    friction_wrench = box_rate - wrench_contact
    x_next = q + H * vv
    if dyn.mode == "dynamic":
        x_next = np.concatenate([x_next, vv])
    return x_next, np.array(forces), friction_wrench, evaluate


@pytest.mark.parametrize("friction", FRICTIONS)
@pytest.mark.parametrize("model", list(MODELS))
@pytest.mark.parametrize("kind, mode, eps", [
    ("slide", "quasi_dynamic", 0.0), ("stick", "quasi_dynamic", 0.0),
    ("corner", "quasi_dynamic", 0.0), ("slide", "dynamic", 0.0),
    ("slide", "quasi_dynamic", 0.02), ("stick", "quasi_dynamic", 0.02),
])
@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")
@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning")  # cvxpy's violation()
def test_step_matches_independent_cvxpy_model(friction, model, kind, mode, eps):
    dyn = planar(friction, model, mode)
    if eps > 0:
        dyn = dyn.smoothed(eps)
    x, u = scenario(dyn, kind)
    x_ref, f_ref, w_ref, evaluate = cvxpy_step(dyn, x, u, friction, eps)
    x_next = dyn.step(x, u)
    nq = dyn.nq
    v, v_ref = (x_next[:nq] - x[:nq]) / H, (x_ref[:nq] - x[:nq]) / H
    # cvxpy's answer is accurate to about 1e-5 here (it warns "inaccurate" on several of
    # these programs), so: the two agree to that, and the task's velocity is feasible in
    # the independent model with an objective no worse than cvxpy's optimum
    np.testing.assert_allclose(v, v_ref, rtol=0, atol=2e-5 * max(1.0, np.abs(v_ref).max()))
    gap, violation = evaluate(v)
    assert violation < 1e-9 and gap < 1e-9, (gap, violation)
    scale = max(1.0, np.abs(f_ref).max())
    np.testing.assert_allclose(dyn.contact_forces(x, u), f_ref, atol=1e-3 * scale)
    wrench = dyn.readouts(x, u)["support_wrench"]
    np.testing.assert_allclose(wrench, w_ref, atol=1e-3 * max(1.0, np.abs(w_ref).max()))
    moved = np.abs(x_next[:3] - x[:3]).max()
    assert (moved > 1e-6) == (kind != "stick" or eps > 0), moved


def test_programs_hand_clarabel_the_second_order_cones():
    dims = {"corners": {3}, "ellipsoid": {4}}
    for friction, want in dims.items():
        dyn = planar(friction, "fdlc2")
        cones = dyn.program(dyn.x0, np.zeros(dyn.nu)).cones
        assert {c.dim for c in cones if c.kind == "soc"} == want
        assert sum(c.kind == "soc" for c in cones) == (4 if friction == "corners" else 1)
        assert {c.dim for c in dyn.smoothed(1e-3).program(dyn.x0, np.zeros(dyn.nu)).cones
                if c.kind == "soc"} == {d + 1 for d in want}
        assert dyn.solve(*scenario(dyn, "slide")).solved


# --------------------------------------------------------------------------- derivatives
@pytest.mark.parametrize("friction", FRICTIONS)
@pytest.mark.parametrize("mode", ["quasi_dynamic", "dynamic"])
@pytest.mark.parametrize("model", list(MODELS))
@pytest.mark.parametrize("kind", ["slide", "stick", "corner"])
def test_jacobians_match_finite_differences(friction, mode, model, kind):
    dyn = planar(friction, model, mode)
    x, u = scenario(dyn, kind)
    if kind == "stick":
        # at rest the corner forces are statically indeterminate: the KKT matrix is
        # singular and the least-squares fallback says so; the ellipsoid's forces are unique
        assert degenerate(dyn, x, u) == (friction == "corners")
    else:
        assert not degenerate(dyn, x, u)
    A, B = dyn.jacobians(x, u, kappa=0.0)
    A_fd, B_fd = fd_jacobians(dyn, x, u)
    scale = max(1.0, np.abs(A_fd).max())
    np.testing.assert_allclose(A, A_fd, atol=2e-7 * scale)
    np.testing.assert_allclose(B, B_fd, atol=2e-7 * max(1e-3, np.abs(B_fd).max()))
    if kind == "stick":
        assert np.abs(B[:3]).max() < 1e-12  # stiction: the box does not respond to u
    else:
        assert np.abs(B[:3]).max() > 1e-5


@pytest.mark.parametrize("friction", FRICTIONS)
def test_smoothed_model_is_differentiable_at_rest(friction):
    dyn = planar(friction, "fdlc2").smoothed(0.01)
    x, u = scenario(dyn, "stick")
    assert not degenerate(dyn, x, u)
    A, B = dyn.jacobians(x, u, kappa=0.0)
    A_fd, B_fd = fd_jacobians(dyn, x, u)
    np.testing.assert_allclose(A, A_fd, atol=2e-7 * max(1.0, np.abs(A_fd).max()))
    np.testing.assert_allclose(B, B_fd, atol=2e-7 * max(1e-3, np.abs(B_fd).max()))
    assert B[0].max() > 1e-5  # the smoothed box creeps under the push


def central_velocity(dyn, x, u, kappa):
    q, v_prev = x[: dyn.nq], np.zeros(dyn.nq)
    program, _ = dyn.task.program(q, v_prev, u)
    sol = dyn.solve(x, u)
    y, _, _, _ = central_point(program, sol.x, sol.s, sol.z, kappa)
    return y[: dyn.nq]


@pytest.mark.parametrize("model", list(MODELS))
def test_kappa_derivative_at_the_degenerate_rest_state(model):
    """Corners at rest: the exact KKT matrix is singular, the central point's is not, and
    its derivative is the derivative of the central-path velocity (checked by central
    differences of the central point itself) and responds to the push."""
    dyn = planar("corners", model)
    x = dyn.x0.copy()
    u = np.tile([1.0, 0.0], dyn.n_points) / dyn.n_points
    assert degenerate(dyn, x, u)
    kappa = 1e-4
    dv = dyn.velocity_derivative(x, u, kappa=kappa)
    sol = dyn.solve(x, u)
    y, s, z, _ = central_point(dyn.program(x, u), sol.x, sol.s, sol.z, kappa)
    assert not KKTSystem(dyn.program(x, u), y, s, z).degenerate
    eps = 1e-6
    for j in range(dyn.nu):
        e = np.zeros(dyn.nu)
        e[j] = eps
        fd = (central_velocity(dyn, x, u + e, kappa) - central_velocity(dyn, x, u - e, kappa))
        np.testing.assert_allclose(dv[:, dyn.nq + j], fd / (2 * eps), rtol=1e-5, atol=1e-9)
    for j in range(dyn.nq):
        e = np.zeros(dyn.nx)
        e[j] = eps
        fd = (central_velocity(dyn, x + e, u, kappa) - central_velocity(dyn, x - e, u, kappa))
        np.testing.assert_allclose(dv[:, j], fd / (2 * eps), rtol=1e-5, atol=1e-6)
    assert dv[0, dyn.nq] > 1e-5  # informative: a harder push would move the box along x
    _, B = dyn.jacobians(x, u, kappa=kappa)
    _, B_exact = dyn.jacobians(x, u, kappa=0.0)
    assert np.abs(B[:3]).max() > 1e-6 and np.abs(B_exact[:3]).max() < 1e-12


# --------------------------------------------------------------------------- physics
@pytest.mark.parametrize("friction", FRICTIONS)
@pytest.mark.parametrize("model", list(MODELS))
@pytest.mark.parametrize("yaw", [0.0, 0.4])
def test_push_through_the_centre_translates_without_turning(friction, model, yaw):
    dyn = planar(friction, model)
    x = place(dyn, np.array([0.02, -0.01, yaw]), on_left_face(dyn))
    F = 20.0
    u = np.tile(rotation(yaw) @ [F, 0.0] / dyn.n_points, dyn.n_points)
    twist = (dyn.step(x, u)[:3] - x[:3]) / H
    assert abs(twist[2]) < 1e-10
    # box and pusher move together: (m + M_p) v = h (F - mu_s m g), along the push
    speed = H * (F - F_MAX) / (M_BOX + M_PUSHER)
    np.testing.assert_allclose(twist[:2], speed * rotation(yaw)[:, 0], rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("friction", FRICTIONS)
@pytest.mark.parametrize("shift", [0.0, -0.03])
def test_below_the_friction_limit_the_box_stays(friction, shift):
    """Through the centre the limit is ``f_max``; off the centre it is lower (the wrench
    leaves the limit surface sooner), and the box holds anywhere below it."""
    dyn = planar(friction, "point")
    x = place(dyn, np.zeros(3), on_left_face(dyn, shift))
    limit = push_limit(dyn.task, shift)
    for factor, moves in ((0.95, False), (0.999, False), (1.01, True), (1.2, True)):
        u = np.array([factor * limit, 0.0])
        moved = np.abs(dyn.step(x, u)[:3]).max()
        assert (moved > 1e-9) == moves, (factor, moved)
        if not moves:
            wrench = dyn.readouts(x, u)["support_wrench"]
            np.testing.assert_allclose(wrench, [-u[0], 0.0, shift * u[0]], atol=1e-7)


def push_limit(task, d):
    """Largest force along +x at offset ``d`` on the left face that the table holds."""
    if task.table.support_friction == "ellipsoid":
        # (F/f_max)^2 + (F d / (c f_max))^2 = 1
        return task.f_max / math.sqrt(1.0 + (d / task.c) ** 2)
    # corners: max F with (-F, 0, F d) a combination of corner forces |f_j| <= mu N_j
    # (a small LP over the corner force directions, solved by bisection on F)
    import cvxpy as cp

    f = cp.Variable((4, 2))
    F = cp.Variable()
    arm = task.corners
    cons = [cp.norm(f[j]) <= task.table.mu_surface * task.corner_loads[j] for j in range(4)]
    cons += [cp.sum(f[:, 0]) == -F, cp.sum(f[:, 1]) == 0,
             cp.sum(cp.multiply(arm[:, 0], f[:, 1]) - cp.multiply(arm[:, 1], f[:, 0])) == F * d]
    cp.Problem(cp.Maximize(F), cons).solve(solver=cp.CLARABEL)
    return float(F.value)


@pytest.mark.parametrize("model", list(MODELS))
def test_steady_sliding_follows_the_limit_surface(model):
    """An off-centre push: the friction wrench lies on the ellipsoid and is normal-opposed
    to the twist (maximum dissipation); in the slow limit the twist direction is the
    limit surface's prediction ``L w`` for the pusher's wrench (centre of rotation at
    ``c^2 / d``); under a constant push through the centre the dynamic box accelerates at
    ``(F - f_max) / (m + M_p)``."""
    dyn = planar("ellipsoid", model)
    task = dyn.task
    L = np.diag([1 / task.f_max**2, 1 / task.f_max**2, 1 / (task.c * task.f_max) ** 2])
    d = -0.02
    x = place(dyn, np.zeros(3), on_left_face(dyn, d))
    for factor in (3.0, 1.0005):
        u = np.tile([factor * push_limit(task, d) / dyn.n_points, 0.0], dyn.n_points)
        twist = (dyn.step(x, u)[:3] - x[:3]) / H
        w = dyn.readouts(x, u)["support_wrench"]
        assert w @ L @ w == pytest.approx(1.0, abs=1e-9)
        np.testing.assert_allclose(-L @ w / np.linalg.norm(L @ w),
                                   twist / np.linalg.norm(twist), atol=1e-8)
    # slow limit: the box's inertia is negligible, the pusher's wrench predicts the twist
    contact = dyn.contact_forces(x, u)  # (f_n, f_t) on the points; n = -x, t = zhat x n = -y
    y_points = dyn.points(x)[:, 1]
    w_push = np.array([contact[:, 0].sum(), contact[:, 1].sum(),
                       np.sum(-A_SIDE / 2 * contact[:, 1] - y_points * contact[:, 0])])
    predicted = L @ w_push
    np.testing.assert_allclose(predicted / np.linalg.norm(predicted),
                               twist / np.linalg.norm(twist), atol=2e-3)
    cor = np.hypot(*twist[:2]) / abs(twist[2])  # distance of the centre of rotation
    assert cor == pytest.approx(task.c**2 / abs(d), rel=2e-2)
    # dynamic mode: constant push through the centre, velocity grows by h (F - f_max)/(m+M)
    dyn = planar("ellipsoid", model, "dynamic")
    F = 20.0
    u = np.tile([F / dyn.n_points, 0.0], dyn.n_points)
    xk = dyn.x0.copy()
    for k in range(1, 6):
        xk = dyn.step(xk, u)
        assert xk[dyn.nq] == pytest.approx(k * H * (F - F_MAX) / (M_BOX + M_PUSHER), rel=1e-8)


@pytest.mark.parametrize("model", list(MODELS))
def test_corner_friction_is_maximum_dissipation_at_each_corner(model):
    """Sliding corners: each corner's force is ``-mu_s N_j`` along its velocity."""
    dyn = planar("corners", model)
    x, u = scenario(dyn, "slide")
    twist = (dyn.step(x, u)[:3] - x[:3]) / H
    task = dyn.task
    z = dyn.solve(x, u).z
    forces = task.corner_forces(z)
    arms = task.world_corners(x[2])
    for j in range(4):
        vc = twist[:2] + twist[2] * np.array([-arms[j, 1], arms[j, 0]])
        np.testing.assert_allclose(forces[j], -MU_S * M_BOX * G / 4 * vc / np.linalg.norm(vc),
                                   atol=1e-8)
    torque = np.sum(arms[:, 0] * forces[:, 1] - arms[:, 1] * forces[:, 0])
    np.testing.assert_allclose(dyn.readouts(x, u)["support_wrench"],
                               [*forces.sum(axis=0), torque], atol=1e-10)


def test_limit_surface_radius_is_the_mean_distance_over_the_square():
    side = 0.09
    g = (np.arange(2000) + 0.5) / 2000 * side - side / 2
    X, Y = np.meshgrid(g, g)
    assert uniform_pressure_radius(side) == pytest.approx(np.hypot(X, Y).mean(), rel=1e-6)
    task = planar().task
    assert task.f_max == pytest.approx(F_MAX)
    assert task.c == pytest.approx(0.38260 * side, rel=1e-4)


# --------------------------------------------------------------------------- geometry
def local_state(region):
    """(centre, theta, points) with a point in a face region and one in a corner region."""
    centre, theta = np.array([0.013, -0.007]), 0.37
    pts_b = {"face": np.array([[-A_SIDE / 2 - 0.0012, 0.011], [0.004, A_SIDE / 2 + 0.002]]),
             "corner": np.array([[-A_SIDE / 2 - 0.002, -A_SIDE / 2 - 0.0015],
                                 [A_SIDE / 2 + 0.001, A_SIDE / 2 + 0.0025]])}[region]
    return centre, theta, centre + pts_b @ rotation(theta).T


def geometry_of(local, compiled):
    """phi (N,), Jn, Jt (N, 5) and their derivatives over ``[c_x, c_y, theta, p_x, p_y]``
    of each point, with every point's local coordinates taken from ``local`` (N, 5)."""
    N = local.shape[0]
    cols = np.tile(np.arange(5), (N, 1))
    out = []
    for i in range(N):
        c, th, p = local[i, :2], local[i, 2], local[i, 3:5][None, :]
        if compiled:
            phi, Jn, Jt, dphi, dJn, dJt = kernels.square_geometry(
                c[0], c[1], th, p, A_SIDE / 2, R_P, True, True)
        else:
            g = square_geometry(c, th, p, A_SIDE / 2, R_P, cols[:1], translating=True)
            phi, Jn, Jt, dphi, dJn, dJt = g.phi, g.Jn, g.Jt, g.dphi, g.dJn, g.dJt
        out.append((phi[0], Jn[0], Jt[0], dphi[0], dJn[0], dJt[0]))
    return out


@pytest.mark.parametrize("region", ["face", "corner"])
@pytest.mark.parametrize("compiled", [False, True])
def test_translating_geometry_derivatives_match_finite_differences(region, compiled):
    centre, theta, pts = local_state(region)
    local = np.column_stack([np.tile(centre, (2, 1)), np.full(2, theta), pts])
    base = geometry_of(local, compiled)
    eps = 1e-7
    for i in range(2):
        phi, Jn, Jt, dphi, dJn, dJt = base[i]
        for k in range(5):
            up, dn = local.copy(), local.copy()
            up[i, k] += eps
            dn[i, k] -= eps
            gu, gd = geometry_of(up, compiled)[i], geometry_of(dn, compiled)[i]
            assert dphi[k] == pytest.approx((gu[0] - gd[0]) / (2 * eps), abs=1e-7)
            np.testing.assert_allclose(dJn[:, k], (gu[1] - gd[1]) / (2 * eps), atol=1e-6)
            np.testing.assert_allclose(dJt[:, k], (gu[2] - gd[2]) / (2 * eps), atol=1e-6)
        # a translation of box and point together changes nothing
        assert dphi[0] + dphi[3] == pytest.approx(0.0, abs=1e-14)
        np.testing.assert_allclose(Jn[:2], -Jn[3:], atol=1e-14)
    # the signed distance is the distance to the square minus the radius
    pb = (pts - centre) @ rotation(theta)
    dist = np.linalg.norm(pb - np.clip(pb, -A_SIDE / 2, A_SIDE / 2), axis=1)
    np.testing.assert_allclose([b[0] for b in base], dist - R_P, atol=1e-15)


def test_compiled_and_plain_geometry_agree():
    for region in ("face", "corner"):
        centre, theta, pts = local_state(region)
        cols = np.tile(np.arange(5), (2, 1))
        g = square_geometry(centre, theta, pts, A_SIDE / 2, R_P, cols, translating=True)
        k = kernels.square_geometry(centre[0], centre[1], theta, pts, A_SIDE / 2, R_P,
                                    True, True)
        for got, want in zip(k, (g.phi, g.Jn, g.Jt, g.dphi, g.dJn, g.dJt)):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- compiled path
def dense_directions(d, n, m):
    dP = np.zeros((n, n, d.p))
    if d.dP is not None:
        np.add.at(dP, d.dP[:3], d.dP[3])
    dA = np.zeros((m, n, d.p))
    if d.dA is not None:
        np.add.at(dA, d.dA[:3], d.dA[3])
    return dP, d.dq, dA, d.db


@pytest.mark.parametrize("friction", FRICTIONS)
@pytest.mark.parametrize("model", list(MODELS))
@pytest.mark.parametrize("mode", ["quasi_dynamic", "dynamic"])
@pytest.mark.parametrize("eps", [0.0, 1e-3])
def test_compiled_and_plain_paths_agree(friction, model, mode, eps, rng):
    compiled = planar(friction, model, mode)
    if eps:
        compiled = compiled.smoothed(eps)
    with use_compiled(False):
        plain = planar(friction, model, mode)
        if eps:
            plain = plain.smoothed(eps)
    assert compiled.task._kernel_args is not None
    for kind in ("slide", "stick", "corner"):
        x, u = scenario(compiled, kind)
        x = x + 1e-4 * rng.standard_normal(x.size)
        q, v_prev = x[: compiled.nq], (x[compiled.nq :] if mode == "dynamic"
                                       else np.zeros(compiled.nq))
        prog_c, data_c = compiled.task.program(q, v_prev, u)
        dir_c = compiled.task.data_derivatives(data_c, mode == "dynamic")
        phi_c, dphi_c = compiled.task.signed_distance(q, True)
        with use_compiled(False):
            prog_p, data_p = plain.task.program(q, v_prev, u)
            dir_p = plain.task.data_derivatives(data_p, mode == "dynamic")
            phi_p, dphi_p = plain.task.signed_distance(q, True)
        pairs = list(zip((prog_c.P, prog_c.q, prog_c.A, prog_c.b, phi_c, dphi_c),
                         (prog_p.P, prog_p.q, prog_p.A, prog_p.b, phi_p, dphi_p)))
        pairs += zip(dense_directions(dir_c, prog_c.n, prog_c.m),
                     dense_directions(dir_p, prog_p.n, prog_p.m))
        for a, b in pairs:  # to 1e-12 of each array's scale
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * max(1.0, np.abs(b).max()))
        A_c, B_c = compiled.jacobians(x, u, kappa=1e-5)
        with use_compiled(False):
            A_p, B_p = plain.jacobians(x, u, kappa=1e-5)
        np.testing.assert_allclose(A_c, A_p, rtol=0, atol=1e-9 * max(1, np.abs(A_p).max()))
        np.testing.assert_allclose(B_c, B_p, rtol=0, atol=1e-9 * max(1, np.abs(B_p).max()))


def test_a_contact_model_without_kernels_takes_the_plain_path():
    from contact_models.point import PointContact

    class Custom(PointContact):
        name = "custom"

    table = PlanarPush.Table()
    task = PlanarPush(table, Custom())
    builtin = PlanarPush(table, PointContact())
    assert task._kernel_args is None and builtin._kernel_args is not None
    x = builtin.q0.copy()
    u = np.array([20.0, 1.0])
    zero = np.zeros(builtin.nq)
    np.testing.assert_allclose(task.program(x, zero, u)[0].A, builtin.program(x, zero, u)[0].A,
                               atol=1e-12)


# --------------------------------------------------------------------------- config, goals
def test_default_study_runs_the_planar_goals_with_both_models():
    from bilevel.config import load
    from bilevel.study import plan_runs

    cfg = resolve({**load(None), "task": {"name": "planar_push"}})
    assert cfg.study.goals == [[0.1, 0.0, 0.0], [0.1, 0.05, 45.0], [0.0, 0.0, 90.0]]
    assert cfg.study.name == "planar_push" and cfg.task.support_friction == "ellipsoid"
    ids = [r.id for r in plan_runs(cfg)]
    assert ids == ["point_x100_y0_yaw0", "point_x100_y50_yaw45", "point_x0_y0_yaw90",
                   "fdlc2_x100_y0_yaw0", "fdlc2_x100_y50_yaw45", "fdlc2_x0_y0_yaw90"]
    assert PlanarPush.goal_id([-0.0125, 0.0, -30.0]) == "x-12.5_y0_yaw-30"
    from bilevel.metrics import POSE_TOLERANCE_DEG, POSE_TOLERANCE_MM  # the figures' criterion

    assert (PlanarPush.position_tolerance_mm, PlanarPush.yaw_tolerance_deg) == \
        (POSE_TOLERANCE_MM, POSE_TOLERANCE_DEG)
    assert PlanarPush.goal_row([0.1, 0.05, 45.0]) == {"goal_x_mm": 100.0, "goal_y_mm": 50.0,
                                                      "goal_yaw_deg": 45.0}


def test_the_annotated_study_file_is_the_default_planar_study():
    from pathlib import Path

    from bilevel.config import load

    annotated = resolve(load(Path(__file__).parent.parent / "experiments/planar_push.toml"))
    assert annotated.to_dict() == resolve({"task": {"name": "planar_push"}}).to_dict()


@pytest.mark.parametrize("goals, field", [
    ([[0.1, 0.0]], "study.goals[0]"),
    ([[0.1, 0.0, float("nan")]], "study.goals[0]"),
    ([[0.1, 0.0, 200.0]], "study.goals[0]"),
    ([[20.0, 0.0, 0.0]], "study.goals[0]"),
    ([[0.1, 0.0, 0.0], "x"], "study.goals[1]"),
    ([], "study.goals"),
])
def test_bad_goals_name_the_field(goals, field):
    with pytest.raises(ConfigError) as err:
        resolve({"task": {"name": "planar_push"}, "study": {"goals": goals}})
    assert err.value.field == field


def test_task_keys_are_validated_by_the_planar_table():
    with pytest.raises(ConfigError) as err:
        make_dynamics({"task": {"name": "planar_push", "support_friction": "viscous"}})
    assert err.value.field == "task.support_friction"
    with pytest.raises(ConfigError) as err:
        make_dynamics({"task": {"name": "planar_push", "box_side": -0.1}})
    assert err.value.field == "task.box_side"
    with pytest.raises(ConfigError) as err:
        resolve({"task": {"name": "planar_push"}, "cost": {"state_yaw_weight": -1.0}})
    assert err.value.field == "cost.state_yaw_weight"


# --------------------------------------------------------------------------- iLQR
@pytest.mark.parametrize("model", ["point", "fdlc"])
def test_ilqr_reaches_every_study_goal(model):
    """The default study (ellipsoid friction, T = 30, the shared continuation schedule),
    shortened by a looser stopping test (cost_tolerance 1e-4 instead of 1e-6; the full
    study's numbers are in the README): every goal within 2 mm and 1 degree."""
    from bilevel.study import plan_runs, run_one

    cfg = {"task": {"name": "planar_push"}, "study": {"contact_models": [model]},
           "optimizer": {"cost_tolerance": 1e-4}}
    for spec in plan_runs(cfg):
        row, arrays, _ = run_one(spec)
        assert row["final_position_error_mm"] < 2.0, (spec.id, row)
        assert abs(row["final_yaw_error_deg"]) < 1.0, (spec.id, row)
        assert 0 <= row["goal_reached_step"] <= spec.config.task.horizon
        states = arrays["states"]
        np.testing.assert_allclose(states[-1, :2], np.array(spec.goal[:2]), atol=2e-3)
        assert math.degrees(states[-1, 2]) == pytest.approx(spec.goal[2], abs=1.0)


def test_planar_study_writes_runs_and_figures(tmp_path):
    """A short planar study end to end: run files with the layout and pose goal, the summary's
    goal columns, and the figures (a translating box) drawn from the files alone; the
    figures' goal-reached step is the summary's."""
    pytest.importorskip("matplotlib")
    from bilevel.plots import FIGURE_NAMES, load_study
    from bilevel.study import run_study

    cfg = {"task": {"name": "planar_push", "horizon": 6},
           "study": {"contact_models": ["point", "fdlc"],
                     "goals": [[0.02, 0.0, 0.0], [0.01, 0.0, 5.0]]},
           "optimizer": {"max_iterations": 8, "kappa_schedule": [1e-4],
                         "friction_smoothing_schedule": [0.0]}}
    out = tmp_path / "study"
    summary = run_study(cfg, out)
    header = (out / "summary.csv").read_text().splitlines()[0].split(",")
    assert header[3:6] == ["goal_x_mm", "goal_y_mm", "goal_yaw_deg"]
    study = load_study(out)
    assert study.goals == ((0.02, 0.0, 0.0), (0.01, 0.0, 5.0))
    assert all(r.translating for r in study.runs)
    for run, row in zip(study.runs, summary["runs"]):
        np.testing.assert_allclose(run.positions, run.states[:, :2])
        assert run.reached_step == row["goal_reached_step"]
        assert run.goal_deg == row["goal_yaw_deg"]
    figures = {p.name for p in (out / "figures").iterdir()}
    assert set(FIGURE_NAMES) <= figures
    assert "snapshots_fdlc2_x20_y0_yaw0.png" in figures
