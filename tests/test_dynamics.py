"""The box-rotation dynamics: Jacobians, physics, an independent cvxpy step, bad input."""

import math

import cvxpy as cp
import numpy as np
import pytest

from bilevel import ConfigError, InvalidInputError, SolverError
from bilevel.dynamics import make_dynamics
from bilevel.sensitivity import KKTSystem

TAU_MAX = 1.0 * 1.0 * 9.81 * 0.02 / np.sqrt(2)  # mu_s m g a / sqrt(2) = 0.1387 N m

MODELS = {
    "point": {"contact_model": {"name": "point"}},
    "fdlc2": {"contact_model": {"name": "fdlc", "n_points": 2}},
    "fdlc4": {"contact_model": {"name": "fdlc", "n_points": 4}},
}


def with_mode(config, mode):
    return {**config, "task": {**config.get("task", {}), "mode": mode}}


def relaxed(config):
    """The same model with Anitescu's relaxed cone (one program per step), which the tests
    of the cone rows and of the independent cvxpy step are written for."""
    return {**config, "task": {**config.get("task", {}), "contact_friction": "anitescu"}}


def scenario(dyn, kind):
    """(x, u) for a sticking push, a sliding push and a push that turns the box."""
    N = dyn.n_points
    x = dyn.x0.copy()
    if kind == "stick":
        u = np.tile([4.0, 1.0], N) / N * 2
    elif kind == "slide":
        u = np.tile([4.0, 3.0], N)
    else:  # turn: torque above the friction limit
        if N == 1:
            x[2] = -0.008  # contact 8 mm below the face centre
            u = np.array([1.3 * TAU_MAX / 0.008, 0.0])
        else:
            u = np.zeros(2 * N)
            u[0::2] = np.linspace(10.0, 80.0 if N == 2 else 120.0, N)
    if dyn.mode == "dynamic":
        x[dyn.nq + 1 :: 2] = 0.002  # points already moving towards the box
    return x, u


def fd_jacobians(dyn, x, u, eps=1e-7):
    A = np.column_stack([(dyn.step(x + e, u) - dyn.step(x - e, u)) / (2 * eps)
                         for e in eps * np.eye(dyn.nx)])
    B = np.column_stack([(dyn.step(x, u + e) - dyn.step(x, u - e)) / (2 * eps)
                         for e in eps * np.eye(dyn.nu)])
    return A, B


@pytest.mark.parametrize("mode", ["quasi_dynamic", "dynamic"])
@pytest.mark.parametrize("model", list(MODELS))
@pytest.mark.parametrize("kind", ["stick", "slide", "turn"])
def test_jacobians_match_finite_differences(model, mode, kind):
    dyn = make_dynamics(with_mode(MODELS[model], mode))
    x, u = scenario(dyn, kind)
    sol = dyn.solve(x, u)
    # the step is smooth here: strictly complementary, nonsingular KKT matrix
    assert not KKTSystem(dyn.program(x, u), sol.x, sol.s, sol.z).degenerate
    x_next = dyn.step(x, u)
    turned = abs(x_next[0] - x[0]) > 1e-6
    assert turned == (kind == "turn")
    A, B = dyn.jacobians(x, u, kappa=0.0)
    A_fd, B_fd = fd_jacobians(dyn, x, u)
    scale = max(1.0, np.abs(A_fd).max(), np.abs(B_fd).max())
    np.testing.assert_allclose(A, A_fd, atol=2e-6 * scale)
    np.testing.assert_allclose(B, B_fd, atol=2e-6 * scale)
    if kind != "stick":
        assert np.abs(B).max() > 1e-4  # something actually moves with u


def test_public_factory_is_exported():
    import bilevel

    assert bilevel.make_dynamics is make_dynamics
    assert "make_dynamics" in bilevel.__all__


def test_jacobians_reuse_the_step_solve():
    dyn = make_dynamics(MODELS["fdlc2"])
    x, u = scenario(dyn, "turn")
    dyn.step(x, u)
    before = dyn.solve_count
    dyn.jacobians(x, u, kappa=0.0)
    dyn.jacobians(x, u, kappa=1e-5)
    dyn.contact_forces(x, u)
    assert dyn.solve_count == before
    dyn.step(x, u + 1.0)
    assert dyn.solve_count == before + 1


def test_finite_difference_fallback_agrees_with_implicit():
    cfg = MODELS["fdlc2"]
    implicit = make_dynamics(cfg)
    fd = make_dynamics({**cfg, "gradient": {"method": "finite_difference"}})
    x, u = scenario(implicit, "turn")
    for got, want in zip(fd.jacobians(x, u), implicit.jacobians(x, u, kappa=0.0)):
        np.testing.assert_allclose(got, want, atol=1e-5)


# --------------------------------------------------------------------------- physics
def test_box_holds_below_friction_torque_and_turns_above():
    dyn = make_dynamics(MODELS["point"])
    x = dyn.x0.copy()
    x[2] = -0.008
    for factor, turns in ((0.95, False), (1.05, True)):
        u = np.array([factor * TAU_MAX / 0.008, 0.0])
        x_next = dyn.step(x, u)
        assert (abs(x_next[0]) > 1e-9) == turns
        torque = dyn.readouts(x, u)["friction_torque"]
        assert torque == pytest.approx(-min(factor, 1.0) * TAU_MAX, rel=1e-6)
    assert dyn.params.friction_torque_limit == pytest.approx(0.1387, abs=1e-4)


@pytest.mark.parametrize("model", list(MODELS))
def test_equal_push_at_face_centre_gives_no_torque(model):
    dyn = make_dynamics(MODELS[model])
    u = np.tile([30.0, 0.0], dyn.n_points)
    x_next = dyn.step(dyn.x0, u)
    assert abs(x_next[0]) < 1e-10
    assert abs(dyn.readouts(dyn.x0, u)["friction_torque"]) < 1e-8
    forces = dyn.contact_forces(dyn.x0, u)
    np.testing.assert_allclose(forces[:, 0], 30.0, rtol=1e-6)  # the box holds the push


@pytest.mark.parametrize("model", ["fdlc2", "fdlc4"])
def test_fdlc_unequal_forces_turn_the_box_without_sliding(model):
    dyn = make_dynamics(MODELS[model])
    x, u = scenario(dyn, "turn")
    x_next = dyn.step(x, u)
    assert x_next[0] < -1e-3  # more force on the upper points: clockwise
    forces = dyn.contact_forces(x, u)
    assert np.all(forces[:, 0] > 0)
    assert np.all(np.abs(forces[:, 1]) < 0.99 * dyn.params.mu_pusher * forces[:, 0])
    # points do not slide along the face: same relative tangential velocity as the box point
    program = dyn.program(x, u)
    sol = dyn.solve(x, u)
    pusher_slack = sol.s[dyn.pusher_rows].reshape(-1, 2)
    np.testing.assert_allclose(pusher_slack, 0.0, atol=1e-9)
    assert program.m == 2 + 2 * dyn.n_points


@pytest.mark.parametrize("mode", ["quasi_dynamic", "dynamic"])
def test_free_point_moves_by_force_over_mass(mode):
    dyn = make_dynamics(with_mode(MODELS["point"], mode))
    x = dyn.x0.copy()
    x[1] = -0.05  # 4 cm away from the box
    v_prev = np.array([0.0, 0.01, -0.02]) if mode == "dynamic" else np.zeros(3)
    if mode == "dynamic":
        x[3:] = v_prev
    u = np.array([3.0, -2.0])
    x_next = dyn.step(x, u)
    m, h = dyn.params.pusher_mass, dyn.h
    v = v_prev[1:] + h * u / m
    np.testing.assert_allclose(x_next[1:3], x[1:3] + h * v, atol=1e-12)
    np.testing.assert_allclose(dyn.contact_forces(x, u), 0.0, atol=1e-9)
    assert x_next[0] == 0.0 or abs(x_next[0]) < 1e-12


def left_face_gap(theta, points, a=0.02, r_p=0.001):
    """Signed distance of points in the left face's region: ``n(theta) . p - a/2 - r_p``
    with the face normal ``n = R(theta) (-1, 0)``, and ``dn/dtheta``."""
    n = np.array([-np.cos(theta), -np.sin(theta)])
    return points @ n - a / 2 - r_p, np.array([np.sin(theta), -np.cos(theta)])


@pytest.mark.parametrize("model", list(MODELS))
@pytest.mark.parametrize("kind", ["stick", "slide", "turn"])
def test_no_penetration_beyond_anitescu_term(model, kind):
    """The true gap after the step is the linearised one plus the exact rotation remainder.

    The rows ``phi/h + Jn v +- mu Jt v = s+-`` make the linearised gap
    ``phi + h Jn v = h (s+ + s-)/2 >= h mu |Jt v|`` (the Anitescu separation, 0 when
    sticking). The true gap at ``q+ = q + h v``, computed here by hand for the left face,
    differs from it by ``phi(q+) - phi(q) - h dphi/dq v``, nonzero only when the box turns;
    only a negative remainder could make the points penetrate (here the turns separate them).
    """
    dyn = make_dynamics(relaxed(MODELS[model]))
    x, u = scenario(dyn, kind)
    sol = dyn.solve(x, u)
    x_next = dyn.step(x, u)
    h, N = dyn.h, dyn.n_points
    v = (x_next - x) / h
    omega, v_points = v[0], v[1:].reshape(N, 2)
    points, points_next = dyn.points(x), dyn.points(x_next)
    for theta, p in ((x[0], points), (x_next[0], points_next)):  # in the face region
        along = p @ np.array([-np.sin(theta), np.cos(theta)])
        assert np.all(np.abs(along) < 0.01)
    phi, dn = left_face_gap(x[0], points)
    true_gap, _ = left_face_gap(x_next[0], points_next)
    n = np.array([-np.cos(x[0]), -np.sin(x[0])])
    linear_gap = phi + h * (v_points @ n + omega * (points @ dn))
    remainder = true_gap - linear_gap
    np.testing.assert_allclose(dyn.signed_distance(x_next), true_gap, rtol=0, atol=1e-15)
    slack = sol.s[dyn.pusher_rows].reshape(-1, 2)
    assert np.all(slack >= -1e-12)
    np.testing.assert_allclose(h * slack.mean(axis=1), linear_gap, rtol=0, atol=1e-12)
    # Anitescu: the rows differ by 2 mu Jt v (the relative tangential velocity against the
    # box point, by hand), and at a pressed point one row is active, so that the
    # linearised gap is exactly h mu |Jt v|: 0 when sticking, a separation when sliding
    t = np.array([-n[1], n[0]])
    jt_v = v_points @ t - omega * (points[:, 0] * t[1] - points[:, 1] * t[0]) + omega * (
        phi + dyn.params.pusher_radius)
    mu = dyn.params.mu_pusher
    np.testing.assert_allclose((slack[:, 0] - slack[:, 1]) / 2, mu * jt_v, rtol=0, atol=1e-12)
    pressed = dyn.contact_forces(x, u)[:, 0] > 1e-6
    assert pressed.all()  # every scenario pushes with every point
    np.testing.assert_allclose(linear_gap, h * mu * np.abs(jt_v), rtol=0, atol=1e-12)
    if kind == "stick":
        np.testing.assert_allclose(jt_v, 0.0, atol=1e-12)
    if kind == "turn":  # the rotation leaves the points 0.02 to 0.7 mm off the face
        assert remainder.min() > 1e-5
    else:
        np.testing.assert_allclose(remainder, 0.0, atol=1e-15)
    # penetration only by a negative remainder: none in these steps
    assert np.all(true_gap >= np.minimum(remainder, 0.0) - 1e-12)
    assert true_gap.min() >= -1e-12


#: Box-frame positions [m] of points in every region of the 20 mm square (1 mm pusher
#: radius): the four face regions, the four corner regions (both coordinates outside, where
#: the normal turns with the point) and one point inside the box (nearest face: left).
REGIONS = {
    "left": (-0.0125, 0.003), "right": (0.013, -0.004), "top": (0.002, 0.0115),
    "bottom": (-0.005, -0.014), "corner++": (0.012, 0.0135), "corner-+": (-0.0115, 0.012),
    "corner--": (-0.013, -0.0125), "corner+-": (0.0122, -0.011), "inside": (-0.0085, 0.001),
}


@pytest.mark.parametrize("mode", ["quasi_dynamic", "dynamic"])
@pytest.mark.parametrize("theta", [0.0, 0.7, -2.0])
def test_signed_distance_jacobian_matches_finite_differences(theta, mode):
    """The real geometry (nonlinear in the yaw, the corner normals in the points too)."""
    dyn = make_dynamics(with_mode({"contact_model": {"name": "fdlc", "n_points": len(REGIONS)}},
                                  mode))
    R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    x = np.zeros(dyn.nx)
    x[0] = theta
    x[1 : dyn.nq] = (np.array(list(REGIONS.values())) @ R.T).ravel()
    phi = dyn.signed_distance(x)
    a, r_p = 0.02, 0.001
    pb = np.array(list(REGIONS.values()))
    corner = np.hypot(np.abs(pb[:, 0]) - a / 2, np.abs(pb[:, 1]) - a / 2) - r_p
    face = np.max(np.abs(pb), axis=1) - a / 2 - r_p
    want = np.where((np.abs(pb) > a / 2).all(axis=1), corner, face)
    np.testing.assert_allclose(phi, want, rtol=0, atol=1e-15)  # the regions are as named
    J = dyn.signed_distance_jacobian(x)
    assert J.shape == (dyn.n_points, dyn.nx)
    eps = 1e-7
    J_fd = np.column_stack([(dyn.signed_distance(x + e) - dyn.signed_distance(x - e)) / (2 * eps)
                            for e in eps * np.eye(dyn.nx)])
    np.testing.assert_allclose(J, J_fd, rtol=0, atol=1e-8)
    assert np.abs(J[:, 0]).min() > 5e-4  # every point's gap moves with the yaw
    if mode == "dynamic":
        assert not J[:, dyn.nq :].any()  # velocities do not move the gap


def test_exact_gradient_vanishes_at_initial_guess_and_smoothed_does_not():
    for cfg in (MODELS["point"], MODELS["fdlc2"]):
        dyn = make_dynamics(cfg)
        u = np.tile([1.0, 0.0], dyn.n_points) / dyn.n_points
        _, B_exact = dyn.jacobians(dyn.x0, u, kappa=0.0)
        _, B_smooth = dyn.jacobians(dyn.x0, u, kappa=1e-3)
        assert np.abs(B_exact[0]).max() < 1e-12  # stiction: yaw does not respond to u
        assert np.abs(B_smooth[0]).max() > 1e-5


# --------------------------------------------------------------------------- cvxpy reference
def cvxpy_step(config, x, u):
    """One quasi-dynamic step written from the formulation with cvxpy (face contacts only).

    Four corner cones (s_j, J_j v) in SOC(3), as the formulation states them, and
    Anitescu cones at the points; the contact force is recovered from the pusher rows of
    the stationarity condition, independent of any dual sign convention.
    """
    a, m_box, mu_s, mu_p, h, g = 0.02, 1.0, 1.0, 0.5, 0.05, 9.81
    r_p, m_pusher = 0.001, 10.0
    cm = config["contact_model"]
    N = 1 if cm["name"] == "point" else cm.get("n_points", 2)
    k, c, d = 1000.0, 10.0, 0.005
    nq = 1 + 2 * N
    theta, pts = x[0], x[1:].reshape(N, 2)
    Rm = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    zx = lambda w: np.array([-w[1], w[0]])  # noqa: E731
    M = np.diag([m_box * a**2 / 6] + [m_pusher / N] * (2 * N))
    H = M.copy()
    f_spring = np.zeros(nq)
    for i in range(N - 1):
        r = pts[i + 1] - pts[i]
        ns = r / np.linalg.norm(r)
        D = np.zeros(nq)
        D[1 + 2 * (i + 1) : 3 + 2 * (i + 1)] = ns
        D[1 + 2 * i : 3 + 2 * i] = -ns
        H += (k * h * h + c * h) * np.outer(D, D)
        f_spring += -k * (np.linalg.norm(r) - d / (N - 1)) * D
    Bu = np.concatenate([[0.0], u])
    v = cp.Variable(nq)
    sig = cp.Variable(4)
    cons = []
    corners = [Rm @ cc for cc in (a / 2) * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]])]
    for j, cj in enumerate(corners):
        cons.append(cp.SOC(sig[j], v[0] * zx(cj)))
    n = Rm @ np.array([-1.0, 0.0])  # left face
    t = zx(n)
    rows = []
    for i in range(N):
        phi = n @ pts[i] - a / 2 - r_p
        ci = pts[i] - (phi + r_p) * n
        w = v[1 + 2 * i : 3 + 2 * i] - v[0] * zx(ci)
        cons.append(cp.SOC(phi / h + n @ w, cp.reshape(mu_p * (t @ w), (1,), order="C")))
        rows.append(slice(1 + 2 * i, 3 + 2 * i))
    friction = h * mu_s * m_box * g / 4 * cp.sum(sig)
    obj = 0.5 * cp.quad_form(v, H) - v @ (h * Bu + h * f_spring) + friction
    cp.Problem(cp.Minimize(obj), cons).solve(solver=cp.CLARABEL, tol_gap_abs=1e-12,
                                             tol_gap_rel=1e-12, tol_feas=1e-12)
    vv = v.value
    impulse = H @ vv - h * Bu - h * f_spring  # contact impulse on each coordinate
    forces = np.array([[impulse[r] @ n / h, impulse[r] @ t / h] for r in rows])
    return x + h * vv, forces


@pytest.mark.parametrize("model", list(MODELS))
@pytest.mark.parametrize("kind", ["stick", "slide", "turn"])
def test_step_matches_independent_cvxpy_step(model, kind):
    cfg = relaxed(MODELS[model])
    dyn = make_dynamics(cfg)
    x, u = scenario(dyn, kind)
    if kind == "stick":
        x[0] = np.radians(10.0)  # a turned box, points re-placed on its face
        R = np.array([[np.cos(x[0]), -np.sin(x[0])], [np.sin(x[0]), np.cos(x[0])]])
        x[1:] = (dyn.points(dyn.x0) @ R.T).ravel()
    x_ref, f_ref = cvxpy_step(cfg, x, u)
    np.testing.assert_allclose(dyn.step(x, u), x_ref, atol=1e-7)
    scale = max(1, np.abs(f_ref).max())
    np.testing.assert_allclose(dyn.contact_forces(x, u), f_ref, atol=1e-4 * scale)


# --------------------------------------------------------------------------- property-based
@pytest.mark.parametrize("friction", ["coulomb", "anitescu"])
def test_random_states_never_return_nonfinite(friction):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    dynamics = {name: make_dynamics({**cfg, "task": {"contact_friction": friction}})
                for name, cfg in MODELS.items()}
    floats = st.floats(-1.0, 1.0, allow_nan=False)
    outcomes: dict[str, list[str]] = {name: [] for name in MODELS}  # "ok" or the failed status

    @settings(max_examples=1500, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow])
    @given(model=st.sampled_from(list(MODELS)), theta=st.floats(-np.pi / 3, np.pi / 3),
           centre=st.tuples(st.floats(-0.03, -0.0105), st.floats(-0.02, 0.02)),
           pad_angle=st.floats(-0.6, 0.6), noise=st.lists(floats, min_size=8, max_size=8),
           forces=st.lists(st.floats(-100.0, 100.0), min_size=8, max_size=8))
    def check(model, theta, centre, pad_angle, noise, forces):
        dyn = dynamics[model]
        N = dyn.n_points
        R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        along = np.array([-np.sin(pad_angle), np.cos(pad_angle)])
        offsets = dyn.contact_model.offsets()
        jitter = 2e-4 * np.reshape(noise, (4, 2))[:N]
        pts_box = np.asarray(centre) + offsets[:, None] * along + jitter
        x = np.concatenate([[theta], (pts_box @ R.T).ravel()])
        u = np.asarray(forces[: 2 * N])
        try:
            x_next = dyn.step(x, u)
        except SolverError as err:  # allowed, rarely (bounded below), and by status
            outcomes[model].append(err.status)
            return
        outcomes[model].append("ok")
        assert np.all(np.isfinite(x_next))
        f = dyn.contact_forces(x, u)
        assert np.all(np.isfinite(f))
        assert np.all(f[:, 0] >= -1e-6)
        assert np.all(np.abs(f[:, 1]) <= dyn.params.mu_pusher * f[:, 0] + 1e-6)

    check()
    # measured (1500 samples, about 500 per model): anitescu none; coulomb 3 max_iterations
    # (fdlc2) and 2 inaccurate (fdlc4), on shifted programs of extreme states
    for model, seen in outcomes.items():
        failed = [status for status in seen if status != "ok"]
        assert len(seen) >= 250, (model, len(seen))
        assert len(failed) <= 0.01 * len(seen), (model, failed)
        assert set(failed) <= {"max_iterations", "inaccurate", "numerical_error",
                               "coulomb_not_converged"}, failed


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "config, field",
    [
        ({"task": {"box_mass": -1.0}}, "task.box_mass"),
        ({"task": {"pusher_mass": 0.0}}, "task.pusher_mass"),
        ({"task": {"mu_surface": -0.1}}, "task.mu_surface"),
        ({"task": {"mu_pusher": -0.5}}, "task.mu_pusher"),
        ({"task": {"time_step": 0.0}}, "task.time_step"),
        ({"task": {"time_step": -0.05}}, "task.time_step"),
        ({"task": {"box_side": float("nan")}}, "task.box_side"),
        ({"task": {"mode": "kinematic"}}, "task.mode"),
        ({"contact_model": {"name": "fdlc", "width": -0.001}}, "contact_model.width"),
        ({"contact_model": {"name": "fdlc", "n_points": 1}}, "contact_model.n_points"),
        ({"contact_model": {"name": "fdlc", "n_points": 1.5}}, "contact_model.n_points"),
        ({"contact_model": {"name": "nope"}}, "contact_model.name"),
        ({"contact_model": {"colour": "red"}}, "contact_model.colour"),
        ({"task": {"boxside": 0.02}}, "task.boxside"),
        ({"tasks": {}}, "tasks"),
        ({"solver": {"name": "nope"}}, None),
    ],
)
def test_bad_config_raises_value_error_naming_field(config, field):
    with pytest.raises(ValueError) as err:
        make_dynamics(config)
    if field is not None:
        assert err.value.field == field, str(err.value)
    if "name" in config.get("contact_model", {}) and config["contact_model"]["name"] == "nope":
        assert "point" in str(err.value) and "fdlc" in str(err.value)


def test_bad_state_and_control_raise_naming_the_argument():
    dyn = make_dynamics(MODELS["fdlc2"])
    u = np.zeros(dyn.nu)
    with pytest.raises(InvalidInputError, match="^x"):
        dyn.step(dyn.x0[:-1], u)
    with pytest.raises(InvalidInputError, match="^u"):
        dyn.step(dyn.x0, np.zeros(3))
    bad = dyn.x0.copy()
    bad[0] = np.nan
    with pytest.raises(InvalidInputError, match="non-finite"):
        dyn.step(bad, u)
    with pytest.raises(InvalidInputError, match="^u"):
        dyn.jacobians(dyn.x0, np.full(dyn.nu, np.inf))
    with pytest.raises(InvalidInputError, match="kappa"):
        dyn.jacobians(dyn.x0, u, kappa=-1.0)
    with pytest.raises(ConfigError):
        make_dynamics("not a mapping")


@pytest.mark.parametrize("value", [np.inf, -np.inf, np.nan])
@pytest.mark.parametrize("where", ["x", "u"])
def test_non_finite_entries_are_caught_wherever_they_are(value, where):
    """An inf or NaN anywhere, alone or beside values so large that x'x overflows, is
    caught and named; huge finite values are not an input error."""
    dyn = make_dynamics(MODELS["fdlc2"])
    for big in (1.0, 1e200):
        x, u = dyn.x0.copy(), np.zeros(dyn.nu)
        arr = x if where == "x" else u
        arr[:] = big
        arr[-1] = value
        with pytest.raises(InvalidInputError, match=f"^{where}.*non-finite"):
            dyn.step(x, u)
    # finite but with x'x = inf: not an input error
    huge = np.full(dyn.nu, 1e200)
    assert not math.isfinite(huge @ huge)
    try:
        dyn.step(dyn.x0, huge)
    except InvalidInputError as exc:  # pragma: no cover - the failure this test looks for
        pytest.fail(f"finite input rejected: {exc}")
    except SolverError:
        pass  # a lower level that cannot solve such a program may say so


# --------------------------------------------------------------------------- smoothed friction
def test_smoothed_friction_is_viscous_below_eps_and_coulomb_above():
    eps = 1e-3  # corner speed [m/s]
    dyn = make_dynamics(MODELS["point"]).smoothed(eps)
    eps_omega = eps / dyn.params.corner_radius
    x = dyn.x0.copy()
    x[2] = -0.008
    # below the Coulomb limit the smoothed box creeps, with a viscous friction torque
    u = np.array([0.5 * TAU_MAX / 0.008, 0.0])
    omega = (dyn.step(x, u)[0] - x[0]) / dyn.h
    assert 0 < omega < eps_omega
    torque = dyn.readouts(x, u)["friction_torque"]
    assert torque == pytest.approx(-TAU_MAX * omega / eps_omega, rel=1e-6)
    # well above it the friction saturates at the Coulomb limit
    u = np.array([3.0 * TAU_MAX / 0.008, 0.0])
    omega = (dyn.step(x, u)[0] - x[0]) / dyn.h
    assert omega > eps_omega
    assert dyn.readouts(x, u)["friction_torque"] == pytest.approx(-TAU_MAX, rel=1e-6)
    # smooth there: Jacobians match finite differences, and the exact model is recovered
    u = np.array([0.5 * TAU_MAX / 0.008, 0.0])
    A, B = dyn.jacobians(x, u, kappa=0.0)
    A_fd, B_fd = fd_jacobians(dyn, x, u)
    np.testing.assert_allclose(A, A_fd, atol=2e-6 * max(1, np.abs(A_fd).max()))
    np.testing.assert_allclose(B, B_fd, atol=2e-6 * max(1, np.abs(B_fd).max()))
    assert abs(B[0]).max() > 1e-4  # the smoothed model responds where the exact one sticks
    exact = make_dynamics(MODELS["point"])
    stuck = exact.step(x, u)[0]
    assert exact.smoothed(0.0).step(x, u)[0] == stuck
    assert abs(stuck) <= 1e-20  # the box sticks (to the rounding of the polish)


def test_smoothed_program_stays_a_qp():
    cfg = MODELS["fdlc2"]
    clarabel = make_dynamics(cfg).smoothed(1e-4)
    proxqp = make_dynamics({**cfg, "solver": {"name": "proxsuite"}}).smoothed(1e-4)
    x, u = scenario(clarabel, "turn")
    assert {c.kind for c in clarabel.program(x, u).cones} == {"nonneg"}
    np.testing.assert_allclose(proxqp.step(x, u), clarabel.step(x, u), atol=1e-9)


def test_nearly_degenerate_step_is_finished_by_the_tightened_retry():
    """A step seen in the study: Clarabel's default stopping point projects onto the wrong
    active set, refinement alone stalls at 1e-5, the tightened re-solve reaches 1e-16."""
    from bilevel.solvers import finish, make_backend

    dyn = make_dynamics(relaxed(MODELS["point"])).smoothed(1e-4)
    x = np.array([0.32305852981334837, -0.009779956951917301, -0.0064112165852567675])
    u = np.array([20.063959315878513, -4.6279185331465404])
    program = dyn.program(x, u)
    alone = finish(program, make_backend("clarabel").solve_raw(program), "clarabel")
    assert not alone.solved and alone.kkt_residual > 1e-8
    sol = dyn.solve(x, u)
    assert sol.solved and sol.kkt_residual <= 1e-10 and sol.timings.get("retry") == 1.0
