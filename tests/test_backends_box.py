"""Every installed backend gives the same box-task step, forces and Jacobians."""

import numpy as np
import pytest

from bilevel import SolverError, available_solvers
from bilevel.dynamics import make_dynamics

# qpsolvers back ends that need a positive definite P (the box program's P is singular in
# the friction epigraph variable) or that fail on some of its steps here: where they fail
# they must say so by status, and where they answer they must agree.
NEEDS_DEFINITE_P = {"qpsolvers:quadprog", "qpsolvers:ecos", "qpsolvers:highs"}


def installed_backends():
    names = []
    installed = set(available_solvers())
    if "proxsuite" in installed:
        names.append("proxsuite")
    if "cvxpy" in installed:
        import cvxpy

        have = cvxpy.installed_solvers()
        names += [f"cvxpy:{s}" for s in ("CLARABEL", "SCS", "ECOS") if s in have]
    if "qpsolvers" in installed:
        import qpsolvers

        names += [f"qpsolvers:{s}" for s in qpsolvers.available_solvers]
    return names


SCENARIOS = {
    "point_turn": ({"contact_model": {"name": "point"}}, [26.0, 0.0], -0.008),
    "point_slide": ({"contact_model": {"name": "point"}}, [4.0, 3.0], 0.0),
    "fdlc_turn": ({"contact_model": {"name": "fdlc"}}, [10.0, 0.0, 80.0, 0.0], 0.0),
    "fdlc_stick": ({"contact_model": {"name": "fdlc"}}, [4.0, 1.0, 6.0, 1.0], 0.0),
}


@pytest.mark.parametrize("backend", installed_backends())
@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_backend_matches_clarabel_on_the_box_task(backend, scenario):
    config, u, y_offset = SCENARIOS[scenario]
    u = np.asarray(u)
    reference = make_dynamics(config)
    x = reference.x0.copy()
    x[2] += y_offset
    dyn = make_dynamics({**config, "solver": {"name": backend}})
    try:
        x_next = dyn.step(x, u)
    except SolverError as err:
        # allowed only for the solvers that need P > 0, and then reported by status
        assert backend in NEEDS_DEFINITE_P, (backend, err.status)
        assert err.status in {"numerical_error", "inaccurate", "primal_infeasible",
                              "dual_infeasible", "max_iterations"}
        return
    np.testing.assert_allclose(x_next, reference.step(x, u), atol=1e-6)
    np.testing.assert_allclose(dyn.contact_forces(x, u), reference.contact_forces(x, u),
                               atol=1e-6)
    for kappa in (0.0, 1e-5):
        for got, want in zip(dyn.jacobians(x, u, kappa=kappa),
                             reference.jacobians(x, u, kappa=kappa)):
            np.testing.assert_allclose(got, want, atol=1e-6)
