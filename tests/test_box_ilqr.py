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
    # the reported trajectory is an exact-model replay of the reported controls
    dyn = make_dynamics(spec.config)
    x = dyn.x0
    for u in arrays["controls"]:
        x = dyn.step(x, u)
    np.testing.assert_allclose(x, arrays["states"][-1], atol=1e-12)
    assert math.isclose(np.degrees(x[0]) - goal_deg, row["final_error_deg"], abs_tol=1e-9)
    # bounds and forces are physical
    assert np.all(np.abs(arrays["controls"]) <= 50.0 + 1e-9)
    forces = arrays["contact_forces"]
    assert np.all(forces[..., 0] >= -1e-6)
    assert np.all(np.abs(forces[..., 1]) <= 0.5 * forces[..., 0] + 1e-6)
    # continuation ends with the exact forward model: the problem's own dynamics
    assert result.stages[-1].label == "friction_smoothing=0"
    assert not result.info["stages"][-1]["own_dynamics"]
