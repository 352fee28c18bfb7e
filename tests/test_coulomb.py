"""Coulomb's law by a fixed point of cone programs (issue 13): no normal force while the
pusher separates, exact Jacobians at the fixed point, and the artefact metrics."""

import numpy as np
import pytest

from bilevel import SolverError
from bilevel.dynamics import make_dynamics
from bilevel.metrics import relaxation_artefact

MODELS = {"point": {"name": "point"}, "fdlc2": {"name": "fdlc", "n_points": 2},
          "fdlc4": {"name": "fdlc", "n_points": 4}}


def dynamics(model, friction, mode="quasi_dynamic"):
    return make_dynamics({"contact_model": MODELS[model],
                          "task": {"contact_friction": friction, "mode": mode}})


@pytest.mark.parametrize("model", list(MODELS))
def test_a_tangential_push_while_pulling_away_gives_force_only_in_anitescus_cone(model):
    anitescu, coulomb = dynamics(model, "anitescu"), dynamics(model, "coulomb")
    N = anitescu.n_points
    u = np.tile([-1.0, 20.0], N)  # every point pulls away and pushes along the face
    relaxed = anitescu.readouts(anitescu.x0, u)
    exact = coulomb.readouts(coulomb.x0, u)
    # Anitescu: a normal force of |u_t| mu / (1 + mu^2) per point (the cone's apex
    # direction), while the point separates at mu |v_t|
    assert np.all(relaxed["contact_forces"][:, 0] > 5.0)
    assert np.all(relaxed["normal_velocity"] > 1e-3)
    # Coulomb: the point leaves the face with no force at all
    np.testing.assert_allclose(exact["contact_forces"], 0.0, atol=1e-9)
    assert np.all(exact["normal_velocity"] > 0.0)


@pytest.mark.parametrize("model", ["point", "fdlc2"])
def test_a_sliding_push_keeps_the_gap_closed_with_force_on_the_cone(model):
    dyn = dynamics(model, "coulomb")
    N = dyn.n_points
    u = np.tile([20.0, 20.0], N) / N  # into the face and along it: the points slide
    r = dyn.readouts(dyn.x0, u)
    f = r["contact_forces"]
    sliding = np.abs(r["tangential_velocity"]) > 1e-6
    assert sliding.any()
    # Signorini: a point with normal force ends the step at zero gap (J_n v = -phi / h) ...
    pushing = f[:, 0] > 1e-6
    np.testing.assert_allclose((r["gap"] + dyn.h * r["normal_velocity"])[pushing], 0.0,
                               atol=1e-12)
    # ... and a sliding point's friction is on the cone, opposing the slip
    mu = dyn.params.mu_pusher
    np.testing.assert_allclose(np.abs(f[sliding, 1]), mu * f[sliding, 0], rtol=1e-8)
    assert np.all(np.sign(f[sliding, 1]) == -np.sign(r["tangential_velocity"][sliding]))
    # the relaxed cone instead separates the sliding point while pushing
    relaxed = dynamics(model, "anitescu").readouts(dyn.x0, u)
    assert np.max(relaxed["normal_velocity"]) > 1e-3


def test_newton_reaches_the_fixed_point_in_a_few_programs():
    rng = np.random.default_rng(0)
    dyn = dynamics("fdlc2", "coulomb")
    counts = []
    for _ in range(60):
        u = rng.normal(size=4) * 20 + np.array([10.0, 0.0, 10.0, 0.0])
        x = dyn.x0 + np.concatenate([[0.0], rng.normal(size=4) * 2e-4])
        before = dyn.solve_count
        dyn.step(x, u)
        counts.append(dyn.solve_count - before)
    counts = np.array(counts)
    # plain iteration needs about a dozen programs for a sliding point
    assert counts.max() <= 6 and np.mean(counts) < 3.5


@pytest.mark.parametrize("mode", ["quasi_dynamic", "dynamic"])
@pytest.mark.parametrize("model", ["point", "fdlc2"])
def test_jacobians_at_the_fixed_point_match_finite_differences(model, mode):
    rng = np.random.default_rng(3)
    dyn = dynamics(model, "coulomb", mode)
    N = dyn.n_points
    checked = sliding = 0
    eps = 1e-7
    for _ in range(12):
        u = rng.normal(size=2 * N) * 20 + np.tile([10.0, 0.0], N)
        x = dyn.x0.copy()
        x[1 : 1 + 2 * N] += rng.normal(size=2 * N) * 2e-4
        if mode == "dynamic":
            x[dyn.nq :] = rng.normal(size=dyn.nq) * 0.01
        A, B = dyn.jacobians(x, u, kappa=0.0)
        step = dyn.step
        plus = np.column_stack([step(x, u + e) - step(x, u) for e in eps * np.eye(dyn.nu)])
        minus = np.column_stack([step(x, u) - step(x, u - e) for e in eps * np.eye(dyn.nu)])
        if np.abs(plus - minus).max() / eps > 1e-4 * max(1.0, np.abs(B).max()):
            continue  # a kink (stick/slip or contact change): no derivative to compare
        A_fd = np.column_stack([(step(x + e, u) - step(x - e, u)) / (2 * eps)
                                for e in eps * np.eye(dyn.nx)])
        np.testing.assert_allclose(B, (plus + minus) / (2 * eps),
                                   atol=1e-9 + 1e-6 * np.abs(B).max())
        np.testing.assert_allclose(A, A_fd, atol=2e-6 * max(1.0, np.abs(A).max()))
        checked += 1
        r = dyn.readouts(x, u)
        sliding += bool(np.any((np.abs(r["tangential_velocity"]) > 1e-6)
                               & (r["contact_forces"][:, 0] > 1e-6)))
    # enough smooth cases, several of them with a point sliding under a normal force: the
    # ones where the fixed point's own derivative (the shift's) matters
    assert checked >= 8 and sliding >= 4


def test_an_impossible_budget_is_a_typed_failure():
    dyn = make_dynamics({"task": {"contact_friction": "coulomb", "coulomb_iterations": 1}})
    with pytest.raises(SolverError) as err:
        dyn.step(dyn.x0, np.array([20.0, 20.0]))
    assert err.value.status == "coulomb_not_converged"


def test_relaxation_artefact_by_hand():
    h = 0.05
    # two steps, two points: (force N, normal velocity m/s, gap at the start m)
    forces = np.array([[[10.0, 0.0], [4.0, 1.0]], [[0.0, 0.0], [6.0, 3.0]]])
    normal_velocity = np.array([[0.0, 0.02], [0.05, 2e-4]])
    gap = np.array([[0.0, 0.0], [0.0, -1e-5]])  # step 2, point 2 backs out of a penetration
    m = relaxation_artefact(forces, normal_velocity, gap, h)
    # only point 2 of step 1 pushes while separating: 4 N * 0.05 s; total (10 + 4 + 6) * h
    assert m["artefact_impulse"] == pytest.approx(0.2)
    assert m["artefact_impulse_fraction"] == pytest.approx(4.0 / 20.0)
    # the separating point without force (step 2, point 1) opens no relaxation gap
    assert m["max_relaxation_gap"] == pytest.approx(h * 0.02)
    none = relaxation_artefact(np.zeros((2, 2, 2)), normal_velocity, gap, h)
    assert none == {"artefact_impulse": 0.0, "artefact_impulse_fraction": 0.0,
                    "max_relaxation_gap": 0.0}
