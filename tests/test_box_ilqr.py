"""The paper's study: iLQR over the box dynamics reaches every goal with both models.

From the paper's initial guess (T = 26, h = 0.05 s, an equal force along +x on each point)
with the default continuation schedule; every number is from the replay of the final
controls through the exact model (the optimizer's result is that replay).
"""

import math

import numpy as np
import pytest

from bilevel.dynamics import make_dynamics
from bilevel.study import plan_runs, run_one

GOALS = [10.0, 20.0, 30.0, 40.0]


@pytest.mark.parametrize("model", ["point", "fdlc"])
@pytest.mark.parametrize("goal_deg", GOALS)
def test_reaches_goal_within_half_a_degree(model, goal_deg):
    (spec,) = plan_runs({"study": {"goals_deg": [goal_deg], "contact_models": [model]}})
    row, arrays, result = run_one(spec)
    assert spec.config.task.horizon == 26 and spec.config.task.time_step == 0.05
    assert abs(row["final_error_deg"]) < 0.5, (spec.id, row, result.stop_reason)
    # the reported trajectory is an exact-model replay of the reported controls: each
    # reported state is the step of the one before (checked step by step, because a fresh
    # model's answers differ from a long-used one's in the last bits: its solver has seen
    # other programs, and its warm starts begin from other solutions; every answer meets the
    # KKT tolerance, and the box's sliding dynamics amplifies the last bits over 26 steps
    # to ~1e-10 rad)
    dyn = make_dynamics(spec.config)
    states = arrays["states"]
    np.testing.assert_array_equal(states[0], dyn.x0)
    for t, u in enumerate(arrays["controls"]):
        np.testing.assert_allclose(dyn.step(states[t], u, t), states[t + 1], rtol=0,
                                   atol=1e-13)
    assert math.isclose(np.degrees(states[-1, 0] - math.radians(goal_deg)),
                        row["final_error_deg"], abs_tol=1e-12)
    # bounds and forces are physical
    assert np.all(np.abs(arrays["controls"]) <= 50.0 + 1e-9)
    forces = arrays["contact_forces"]
    assert np.all(forces[..., 0] >= -1e-6)
    assert np.all(np.abs(forces[..., 1]) <= 0.5 * forces[..., 0] + 1e-6)
    # continuation ends with the exact forward model (the problem's own dynamics), which is
    # the Coulomb fixed point by default: no normal impulse while a point separates
    assert result.stages[-1].label == "friction_smoothing=0"
    assert not result.info["stages"][-1]["own_dynamics"]
    assert dyn.options.contact_friction == "coulomb"
    np.testing.assert_allclose(row["artefact_impulse"], 0.0, atol=1e-12)


def test_the_bench_plan_profile_accounts_for_the_plan():
    """``bilevel bench``'s plan profile: the timed parts (steps, Jacobians, cost terms,
    backward passes) add up to at most the wall time, every backend call is a stage's
    first solve of its time step or a missed warm start, the first rollout has no earlier
    solution at any time step, and the timed methods are restored afterwards."""
    from bilevel.bench import plan_profile
    from bilevel.costs import SumCost
    from bilevel.dynamics import OptimizationDynamics

    originals = (OptimizationDynamics.step, OptimizationDynamics.jacobians,
                 OptimizationDynamics._solve_program, SumCost.stage)
    T = 8
    profile = plan_profile({"study": {"goals_deg": [20.0], "contact_models": ["fdlc"]},
                            "task": {"horizon": T},
                            "optimizer": {"max_iterations": 3, "goal_retries": 0}})
    parts = sum(profile[f"{b}_s"] for b in ("step", "jacobians", "cost", "backward_pass"))
    assert 0.0 < parts <= profile["wall_s"]
    assert profile["other_s"] == pytest.approx(profile["wall_s"] - parts)
    backend = profile["backend_first_calls"] + profile["backend_missed_calls"]
    assert T <= profile["backend_first_calls"] and backend <= profile["lower_level_solves"]
    assert (profile["backend_first_s"] + profile["backend_missed_s"]
            <= profile["step_s"] + profile["jacobians_s"])
    assert profile["cost_calls"] >= profile["step_calls"] >= 2 * T  # a value per step
    assert profile["jacobians_calls"] >= T and profile["backward_pass_calls"] >= 1
    assert originals == (OptimizationDynamics.step, OptimizationDynamics.jacobians,
                         OptimizationDynamics._solve_program, SumCost.stage)
