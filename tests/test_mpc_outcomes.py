"""experiments/mpc_outcomes.py: the classes of closed-loop trials and the pulse ratios that the
README's MPC section quotes."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).parent.parent / "experiments" / "mpc_outcomes.py"


@pytest.fixture(scope="module")
def mpc_outcomes():
    spec = importlib.util.spec_from_file_location("mpc_outcomes", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(("error", "yaw_max", "expected"), [
    (0.5, 30.5, "success"),
    (-1.9, 31.9, "success"),                     # the band is open: 32 would be an overshoot
    (1.0, 35.0, "success after overshoot"),
    (2.0, 32.0, "overshoot"),
    (-3.0, 29.0, "turned back too far"),         # it was within 2 degrees on the way
    (-3.0, 35.0, "turned back too far"),
    (-3.0, 27.9, "short"),
])
def test_classify(mpc_outcomes, error, yaw_max, expected):
    assert mpc_outcomes.classify(error, yaw_max, 30.0) == expected


def test_pulse_ratios_pair_each_prediction_with_the_next_measurement(mpc_outcomes):
    measured = np.array([[0.0, 10.0, 12.0, 6.0, 6.2]])
    predicted = np.array([[5.0, 11.0, 8.0, 6.1, 0.0]])  # the last column is never read
    forward, back = mpc_outcomes.pulse_ratios(predicted, measured)
    np.testing.assert_allclose(forward, [10.0 / 5.0, 2.0 / 1.0])
    np.testing.assert_allclose(back, [-6.0 / -4.0])    # 0.2 vs 0.1: below the pulse size


def test_outcomes_of_a_validation_directory(mpc_outcomes, tmp_path):
    trials = tmp_path / "trials"
    trials.mkdir()
    yaw = np.array([[0.0, 10.0, 20.5], [0.0, 25.0, 17.0], [0.0, 5.0, 10.0]])
    np.savez(trials / "point_goal20__mpc__flat.npz", goal_deg=np.array(20.0),
             yaw_deg=yaw, final_yaw_deg=yaw[:, -1])
    table = mpc_outcomes.outcomes(tmp_path)
    assert table["all"] == {"success": 1, "success after overshoot": 0, "overshoot": 0,
                            "turned back too far": 1, "short": 1}
    assert table["pulses"]["forward"] == {"count": 0, "q10": None, "median": None, "q90": None}
    # another controller's file next to it: counted in all, left out for --controller mpc
    np.savez(trials / "point_goal20__admittance__flat.npz", goal_deg=np.array(20.0),
             yaw_deg=yaw[:1], final_yaw_deg=yaw[:1, -1])
    assert sum(mpc_outcomes.outcomes(tmp_path)["all"].values()) == 4
    assert mpc_outcomes.outcomes(tmp_path, "mpc")["all"] == table["all"]
    assert sum(mpc_outcomes.outcomes(tmp_path, "admittance")["all"].values()) == 1
    with pytest.raises(SystemExit, match="no trials"):
        mpc_outcomes.outcomes(tmp_path / "missing")
