"""Warm-started lower-level solves: Newton steps on a program's KKT conditions from a nearby
solution (the Coulomb fixed point's previous program, the last solve of the same time step)
instead of a backend call, accepted only where they meet the same KKT tolerance."""

from dataclasses import replace

import numpy as np
import pytest

from bilevel import ConfigError, solve
from bilevel.cone_program import ConeProgram
from bilevel.dynamics import make_dynamics
from bilevel.sensitivity import kkt_residual
from bilevel.solution import Status
from bilevel.solvers import warm_solve


def dynamics(warm: bool, model: str = "fdlc", friction: str = "coulomb"):
    return make_dynamics({"contact_model": {"name": model},
                          "task": {"contact_friction": friction},
                          "solver": {"warm_start": warm}})


def shifted(program: ConeProgram, rows: slice, shift: float) -> ConeProgram:
    b = program.b.copy()
    b[rows] += shift
    return ConeProgram(program.P, program.q, program.A, b, program.cones,
                       structure=program.structure, validate=False)


def test_warm_solve_from_a_shifted_program_meets_the_tolerance_and_agrees_with_the_backend():
    dyn = dynamics(False, friction="anitescu")
    u = np.array([12.0, 1.0, 9.0, -1.0])
    program = dyn.program(dyn.x0, u)
    start = solve(program)
    moved = shifted(program, dyn.contact_rows, 1e-4)
    warm = warm_solve(moved, start, "clarabel")
    reference = solve(moved)
    assert warm is not None and warm.solved and warm.timings["warm"] == 1.0
    assert warm.iterations == 0 and 1 <= warm.refine_steps <= 8
    assert kkt_residual(moved, warm.x, warm.s, warm.z) <= 1e-10
    # the program moved: the start itself is not a solution of it
    assert kkt_residual(moved, start.x, start.s, start.z) > 1e-6
    np.testing.assert_allclose(warm.x, reference.x, atol=1e-9 * np.abs(reference.x).max())
    np.testing.assert_allclose(warm.z, reference.z, atol=1e-9 * np.abs(reference.z).max())


def test_warm_solve_declines_what_it_cannot_finish():
    dyn = dynamics(False, friction="anitescu")
    pushing = dyn.program(dyn.x0, np.array([12.0, 1.0, 9.0, -1.0]))
    start = solve(pushing)
    # a start of other dimensions, or one that is not a solution, is not used
    point = dynamics(False, model="point", friction="anitescu")
    other = solve(point.program(point.x0, np.array([10.0, 0.0])))
    assert warm_solve(pushing, other, "clarabel") is None
    unsolved = replace(start, status=Status.INACCURATE)
    assert warm_solve(pushing, unsolved, "clarabel") is None
    # pulling away instead of pushing: every contact row changes its active set, which one
    # Newton step does not finish; the caller then asks the backend
    pulling = dyn.program(dyn.x0, np.array([-12.0, 1.0, -9.0, -1.0]))
    assert kkt_residual(pulling, start.x, start.s, start.z) > 1e-3
    assert warm_solve(pulling, start, "clarabel", max_steps=1) is None


@pytest.mark.parametrize("model", ["point", "fdlc"])
@pytest.mark.parametrize("friction", ["coulomb", "anitescu"])
def test_warm_started_rollouts_match_the_backend_and_rarely_call_it(model, friction):
    """Line-search-like rollouts (the same time steps at controls a little apart): the
    warm-started dynamics gives the states the backend gives, to the KKT tolerance's
    order, and calls the backend for few of the programs."""
    rng = np.random.default_rng(1)
    warm, cold = dynamics(True, model, friction), dynamics(False, model, friction)
    nu, T = warm.nu, 8
    push = [22.0, 12.0] if model == "point" else [18.0, 8.0]  # the box breaks away
    base = np.tile(push, nu // 2) + 0.5 * rng.normal(size=(T, nu))
    worst, turned = 0.0, 0.0
    for trial in range(6):
        if trial == 1:  # the first rollout has no earlier solve of its steps
            first_backend = warm.solve_count - warm.warm_count
            first_programs = warm.solve_count
        controls = base + 0.1 * trial * rng.normal(size=(T, nu))
        xw = xc = warm.x0
        for t in range(T):
            xw, xc = warm.step(xw, controls[t], t), cold.step(xc, controls[t], t)
            worst = max(worst, float(np.abs(xw - xc).max()))
        turned = max(turned, abs(float(xc[0])))
    assert turned > np.radians(1.0)  # the rollouts turn the box: sticking and sliding
    assert worst <= 1e-9
    assert cold.warm_count == 0
    assert first_backend >= (T if friction == "anitescu" else 1)
    later_backend = warm.solve_count - warm.warm_count - first_backend
    assert later_backend <= 0.25 * (warm.solve_count - first_programs)


def test_warm_steps_out_of_range_name_the_field():
    with pytest.raises(ConfigError, match="solver.warm_steps"):
        make_dynamics({"solver": {"warm_steps": 0}})


def rollouts(dyn, model: str, trials: int = 6, T: int = 8):
    """Line-search-like rollouts from x0 (the same controls for every dynamics)."""
    rng = np.random.default_rng(1)
    push = [22.0, 12.0] if model == "point" else [18.0, 8.0]
    base = np.tile(push, dyn.nu // 2) + 0.5 * rng.normal(size=(T, dyn.nu))
    states, compiled = [], 0
    for trial in range(trials):
        controls = base + 0.1 * trial * rng.normal(size=(T, dyn.nu))
        x = dyn.x0
        for t in range(T):
            x = dyn.step(x, controls[t], t)
            states.append(x)
            compiled += "compiled_fixed_point" in dyn.solved_step(
                states[-2] if t else dyn.x0, controls[t], t).solution.timings
    return np.array(states), compiled


@pytest.mark.parametrize("model", ["point", "fdlc"])
def test_the_compiled_fixed_point_agrees_with_the_general_loop(model):
    """Rollout steps take Coulomb's fixed point in one compiled call; the general loop (the
    same warm starts, one program per call) gives the same states to rounding."""
    fast = dynamics(True, model)
    loop = dynamics(True, model)
    loop._compiled_coulomb = False
    fast_states, compiled = rollouts(fast, model)
    loop_states, none = rollouts(loop, model)
    assert none == 0 and compiled >= 0.5 * len(fast_states)
    np.testing.assert_allclose(fast_states, loop_states, rtol=0, atol=1e-12)
    assert fast.solve_count >= len(fast_states)  # every program of the fixed point counted


def test_a_contact_model_with_its_own_coulomb_correction_keeps_it():
    """The compiled fixed point is the default polyhedral correction's; a plugin that
    overrides ``coulomb_shift`` has its own method called on every program."""
    from bilevel.dynamics import OptimizationDynamics
    from contact_models.point import PointContact

    calls = []

    class Recorded(PointContact):
        def coulomb_shift(self, geometry, v, mu, derivatives=False):
            calls.append(1)
            return super().coulomb_shift(geometry, v, mu, derivatives)

    reference = dynamics(True, "point")
    own = OptimizationDynamics(type(reference.task)(reference.task.table, Recorded()),
                               reference.options)
    own_states, compiled = rollouts(own, "point", trials=3)
    assert compiled == 0 and len(calls) >= len(own_states)
    np.testing.assert_allclose(own_states, rollouts(reference, "point", trials=3)[0],
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("mode", ["quasi_dynamic", "dynamic"])
@pytest.mark.parametrize("model", ["point", "fdlc"])
def test_the_compiled_chain_rule_agrees_with_the_general_one(model, mode):
    """The Jacobians through Coulomb's fixed point (one reduced solve for the data and the
    shifted rows, the shift's derivatives compiled) equal the general chain rule's, at
    sliding and sticking states, exact and at kappa > 0."""
    fast = make_dynamics({"contact_model": {"name": model}, "task": {"mode": mode}})
    loop = make_dynamics({"contact_model": {"name": model}, "task": {"mode": mode}})
    loop._compiled_coulomb = False
    rng = np.random.default_rng(4)
    push = [22.0, 12.0] if model == "point" else [18.0, 8.0]
    sliding = 0
    for _ in range(16):
        u = np.tile(push, fast.nu // 2) + 2.0 * rng.normal(size=fast.nu)
        x = fast.x0.copy()
        if mode == "dynamic":
            x[fast.nq:] = 0.01 * rng.normal(size=fast.nq)
        for kappa in (0.0, 1e-5):
            A, B = fast.jacobians(x, u, kappa=kappa)
            A_ref, B_ref = loop.jacobians(x, u, kappa=kappa)
            scale = max(1.0, np.abs(A_ref).max(), np.abs(B_ref).max())
            np.testing.assert_allclose(A, A_ref, rtol=0, atol=1e-11 * scale)
            np.testing.assert_allclose(B, B_ref, rtol=0, atol=1e-11 * scale)
        r = fast.readouts(x, u)
        sliding += bool(np.any((np.abs(r["tangential_velocity"]) > 1e-6)
                               & (r["contact_forces"][:, 0] > 1e-6)))
    assert sliding >= 3  # the shift's own derivative matters at these
