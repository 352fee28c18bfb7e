"""Refinement and KKT derivatives on random programs with a known solution."""

import diffcp
import numpy as np
import pytest
import scipy.sparse as sp
from programs import random_program

import bilevel
from bilevel import ConeProgram, KKTSystem, solution_adjoint, solution_derivative
from bilevel.cone_algebra import jordan_product

SEEDS = range(8)


def directions(program, seed, p=3):
    rng = np.random.default_rng(1000 + seed)
    n, m = program.n, program.m
    dP = rng.normal(size=(n, n, p))
    dP = dP + dP.transpose(1, 0, 2)
    return dP, rng.normal(size=(n, p)), rng.normal(size=(m, n, p)), rng.normal(size=(m, p))


def perturbed(program, t, dP, dq, dA, db):
    return program.replace(P=program.P + t * dP, q=program.q + t * dq,
                           A=program.A + t * dA, b=program.b + t * db)


def test_generator_covers_every_placement():
    placements = {p for seed in SEEDS for (_, _, p) in random_program(seed).placements}
    assert {"zero", "nonneg", "s_interior", "apex", "boundary"} <= placements


@pytest.mark.parametrize("seed", SEEDS)
def test_refined_solution_matches_known_optimum(seed):
    kp = random_program(seed)
    sol = bilevel.solve(kp.program)
    assert sol.solved
    assert sol.kkt_residual <= 1e-10
    for got, want in ((sol.x, kp.x), (sol.z, kp.z), (sol.s, kp.s)):
        np.testing.assert_allclose(got, want, atol=1e-9)


def test_refinement_is_needed():
    """Clarabel's default stopping point is visibly off; refinement fixes it."""
    errors = []
    for seed in SEEDS:
        kp = random_program(seed)
        raw = bilevel.solve(kp.program, polish=False)
        errors.append(np.abs(raw.x - kp.x).max())
    assert max(errors) > 1e-7


@pytest.mark.parametrize("seed", SEEDS)
def test_exact_derivative_matches_known_point_and_finite_differences(seed):
    kp = random_program(seed)
    program = kp.program
    sol = bilevel.solve(program)
    dP, dq, dA, db = directions(program, seed)
    d = solution_derivative(program, sol, dP, dq, dA, db)
    assert not d.degenerate
    at_known = KKTSystem(program, kp.x, kp.s, kp.z).jacobian(dP, dq, dA, db)
    for got, want in zip((d.dx, d.dz, d.ds), at_known):
        np.testing.assert_allclose(got, want, atol=1e-8)
    eps = 1e-6
    for k in range(dq.shape[1]):
        plus = bilevel.solve(perturbed(program, eps, dP[..., k], dq[:, k], dA[..., k], db[:, k]))
        minus = bilevel.solve(perturbed(program, -eps, dP[..., k], dq[:, k], dA[..., k], db[:, k]))
        scale = max(1.0, np.abs(d.dx[:, k]).max())
        np.testing.assert_allclose((plus.x - minus.x) / (2 * eps), d.dx[:, k], atol=1e-5 * scale)
        np.testing.assert_allclose((plus.z - minus.z) / (2 * eps), d.dz[:, k], atol=1e-5 * scale)


@pytest.mark.parametrize("seed", SEEDS)
def test_adjoint_is_transposed_jacobian(seed):
    kp = random_program(seed)
    program = kp.program
    sol = bilevel.solve(program)
    rng = np.random.default_rng(seed)
    gx, gz, gs = rng.normal(size=program.n), rng.normal(size=program.m), rng.normal(size=program.m)
    for kappa in (0.0, 1e-3):
        adj = solution_adjoint(program, sol, gx, gz, gs, kappa=kappa)
        dP, dq, dA, db = directions(program, seed)
        d = solution_derivative(program, sol, dP, dq, dA, db, kappa=kappa)
        forward = gx @ d.dx + gz @ d.dz + gs @ d.ds
        backward = (np.einsum("ij,ijp->p", adj.dP, dP) + adj.dq @ dq
                    + np.einsum("ij,ijp->p", adj.dA, dA) + adj.db @ db)
        np.testing.assert_allclose(backward, forward, rtol=1e-9, atol=1e-9)


def _diffcp_epigraph(program):
    """The QP as an SOCP with a linear objective (diffcp's dense mode takes no P)."""
    n, m = program.n, program.m
    F = np.linalg.cholesky(program.P).T  # P = F'F; 1/2||Fx||^2 <= t as a rotated cone
    A = np.zeros((m + n + 2, n + 1))
    b = np.zeros(m + n + 2)
    A[:m, :n], b[:m] = program.A, program.b
    A[m, n], b[m] = -0.5, 0.5
    A[m + 1 : m + 1 + n, :n] = -F / np.sqrt(2)
    A[m + 1 + n, n], b[m + 1 + n] = -0.5, -0.5
    c = np.concatenate([program.q, [1.0]])
    cones = {
        "z": sum(c.dim for c in program.cones if c.kind == "zero"),
        "l": sum(c.dim for c in program.cones if c.kind == "nonneg"),
        "q": [c.dim for c in program.cones if c.kind == "soc"] + [n + 2],
    }
    return A, b, c, cones


def _cholesky_derivative(L, dP):
    """``dL`` for ``P = L L'`` (L lower) along a symmetric ``dP``: ``L Phi(L^-1 dP L^-T)``,
    ``Phi`` = the lower triangle with the diagonal halved."""
    Li = np.linalg.inv(L)
    X = Li @ dP @ Li.T
    return L @ (np.tril(X) - 0.5 * np.diag(np.diag(X)))


#: diffcp's derivative map and ours, evaluated at the same refined point, agree to 4e-12 of
#: each direction's largest |dx| on seeds 0-3. (At diffcp's own Clarabel solution, which
#: stops 1e-8 to 3e-6 from the optimum, the two differed by up to 5.3e-6: that was the
#: reference's solve error, and it depended on the CPU.)
DIFFCP_RTOL = 1e-9


def _epigraph_direction(program, A, b, dq, dA, db, dP=None):
    """One QP data direction as the epigraph form's ``(dA, db, dc)`` for diffcp's
    ``derivative``; ``dP`` moves the Cholesky factor ``F`` in the rotated cone's rows."""
    n, m = program.n, program.m
    dA_ep = np.zeros_like(A)
    dA_ep[:m, :n] = dA
    if dP is not None:
        L = np.linalg.cholesky(program.P)
        dA_ep[m + 1 : m + 1 + n, :n] = -_cholesky_derivative(L, dP).T / np.sqrt(2)
    db_ep = np.zeros_like(b)
    db_ep[:m] = db
    return sp.csc_matrix(dA_ep), db_ep, np.concatenate([dq, [0.0]])


def _epigraph_solution(program, A, b, c):
    """The epigraph SOCP solved and refined by ``bilevel.solve``; its ``x`` must be the QP's."""
    n = program.n
    epigraph = ConeProgram(np.zeros((n + 1, n + 1)), c, A, b,
                           list(program.cones) + [("soc", n + 2)])
    solution = bilevel.solve(epigraph)
    assert solution.status == "solved"
    return solution


@pytest.mark.parametrize("seed", range(4))
def test_derivative_matches_diffcp(seed, monkeypatch):
    """All four data directions against diffcp, on the epigraph form of the QP.

    diffcp's dense mode takes no quadratic objective, so ``P = F'F`` moves into a rotated
    cone; a ``dP`` direction becomes ``dF`` (the derivative of the Cholesky factor) there.
    Direction k perturbs one of ``P, q, A, b`` only, so that each term is held to a
    tolerance relative to its own effect. diffcp differentiates its residual map at the
    point its solver returns; that point is replaced by the refined epigraph solution (the
    QP's own ``x`` to 1e-12), so that what is compared is the two derivative computations
    and not two solvers' accuracy.
    """
    import diffcp.cone_program

    program = random_program(seed).program
    n, m = program.n, program.m
    A, b, c, cones = _diffcp_epigraph(program)
    solution = bilevel.solve(program)
    epigraph = _epigraph_solution(program, A, b, c)
    np.testing.assert_allclose(epigraph.x[:n], solution.x, rtol=0, atol=1e-12)
    point = {"x": epigraph.x.copy(), "y": epigraph.z.copy(), "s": epigraph.s.copy(),
             "info": {"status": "Solved"}}
    monkeypatch.setattr(diffcp.cone_program, "solve_internal", lambda *a, **k: point)
    _, _, _, derivative, _ = diffcp.solve_and_derivative(
        sp.csc_matrix(A), b, c, cones, solve_method="Clarabel", mode="dense")
    dP, dq, dA, db = directions(program, seed, p=4)
    for k, data in enumerate((dP, dq, dA, db)):
        keep = data[..., k].copy()
        data[...] = 0.0
        data[..., k] = keep  # direction k: P, q, A or b alone
    d = solution_derivative(program, solution, dP, dq, dA, db)
    for k in range(4):
        dx_ref, dz_ref, _ = derivative(*_epigraph_direction(
            program, A, b, dq[:, k], dA[..., k], db[:, k], dP[..., k]))
        scale = np.abs(d.dx[:, k]).max()
        assert scale > 0.1  # each direction moves the solution
        np.testing.assert_allclose(d.dx[:, k], dx_ref[:n], rtol=0, atol=DIFFCP_RTOL * scale)
        np.testing.assert_allclose(d.dz[:, k], dz_ref[:m], rtol=0, atol=DIFFCP_RTOL * scale)


def test_diffcp_end_to_end_within_its_solve_error():
    """diffcp's own solve and derivative, unpatched: the derivative differs from ours by no
    more than a small multiple of its solution's distance from the refined optimum (the
    error a derivative taken at that inexact point carries)."""
    for seed in range(4):
        program = random_program(seed).program
        n = program.n
        A, b, c, cones = _diffcp_epigraph(program)
        tight = dict(tol_gap_abs=1e-13, tol_gap_rel=1e-13, tol_feas=1e-13, max_iter=500)
        x_ref, _, _, derivative, _ = diffcp.solve_and_derivative(
            sp.csc_matrix(A), b, c, cones, solve_method="Clarabel", mode="dense", **tight)
        solution = bilevel.solve(program)
        solve_error = np.abs(x_ref[:n] - solution.x).max() / max(1.0, np.abs(solution.x).max())
        dP, dq, dA, db = directions(program, seed, p=1)
        d = solution_derivative(program, solution, np.zeros_like(dP), dq, dA, db)
        dx_ref, _, _ = derivative(*_epigraph_direction(program, A, b, dq[:, 0], dA[..., 0],
                                                       db[:, 0]))
        scale = np.abs(d.dx[:, 0]).max()
        assert np.abs(d.dx[:, 0] - dx_ref[:n]).max() <= 1e-9 * scale + 100 * solve_error * scale


@pytest.mark.parametrize("seed", range(4))
def test_central_point_and_smoothed_derivative_limit(seed):
    program = random_program(seed).program
    sol = bilevel.solve(program)
    dP, dq, dA, db = directions(program, seed)
    exact = solution_derivative(program, sol, dP, dq, dA, db)
    gaps = []
    for kappa in (1e-2, 1e-4, 1e-6, 1e-8):
        d = solution_derivative(program, sol, dP, dq, dA, db, kappa=kappa)
        comp = jordan_product(program.layout, d.s, d.z) - kappa * program.layout.identity
        comp[program.layout.zero] = 0.0
        assert np.abs(comp).max() <= 1e-10
        assert np.all(program.layout.identity @ d.s >= 0)
        gaps.append(np.abs(d.dx - exact.dx).max())
    # the smoothed derivative tends to the exact one (linearly in kappa here)
    assert gaps[-1] < 1e-4 * max(1.0, np.abs(exact.dx).max())
    assert gaps[0] > gaps[1] > gaps[2] > gaps[3]


def degenerate_program():
    """min 1/2 x^2 s.t. x >= 0: optimum x = 0 with s = z = 0 (not strictly complementary)."""
    return ConeProgram(np.eye(1), np.zeros(1), -np.eye(1), np.zeros(1), [("nonneg", 1)])


def test_degenerate_point_is_reported_finite_and_bounded():
    program = degenerate_program()
    sol = bilevel.solve(program)
    assert sol.solved and abs(sol.x[0]) < 1e-9
    d = solution_derivative(program, sol, dq=np.array([[1.0, -1.0]]))
    assert d.degenerate
    # K = [[1, -1], [0, 0]] (s = z = 0): the least-squares (minimum-norm) solution of
    # dx - dz = -dq is dx = -dq/2, dz = dq/2, halfway between the one-sided derivatives
    # 0 (q up) and -1 (q down)
    np.testing.assert_allclose(d.dx, [[-0.5, 0.5]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(d.dz, [[0.5, -0.5]], rtol=0, atol=1e-12)
    # on the central path x = s = z = sqrt(kappa), K = [[1, -1], [z, s]] is regular and
    # dx = -dq/2 for every kappa
    for kappa in (1e-2, 1e-6, 1e-10):
        smooth = solution_derivative(program, sol, dq=np.array([[1.0]]), kappa=kappa)
        assert not smooth.degenerate
        np.testing.assert_allclose(smooth.dx, [[-0.5]], rtol=0, atol=1e-9)
        np.testing.assert_allclose(smooth.dz, [[0.5]], rtol=0, atol=1e-9)


def test_bad_directions_are_rejected():
    program = random_program(0).program
    sol = bilevel.solve(program)
    with pytest.raises(ValueError, match="dq"):
        solution_derivative(program, sol, dq=np.ones((program.n + 1, 2)))
    with pytest.raises(ValueError, match="directions"):
        solution_derivative(program, sol, dq=np.ones((program.n, 2)), db=np.ones((program.m, 3)))
    with pytest.raises(ValueError, match="kappa"):
        solution_derivative(program, sol, dq=np.ones((program.n, 1)), kappa=-1.0)


@pytest.mark.parametrize("seed", SEEDS[:4])
def test_sparse_directions_give_the_dense_jacobian(seed):
    """COO data derivatives (how tasks emit them) contract to the dense directions' result."""
    kp = random_program(seed)
    program = kp.program
    sol = bilevel.solve(program)
    dP, dq, dA, db = directions(program, seed)
    rng = np.random.default_rng(seed)
    dA[rng.random(dA.shape) < 0.7] = 0.0  # sparse, like a task's
    system = KKTSystem(program, sol.x, sol.s, sol.z)
    dense = system.jacobian(dP, dq, dA, db)
    coo = system.jacobian(bilevel.SparseDirections.from_dense(dP, dq, dA, db))
    for got, want in zip(coo, dense):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    # duplicates add up: dA split into two halves listed separately
    r, c, k, v = bilevel.SparseDirections.from_dense(dA=dA).dA
    split = (np.concatenate([r, r]), np.concatenate([c, c]), np.concatenate([k, k]),
             np.concatenate([0.25 * v, 0.75 * v]))
    twice = system.jacobian(bilevel.SparseDirections(dq.shape[1], dA=split))
    once = system.jacobian(dA=dA)
    for got, want in zip(twice, once):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", SEEDS[:4])
def test_sparse_program_gives_the_dense_derivative_and_adjoint(seed):
    """The same program with scipy.sparse ``P`` and ``A`` (large programs take the sparse
    path): the same refined point, derivative and adjoint, exact and smoothed."""
    program = random_program(seed).program
    sparse = ConeProgram(sp.csc_array(program.P), program.q, sp.csc_array(program.A),
                         program.b, program.cones)
    sol, sol_sparse = bilevel.solve(program), bilevel.solve(sparse)
    np.testing.assert_allclose(sol_sparse.x, sol.x, rtol=0, atol=1e-10)
    dirs = directions(program, seed)
    rng = np.random.default_rng(seed)
    g = rng.normal(size=program.n), rng.normal(size=program.m), rng.normal(size=program.m)
    for kappa in (0.0, 1e-3):
        want = solution_derivative(program, sol, *dirs, kappa=kappa)
        got = solution_derivative(sparse, sol_sparse, *dirs, kappa=kappa)
        scale = np.abs(want.dx).max()
        for a, b in ((got.dx, want.dx), (got.dz, want.dz), (got.ds, want.ds)):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * scale)
        adj, adj_sparse = (solution_adjoint(p, s_, *g, kappa=kappa)
                           for p, s_ in ((program, sol), (sparse, sol_sparse)))
        for name in ("dP", "dq", "dA", "db"):
            want_g = getattr(adj, name)
            np.testing.assert_allclose(np.asarray(getattr(adj_sparse, name)), want_g, rtol=0,
                                       atol=1e-9 * np.abs(want_g).max())
