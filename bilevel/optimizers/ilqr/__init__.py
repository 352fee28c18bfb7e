"""Iterative LQR with control limits, a Levenberg-Marquardt schedule and continuation.

The solver knows dynamics (``nx``, ``nu``, ``step(x, u, t)``, ``jacobians(x, u, t,
kappa=None)``) and a :class:`~bilevel.optimizers.base.Cost` only: nothing about cones,
contact or smoothing, and it runs on a plain analytic system. Modules:

- :mod:`~bilevel.optimizers.ilqr.options`: :class:`ILQROptions`, the settings and their
  ranges (the config's ``[optimizer]`` table is validated through it);
- :mod:`~bilevel.optimizers.ilqr.box_qp`: the projected-Newton box QP;
- :mod:`~bilevel.optimizers.ilqr.lqr`: the backward pass over stacked arrays;
- :mod:`~bilevel.optimizers.ilqr.derivatives`: Jacobians and cost derivatives along a
  trajectory;
- :mod:`~bilevel.optimizers.ilqr.line_search`: the one rollout function (open loop,
  closed-loop trials, final replay) and the acceptance test;
- :mod:`~bilevel.optimizers.ilqr.continuation`: stages, stall retries, solve counting;
- :mod:`~bilevel.optimizers.ilqr.solver`: one stage's iterations and :func:`ilqr`.
"""

from bilevel.optimizers.ilqr.box_qp import BoxQPResult, box_qp
from bilevel.optimizers.ilqr.derivatives import linearize, quadratize
from bilevel.optimizers.ilqr.line_search import Feedback, Trial, rollout, trajectory_cost
from bilevel.optimizers.ilqr.lqr import BackwardPass, CostDerivatives, backward_pass
from bilevel.optimizers.ilqr.options import ILQROptions
from bilevel.optimizers.ilqr.solver import ilqr

__all__ = [
    "BackwardPass",
    "BoxQPResult",
    "CostDerivatives",
    "Feedback",
    "ILQROptions",
    "Trial",
    "backward_pass",
    "box_qp",
    "ilqr",
    "linearize",
    "quadratize",
    "rollout",
    "trajectory_cost",
]
