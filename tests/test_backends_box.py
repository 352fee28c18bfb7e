"""Every installed backend gives the box task's step and forces, before and after refinement.

Each backend's own answer (``solve_raw``, before the shared KKT refinement) must already be
close to Clarabel's refined point, so that refinement cannot hide a wrong conversion whose
answer lands in its basin; the refined point must then agree to round-off. The Jacobians
are not compared here: they are a function of the program and the refined point alone
(:class:`bilevel.KKTSystem`), computed by the same code for every backend, so agreement of
the points already implies it. Derivatives are checked against finite differences and
diffcp in ``test_sensitivity.py`` and ``test_dynamics.py``.
"""

import numpy as np
import pytest
import qpsolvers

from bilevel import SolverError, Status
from bilevel.dynamics import make_dynamics
from bilevel.solvers import make_backend


def installed_backends():
    """Every backend but the reference (the test dependencies install them all; see
    ``test_backends.py::test_the_test_dependencies_bring_every_backend``)."""
    return (["proxsuite"] + [f"cvxpy:{s}" for s in ("CLARABEL", "SCS", "ECOS")]
            + [f"qpsolvers:{s}" for s in qpsolvers.available_solvers])


SCENARIOS = {
    "point_turn": ({"contact_model": {"name": "point"}}, [26.0, 0.0], -0.008),
    "point_slide": ({"contact_model": {"name": "point"}}, [4.0, 3.0], 0.0),
    "fdlc_turn": ({"contact_model": {"name": "fdlc"}}, [10.0, 0.0, 80.0, 0.0], 0.0),
    "fdlc_stick": ({"contact_model": {"name": "fdlc"}}, [4.0, 1.0, 6.0, 1.0], 0.0),
}

_DEFINITE_P = "needs P positive definite; the friction epigraph variable has no curvature"
_HIGHS = ("HiGHS's QP solver declares the turning step unbounded (the friction epigraph "
          "variable has no curvature) and qpsolvers passes on no status")
#: (backend, scenario) pairs whose step fails, with the reason and what the backend reports.
KNOWN_FAILURES = {
    **{("qpsolvers:quadprog", s): (f"quadprog {_DEFINITE_P}", "ProblemError")
       for s in SCENARIOS},
    **{("qpsolvers:ecos", s): (f"qpsolvers' ECOS wrapper {_DEFINITE_P}", "ProblemError")
       for s in SCENARIOS},
    ("qpsolvers:highs", "point_turn"): (_HIGHS, "gives qpsolvers no status"),
    ("qpsolvers:highs", "fdlc_turn"): (_HIGHS, "gives qpsolvers no status"),
}


def _cases():
    for scenario in SCENARIOS:
        for backend in installed_backends():
            known = KNOWN_FAILURES.get((backend, scenario))
            marks = [] if known is None else [
                pytest.mark.xfail(raises=SolverError, strict=True, reason=known[0])]
            yield pytest.param(backend, scenario, marks=marks, id=f"{scenario}-{backend}")


def _state(scenario):
    config, u, y_offset = SCENARIOS[scenario]
    reference = make_dynamics(config)
    x = reference.x0.copy()
    x[2] += y_offset
    return config, reference, x, np.asarray(u)


@pytest.mark.parametrize(("backend", "scenario"), list(_cases()))
def test_backend_matches_clarabel_on_the_box_task(backend, scenario):
    config, reference, x, u = _state(scenario)
    want = reference.solve(x, u)
    # the backend's own answer: interior-point and first-order backends stop up to 2e-5 of
    # the solution's scale away (DAQP, regularized because P is singular: 5e-4 on
    # fdlc_turn); a wrong conversion (a sign, a dual mapping) is off by O(1) of it
    raw = make_backend(backend).solve_raw(reference.program(x, u))
    if raw.status is Status.SOLVED:
        for got, ref in ((raw.x, want.x), (raw.z, want.z), (raw.s, want.s)):
            np.testing.assert_allclose(got, ref, rtol=0, atol=3e-3 * np.abs(ref).max() + 1e-6)
    dyn = make_dynamics({**config, "solver": {"name": backend}})
    x_next = dyn.step(x, u)  # raises SolverError where the backend fails (KNOWN_FAILURES)
    assert raw.status is Status.SOLVED, (raw.status, raw.backend_status)
    sol = dyn.solve(x, u)
    assert sol.solver == backend
    for got, ref in ((sol.x, want.x), (sol.z, want.z), (sol.s, want.s)):
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(x_next, reference.step(x, u), rtol=0, atol=1e-10)
    np.testing.assert_allclose(dyn.contact_forces(x, u), reference.contact_forces(x, u),
                               rtol=0, atol=1e-8)


@pytest.mark.parametrize(("backend", "scenario"),
                         [k for k in KNOWN_FAILURES if k[0] in installed_backends()])
def test_known_failures_are_reported_by_status(backend, scenario):
    config, reference, x, u = _state(scenario)
    _, text = KNOWN_FAILURES[(backend, scenario)]
    raw = make_backend(backend).solve_raw(reference.program(x, u))
    assert raw.status is Status.NUMERICAL_ERROR and text in raw.backend_status, raw
    dyn = make_dynamics({**config, "solver": {"name": backend}})
    with pytest.raises(SolverError) as info:
        dyn.step(x, u)
    assert info.value.status == "numerical_error"
