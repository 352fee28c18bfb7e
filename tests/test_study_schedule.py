"""The study's side of the optimizer interface: stage models and the force replay."""

from __future__ import annotations

import numpy as np
import pytest

from bilevel.config import resolve
from bilevel.dynamics import make_dynamics
from bilevel.errors import ConfigError
from bilevel.optimizers.ilqr import rollout
from bilevel.study import _schedule, replay_readouts
from bilevel.tasks.box_rotation import BoxRotation


def test_schedule_builds_one_smoothed_model_per_distinct_eps():
    cfg = resolve({"contact_model": {"name": "fdlc"},
                   "optimizer": {"kappa_schedule": [1e-3, 1e-4, 1e-5, 1e-7],
                                 "friction_smoothing_schedule": [1e-3, 1e-3, 1e-4, 0.0]}})
    dyn = make_dynamics(cfg)
    stages = _schedule(cfg, dyn)
    assert [s.kappa for s in stages] == [1e-3, 1e-4, 1e-5, 1e-7]
    assert stages[0].dynamics is stages[1].dynamics  # shared: its rollout is reused
    assert stages[2].dynamics is not stages[0].dynamics
    assert stages[3].dynamics is None  # the exact stage runs on the problem's dynamics
    assert [s.dynamics.task.friction_smoothing for s in stages[:3]] == [1e-3, 1e-3, 1e-4]
    assert stages[0].label == "friction_smoothing=0.001, relaxed contact"  # the first two
    assert stages[2].label == "friction_smoothing=0.0001"


def test_default_schedule_relaxes_the_contact_in_its_first_stages_only():
    """Anitescu's cone smooths the contact in the first two of four stages; the last two
    use the task's own law (Coulomb), the last on the problem's dynamics itself."""
    cfg = resolve({"contact_model": {"name": "fdlc"}})
    dyn = make_dynamics(cfg)
    stages = _schedule(cfg, dyn)
    assert [s.kappa for s in stages] == [1e-3, 1e-5, 1e-5, 1e-7]
    laws = [s.dynamics.options.contact_friction for s in stages[:3]]
    assert laws == ["anitescu", "anitescu", "coulomb"]
    assert stages[1].dynamics is not stages[2].dynamics  # same eps, other contact law
    assert [s.dynamics.task.friction_smoothing for s in stages[:3]] == [1e-3, 1e-4, 1e-4]
    assert stages[3].dynamics is None
    # a relaxed model on an exact friction stage is the relaxed dynamics itself
    given = resolve({"optimizer": {"kappa_schedule": [1e-3, 1e-7],
                                   "friction_smoothing_schedule": [0.0, 0.0],
                                   "relaxed_contact_schedule": [True, False]}})
    first, last = _schedule(given, make_dynamics(given))
    assert first.dynamics.options.contact_friction == "anitescu" and last.dynamics is None
    with pytest.raises(ConfigError) as info:
        resolve({"optimizer": {"relaxed_contact_schedule": [True, True, True, True]}})
    assert info.value.field == "optimizer.relaxed_contact_schedule"
    with pytest.raises(ConfigError) as info:
        resolve({"optimizer": {"relaxed_contact_schedule": [True, False]}})
    assert "one value per kappa_schedule stage" in str(info.value)


def test_force_replay_reuses_the_replayed_solves():
    dyn = make_dynamics({"contact_model": {"name": "fdlc"}})
    T = 26
    us = dyn.task.initial_controls(T, 8.0)
    us[:, 0] += 12.0  # the lower point pushes harder: the box turns every step
    us[:, 1::2] = 1.0
    xs = rollout(dyn, dyn.x0, us).xs
    before = dyn.solve_count
    forces = replay_readouts(dyn, xs, us)["contact_forces"]
    assert dyn.solve_count == before  # every (x_t, u_t) was just solved by the replay
    assert forces.shape == (T, dyn.n_points, 2)
    fresh = make_dynamics({"contact_model": {"name": "fdlc"}})
    np.testing.assert_array_equal(forces, [fresh.contact_forces(x, u) for x, u in zip(xs, us)])
    assert fresh.solve_count >= T  # at least one program per step (Coulomb: the fixed point)
    assert len({x.tobytes() for x in xs}) == T + 1  # every step a new state
    assert np.all(forces[:, :, 0] > 0)  # the pad pushes the box


@pytest.mark.parametrize("key, value, words", [
    ("line_search_armijo", 2.0, "less than 1"),
    ("max_iterations", 0, "greater than or equal to 1"),
    ("regularization_init", 1e12, "regularization_max"),
    ("max_iter", 3, "known: max_iterations"),
])
def test_config_validates_optimizer_options_through_ilqr_options(key, value, words):
    with pytest.raises(ConfigError) as info:
        resolve({"optimizer": {key: value}})
    assert info.value.field == f"optimizer.{key}"
    assert words in str(info.value)


@pytest.fixture
def ilqr_calls(monkeypatch):
    """The study's optimizer replaced by iLQR that records each call's result and initial
    controls: a list of ``(u_init, schedule length, result)``, appended as the study runs."""
    import bilevel.study as study
    from bilevel.optimizers import get_optimizer

    calls = []
    ilqr = get_optimizer("ilqr")

    def recording(dynamics, cost, x0, u_init, **kwargs):
        result = ilqr(dynamics, cost, x0, u_init, **kwargs)
        calls.append((u_init, len(kwargs["schedule"]), result))
        return result

    monkeypatch.setattr(study, "get_optimizer", lambda name: recording)
    return calls


def test_goal_retries_start_from_scaled_initial_forces(ilqr_calls, monkeypatch):
    """A plan that misses its goal is planned again from initial_force times the next
    goal_retry_force_scales entry, with the same schedule; the cheapest attempt is kept and
    every attempt's solves and iterations count."""
    import bilevel.study as study

    calls = ilqr_calls
    monkeypatch.setattr(BoxRotation, "goal_met", lambda self, x, goal, layout: False)
    cfg = {"study": {"goals_deg": [10.0], "contact_models": ["point"]},
           "task": {"horizon": 4},
           "optimizer": {"max_iterations": 2, "goal_retries": 2, "initial_force": 2.0,
                         "goal_retry_force_scales": [1.5, 0.5, 3.0]}}
    spec = study.plan_runs(cfg)[0]
    row, arrays, result = study.run_one(spec)
    assert [u[0, 0] for u, _, _ in calls] == pytest.approx([2.0, 3.0, 1.0])  # N=1 point
    assert {stages for _, stages, _ in calls} == {4}  # the same schedule every time
    assert row["attempts"] == 3
    assert row["lower_level_solves"] == sum(r.lower_level_solves for _, _, r in calls)
    assert row["iterations"] == sum(r.iterations for _, _, r in calls)
    assert result.cost == min(r.cost for _, _, r in calls)


@pytest.mark.parametrize("optimizer, words", [
    ({"goal_retries": 3, "goal_retry_force_scales": [1.5, 0.5]}, "at least goal_retries (3)"),
    ({"goal_retries": 2, "goal_retry_force_scales": [1.5, 1.5]}, "distinct"),
    ({"goal_retries": 2, "goal_retry_force_scales": [1.0, 0.5]}, "not 1"),
    ({"goal_retry_force_scales": [-1.0]}, "greater than 0"),
])
def test_goal_retry_force_scales_are_validated(optimizer, words):
    with pytest.raises(ConfigError) as err:
        resolve({"optimizer": optimizer})
    assert err.value.field.startswith("optimizer.goal_retry_force_scales")
    assert words in str(err.value)


def test_a_plan_that_reaches_the_goal_is_kept_over_a_cheaper_miss(ilqr_calls, monkeypatch):
    """The kept attempt is the cheapest of those that reach the goal, not the cheapest of all:
    here only the second attempt "reaches" it, and it costs more than the first."""
    import bilevel.study as study

    monkeypatch.setattr(BoxRotation, "goal_met",
                        lambda self, x, goal, layout: len(ilqr_calls) == 2)
    cfg = {"study": {"goals_deg": [10.0], "contact_models": ["point"]},
           "task": {"horizon": 4},
           "optimizer": {"max_iterations": 1, "goal_retries": 3, "initial_force": 20.0,
                         "goal_retry_force_scales": [0.05, 2.0, 3.0]}}
    row, _, result = study.run_one(study.plan_runs(cfg)[0])
    calls = [r for _, _, r in ilqr_calls]
    assert row["attempts"] == 2  # stopped at the attempt that reached the goal
    assert calls[1].cost > calls[0].cost  # the test's premise: the miss was cheaper
    assert result.cost == calls[1].cost
    np.testing.assert_array_equal(result.controls, calls[1].controls)
