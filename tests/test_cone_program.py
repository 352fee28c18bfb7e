"""Validation of ConeProgram data and of solve()'s inputs and statuses."""

import numpy as np
import pytest
import scipy.sparse as sp

import bilevel
from bilevel import ConeProgram, InvalidProgramError, SolverNotFound, Status


def small():
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    q = np.array([-1.0, 0.3])
    A = np.array([[1.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    b = np.array([1.0, 0.0, 0.0])
    return P, q, A, b, [("zero", 1), ("nonneg", 2)]


def test_valid_program_dense_and_sparse_agree():
    P, q, A, b, cones = small()
    dense = bilevel.solve(ConeProgram(P, q, A, b, cones))
    sparse = bilevel.solve(ConeProgram(sp.csc_matrix(P), q, sp.csr_matrix(A), b, cones))
    assert dense.solved and sparse.solved
    np.testing.assert_allclose(dense.x, sparse.x, atol=1e-12)
    assert dense.x.sum() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize(
    "change, field",
    [
        (dict(P=np.ones((3, 3))), "P"),
        (dict(P=np.array([[1.0, 2.0], [0.0, 1.0]])), "P"),  # not symmetric
        (dict(q=np.array([1.0, np.nan])), "q"),
        (dict(q=np.zeros((2, 1))), "q"),
        (dict(A=np.ones((3, 3))), "A"),
        (dict(A=np.array([[np.inf, 0], [0, 0], [0, 0.0]])), "A"),
        (dict(b=np.array([1.0, 2.0])), "cones"),  # rows of A vs b disagree -> A shape
        (dict(b=np.array([1.0, np.inf, 0.0])), "b"),
        (dict(cones=[("zero", 1), ("nonneg", 1)]), "cones"),  # sums to 2, m = 3
        (dict(cones=[("zero", 0), ("nonneg", 3)]), "cones"),
        (dict(cones=[("psd", 3)]), "cones"),
        (dict(cones=[("soc", 1.5), ("zero", 1.5)]), "cones"),
        (dict(cones="soc"), "cones"),
    ],
)
def test_validation_errors_name_the_field(change, field):
    P, q, A, b, cones = small()
    data = dict(P=P, q=q, A=A, b=b, cones=cones)
    data.update(change)
    with pytest.raises(InvalidProgramError) as err:
        ConeProgram(**data)
    assert isinstance(err.value, ValueError)
    # a b of the wrong length surfaces as A's shape mismatch (A is checked against len(b))
    expected = "A" if "b" in change and len(change["b"]) == 2 else field
    assert err.value.field.startswith(expected), str(err.value)


def test_unknown_solver_lists_installed_ones():
    with pytest.raises(SolverNotFound) as err:
        bilevel.solve(ConeProgram(*small()), solver="gurobi-nope")
    assert "clarabel" in str(err.value)
    assert "clarabel" in err.value.available


def test_settings_are_forwarded_and_checked():
    program = ConeProgram(*small())
    sol = bilevel.solve(program, max_iter=1, polish=False)
    assert sol.status is Status.MAX_ITERATIONS
    assert sol.iterations == 1
    with pytest.raises(ValueError, match="not_a_setting"):
        bilevel.solve(program, not_a_setting=3)


def test_infeasible_program_reports_status_without_nan():
    # x >= 1 and x <= 0
    program = ConeProgram(np.eye(1), np.zeros(1), np.array([[-1.0], [1.0]]), np.array([-1.0, 0.0]),
                          [("nonneg", 2)])
    sol = bilevel.solve(program)
    assert sol.status is Status.PRIMAL_INFEASIBLE and not sol.solved
    assert np.all(np.isfinite(sol.x)) and np.all(np.isfinite(sol.z))
    with pytest.raises(bilevel.SolverError):
        bilevel.solution_derivative(program, sol, dq=np.ones((1, 1)))


def test_unbounded_program_reports_status_without_nan():
    # min -x  s.t. x >= 0
    program = ConeProgram(np.zeros((1, 1)), -np.ones(1), -np.eye(1), np.zeros(1), [("nonneg", 1)])
    sol = bilevel.solve(program)
    assert sol.status is Status.DUAL_INFEASIBLE and not sol.solved
    assert np.all(np.isfinite(sol.x)) and sol.objective == -np.inf


def test_backend_reuses_solver_through_update():
    """Within the structure masks the kept pattern is the union of the nonzeros seen: new
    values on it are an update of the kept solver, a new nonzero grows it (once)."""
    P, q, A, b, cones = small()
    mask = (np.ones((2, 2), bool), np.ones((3, 2), bool))
    backend = bilevel.make_backend("clarabel")
    first = backend.solve_raw(ConeProgram(P, q, A, b, cones, structure=mask))
    solver_obj = backend._solver
    # new values on the same nonzeros: the kept solver is updated
    q1 = q + np.array([0.25, 0.0])
    again = backend.solve_raw(ConeProgram(P, q1, A, b, cones, structure=mask))
    assert backend._solver is solver_obj
    fresh = bilevel.make_backend("clarabel").solve_raw(ConeProgram(P, q1, A, b, cones))
    np.testing.assert_allclose(again.x, fresh.x, atol=1e-7)
    # a structurally-zero entry of the mask becomes nonzero: the pattern grows
    A2 = A.copy()
    A2[1, 1] = -0.5
    q2 = q + np.array([0.5, -0.5])
    second = backend.solve_raw(ConeProgram(P, q2, A2, b, cones, structure=mask))
    grown = backend._solver
    fresh = bilevel.make_backend("clarabel").solve_raw(ConeProgram(P, q2, A2, b, cones))
    np.testing.assert_allclose(second.x, fresh.x, atol=1e-7)
    assert not np.allclose(first.x, second.x)
    # and is kept: back to the old nonzeros (a zero there now) is an update again
    third = backend.solve_raw(ConeProgram(P, q, A, b, cones, structure=mask))
    assert backend._solver is grown
    np.testing.assert_allclose(third.x, first.x, atol=1e-7)
