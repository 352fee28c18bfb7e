"""Every installed backend against known solutions, before and after refinement.

Backends: ``clarabel``; ``proxsuite``; every solver ``qpsolvers`` finds
(``qpsolvers:<name>``); and through cvxpy the conic solvers CLARABEL, SCS, ECOS plus one
QP-only solver (OSQP, which goes through the polyhedral conversion). The test dependencies
install all of them (checked by ``test_the_test_dependencies_bring_every_backend``).

Status expectations on infeasible/unbounded programs are exact; backends that cannot tell
are listed in ``INFEASIBLE_UNDETECTED`` / ``UNBOUNDED_UNDETECTED`` with the reason, and for
those only "not solved" is required.

Derivatives are not compared across backends: the KKT derivative is a function of the
program and the refined point alone, computed by the same code whatever the backend, so it
agrees exactly when the points do (they are compared to 1e-8 here). Derivatives are checked
against finite differences, the known point and diffcp in ``test_sensitivity.py``.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from functools import cache

import cvxpy
import numpy as np
import pytest
import qpsolvers
import scipy.sparse as sp
from programs import random_program

import bilevel
from bilevel import ConeProgram, InvalidInputError, SolverNotFound, Status
from bilevel.solvers import backends, make_backend
from bilevel.solvers.polyhedral import NonPolyhedralConeError, polyhedral_form, to_qp

#: Sub-solvers the ``qpsolvers`` extra installs, or that come with the other test
#: dependencies (clarabel, scs and ecos with cvxpy, proxqp with proxsuite).
QPSOLVERS_EXPECTED = {"clarabel", "daqp", "ecos", "highs", "osqp", "piqp", "proxqp", "quadprog",
                      "scs"}
QPSOLVERS = [f"qpsolvers:{s}" for s in qpsolvers.available_solvers]

#: Backends that take any SOC dimension.
CONIC = ["clarabel", "cvxpy:CLARABEL", "cvxpy:SCS", "cvxpy:ECOS"]
#: Backends limited to polyhedral cones (zero, nonneg, SOC(1), SOC(2)).
POLYHEDRAL = ["proxsuite", *QPSOLVERS, "cvxpy:OSQP"]
ALL = CONIC + POLYHEDRAL


def test_the_test_dependencies_bring_every_backend():
    """``.[test]`` installs every optional backend, so that none drops out of the lists
    above (and out of the suite) unnoticed."""
    assert QPSOLVERS_EXPECTED <= set(qpsolvers.available_solvers), qpsolvers.available_solvers
    assert {"CLARABEL", "SCS", "ECOS", "OSQP"} <= set(cvxpy.installed_solvers())
    assert {"clarabel", "proxsuite", "qpsolvers", "cvxpy"} <= set(bilevel.available_solvers())


#: Backends that report an infeasible program only as "not solved", and why.
INFEASIBLE_UNDETECTED = {
    "qpsolvers:highs": "qpsolvers' HiGHS interface passes on no status",
}
#: Backends that report an unbounded program only as "not solved", and why.
UNBOUNDED_UNDETECTED = {
    **INFEASIBLE_UNDETECTED,
    "qpsolvers:quadprog": "quadprog needs P positive definite (ProblemError)",
    "qpsolvers:ecos": "qpsolvers' ECOS wrapper needs P positive definite (ProblemError)",
}

SEEDS = range(4)


@cache
def _known(seed: int, polyhedral_only: bool):
    return random_program(seed, polyhedral_only=polyhedral_only)


def _check_against_reference(name: str, program: ConeProgram, seed: int, polyhedral_only: bool):
    known = _known(seed, polyhedral_only)
    # the backend's own answer, before refinement, must already be close: refinement would
    # otherwise hide a wrong conversion whose answer lands in its basin. Interior-point
    # backends stop up to ~1e-4 away (Clarabel itself: 9e-5 on these programs); a wrong
    # conversion is off by O(1).
    raw = make_backend(name).solve_raw(program)
    assert raw.status in (Status.SOLVED, Status.INACCURATE), raw.backend_status
    for got, want in ((raw.x, known.x), (raw.z, known.z), (raw.s, known.s)):
        np.testing.assert_allclose(got, want, atol=1e-3, rtol=0)
    sol = bilevel.solve(program, solver=name)
    assert sol.solved, (sol, sol.backend_status)
    assert sol.solver == name
    np.testing.assert_allclose(sol.x, known.x, atol=1e-8, rtol=0)
    np.testing.assert_allclose(sol.z, known.z, atol=1e-8, rtol=0)
    np.testing.assert_allclose(sol.s, known.s, atol=1e-8, rtol=0)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("name", ALL)
def test_polyhedral_program_known_solution_and_derivative(name, seed):
    _check_against_reference(name, _known(seed, True).program, seed, True)


@pytest.mark.parametrize("name", ALL)
def test_sparse_polyhedral_program(name):
    p = _known(0, True).program
    sparse = ConeProgram(sp.csc_array(p.P), p.q, sp.csc_array(p.A), p.b, p.cones)
    _check_against_reference(name, sparse, 0, True)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("name", [n for n in CONIC if n != "clarabel"])
def test_soc_program_known_solution_and_derivative(name, seed):
    program = _known(seed, False).program
    assert max(c.dim for c in program.cones) == 6
    _check_against_reference(name, program, seed, False)


@pytest.mark.parametrize("name", POLYHEDRAL)
def test_qp_backend_rejects_soc3_naming_capable_backends(name):
    program = random_program(0).program  # SOC(2) ... SOC(6)
    with pytest.raises(NonPolyhedralConeError) as info:
        bilevel.solve(program, solver=name)
    assert isinstance(info.value, InvalidInputError) and isinstance(info.value, ValueError)
    message = str(info.value)
    assert "SOC(3)" in message and name in message
    assert "clarabel" in message and "cvxpy:CLARABEL" in message


def _infeasible() -> ConeProgram:  # x >= 1 and x <= 0
    return ConeProgram(np.eye(1), np.zeros(1), [[-1.0], [1.0]], [-1.0, 0.0], [("nonneg", 2)])


def _unbounded() -> ConeProgram:  # min -x, x >= 0
    return ConeProgram(np.zeros((1, 1)), [-1.0], [[-1.0]], [0.0], [("nonneg", 1)])


def _check_status(name: str, program: ConeProgram, expected: Status, undetected: dict):
    sol = bilevel.solve(program, solver=name)
    for v in (sol.x, sol.z, sol.s):
        assert np.all(np.isfinite(v))
    if name in undetected:
        assert sol.status in (Status.NUMERICAL_ERROR, Status.MAX_ITERATIONS), sol
    else:
        assert sol.status is expected, (sol, sol.backend_status)
    assert not sol.solved


@pytest.mark.parametrize("name", ALL)
def test_infeasible_program_status(name):
    _check_status(name, _infeasible(), Status.PRIMAL_INFEASIBLE, INFEASIBLE_UNDETECTED)


@pytest.mark.parametrize("name", ALL)
def test_unbounded_program_status(name):
    _check_status(name, _unbounded(), Status.DUAL_INFEASIBLE, UNBOUNDED_UNDETECTED)


UNDETECTED = sorted({(name, "infeasible") for name in INFEASIBLE_UNDETECTED}
                    | {(name, "unbounded") for name in UNBOUNDED_UNDETECTED})


@pytest.mark.parametrize(("name", "kind"), UNDETECTED)
def test_undetected_lists_name_backends_that_miss_the_status(name, kind):
    """Keeps the exception lists honest: a misspelt entry would exempt nothing and a backend
    that learnt to tell would stay exempt."""
    assert name in ALL, f"{name!r} is not a backend this suite collects: {ALL}"
    assert make_backend(name).name == name  # and the registry resolves it
    program, status = ((_infeasible(), Status.PRIMAL_INFEASIBLE) if kind == "infeasible"
                       else (_unbounded(), Status.DUAL_INFEASIBLE))
    sol = bilevel.solve(program, solver=name)
    assert sol.status is not status, f"{name} reports {status}: remove it from the list"


def test_unknown_qpsolvers_subsolver_lists_installed():
    with pytest.raises(SolverNotFound) as info:
        make_backend("qpsolvers:no_such_solver")
    assert info.value.available == [f"qpsolvers:{s}" for s in qpsolvers.available_solvers]
    for s in qpsolvers.available_solvers:
        assert f"qpsolvers:{s}" in str(info.value)
    with pytest.raises(SolverNotFound):
        make_backend("qpsolvers")  # a sub-solver is required


def test_unknown_cvxpy_solver_lists_installed():
    with pytest.raises(SolverNotFound) as info:
        bilevel.solve(_infeasible(), solver="cvxpy:NO_SUCH_SOLVER")
    for s in cvxpy.installed_solvers():
        assert f"cvxpy:{s}" in str(info.value)


@pytest.mark.parametrize(
    "name", [n for n in ALL if n != "clarabel"]
)
def test_unknown_setting_is_named(name):
    with pytest.raises(InvalidInputError) as info:
        make_backend(name, no_such_setting=1)
    assert info.value.field == "solver.settings.no_such_setting"


@pytest.mark.parametrize("value", [-1, 2**40, 1.5, "ten"])
def test_a_bad_clarabel_setting_value_is_named_with_its_type(value):
    """Values Clarabel's settings cannot hold (a negative or too large iteration count, which
    its Rust side rejects with an OverflowError, a float, a string) are an input error naming
    the setting and the expected type, never a traceback (the config fuzzer found -1)."""
    with pytest.raises(InvalidInputError, match="must be a non-negative integer") as info:
        make_backend("clarabel", max_iter=value)
    assert info.value.field == "solver.settings.max_iter"


@pytest.mark.parametrize("value", [-1e-8, -1, float("nan"), float("-inf")])
def test_a_negative_clarabel_tolerance_is_an_input_error(value):
    """Clarabel itself takes tol_feas = -1 without complaint (and then can report no better
    than AlmostSolved: a 2-variable QP it solves in 14 iterations); every
    real-valued setting is a tolerance, scaling, step or time, so a negative or NaN one is
    bad input. inf (a time limit) and 0 are allowed."""
    with pytest.raises(InvalidInputError, match=">= 0") as info:
        make_backend("clarabel", tol_feas=value)
    assert info.value.field == "solver.settings.tol_feas"
    make_backend("clarabel", time_limit=float("inf"), tol_feas=0.0)


@pytest.mark.parametrize(
    ("name", "settings"),
    [("proxsuite", {"max_iter": 1}), ("qpsolvers:osqp", {"max_iter": 1}),
     ("qpsolvers:proxqp", {"max_iter": 1}), ("cvxpy:SCS", {"max_iters": 1})],
)
def test_settings_are_forwarded(name, settings):
    program = random_program(0, polyhedral_only=True).program
    assert make_backend(name).solve_raw(program).status is Status.SOLVED
    raw = make_backend(name, **settings).solve_raw(program)
    assert raw.status in (Status.MAX_ITERATIONS, Status.INACCURATE), raw.backend_status


def test_proxsuite_warm_start_per_key():
    base = random_program(2, n=20, polyhedral_only=True).program
    rng = np.random.default_rng(0)
    programs = [base.replace(q=base.q + 0.5 * rng.normal(size=base.n)) for _ in range(3)]
    backend = make_backend("proxsuite")
    cold = [backend.solve_raw(p, key=k) for k, p in enumerate(programs)]
    assert all(r.status is Status.SOLVED and r.iterations > 0 for r in cold)
    # each key restarts from its own last answer: the same program takes no iterations
    again = [backend.solve_raw(p, key=k) for k, p in enumerate(programs)]
    assert [r.iterations for r in again] == [0, 0, 0]
    for a, c in zip(again, cold):
        np.testing.assert_allclose(a.x, c.x, atol=1e-8)
    # without warm starts (or with one shared slot cycling programs) it starts over
    plain = make_backend("proxsuite", warm_start=False)
    plain.solve_raw(programs[0], key=0)
    assert plain.solve_raw(programs[0], key=0).iterations > 0
    # a failed solve empties the slot; the next solve under that key starts cold and works
    assert backend.solve_raw(_infeasible(), key=0).status is Status.PRIMAL_INFEASIBLE
    assert backend.solve_raw(programs[0], key=0).iterations > 0
    assert backend.solve_raw(programs[1], key=1).iterations == 0
    # the base signature still works
    sol = bilevel.solve(programs[0], solver="proxsuite")
    np.testing.assert_allclose(sol.x, cold[0].x, atol=1e-8)


def _proxqp_answers(name: str, allocation_seed: int, **options) -> np.ndarray:
    """x of 60 ProxQP solves on three keys (warm-started per key where the backend does
    that), with a seeded pattern of allocations in between (what differs between two
    processes running one plan)."""
    base = random_program(3, n=20, polyhedral_only=True).program
    data_rng, junk_rng = np.random.default_rng(0), np.random.default_rng(allocation_seed)
    backend = make_backend(name, **options)
    kept, answers = [], []
    for i in range(60):
        program = base.replace(q=base.q + 0.3 * data_rng.normal(size=base.n),
                               b=base.b + 0.05 * data_rng.normal(size=base.m))
        kept.append([np.empty(int(k)) for k in junk_rng.integers(1, 200, junk_rng.integers(0, 4))])
        answers.append(backend.solve_raw(program, key=i % 3).x)
    return np.array(answers)


@pytest.mark.parametrize("name", ["proxsuite", "qpsolvers:proxqp"])
def test_proxqp_answers_do_not_depend_on_the_allocator(name):
    """The same programs give the same bits whatever was allocated in between. ProxQP's
    PrimalDualLDLT dense backend (its ``Automatic`` choice here) fails this for
    ``proxsuite`` when warm-started, by up to 2e-10 in x in runs here, which made that
    backend's plans differ from run to run; the default ``dense_backend="PrimalLDLT"``
    passes it. ``qpsolvers:proxqp`` uses ProxQP's sparse solver by default (its dense
    ``proxqp.dense.solve``, a fresh solver per call, gave two different answers in eight
    replays of a plan's calls: experiments/proxsuite_determinism.py)."""
    reference = _proxqp_answers(name, 0)
    for seed in range(1, 6):
        np.testing.assert_array_equal(_proxqp_answers(name, seed), reference)
    if name == "proxsuite":
        with pytest.raises(InvalidInputError,
                           match=r"solver\.settings\.dense_backend.*PrimalLDLT"):
            make_backend(name, dense_backend="ldlt")


def test_polyhedral_form_signs():
    cones = (bilevel.ZeroCone(1), bilevel.NonnegativeCone(1), bilevel.SecondOrderCone(2),
             bilevel.SecondOrderCone(1))
    form = polyhedral_form(cones, "test")
    assert (form.n_eq, form.n_in) == (1, 4)
    np.testing.assert_array_equal(
        form.M,
        [[1, 0, 0, 0, 0],
         [0, 1, 0, 0, 0],
         [0, 0, 1, 1, 0],   # t + y >= 0
         [0, 0, 1, -1, 0],  # t - y >= 0
         [0, 0, 0, 0, 1]],
    )
    # z0 = l+ + l-, z1 = l+ - l- on the SOC(2) block
    z = form.cone_dual(np.array([-3.0]), np.array([1.0, 2.0, 5.0, 7.0]))
    np.testing.assert_array_equal(z, [-3.0, 1.0, 7.0, -3.0, 7.0])
    assert polyhedral_form(cones, "test") is form  # cached by cone tuple
    with pytest.raises(NonPolyhedralConeError, match=r"cones\[1\].*SOC\(3\)"):
        polyhedral_form((bilevel.ZeroCone(1), bilevel.SecondOrderCone(3)), "test")


def test_polyhedral_qp_is_exact():
    known = random_program(3, polyhedral_only=True)
    form = polyhedral_form(known.program.cones, "test")
    qp = to_qp(known.program, form)
    slack = known.program.b - known.program.A @ known.x
    np.testing.assert_allclose(qp.A_eq @ known.x, qp.b_eq, atol=1e-12)
    assert np.all(qp.G @ known.x <= qp.h + 1e-12)
    # the known cone dual is z = M'(y, lambda) for lambda >= 0 complementary to T s
    v = np.linalg.lstsq(form.Mt, known.z, rcond=None)[0]
    np.testing.assert_allclose(form.Mt @ v, known.z, atol=1e-12)
    lam = v[form.n_eq :]
    assert np.all(lam >= -1e-12)
    np.testing.assert_allclose(lam * (form.T @ slack), 0.0, atol=1e-10)


def test_registered_backends_and_extras(monkeypatch):
    for name in ("proxsuite", "qpsolvers", "cvxpy"):
        assert backends.get(name).extra == name
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n == "proxsuite" else real(n, *a)
    )
    with pytest.raises(SolverNotFound, match=r"bilevel\[proxsuite\]") as info:
        make_backend("proxsuite")
    assert "'proxsuite' is not installed" in str(info.value)  # known, just not installed


def test_importing_bilevel_imports_no_optional_backend():
    code = (
        "import sys, bilevel, bilevel.solvers\n"
        "bilevel.available_solvers()\n"
        "loaded = [m for m in ('proxsuite', 'qpsolvers', 'cvxpy') if m in sys.modules]\n"
        "assert not loaded, loaded\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
